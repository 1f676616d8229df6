"""An independent integrator of the forward models for the tests: scipy's LSODA (Radau where
its event location fails) with its own event location, on the numpy model functions rather
than the generated scalar code.

This was the forward PID simulation's integrator before the compiled forward step ran it; it
is kept here, and only here, as the oracle the compiled step (``invdyn.forward_kernel``) is
checked against: slow (about 1 ms per 0.1 s step) but written from the model's numpy
equations, with an error control the kernel does not have.
"""
from __future__ import annotations

import time as _time

import numpy as np
from scipy.integrate import solve_ivp

from invdyn import fp, sp
from invdyn.cycles import Cycle, with_rest_at_ends
from invdyn.forward_pid import PIDDriver
from invdyn.results import SimulationResult
from invdyn.tracking import check_tracking

#: Absolute tolerances: v [m/s], omega_e [rad/s], theta_d [rad], p_i [Pa], fuel [kg], distance [m].
FP_ATOL = (1e-7, 1e-5, 1e-9, 1e-2, 1e-10, 1e-6)
SP_ATOL = np.array([1e-7, 1e-2, 1e-10, 1e-6])   # v [m/s], p_i [Pa], fuel [kg], distance [m]
_MAX_EVENTS = 1000
_DRIVELINE = {d.name: d for d in fp.MODEL.driveline}
_RELEASE_MARGIN = 0.1       # [N]: as invdyn.forward_kernel.RELEASE_MARGIN


def model_rhs(v, p, A_eff, brake_force, gear, P: sp.SPParams, road_grade=0.0):
    """(dv/dt, dp_i/dt, fuel rate, dx/dt) of the forward model on a road of grade ``road_grade`` [rad]."""
    omega = sp.engine_speed(v, gear, P)[0]
    return (float(sp.acceleration(v, p, gear, brake_force, P, road_grade)),
            float(sp.manifold_pressure_rate(omega, p, A_eff, P)),
            float(sp.fuel_rate(omega, p, P)),
            float(v))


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


def continuous_pid_sp(cycle: Cycle, params: sp.SPParams | None = None, driver: PIDDriver | None = None, *,
                      dt: float = 0.1, lead_in: float = 5.0, rtol: float = 1e-6) -> SimulationResult:
    """SP with the PID driver as a continuous-time controller, the loop integrated with LSODA
    between the gear-selector samples (every ``dt``): the oracle of the compiled, sampled loop
    (``invdyn.forward_pid``). Level road, the selector's gears."""
    P = params or sp.SPParams()
    drv = driver or PIDDriver()
    started = _time.perf_counter()
    cyc = with_rest_at_ends(cycle, lead_in)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    prescribed = None
    grades = np.zeros(n)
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
