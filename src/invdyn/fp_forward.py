"""Forward dynamic simulation of the flexible power train (FP).

The same two users as :mod:`invdyn.forward` has for SP, on FP's equations (:mod:`invdyn.fp`):

* :class:`FPForwardStepper` advances the model over one communication step with the inputs
  held (the forward FMU, the open-loop round trip), same interface as
  :class:`invdyn.forward.SPForwardStepper` plus the gear and clutch state in its outputs.
* :func:`simulate_forward_pid_fp` closes the loop with the paper's PID driver
  (:class:`invdyn.forward.PIDDriver`) tracking the raw cycle, for the Fig. 7/8 comparison.

The stepper runs on the compiled kernel (:mod:`invdyn.forward_kernel`); the PID simulation
integrates with :func:`integrate_fp`: LSODA between events, with the kernel's terminal events,
which switch the hybrid state exactly where it changes instead of chattering on a kink:

* stop: the speed reaches 0 while moving; the dry-friction brake then holds the vehicle
  (speed rate 0) while the drive force does not exceed the brake force;
* release: at rest, the drive force T_s / r - F_road(0) rises past the brake force;
* the driveline's switch (:attr:`invdyn.fp.MODEL` ``.driveline``): while the clutch slips in
  gear, its output speed omega_c reaches idle (:func:`invdyn.fp.clutch_output_speed`) and the
  clutch locks with omega_e = idle = omega_c; while it is locked, the engine speed falls to
  idle and the clutch slips (:func:`invdyn.fp.slip`).

Gear changes happen at the start of a step with the rules of :func:`invdyn.fp.change_gear`.
"""
from __future__ import annotations

import time as _time

import numpy as np
from scipy.integrate import solve_ivp

from . import fp, sp
from .cycles import Cycle, with_rest_at_ends
from .forward import PIDDriver, check_inputs, road_grade_steps
from .forward_kernel import MAX_SUBSTEP, DrivelineStepper
from .results import SimulationResult
from .tracking import check_tracking

#: Absolute tolerances: v [m/s], omega_e [rad/s], theta_d [rad], p_i [Pa], fuel [kg], distance [m].
ATOL = (1e-7, 1e-5, 1e-9, 1e-2, 1e-10, 1e-6)
_STATES = ("v", "omega_e", "theta_d", "p_i")
_MAX_EVENTS = 1000
_DRIVELINE = {d.name: d for d in fp.MODEL.driveline}
_RELEASE_MARGIN = 0.1       # [N]: the drive force must exceed the brake force by this to start moving
# (smaller margins let round-off of a zero net force at rest chatter between stop and release)


def _x(z, at_rest=False) -> dict:
    return {"v": 0.0 if at_rest else float(z[0]), "omega_e": float(z[1]), "theta_d": float(z[2]),
            "p_i": float(z[3])}


def _u(A_eff, brake_force, ratio, road_grade=0.0) -> dict:
    return {"A_eff": A_eff, "brake_force": brake_force, "drive_ratio": ratio, "road_grade": road_grade}


def model_rates(z, A_eff, brake_force, ratio, clutch, at_rest, P: fp.FPParams, road_grade=0.0) -> list:
    """Rates of (v, omega_e, theta_d, p_i, fuel mass, distance) in clutch state ``clutch``.

    ``at_rest``: the brake holds the vehicle, v = 0 and v' = 0.
    """
    x = _x(z, at_rest)
    r = fp.rhs_for(clutch)(x, _u(A_eff, brake_force, ratio, road_grade), P)
    omega = x["omega_e"] if clutch == "locked" else P.idle_speed
    return [0.0 if at_rest else float(r["v"]), float(r["omega_e"]), float(r["theta_d"]), float(r["p_i"]),
            float(sp.fuel_rate(omega, x["p_i"], P)), x["v"]]


def drive_force(z, ratio, clutch, P: fp.FPParams, road_grade=0.0) -> float:
    """Force that would move the vehicle from rest: T_s / r - F_road(0). [N]"""
    x = _x(z, at_rest=True)
    return float(fp.shaft_torque(x, ratio, clutch, P)) / P.wheel_radius - float(sp.road_load(0.0, road_grade, P)[0])


