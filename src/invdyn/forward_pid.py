"""Forward dynamic simulation with the paper's PID driver (Sec. III-A and V-A): one loop for
every power train with a forward stepper.

The driver reads the speed error [m/s] against the raw cycle and sets the effective throttle
area [m2] (Kp = 8e-5, Ki = 1e-6, Kd = 0 by default) with anti-windup at full throttle and in
neutral; negative demand brakes; at rest on a cycle at rest it holds the brake. It is a
sampled controller, as on a vehicle bus: it reads the speed every ``control_period`` (10 ms)
and holds its outputs until the next reading (:func:`invdyn.forward_kernel.pid_advance`, the
compiled loop around the forward step). The gear selector (:func:`invdyn.sp.select_gear`,
the one the inverse uses) or the cycle's prescribed gears set the gear every ``dt``.

The model runs on the same compiled forward step as the forward FMUs and the replay
(:class:`invdyn.forward.ForwardStepper`), so a forward PID run and a co-simulation of the
forward FMU with a PID master differ only in where the driver sits.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass

import numpy as np

from . import sp
from .cycles import Cycle, with_rest_at_ends
from .forward import ForwardStepper, road_grade_steps
from .forward_kernel import MAX_SUBSTEP, PID_DRIVER
from .registry import entry_for
from .results import SimulationResult
from .tracking import check_tracking

#: the PID driver's sample period [s]. Measured (tests/test_forward_pid.py): against the
#: continuous PID the fuel differs by 2e-5 relative on two ECE-15 hills; halving the period and
#: the sub-step moves NEDC's fuel by 3e-5 (SP) and 1e-6 (FP)
CONTROL_PERIOD = 0.01


def forward_stepper(params, max_substep: float = MAX_SUBSTEP) -> ForwardStepper:
    """The forward stepper of the power train whose parameter set ``params`` is (its registry
    entry's)."""
    stepper_type = entry_for(params).forward_stepper
    if stepper_type is None:
        raise TypeError(f"no forward stepper for parameters of type {type(params).__name__}: "
                        f"{entry_for(params).name} is not a power train")
    return stepper_type(params, max_substep)


@dataclass(frozen=True)
class PIDDriver:
    """The forward driver: PID on the speed error with anti-windup, brake for negative demand.

    Attributes
    ----------
    kp : proportional gain. [m2/(m/s)]
    ki : integral gain. [m2/m]
    kd : derivative gain, on the error's rate: the cycle's slope minus the model's acceleration
        with the brake off. [m2/(m/s2)]
    brake_gain : brake force per unit of negative demand below the closed throttle. [N/m2]
    """

    kp: float = 8e-5
    ki: float = 1e-6
    kd: float = 0.0
    brake_gain: float = 2.0e7

    def __post_init__(self):
        for name in ("kp", "ki", "kd", "brake_gain"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"PID {name} must be finite and >= 0, got {value}")


def simulate_forward_pid(cycle: Cycle, params=None, driver: PIDDriver | None = None, *, dt: float = 0.1,
                         lead_in: float = 5.0, control_period: float = CONTROL_PERIOD,
                         max_substep: float = MAX_SUBSTEP) -> SimulationResult:
    """Forward dynamic simulation of a power train (``params``: its parameter set, default SP's)
    with the PID driver tracking the raw cycle.

    The gear is set every ``dt`` [s] (the grid of the result) by the selector or by the cycle's
    ``gear`` column; the driver samples every ``control_period`` [s]; the model integrates on RK4
    sub-steps of at most ``max_substep`` [s]. A cycle's road grade is smoothed as the inverse
    smooths it and held at its mean over each ``dt``, as a co-simulation master feeds the
    forward FMU. ``lead_in`` [s] of rest are ensured at the start so the run compares with the
    inverse.

    FP's result also carries the driveshaft twist (``theta_d``) and, in ``stats``, the clutch
    state (``"clutch"``, strings), the shaft torque (``"shaft_torque"`` [N m]) and the lock-up
    times (``"lockup_times"`` [s]).
    """
    stepper = forward_stepper(params if params is not None else sp.SPParams(), max_substep)
    P = stepper.P
    drv = driver or PIDDriver()
    for name, value in (("dt", dt), ("control_period", control_period)):
        if not (np.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} = {value} s must be finite and > 0")
    started = _time.perf_counter()
    cyc = with_rest_at_ends(cycle, lead_in)
    sp.check_prescribed_gears(cyc, P)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    prescribed = cyc.gear_at(t)          # the cycle's gears, or None: the selector
    grades = road_grade_steps(cyc, t, lead_in)
    settings = {"kp": drv.kp, "ki": drv.ki, "kd": drv.kd, "brake_gain": drv.brake_gain,
                "throttle_area_min": P.throttle_area_min, "throttle_area_max": P.throttle_area_max,
                "idle_throttle_area": stepper.model.hybrid.idle_state(P)[2], "brake_hold_force": P.brake_hold_force,
                "control_period": control_period}
    gains = np.array([settings[name] for name in PID_DRIVER], dtype=float)
    cyc_t, cyc_v = np.asarray(cyc.time, dtype=float), np.asarray(cyc.speed, dtype=float)
    control = np.zeros(1)                # the error's integral [m]
    left_gear, shifted_at = -1, -np.inf
    rows, A_eff, brake_force, gears = [], np.zeros(n), np.zeros(n), np.zeros(n, dtype=int)
    substeps = 0
    for k in range(n):
        v = max(float(stepper.x[0]), 0.0)
        u = stepper.input_vector(0.0, 0.0, stepper.gear, float(grades[k]))
        demand = stepper.kernel.pid_controls(stepper.x, stepper.driveline, u, t[k], control, cyc_t, cyc_v, gains)[0]
        gear = (int(prescribed[k]) if prescribed is not None else
                sp.select_gear(stepper.gear, v, braking=demand < P.throttle_area_min,
                               wants_drive=demand > P.throttle_area_min, P=P,
                               blocked=sp.blocked_gear(left_gear, t[k] - shifted_at)))
        if gear != stepper.gear:
            left_gear, shifted_at = stepper.gear, t[k]
        stepper.engage(gear)
        u = stepper.input_vector(0.0, 0.0, gear, float(grades[k]))
        _, A_eff[k], brake_force[k], _ = stepper.kernel.pid_controls(stepper.x, stepper.driveline, u, t[k], control,
                                                                     cyc_t, cyc_v, gains)
        stepper.inputs = (A_eff[k], brake_force[k], gear, float(grades[k]))
        rows.append(stepper.outputs())
        gears[k] = gear
        if k < n - 1:
            substeps += stepper.step_driven(t[k], dt, float(grades[k]), cyc_t, cyc_v, gains, control)
    out = {name: np.array([row[name] for row in rows]) for name in rows[0]}
    tracking = check_tracking(cyc, t, out["v"])
    stats = {"wall_time": _time.perf_counter() - started, "ode_rhs_evaluations": stepper.kernel.evaluations,
             "ode_steps": substeps, "grid_points": n, "tracking": tracking, "model": stepper.model.name,
             "solver": f"compiled forward step (RK4, sub-steps <= {max_substep * 1e3:g} ms), PID sampled every "
                       f"{control_period * 1e3:g} ms"}
    if "clutch" in out:
        lockups = list(stepper.lockup_times)
        stats.update(clutch=out["clutch"], shaft_torque=out["shaft_torque"], lockup_times=lockups,
                     lockups=len(lockups))
    notes = ["tracking: " + tracking.summary()]
    return SimulationResult(t=t, v_ref=cyc.speed_at(t), v=out["v"], A_eff=A_eff, brake_force=brake_force,
                            gear=gears, omega_e=out["omega_e"], p_i=out["p_i"], F_wheel=out["F_wheel"],
                            fuel_rate=out["fuel_rate"], fuel_mass=out["fuel_mass"], distance=out["distance"],
                            theta_d=out.get("theta_d"), road_grade=grades, notes=notes, stats=stats)
