"""Forward dynamic simulation of the stiff power train (SP).

Two users of the same right-hand side (``sp.acceleration`` and ``sp.manifold_pressure_rate``):

* ``SPForwardStepper`` advances the model over one communication step with the inputs held
  (the forward FMU, the open-loop round trip).
* ``simulate_forward_pid`` closes the loop with the paper's PID driver (Sec. III-A and V-A:
  speed error [m/s] -> effective throttle area [m2], Kp = 8e-5, Ki = 1e-6, Kd = 0) tracking the
  raw cycle; negative demand brakes; the same sampled gear selector as the inverse.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from . import sp
from .cycles import Cycle, with_rest_at_ends
from .driver import smoothed_grade
from .forward_kernel import MAX_SUBSTEP, DrivelineStepper
from .results import SimulationResult
from .tracking import check_tracking

_ATOL = np.array([1e-7, 1e-2, 1e-10, 1e-6])   # v [m/s], p_i [Pa], fuel [kg], distance [m]


def model_rhs(v, p, A_eff, brake_force, gear, P: sp.SPParams, road_grade=0.0):
    """(dv/dt, dp_i/dt, fuel rate, dx/dt) of the forward model on a road of grade ``road_grade`` [rad]."""
    omega = sp.engine_speed(v, gear, P)[0]
    return (float(sp.acceleration(v, p, gear, brake_force, P, road_grade)),
            float(sp.manifold_pressure_rate(omega, p, A_eff, P)),
            float(sp.fuel_rate(omega, p, P)),
            float(v))


def check_inputs(A_eff, brake_force, gear, P: sp.SPParams, road_grade=0.0):
    """Raise ValueError for inputs outside their physical range."""
    if not (np.isfinite(road_grade) and abs(road_grade) <= sp.MAX_ROAD_GRADE):
        raise ValueError(f"road_grade = {road_grade} rad outside [-{sp.MAX_ROAD_GRADE}, {sp.MAX_ROAD_GRADE}] rad "
                         f"(a 30 % grade; the angle in radians, not per cent)")
    if not (np.isfinite(A_eff) and 0.0 <= A_eff <= 1.5 * P.throttle_area_max):
        raise ValueError(f"A_eff = {A_eff} m2 outside [0, {1.5 * P.throttle_area_max:g}] m2")
    if not (np.isfinite(brake_force) and brake_force >= 0.0):
        raise ValueError(f"brake_force = {brake_force} N must be finite and >= 0")
    if not (0 <= int(gear) <= P.n_gears) or int(gear) != gear:
        raise ValueError(f"gear = {gear} must be an integer in 0..{P.n_gears}")


def integrate_with_stops(rhs, held_at_rest, x, t0, t1, rtol, atol):
    """Integrate dx/dt = rhs(t, x, at_rest) from t0 to t1; x[0] is the vehicle speed.

    The brake is dry friction, so a stop is an event: once the car has come to rest it stays
    there (speed derivative 0) while ``held_at_rest(t, x)`` is true, and the solver never
    chatters on the kink at v = 0. Returns (x at t1, RHS evaluations, solver steps).
    """
    def stops(_, y, *args):
        return y[0]

    stops.terminal, stops.direction = True, -1.0
    x = np.array(x, dtype=float)
    nfev = steps = 0
    at_rest = x[0] <= 0.0 and held_at_rest(t0, x)
    while t0 < t1:
        sol = solve_ivp(rhs, (t0, t1), x, method="LSODA", rtol=rtol, atol=atol, args=(at_rest,),
                        events=None if at_rest else stops)
        if not sol.success:
            raise RuntimeError(f"forward model: solver failed at t = {t0:.3f} s: {sol.message}")
        nfev += sol.nfev
        steps += len(sol.t) - 1                      # no t_eval: sol.t are the solver's steps
        x, t0 = sol.y[:, -1].copy(), sol.t[-1]
        if at_rest or sol.status == 0:
            break
        x[0] = 0.0                                   # stopped inside the step
        at_rest = held_at_rest(t0, x)
        if not at_rest:
            break
    x[0] = max(x[0], 0.0)
    return x, nfev, steps


class SPForwardStepper:
    """The forward SP model advanced step by step with the inputs held over each step, on the
    compiled forward step (:mod:`invdyn.forward_kernel`).

    State: speed v [m/s], manifold pressure p_i [Pa], fuel mass [kg], distance [m]. Starts at
    rest with the engine idling in neutral.
    """

    def __init__(self, params: sp.SPParams | None = None, max_substep: float = MAX_SUBSTEP):
        self.P = params or sp.SPParams()
        self.kernel = DrivelineStepper(sp.MODEL, self.P, max_substep)
        self.reset()

    def reset(self, v0: float = 0.0, p0: float | None = None):
        self.t = 0.0
        self.x = np.array([v0, sp.idle_state(self.P)[1] if p0 is None else p0, 0.0, 0.0])
        self.inputs = (sp.idle_state(self.P)[2], 0.0, 0, 0.0)

    def step(self, t: float, h: float, A_eff: float, brake_force: float, gear: int, road_grade: float = 0.0):
        """Advance from t to t + h with the inputs held (``road_grade`` [rad], positive uphill)."""
        P = self.P
        check_inputs(A_eff, brake_force, gear, P, road_grade)
        if not (np.isfinite(h) and h >= 0.0):
            raise ValueError(f"step size h = {h} s must be finite and >= 0")
        gear = int(gear)
        self.inputs = (float(A_eff), float(brake_force), gear, float(road_grade))
        if h > 0.0:
            u = np.array([A_eff, brake_force, float(sp.total_ratio(gear, P)), road_grade], dtype=float)
            self.kernel.advance(self.x, "engaged", u, h)
        self.t = t + h

    def outputs(self) -> dict:
        P = self.P
        v, p, fuel, dist = self.x
        A_eff, brake_force, gear, grade = self.inputs
        omega = float(sp.engine_speed(v, gear, P)[0])
        road = float(sp.road_load(v, grade, P)[0])
        accel = float(sp.acceleration(v, p, gear, brake_force, P, grade))
        base = P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2
        wheel = base * accel + road + (brake_force if v > 0.0 or accel != 0.0 else 0.0) if gear > 0 else 0.0
        return {"v": float(v), "omega_e": omega, "p_i": float(p), "fuel_rate": float(sp.fuel_rate(omega, p, P)),
                "fuel_mass": float(fuel), "distance": float(dist), "F_wheel": float(wheel)}


@dataclass(frozen=True)
class PIDDriver:
    """The forward driver: PID on the speed error with anti-windup, brake for negative demand.

    Attributes
    ----------
    kp : proportional gain. [m2/(m/s)]
    ki : integral gain. [m2/m]
    kd : derivative gain (on the error rate from the cycle slope and the model's acceleration). [m2/(m/s2)]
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


def simulate_forward_pid(cycle: Cycle, params: sp.SPParams | None = None, driver: PIDDriver | None = None, *,
                         dt: float = 0.1, lead_in: float = 5.0, rtol: float = 1e-6) -> SimulationResult:
    """Forward dynamic simulation of SP with the PID driver tracking the raw cycle.

    The loop is integrated with LSODA between the gear-selector samples (every ``dt``); a cycle
    that prescribes its gears (its ``gear`` column) sets the gear instead of the selector. A
    cycle's road grade is smoothed as the inverse smooths it and held at its mean over each
    step, as a co-simulation master feeds the forward FMU.
    ``lead_in`` [s] of rest are ensured at the start so the run compares with the inverse.
    """
    P = params or sp.SPParams()
    drv = driver or PIDDriver()
    started = _time.perf_counter()
    cyc = with_rest_at_ends(cycle, lead_in)
    sp.check_prescribed_gears(cyc, P)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    prescribed = cyc.gear_at(t)          # the cycle's gears, or None: the selector
    grades = road_grade_steps(cyc, t, lead_in)
    omega_idle, p_idle, A_idle = sp.idle_state(P)
    cyc_t, cyc_v = cyc.time, cyc.speed
    grade = 0.0

    def cycle_speed(tt):
        return float(np.interp(tt, cyc_t, cyc_v))

    def cycle_slope(tt):
        j = min(max(int(np.searchsorted(cyc_t, tt, side="right")) - 1, 0), len(cyc_t) - 2)
        return (cyc_v[j + 1] - cyc_v[j]) / (cyc_t[j + 1] - cyc_t[j]) if cyc_t[0] <= tt < cyc_t[-1] else 0.0

    def controls(tt, v, p, integral, gear):
        """Driver outputs (A_eff, brake_force, demand, error) at one instant."""
        err = cycle_speed(tt) - v
        accel_free = float(sp.acceleration(v, p, gear, 0.0, P, grade))
        demand = drv.kp * err + drv.ki * integral + drv.kd * (cycle_slope(tt) - accel_free)
        if gear == 0:
            area = A_idle
        else:
            area = min(max(demand, P.throttle_area_min), P.throttle_area_max)
        brake = drv.brake_gain * max(P.throttle_area_min - demand, 0.0)
        if cycle_speed(tt) <= 0.0 and v < 0.1:
            brake = max(brake, P.brake_hold_force)
        return area, brake, demand, err

    def rhs(tt, x, at_rest):
        v, p, integral = (0.0 if at_rest else max(x[0], 0.0)), x[1], x[2]
        area, brake, demand, err = controls(tt, v, p, integral, gear)
        winding = (demand >= P.throttle_area_max and err > 0.0) or gear == 0
        dv, dp, fuel, dist = model_rhs(v, p, area, brake, gear, P, grade)
        return [0.0 if at_rest else dv, dp, 0.0 if winding else err, fuel, dist]

    def held(tt, x):
        area, brake, _, _ = controls(tt, 0.0, x[1], x[2], gear)
        return float(sp.acceleration(0.0, x[1], gear, brake, P, grade)) == 0.0

    x = np.array([0.0, p_idle, 0.0, 0.0, 0.0])
    gear, left_gear, shifted_at = 0, -1, -np.inf
    out = {name: np.zeros(n) for name in ("v", "A_eff", "brake_force", "p_i", "omega_e", "F_wheel", "fuel_mass", "distance")}
    gears = np.zeros(n, dtype=int)
    nfev = steps = 0
    base = P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2
    for k in range(n):
        grade = float(grades[k])
        v, p, integral = max(x[0], 0.0), x[1], x[2]
        area, brake, demand, _ = controls(t[k], v, p, integral, gear)
        new = (int(prescribed[k]) if prescribed is not None else
               sp.select_gear(gear, v, braking=demand < P.throttle_area_min, wants_drive=demand > P.throttle_area_min, P=P,
                              blocked=sp.blocked_gear(left_gear, t[k] - shifted_at)))
        if new != gear:
            left_gear, shifted_at = gear, t[k]
        gear = new
        area, brake, _, _ = controls(t[k], v, p, integral, gear)
        accel = float(sp.acceleration(v, p, gear, brake, P, grade))
        out["v"][k], out["A_eff"][k], out["brake_force"][k], out["p_i"][k] = v, area, brake, p
        out["omega_e"][k] = sp.engine_speed(v, gear, P)[0]
        out["F_wheel"][k] = base * accel + float(sp.road_load(v, grade, P)[0]) + brake if gear > 0 else 0.0
        out["fuel_mass"][k], out["distance"][k] = x[3], x[4]
        gears[k] = gear
        if k == n - 1:
            break
        x, nfev_k, steps_k = integrate_with_stops(rhs, held, x, t[k], t[k + 1], rtol, [1e-7, 1e-2, 1e-6, 1e-10, 1e-6])
        nfev += nfev_k
        steps += steps_k
    fuel = sp.fuel_rate(out["omega_e"], out["p_i"], P)
    tracking = check_tracking(cyc, t, out["v"])
    stats = {"wall_time": _time.perf_counter() - started, "ode_rhs_evaluations": nfev, "ode_steps": steps,
             "grid_points": n, "solver": "LSODA", "tracking": tracking}
    notes = ["tracking: " + tracking.summary()]
    return SimulationResult(t=t, v_ref=cyc.speed_at(t), v=out["v"], A_eff=out["A_eff"], brake_force=out["brake_force"],
                            gear=gears, omega_e=out["omega_e"], p_i=out["p_i"], F_wheel=out["F_wheel"],
                            fuel_rate=fuel, fuel_mass=out["fuel_mass"], distance=out["distance"],
                            road_grade=grades, notes=notes, stats=stats)


def road_grade_steps(cycle: Cycle, t: np.ndarray, a: float) -> np.ndarray:
    """The cycle's road grade [rad] smoothed with half-width ``a`` [s] (as the inverse smooths it)
    and averaged over each step of the grid ``t``: what a forward run holds over each step.
    Zeros on level road."""
    grade = smoothed_grade(cycle, a)
    return np.zeros(len(t)) if grade is None else grade.step_means(t)