def integrate_fp(t0: float, t1: float, z, clutch: str, ratio: float, controls, P: fp.FPParams,
                 rtol: float, atol, road_grade: float = 0.0) -> tuple:
    """Integrate FP from t0 to t1 in gear ``ratio`` on a road of grade ``road_grade`` [rad] with
    the stop, release and lock-up events.

    Parameters
    ----------
    z : (v, omega_e, theta_d, p_i, fuel mass, distance, *extra) at t0
    clutch : clutch state at t0, one of :data:`invdyn.fp.CLUTCH_STATES`
    controls : ``controls(t, z, clutch, at_rest) -> (A_eff, brake_force, extra_rates)``: the
        inputs (held, or a driver's feedback) and the rates of the extra states
    rtol, atol : solver tolerances (atol per entry of z)

    Returns
    -------
    (z at t1, clutch at t1, dict of counters: nfev, steps, stops, releases, lockups, slips,
    lockup_times)
    """
    z = np.array(z, dtype=float)
    stats = {"nfev": 0, "steps": 0, "stops": 0, "releases": 0, "lockups": 0, "slips": 0, "lockup_times": []}

    def rhs(t, y, clutch, at_rest):
        A_eff, brake, extra = controls(t, y, clutch, at_rest)
        return model_rates(y, A_eff, brake, ratio, clutch, at_rest, P, road_grade) + list(extra)

    def held(t, y, clutch):
        _, brake, _ = controls(t, y, clutch, True)
        return drive_force(y, ratio, clutch, P, road_grade) <= brake + _RELEASE_MARGIN   # as the release event

    def stop(t, y, clutch, at_rest):
        return y[0]

    def release(t, y, clutch, at_rest):
        # strictly more than the brake force: a drive force equal to it (both 0 in neutral on a
        # level road) holds the vehicle and must not fire the event again and again
        _, brake, _ = controls(t, y, clutch, True)
        return drive_force(y, ratio, clutch, P, road_grade) - brake - _RELEASE_MARGIN

    def switch(t, y, clutch, at_rest):
        return float(_DRIVELINE[clutch].switch_margin(_x(y, at_rest), _u(0.0, 0.0, ratio, road_grade), P))

    stop.terminal, stop.direction = True, -1.0
    release.terminal, release.direction = True, 1.0
    switch.terminal, switch.direction = True, 1.0

    at_rest = z[0] <= 0.0 and held(t0, z, clutch)
    if at_rest:
        z[0] = 0.0
    for _ in range(_MAX_EVENTS):
        if t0 >= t1:
            break
        events = [release if at_rest else stop]
        if _DRIVELINE[clutch].switches_to is not None and ratio > 0.0:
            events.append(switch)
        try:
            sol = solve_ivp(rhs, (t0, t1), z, method="LSODA", rtol=rtol, atol=atol, args=(clutch, at_rest),
                            events=events)
        except ValueError:
            # scipy locates events on LSODA's interpolant, which can miss the sign change the
            # step itself saw (brentq: "f(a) and f(b) must have different signs"): Radau's
            # collocation interpolant agrees with its steps
            sol = solve_ivp(rhs, (t0, t1), z, method="Radau", rtol=rtol, atol=atol, args=(clutch, at_rest),
                            events=events)
        if not sol.success:
            raise RuntimeError(f"FP forward model: solver failed at t = {t0:.3f} s: {sol.message}")
        stats["nfev"] += sol.nfev
        stats["steps"] += max(len(sol.t) - 1, 0)
        z, t0 = sol.y[:, -1].copy(), float(sol.t[-1])
        if sol.status == 0:
            break
        fired = [e for e, te in zip(events, sol.t_events) if te.size]
        if stop in fired:
            stats["stops"] += 1
            z[0] = 0.0
            at_rest = held(t0, z, clutch)
        if release in fired:
            stats["releases"] += 1
            at_rest = False
        if switch in fired:
            d = _DRIVELINE[clutch]
            z[1] = d.on_switch(_x(z, at_rest), P)["omega_e"]
            clutch = d.switches_to
            if clutch == "locked":
                stats["lockups"] += 1
                stats["lockup_times"].append(t0)
            else:
                stats["slips"] += 1
    else:
        raise RuntimeError(f"FP forward model: more than {_MAX_EVENTS} events in one step ending at t = {t1:.3f} s")
    z[0] = max(z[0], 0.0)
    return z, clutch, stats


