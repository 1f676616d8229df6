"""Inverse dynamic simulation of the stiff power train (SP) over a drive cycle.

The implicit driver turns the cycle into a smooth desired speed v_d. In traction SP has
relative degree 2 and no zero dynamics, so the state (v, p_i) and the input A_eff follow from
v_d, v_d', v_d'' by static equations (``sp.traction_inverse``), vectorised over the grid.

The cycle is hybrid; each mode keeps the forward model's state continuity:

* TRACTION: static inversion along the reference y (= v_d, or v_d plus a rejoin blend).
* BRAKING: required throttle below the closed throttle. The throttle stays closed, p_i becomes
  an internal state (its ODE is integrated), the brake force is the input that keeps v = y.
  It ends when that brake force reaches zero, which is exactly where the static p_i equals the
  integrated one, so p_i is continuous at both switches.
* NEUTRAL: clutch open at low speed while braking and at standstill; the engine idles, the
  idle controller holds the idle throttle, the brake tracks y (and holds the car at rest).
* SATURATED: required throttle above wide open. The throttle is clamped, (v, p_i) are
  integrated forward with the achieved speed, and the run is reported.

Gear changes happen on the grid (a sampled gear selector, shared with the forward driver).
Where a gear change or a saturation leaves the vehicle off the reference (v != v_d or
v' != v_d'), the reference becomes v_d plus a blend e(t) = (e0 + e0' s) S(s / T) that starts
at the achieved speed and acceleration and returns onto v_d after the rejoin time T with all
derivatives continuous (S is the smooth step of the driver's kernel); the inversion then
follows that blend with static equations again.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from . import sp
from .cycles import Cycle, with_rest_lead_in
from .driver import ImplicitDriver, smooth_step_down
from .results import SimulationResult, Interval
from .tracking import check_tracking

TRACTION, BRAKING, NEUTRAL, SATURATED = "traction", "braking", "neutral", "saturated"
_CHUNK = 512            # grid points inverted per vectorised block
_TINY_SPEED = 1e-9      # [m/s] below this a mismatch needs no blend
_TINY_ACCEL = 1e-7      # [m/s2]


@dataclass(frozen=True)
class Blend:
    """Rejoin term e(t) = (e0 + de0 (t - t0)) S((t - t0) / duration), zero outside [t0, t0 + duration]."""

    t0: float
    e0: float
    de0: float
    duration: float

    def terms(self, t):
        t = np.asarray(t, dtype=float)
        x = (t - self.t0) / self.duration
        on = (x >= 0.0) & (x <= 1.0)
        xc = np.clip(x, 0.0, 1.0)
        lin = self.e0 + self.de0 * (t - self.t0)
        s0, s1, s2 = (smooth_step_down(xc, r) for r in range(3))
        e = lin * s0
        de = self.de0 * s0 + lin * s1 / self.duration
        dde = 2.0 * self.de0 * s1 / self.duration + lin * s2 / self.duration**2
        return np.where(on, e, 0.0), np.where(on, de, 0.0), np.where(on, dde, 0.0)


def _above_wide_open(inv, P):
    """Where the static solution asks for more than the wide-open throttle can give.

    That is a throttle area above the maximum, or a manifold pressure at or above ambient
    (no throttle area reaches it: the static formula then returns a negative area).
    """
    return (inv["A_eff"] > P.throttle_area_max) | (inv["p_i"] >= P.ambient_pressure)


class _GridHermite:
    """y(t) and y'(t) between the points of a uniform grid, from y, y', y'' on the grid."""

    def __init__(self, t0, dt, y, y1, y2):
        self.t0, self.dt = t0, dt
        self.y, self.y1, self.y2 = (np.asarray(arr, dtype=float) for arr in (y, y1, y2))
        self.last = len(self.y) - 2

    def __call__(self, tt):
        if self.last < 0:
            return float(self.y[0]), float(self.y1[0])
        dt = self.dt
        j = min(max(int((tt - self.t0) / dt), 0), self.last)
        s = (tt - self.t0) / dt - j
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        y, y1, y2 = self.y, self.y1, self.y2
        value = h00 * y[j] + h10 * dt * y1[j] + h01 * y[j + 1] + h11 * dt * y1[j + 1]
        rate = h00 * y1[j] + h10 * dt * y2[j] + h01 * y1[j + 1] + h11 * dt * y2[j + 1]
        return float(value), float(rate)


class _Walker:
    """Walks the grid mode by mode; fills the output arrays of one inverse simulation."""

    def __init__(self, driver: ImplicitDriver, t: np.ndarray, P: sp.SPParams, rejoin_time: float, rtol: float):
        self.drv, self.t, self.P = driver, t, P
        self.rejoin_time, self.rtol = rejoin_time, rtol
        self.dt = t[1] - t[0]
        n = len(t)
        self.vd, self.vd1, self.vd2 = driver.derivatives(t, 2)
        self.out = {name: np.zeros(n) for name in ("v", "A_eff", "brake_force", "omega_e", "p_i", "F_wheel", "accel")}
        self.out["gear"] = np.zeros(n, dtype=int)
        self.mode_of = np.empty(n, dtype=object)
        self.blend: Blend | None = None
        self.saturations: list[Interval] = []
        self.stats = {"ode_rhs_evaluations": 0, "ode_steps": 0, "ode_solves": 0, "blends": 0, "max_pressure_jump": 0.0}
        self.omega_idle, self.p_idle, self.A_idle = sp.idle_state(P)
        self.m0 = P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2

    # -- reference y = v_d + blend
    def ref(self, t):
        """(y, y', y'') at arbitrary times t (arrays), from the driver plus the active blend."""
        y, y1, y2 = self.drv.derivatives(t, 2)
        if self.blend is not None:
            e, de, dde = self.blend.terms(t)
            y, y1, y2 = y + e, y1 + de, y2 + dde
        return y, y1, y2

    def ref_grid(self, lo, hi):
        y, y1, y2 = self.vd[lo:hi], self.vd1[lo:hi], self.vd2[lo:hi]
        if self.blend is not None and self.blend.t0 + self.blend.duration >= self.t[lo]:
            e, de, dde = self.blend.terms(self.t[lo:hi])
            y, y1, y2 = y + e, y1 + de, y2 + dde
        return y, y1, y2

    def start_blend(self, t0, v, accel):
        """Make the reference pass through (v, accel) at t0 and return onto v_d."""
        vd, vd1 = (x[0] for x in self.drv.derivatives([t0], 1))
        e0, de0 = v - vd, accel - vd1
        if abs(e0) < _TINY_SPEED and abs(de0) < _TINY_ACCEL:
            self.blend = None
            return
        self.blend = Blend(t0, e0, de0, self.rejoin_time)
        self.stats["blends"] += 1

    # -- output filling
    def fill(self, idx, mode, gear, v, A, Fb, p, accel):
        P = self.P
        omega, _, _ = sp.engine_speed(v, gear, P)
        road, _ = sp.road_load(v, P)
        o = self.out
        o["v"][idx], o["A_eff"][idx], o["brake_force"][idx], o["p_i"][idx] = v, A, Fb, p
        o["gear"][idx], o["omega_e"][idx], o["accel"][idx] = gear, omega, accel
        o["F_wheel"][idx] = np.where(gear > 0, self.m0 * accel + road + Fb, 0.0)
        self.mode_of[idx] = mode

    def grid_after(self, t):
        """Index of the first grid point strictly after t (allowing for round-off on the grid)."""
        return int(np.searchsorted(self.t, t + 1e-9 * self.dt, side="right"))

    def first_grid_at_or_after(self, t):
        return int(np.searchsorted(self.t, t - 1e-9 * self.dt, side="left"))

    def scan_gear(self, k_from, k_to, gear, speeds, braking, wants_drive=None):
        """First grid index in [k_from, k_to) where the selector leaves ``gear`` (else k_to)."""
        for j in range(k_from, k_to):
            want = True if wants_drive is None else bool(wants_drive[j - k_from])
            if sp.select_gear(gear, speeds[j - k_from], braking, want, self.P) != gear:
                return j
        return k_to

    def ode(self, rhs, t0, t1, y0, t_eval, events=None):
        sol = solve_ivp(rhs, (t0, t1), y0, method="LSODA", t_eval=t_eval, events=events,
                        rtol=self.rtol, atol=[1e-6] * len(y0) if len(y0) > 1 else 1e-3, dense_output=True)
        if sol.status < 0:
            raise RuntimeError(f"inverse simulation: ODE solver failed at t = {t0:.2f} s: {sol.message}")
        self.stats["ode_rhs_evaluations"] += sol.nfev
        self.stats["ode_solves"] += 1
        self.stats["ode_steps"] += len(sol.sol.ts) - 1 if sol.sol is not None else 0
        return sol

    # -- segments: each starts at t_cur with next grid index k, returns (t, k, mode, gear, v, p)
    def traction(self, t_cur, k, gear, decided):
        P, n = self.P, len(self.t)
        while k < n:
            hi = min(n, k + _CHUNK)
            y, y1, y2 = self.ref_grid(k, hi)
            inv = sp.traction_inverse(y, y1, y2, gear, P)
            A = inv["A_eff"]
            above = _above_wide_open(inv, P)
            bad = np.flatnonzero((A < P.throttle_area_min) | above)
            j_bad = k + bad[0] if len(bad) else hi
            j_gear = self.scan_gear(k + 1 if decided else k, j_bad, gear, y[(1 if decided else 0):], braking=False)
            j_end = min(j_bad, j_gear)
            idx = slice(k, j_end)
            self.fill(idx, TRACTION, gear, y[: j_end - k], A[: j_end - k], 0.0, inv["p_i"][: j_end - k], y1[: j_end - k])
            if j_gear < j_bad:     # a gear change comes first: decide it on arrival
                jj = j_gear - k
                return self.t[j_gear], j_gear, TRACTION, gear, y[jj], inv["p_i"][jj]
            if j_bad < hi:
                jj = j_bad - k
                too_low = not above[jj]
                new_mode = BRAKING if too_low else SATURATED
                if j_bad == k and (decided or t_cur >= self.t[k] - 1e-9 * self.dt):
                    t_sw = t_cur           # infeasible right at the start: switch now
                else:
                    t_lo = max(t_cur, self.t[j_bad - 1]) if j_bad > 0 else t_cur
                    f = (lambda tt: self._static_at(tt, gear)["A_eff"] - P.throttle_area_min) if too_low \
                        else (lambda tt: self._margin_to_wide_open(tt, gear))
                    t_sw = brentq(f, t_lo, self.t[j_bad], xtol=1e-10) if f(t_lo) * f(self.t[j_bad]) < 0 else t_lo
                st = self._static_at(t_sw, gear)
                ys = self.ref([t_sw])[0][0]
                return t_sw, j_bad, new_mode, gear, ys, st["p_i"]
            k, decided = hi, True   # the scan covered the decision at every filled point
            if hi == n:
                return self.t[-1], n, TRACTION, gear, y[-1], inv["p_i"][-1]
        raise AssertionError("traction segment entered past the end of the grid")

    def _margin_to_wide_open(self, tt, gear):
        """A_eff - A_max where the static solution exists, +1 where it needs p_i >= p_a."""
        st = self._static_at(tt, gear)
        if st["p_i"] >= self.P.ambient_pressure:
            return 1.0
        return st["A_eff"] - self.P.throttle_area_max

    def _static_at(self, tt, gear):
        y, y1, y2 = self.ref([tt])
        inv = sp.traction_inverse(y, y1, y2, gear, self.P)
        return {key: float(val[0]) for key, val in inv.items()}

    def braking(self, t_cur, k, gear, p0, decided, neutral=False):
        """BRAKING (in gear, closed throttle) or NEUTRAL (clutch open, idle throttle)."""
        P, n = self.P, len(self.t)
        hi = min(n, k + _CHUNK)
        y, y1, _ = self.ref_grid(k, hi)
        start = k + 1 if decided else k
        off = start - k
        if neutral:
            road, _ = sp.road_load(y, P)
            wants = self.m0 * y1 + road > 0.0
            j_gear = self.scan_gear(start, hi, 0, y[off:], braking=True, wants_drive=wants[off:])
        else:
            j_gear = self.scan_gear(start, hi, gear, y[off:], braking=True)
        t_stop = self.t[j_gear] if j_gear < n else self.t[-1]
        area = self.A_idle if neutral else P.throttle_area_min

        # The reference between grid points: cubic Hermite in (y, y') and (y', y''); its error,
        # about dt^4 max|y^(4)| / 384, is far below the solver tolerance, at 1/50 of the cost
        # of evaluating the driver.
        lo_i, hi_i = max(k - 1, 0), min(n, j_gear + 1)
        ref_at = _GridHermite(self.t[lo_i], self.dt, *self.ref_grid(lo_i, hi_i))

        def pressure_rate(tt, x):
            omega = self.omega_idle if neutral else sp.engine_speed(ref_at(tt)[0], gear, P)[0]
            return [float(sp.manifold_pressure_rate(omega, x[0], area, P))]

        def brake(tt, x):
            yy, yy1 = ref_at(tt)
            return float(self._brake_force(yy, yy1, x[0], gear, neutral))

        brake.terminal, brake.direction = True, -1.0
        grid_eval = self.t[k:j_gear]
        grid_eval = grid_eval[grid_eval >= t_cur]
        if t_stop > t_cur:
            sol = self.ode(pressure_rate, t_cur, t_stop, [p0], grid_eval, events=None if neutral else [brake])
            p_grid = np.asarray(sol.y[0]) if np.size(sol.y) else np.array([])
            t_end_seg = sol.t[-1] if len(sol.t) else t_cur
            ended_by_event = (not neutral) and len(sol.t_events[0]) > 0
            if ended_by_event:
                t_end_seg = float(sol.t_events[0][0])
                p_end = float(sol.y_events[0][0][0])
            else:
                p_end = self._pressure_at(sol, p_grid, t_stop, t_cur, p0, pressure_rate)
        else:
            p_grid, ended_by_event, t_end_seg, p_end = np.array([]), False, t_cur, p0
        m = len(p_grid)
        k_first = self.first_grid_at_or_after(t_cur)
        if m:
            idx = slice(k_first, k_first + m)
            yy, yy1 = y[k_first - k: k_first - k + m], y1[k_first - k: k_first - k + m]
            Fb = self._brake_force(yy, yy1, p_grid, gear, neutral)
            if neutral:
                Fb = np.where(yy <= 0.0, np.maximum(Fb, P.brake_hold_force), Fb)
            self.fill(idx, NEUTRAL if neutral else BRAKING, gear, yy, area, np.maximum(Fb, 0.0), p_grid, yy1)
        if ended_by_event:
            st = self._static_at(t_end_seg, gear)
            self.stats["max_pressure_jump"] = max(self.stats["max_pressure_jump"], abs(st["p_i"] - p_end))
            return t_end_seg, k_first + m, TRACTION, gear, self.ref([t_end_seg])[0][0], p_end
        if j_gear >= n:
            return self.t[-1], n, NEUTRAL if neutral else BRAKING, gear, y[-1], p_end
        return t_stop, j_gear, NEUTRAL if neutral else BRAKING, gear, float(self.ref([t_stop])[0][0]), p_end

    def _pressure_at(self, sol, p_grid, t_stop, t_cur, p0, rhs):
        """p_i at t_stop (the grid point after the last one evaluated)."""
        t_last = sol.t[-1] if len(sol.t) else t_cur
        p_last = p_grid[-1] if len(p_grid) else p0
        if t_stop - t_last <= 1e-12:
            return float(p_last)
        s2 = self.ode(rhs, t_last, t_stop, [p_last], None)
        return float(s2.y[0][-1])

    def _brake_force(self, y, y1, p, gear, neutral):
        P = self.P
        road, _ = sp.road_load(y, P)
        if neutral:
            return -road - self.m0 * y1
        m_eff, _ = sp.effective_mass(y, gear, P)
        return sp.traction_force(y, p, gear, P) - road - m_eff * y1

    def saturated(self, t_cur, k, gear, v, p):
        """One grid interval at wide-open throttle, integrating (v, p_i) forward."""
        P, n = self.P, len(self.t)
        if t_cur >= self.t[k] - 1e-9 * self.dt:         # at a grid point: try to rejoin, else record it
            accel = float(sp.acceleration(v, p, gear, 0.0, P))
            old = self.blend
            self.start_blend(self.t[k], v, accel)
            hi = min(n, k + int(np.ceil(self.rejoin_time / self.dt)) + 1)
            y, y1, y2 = self.ref_grid(k, hi)
            if not np.any(_above_wide_open(sp.traction_inverse(y, y1, y2, gear, P), P)):
                return self.t[k], k, TRACTION, gear, v, p
            self.blend = old
            self.fill(k, SATURATED, gear, v, P.throttle_area_max, 0.0, p, accel)
            self._note_saturation(self.t[k], abs(v - self.vd[k]))
            t_cur, k = self.t[k], k + 1
        if k >= n:
            return self.t[-1], n, SATURATED, gear, v, p

        def rhs(tt, x):
            vv, pp = x
            omega = sp.engine_speed(vv, gear, P)[0]
            return [float(sp.acceleration(vv, pp, gear, 0.0, P)), float(sp.manifold_pressure_rate(omega, pp, P.throttle_area_max, P))]

        sol = self.ode(rhs, t_cur, self.t[k], [v, p], None)
        return self.t[k], k, SATURATED, gear, float(sol.y[0][-1]), float(sol.y[1][-1])

    def _note_saturation(self, tt, dev):
        last = self.saturations[-1] if self.saturations else None
        if last is not None and tt - last.end <= 1.5 * self.dt:
            self.saturations[-1] = Interval(last.start, tt, max(last.max_deviation, dev))
        else:
            self.saturations.append(Interval(tt, tt, dev))

    def switch_gear(self, k, old, new, mode, v, p):
        """Apply a gear change at grid point k with v and p_i continuous; returns the new mode."""
        P, tk = self.P, self.t[k]
        if new == 0:
            return NEUTRAL
        if mode == SATURATED:
            return SATURATED
        y, y1, _ = (x[0] for x in self.ref([tk]))
        if mode == BRAKING and self._brake_force(np.array([y]), np.array([y1]), p, new, False)[0] >= 0.0:
            return BRAKING
        accel = float(sp.acceleration(v, p, new, 0.0, P))
        self.start_blend(tk, v, accel)
        return TRACTION

    def run(self):
        P, n = self.P, len(self.t)
        t_cur, k, mode, gear, v, p = self.t[0], 0, NEUTRAL, 0, 0.0, self.p_idle
        guard = 0
        while k < n:
            at_grid = abs(t_cur - self.t[k]) <= 1e-9 * self.dt
            decided = False
            if at_grid:
                braking = mode in (BRAKING, NEUTRAL)
                wants = True
                if gear == 0:
                    y, y1, _ = (x[0] for x in self.ref([self.t[k]]))
                    wants = self.m0 * y1 + sp.road_load(y, P)[0] > 0.0
                new = sp.select_gear(gear, v, braking, wants, P)
                if new != gear:
                    mode = self.switch_gear(k, gear, new, mode, v, p)
                    gear = new
                decided = True
            prev = (t_cur, k, mode)
            if mode == TRACTION:
                t_cur, k, mode, gear, v, p = self.traction(t_cur, k, gear, decided)
            elif mode in (BRAKING, NEUTRAL):
                t_cur, k, mode, gear, v, p = self.braking(t_cur, k, gear, p, decided, neutral=mode == NEUTRAL)
            else:
                t_cur, k, mode, gear, v, p = self.saturated(t_cur, k, gear, v, p)
            guard = guard + 1 if (t_cur, k, mode) == prev else 0
            if guard > 3:
                raise RuntimeError(f"inverse simulation made no progress at t = {t_cur:.3f} s in mode {mode}")


def simulate_inverse(cycle: Cycle, params: sp.SPParams | None = None, *, a: float = 5.0, dt: float = 0.1,
                     rejoin_time: float = 2.0, rtol: float = 1e-8) -> SimulationResult:
    """Inverse dynamic simulation of SP over ``cycle``.

    Parameters
    ----------
    cycle : the drive cycle (raw, piecewise linear).
    params : power-train parameters (default: the typical sedan).
    a : tracking time constant of the implicit driver. [s]
    dt : output grid step; gear decisions are taken on this grid. [s]
    rejoin_time : duration of the blend back onto the smoothed cycle after a disturbance. [s]
    rtol : relative tolerance of the ODE solves in braking, neutral and saturated phases.
    """
    P = params or sp.SPParams()
    if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
        raise ValueError(f"dt must be in (0, 1] s, got {dt}")
    if not (np.isfinite(rejoin_time) and rejoin_time > 0.0):
        raise ValueError(f"rejoin_time must be positive, got {rejoin_time}")
    started = _time.perf_counter()
    cyc = with_rest_lead_in(cycle, a)
    driver = ImplicitDriver(cyc.time, cyc.speed, a)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    walker = _Walker(driver, t, P, rejoin_time, rtol)
    walker.run()
    o = walker.out
    fuel = sp.fuel_rate(o["omega_e"], o["p_i"], P)
    fuel_mass = np.concatenate([[0.0], np.cumsum(0.5 * (fuel[1:] + fuel[:-1]) * dt)])
    distance = np.concatenate([[0.0], np.cumsum(0.5 * (o["v"][1:] + o["v"][:-1]) * dt)])
    notes = []
    if cyc.idle_prepended > 0.0:
        notes.append(f"{cyc.idle_prepended:.1f} s of idle prepended so that the cycle is at rest for a = {a} s at its start")
    tracking = check_tracking(cyc, t, o["v"])
    notes.append("tracking: " + tracking.summary())
    if walker.saturations:
        worst = max(s.max_deviation for s in walker.saturations)
        notes.append(f"throttle saturated at wide open in {len(walker.saturations)} interval(s), "
                     f"largest speed deviation {worst * 3.6:.2f} km/h")
    stats = dict(walker.stats, wall_time=_time.perf_counter() - started, grid_points=n,
                 modes={m: int(np.sum(walker.mode_of == m)) for m in (TRACTION, BRAKING, NEUTRAL, SATURATED)},
                 tracking=tracking)
    return SimulationResult(t=t, v_ref=walker.vd, v=o["v"], A_eff=o["A_eff"], brake_force=o["brake_force"],
                         gear=o["gear"], omega_e=o["omega_e"], p_i=o["p_i"], F_wheel=o["F_wheel"],
                         fuel_rate=fuel, fuel_mass=fuel_mass, distance=distance,
                         saturations=walker.saturations, notes=notes, stats=stats)
