"""The flexible power train (FP) stepped forward with its inputs held: :class:`FPForwardStepper`,
the :class:`invdyn.forward.ForwardStepper` of FP's equations (:mod:`invdyn.fp`) with the gear
and clutch state.

The compiled step (:mod:`invdyn.forward_kernel`) switches the clutch state exactly where it
changes, by its events: while the clutch slips in gear, its output speed omega_c reaches idle
(:func:`invdyn.fp.clutch_output_speed`) and it locks with omega_e = idle = omega_c; while it is
locked, the engine speed falls to idle and it slips (:func:`invdyn.fp.slip`). Gear changes
happen at the start of a step with the rules of :func:`invdyn.fp.change_gear`.
"""
from __future__ import annotations

import numpy as np

from . import fp, sp
from .forward import ForwardStepper

_STATES = ("v", "omega_e", "theta_d", "p_i")


def _x(z) -> dict:
    return {name: float(z[i]) for i, name in enumerate(_STATES)}


class FPForwardStepper(ForwardStepper):
    """The forward FP model.

    State: v [m/s], omega_e [rad/s], theta_d [rad], p_i [Pa], fuel mass [kg], distance [m],
    the engaged gear and the clutch state (``clutch``, the driveline state). Starts at rest in
    neutral with the engine idling (:func:`invdyn.fp.idle_state`) and the driveshaft relaxed.
    ``lockup_times`` [s]: when the clutch locked inside a step.
    """

    model, params_type = fp.MODEL, fp.FPParams

    def reset(self, v0: float = 0.0, p0: float | None = None):
        """At rest (or rolling at v0 [m/s]) in neutral, engine idling, theta_d = 0; p_i = p0 [Pa] or idle."""
        if not (np.isfinite(v0) and v0 >= 0.0):
            raise ValueError(f"v0 = {v0} m/s must be finite and >= 0")
        omega, p_idle, area = fp.idle_state(self.P)
        self.t = 0.0
        self.x = np.array([v0, omega, 0.0, p_idle if p0 is None else p0, 0.0, 0.0])
        self.gear = 0
        self.driveline = "open"
        self.inputs = (area, 0.0, 0, 0.0)
        self.lockup_times: list[float] = []

    @property
    def clutch(self) -> str:
        """The clutch state, one of :data:`invdyn.fp.CLUTCH_STATES`."""
        return self.driveline

    @clutch.setter
    def clutch(self, state: str) -> None:
        self.driveline = state

    def engage(self, gear: int) -> None:
        """A gear change by :func:`invdyn.fp.change_gear`; a slipping clutch is also checked for
        lock-up at every step's start (a gear change may have made its output speed reach idle)."""
        if gear != self.gear or self.clutch == "slipping":
            old, new = float(sp.total_ratio(self.gear, self.P)), float(sp.total_ratio(gear, self.P))
            x, self.clutch = fp.change_gear(_x(self.x), self.clutch, old, new, self.P)
            self.x[:4] = [x[n] for n in _STATES]
        self.gear = gear

    def _switched(self, t: float, end: str, t_switch: float | None) -> None:
        self.driveline = end
        if t_switch is not None and end == "locked":
            self.lockup_times.append(t + t_switch)

    def outputs(self) -> dict:
        """The outputs after the last step, as a dict.

        v [m/s], omega_e [rad/s], theta_d [rad], p_i [Pa], accel [m/s2] (with the standstill
        hold), gear (int), clutch (one of :data:`invdyn.fp.CLUTCH_STATES`), clutch_code (its
        index: 0 open, 1 slipping, 2 locked), fuel_rate [kg/s] (floored at idle flow),
        shaft_torque [N m], F_wheel = T_s / r [N], fuel_mass [kg], distance [m].
        """
        P = self.P
        A_eff, brake_force, gear, grade = self.inputs
        x = _x(self.x)
        ratio = float(sp.total_ratio(gear, P))
        u = {"A_eff": A_eff, "brake_force": brake_force, "drive_ratio": ratio, "road_grade": grade}
        T_s = float(fp.shaft_torque(x, ratio, self.clutch, P))
        omega = x["omega_e"] if self.clutch == "locked" else float(P.idle_speed)
        return {"v": x["v"], "omega_e": omega, "theta_d": x["theta_d"], "p_i": x["p_i"],
                "accel": float(fp.acceleration(x, u, self.clutch, P)), "gear": int(gear), "clutch": self.clutch,
                "clutch_code": fp.CLUTCH_STATES.index(self.clutch),
                "fuel_rate": float(sp.fuel_rate(omega, x["p_i"], P)), "shaft_torque": T_s,
                "F_wheel": T_s / P.wheel_radius, "fuel_mass": float(self.x[4]), "distance": float(self.x[5])}