class FPForwardStepper:
    """The forward FP model advanced step by step with the inputs held over each step.

    State: v [m/s], omega_e [rad/s], theta_d [rad], p_i [Pa], fuel mass [kg], distance [m],
    the engaged gear and the clutch state. Starts at rest in neutral with the engine idling
    (:func:`invdyn.fp.idle_state`) and the driveshaft relaxed.
    """

    def __init__(self, params: fp.FPParams | None = None, max_substep: float = MAX_SUBSTEP):
        self.P = params or fp.FPParams()
        self.kernel = DrivelineStepper(fp.MODEL, self.P, max_substep)
        self.reset()

    def reset(self, v0: float = 0.0, p0: float | None = None):
        """At rest (or rolling at v0 [m/s]) in neutral, engine idling, theta_d = 0; p_i = p0 [Pa] or idle."""
        if not (np.isfinite(v0) and v0 >= 0.0):
            raise ValueError(f"v0 = {v0} m/s must be finite and >= 0")
        omega, p_idle, area = fp.idle_state(self.P)
        self.t = 0.0
        self.x = np.array([v0, omega, 0.0, p_idle if p0 is None else p0, 0.0, 0.0])
        self.gear = 0
        self.clutch = "open"
        self.inputs = (area, 0.0, 0, 0.0)
        self.lockup_times: list[float] = []

    def step(self, t: float, h: float, A_eff: float, brake_force: float, gear: int, road_grade: float = 0.0):
        """Advance from t to t + h [s] with the inputs held (``road_grade`` [rad], positive uphill);
        a gear change applies at t."""
        P = self.P
        check_inputs(A_eff, brake_force, gear, P, road_grade)
        if not (np.isfinite(h) and h >= 0.0):
            raise ValueError(f"step size h = {h} s must be finite and >= 0")
        gear = int(gear)
        if gear != self.gear or self.clutch == "slipping":
            old, new = float(sp.total_ratio(self.gear, P)), float(sp.total_ratio(gear, P))
            x, self.clutch = fp.change_gear(_x(self.x), self.clutch, old, new, P)
            self.x[:4] = [x[n] for n in _STATES]
        self.gear = gear
        self.inputs = (float(A_eff), float(brake_force), gear, float(road_grade))
        if h > 0.0:
            u = np.array([A_eff, brake_force, float(sp.total_ratio(gear, P)), road_grade], dtype=float)
            self.clutch, _, t_switch = self.kernel.advance(self.x, self.clutch, u, h)
            if t_switch is not None and self.clutch == "locked":
                self.lockup_times.append(t + t_switch)
        self.t = t + h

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
        u = _u(A_eff, brake_force, ratio, grade)
        T_s = float(fp.shaft_torque(x, ratio, self.clutch, P))
        omega = x["omega_e"] if self.clutch == "locked" else float(P.idle_speed)
        return {"v": x["v"], "omega_e": omega, "theta_d": x["theta_d"], "p_i": x["p_i"],
                "accel": float(fp.acceleration(x, u, self.clutch, P)), "gear": int(gear), "clutch": self.clutch,
                "clutch_code": fp.CLUTCH_STATES.index(self.clutch),
                "fuel_rate": float(sp.fuel_rate(omega, x["p_i"], P)), "shaft_torque": T_s,
                "F_wheel": T_s / P.wheel_radius, "fuel_mass": float(self.x[4]), "distance": float(self.x[5])}


def simulate_forward_pid_fp(cycle: Cycle, params: fp.FPParams | None = None, driver: PIDDriver | None = None, *,
                            dt: float = 0.1, lead_in: float = 5.0, rtol: float = 1e-6) -> SimulationResult:
    """Forward dynamic simulation of FP with the PID driver tracking the raw cycle.

    As :func:`invdyn.forward.simulate_forward_pid`: PID on the speed error to A_eff (clamped to
    the throttle range, anti-windup at full throttle and in neutral), brake for demand below
    the closed throttle, the brake hold at standstill, and ``sp.select_gear`` (or the cycle's
    prescribed gears) sampled every
    ``dt`` [s]; gear changes follow :func:`invdyn.fp.change_gear` and the clutch locks inside
    a step by the lock-up event. ``lead_in`` [s] of rest are ensured at the start.

    The driveshaft twist is ``result.theta_d``; ``result.stats`` also holds the clutch
    state (``"clutch"``, strings), the shaft torque (``"shaft_torque"`` [N m]) and the
    lock-up times (``"lockup_times"`` [s]).
    """
    P = params or fp.FPParams()
    drv = driver or PIDDriver()
    started = _time.perf_counter()
    cyc = with_rest_at_ends(cycle, lead_in)
    sp.check_prescribed_gears(cyc, P)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    prescribed = cyc.gear_at(t)          # the cycle's gears, or None: the selector
    grades = road_grade_steps(cyc, t, lead_in)     # held over each step, as the forward FMU's input
    omega_idle, p_idle, A_idle = fp.idle_state(P)
    cyc_t, cyc_v = cyc.time, cyc.speed

    def cycle_speed(tt):
        return float(np.interp(tt, cyc_t, cyc_v))

    def cycle_slope(tt):
        j = min(max(int(np.searchsorted(cyc_t, tt, side="right")) - 1, 0), len(cyc_t) - 2)
        return (cyc_v[j + 1] - cyc_v[j]) / (cyc_t[j + 1] - cyc_t[j]) if cyc_t[0] <= tt < cyc_t[-1] else 0.0

    def driver_outputs(tt, z, gear, clutch, at_rest=False):
        """(A_eff, brake_force, demand, error) at one instant."""
        v = 0.0 if at_rest else max(float(z[0]), 0.0)
        err = cycle_speed(tt) - v
        demand = drv.kp * err + drv.ki * z[6]
        if drv.kd != 0.0:
            ratio = float(sp.total_ratio(gear, P))
            zz = np.array(z, dtype=float)
            zz[0] = v
            accel_free = float(fp.acceleration(_x(zz), _u(A_idle, 0.0, ratio, float(grades[min(int(tt / dt), n - 1)])),
                                               clutch, P))
            demand += drv.kd * (cycle_slope(tt) - accel_free)
        area = A_idle if gear == 0 else min(max(demand, P.throttle_area_min), P.throttle_area_max)
        brake = drv.brake_gain * max(P.throttle_area_min - demand, 0.0)
        if cycle_speed(tt) <= 0.0 and v < 0.1:
            brake = max(brake, P.brake_hold_force)
        return area, brake, demand, err

    z = np.array([0.0, omega_idle, 0.0, p_idle, 0.0, 0.0, 0.0])
    gear, clutch, left_gear, shifted_at = 0, "open", -1, -np.inf
    out = {name: np.zeros(n) for name in ("v", "A_eff", "brake_force", "p_i", "omega_e", "theta_d", "F_wheel",
                                          "shaft_torque", "fuel_mass", "distance")}
    gears = np.zeros(n, dtype=int)
    clutches = np.empty(n, dtype=object)
    totals = {"nfev": 0, "steps": 0, "stops": 0, "releases": 0, "lockups": 0, "slips": 0, "lockup_times": []}
    atol = list(ATOL) + [1e-6]
    for k in range(n):
        v = max(float(z[0]), 0.0)
        _, _, demand, _ = driver_outputs(t[k], z, gear, clutch)
        new_gear = (int(prescribed[k]) if prescribed is not None else
                    sp.select_gear(gear, v, braking=demand < P.throttle_area_min,
                                   wants_drive=demand > P.throttle_area_min, P=P,
                                   blocked=sp.blocked_gear(left_gear, t[k] - shifted_at)))
        if new_gear != gear:
            left_gear, shifted_at = gear, t[k]
        if new_gear != gear or clutch == "slipping":
            x, clutch = fp.change_gear(_x(z), clutch, float(sp.total_ratio(gear, P)),
                                       float(sp.total_ratio(new_gear, P)), P)
            z[:4] = [x[s] for s in _STATES]
        gear = new_gear
        ratio = float(sp.total_ratio(gear, P))
        area, brake, _, _ = driver_outputs(t[k], z, gear, clutch)
        x = _x(z)
        T_s = float(fp.shaft_torque(x, ratio, clutch, P))
        out["v"][k], out["A_eff"][k], out["brake_force"][k], out["p_i"][k] = v, area, brake, x["p_i"]
        out["omega_e"][k] = x["omega_e"] if clutch == "locked" else omega_idle
        out["theta_d"][k], out["shaft_torque"][k], out["F_wheel"][k] = x["theta_d"], T_s, T_s / P.wheel_radius
        out["fuel_mass"][k], out["distance"][k] = z[4], z[5]
        gears[k], clutches[k] = gear, clutch
        if k == n - 1:
            break

        def controls(tt, y, clutch_now, at_rest, gear=gear):
            area, brake, demand, err = driver_outputs(tt, y, gear, clutch_now, at_rest)
            winding = (demand >= P.throttle_area_max and err > 0.0) or gear == 0
            return area, brake, (0.0 if winding else err,)

        z, clutch, stats = integrate_fp(t[k], t[k + 1], z, clutch, ratio, controls, P, rtol, atol, float(grades[k]))
        for key in ("nfev", "steps", "stops", "releases", "lockups", "slips"):
            totals[key] += stats[key]
        totals["lockup_times"].extend(stats["lockup_times"])
    fuel = sp.fuel_rate(out["omega_e"], out["p_i"], P)
    tracking = check_tracking(cyc, t, out["v"])
    stats = {"wall_time": _time.perf_counter() - started, "ode_rhs_evaluations": totals["nfev"],
             "ode_steps": totals["steps"], "grid_points": n, "solver": "LSODA", "tracking": tracking,
             "clutch": clutches, "shaft_torque": out["shaft_torque"], "lockups": totals["lockups"],
             "lockup_times": totals["lockup_times"], "stops": totals["stops"], "model": "FP"}
    notes = ["tracking: " + tracking.summary()]
    return SimulationResult(t=t, v_ref=cyc.speed_at(t), v=out["v"], A_eff=out["A_eff"], brake_force=out["brake_force"],
                            gear=gears, omega_e=out["omega_e"], p_i=out["p_i"], F_wheel=out["F_wheel"],
                            fuel_rate=fuel, fuel_mass=out["fuel_mass"], distance=out["distance"],
                            theta_d=out["theta_d"], road_grade=grades, notes=notes, stats=stats)
