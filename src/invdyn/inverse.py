"""Inverse dynamic simulation of a power train over a drive cycle, through the inversion engine.

The implicit driver turns the cycle into a smooth desired speed v_d. The power train is
hybrid; in each phase one mode of the model definition is inverted, with the code that
``python -m invdyn.codegen`` generated from it (:mod:`invdyn.inversion`), and the whole
state is carried across every switch:

* THROTTLE: the throttle is the input that keeps v = y (SP ``traction``: relative degree 2,
  no zero dynamics, static and vectorised; FP ``traction``: relative degree 3, the zero
  dynamics of the driveshaft are integrated along the grid; FP ``launch``: clutch slipping
  with the engine at idle).
* BRAKE: required throttle below the closed throttle. The throttle is held closed (the idle
  area in neutral), the brake force is the input, the other states are the zero dynamics and
  are integrated. It ends when the brake force reaches zero, where the states are those the
  throttle mode needs, so nothing jumps.
* SATURATED: required throttle above wide open. The throttle is clamped, the model is
  integrated forward with the achieved speed, and the run is reported.

Gear changes happen on the grid (a sampled gear selector, shared with the forward driver).
Where a gear change, a clutch lock-up or a saturation leaves the vehicle off the reference
(its output derivatives xi differ from those of y), the reference becomes v_d plus a blend
e(t) = p(t - t0) S((t - t0) / T), p the Taylor polynomial of the mismatch, S the driver's
smooth step: it starts at the achieved state and returns onto v_d after the rejoin time T
with all derivatives continuous; the inversion then follows that blend.
"""
from __future__ import annotations

import importlib
import math
import time as _time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from . import fp, models, sp
# imported now, not on first use: a host may delete an FMU's extracted package folder after
# loading it, and a later import from there fails (see fmu_src/_slave_support.py)
from .generated import fp_inverse, sp_inverse  # noqa: F401
from .cycles import Cycle, with_rest_lead_in
from .driver import ImplicitDriver, smooth_step_down
from .modeldef import ModelDefinition
from .ops import NUMERIC
from .results import SimulationResult, Interval, step_means
from .tracking import check_tracking

THROTTLE, BRAKE, SATURATED = "throttle", "brake", "saturated"
_CHUNK = 512            # grid points inverted per vectorised block
_TINY = 1e-9            # relative size below which an output mismatch needs no blend
_RELEASE = 1e-3         # [N] brake force below -_RELEASE ends a brake phase


# ----------------------------------------------------------------------------- reference
@dataclass(frozen=True)
class Blend:
    """e(t) = p(s) S(s / T), s = t - t0, p(s) = sum_j coeffs[j] s^j / j!; zero outside [t0, t0 + T]."""

    t0: float
    coeffs: tuple
    duration: float

    def terms(self, t, max_order: int) -> list:
        t = np.asarray(t, dtype=float)
        s = t - self.t0
        x = s / self.duration
        on = (x >= 0.0) & (x <= 1.0)
        xc = np.clip(x, 0.0, 1.0)
        S = [smooth_step_down(xc, k) / self.duration**k for k in range(max_order + 1)]
        n = len(self.coeffs)

        def poly(m):   # p^(m)(s)
            return sum((self.coeffs[j] * s ** (j - m) / math.factorial(j - m) for j in range(m, n)), np.zeros_like(s))

        out = []
        for order in range(max_order + 1):
            e = sum(math.comb(order, k) * poly(order - k) * S[k] for k in range(order + 1))
            out.append(np.where(on, e, 0.0))
        return out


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


def _phi(z):
    """phi_1, phi_2, phi_3 of the exponential integrator, stable for small |z|."""
    z = np.asarray(z, dtype=float)
    small = np.abs(z) < 0.05
    zs = np.where(small, 1.0, z)
    ez = np.exp(zs)
    p1 = np.where(small, 1 + z / 2 + z**2 / 6 + z**3 / 24, (ez - 1) / zs)
    p2 = np.where(small, 0.5 + z / 6 + z**2 / 24 + z**3 / 120, (ez - 1 - zs) / zs**2)
    p3 = np.where(small, 1 / 6 + z / 24 + z**2 / 120 + z**3 / 720, (ez - 1 - zs - zs**2 / 2) / zs**3)
    return p1, p2, p3


# ----------------------------------------------------------------------------- generated modes
class _Mode:
    """The generated inverse of one mode, bound to a parameter set."""

    def __init__(self, gen, name: str, P):
        meta = gen.MODES[name]
        self.name, self.P = name, P
        self.r = meta["relative_degree"][0]
        self.eta = meta["eta"]
        self.eta_affine = meta["eta_affine"]
        self.solved = meta["solved"]
        self.held_states = meta["held_states"]
        self._state = getattr(gen, f"{name}_state")
        self._inputs = getattr(gen, f"{name}_inputs")
        self._eta_rate = getattr(gen, f"{name}_eta_rate", None)
        self._xi = getattr(gen, f"{name}_xi")
        self._jac = getattr(gen, f"{name}_zd_jacobian", None)

    def state(self, eta: dict, Y, held) -> dict:
        """The whole state from eta and Y (psi^-1), held states included."""
        x = dict(zip(self.solved, self._state(eta, Y, held, self.P)))
        x.update(eta)
        for name in self.held_states:
            x[name] = held[name]
        return x

    def input(self, x, Y, held):
        return self._inputs(x, Y, held, self.P)[0]

    def eta_rate(self, x, Y, held):
        return self._eta_rate(x, Y, held, self.P)

    def xi(self, x, held) -> list:
        return [float(v) for v in self._xi(x, [[0.0] * (self.r + 1)], held, self.P)]

    def jacobian(self, x, Y, held):
        return self._jac(x, Y, held, self.P)


# ----------------------------------------------------------------------------- power trains
class _PowertrainRules:
    """How a model's modes map onto the driver's actions and the clutch (SP: no clutch state)."""

    throttle_modes = {"locked": "traction"}
    brake_modes = {"locked": "braking", "open": "braking"}
    #: Blend back onto v_d after a gear change or a saturation [s]: SP's mismatch is one of
    #: speed and acceleration, which a slow return keeps small
    rejoin_time = 2.0
    outputs = ("v", "A_eff", "brake_force", "omega_e", "p_i", "F_wheel", "accel")

    def __init__(self, model: ModelDefinition, P):
        self.model, self.P = model, P
        gen = importlib.import_module(model.generated)
        self.modes = {name: _Mode(gen, name, P) for name in gen.MODES}
        self.omega_idle, self.p_idle, self.A_idle = sp.idle_state(P)

    def initial_state(self) -> dict:
        return {"v": 0.0, "p_i": self.p_idle}

    def engine_speed(self, x, ratio):
        return sp.engine_speed_at(x["v"], ratio, self.P)[0]

    def held_states(self, clutch) -> dict:
        return {}

    def change_gear(self, x, clutch, old_ratio, new_ratio):
        """State and clutch state after a gear change (total ratios, 0 = neutral)."""
        return dict(x), "open" if new_ratio == 0.0 else "locked"

    def lock_margin(self, x, held):
        return None

    def lock_up(self, x):
        return dict(x), "locked"


class _FPRules(_PowertrainRules):
    """FP: the clutch slips at launch (engine at idle) and locks when the speeds meet; the
    rules are :mod:`invdyn.fp`'s, the ones the forward stepper applies."""

    throttle_modes = {"locked": "traction", "slipping": "launch"}
    brake_modes = {"locked": "braking", "slipping": "coast", "open": "coast"}
    outputs = _PowertrainRules.outputs + ("theta_d",)
    #: FP's mismatch at a lock-up and where a brake phase ends is in v''; the blend's s^2
    #: term grows with the rejoin time, so FP returns fast (measured on NEDC before shifts
    #: became jerk-free: no saturation at 0.5 s, 3 saturated samples at 1 s, 825 at 4 s)
    rejoin_time = 0.5

    def __init__(self, model, P):
        super().__init__(model, P)
        self.omega_idle, self.p_idle, self.A_idle = fp.idle_state(P)

    def initial_state(self):
        return {"v": 0.0, "omega_e": self.omega_idle, "theta_d": 0.0, "p_i": self.p_idle}

    def engine_speed(self, x, ratio):
        return x["omega_e"]

    def held_states(self, clutch):
        return {} if clutch == "locked" else {"omega_e": self.omega_idle}

    def change_gear(self, x, clutch, old_ratio, new_ratio):
        return fp.change_gear(x, clutch, old_ratio, new_ratio, self.P)

    def lock_up(self, x):
        return fp.lock_up(x, self.P), "locked"

    def lock_margin(self, x, held):
        """Clutch output speed minus idle: the clutch locks where it reaches zero. [rad/s]"""
        return fp.clutch_output_speed(x, held["drive_ratio"], self.P) - self.omega_idle


def _rules_for(params):
    """The model whose parameter type ``params`` is, with its hybrid rules."""
    for model in models.MODELS.values():
        if type(params) is model.params and model.name in _RULES:
            return _RULES[model.name](model, params)
    raise TypeError(f"no power-train model takes parameters of type {type(params).__name__} "
                    f"(DE: invdyn.de_simulation; a model of your own: invdyn.generic)")


_RULES = {"SP": _PowertrainRules, "FP": _FPRules}


# ----------------------------------------------------------------------------- the walker
class _Walker:
    """Walks the grid phase by phase; fills the output arrays of one inverse simulation."""

    def __init__(self, driver: ImplicitDriver, t: np.ndarray, rules: _PowertrainRules, rejoin_time: float, rtol: float):
        self.drv, self.t, self.rules, self.P = driver, t, rules, rules.P
        self.rejoin_time, self.rtol = rejoin_time, rtol
        self.dt = t[1] - t[0]
        self.R = max(m.r for m in rules.modes.values())     # highest derivative any mode needs
        n = len(t)
        self.vd_all = driver.derivatives(t, self.R)
        self.vd = self.vd_all[0]
        self.out = {name: np.zeros(n) for name in rules.outputs}
        self.out["gear"] = np.zeros(n, dtype=int)
        # the inputs half a step after each grid point, for the step means (results.step_means)
        self.mid = {"A_eff": np.full(n, np.nan), "brake_force": np.full(n, np.nan)}
        self.phase_of = np.empty(n, dtype=object)
        self.blend: Blend | None = None
        self.saturations: list[Interval] = []
        self.stats = {"ode_rhs_evaluations": 0, "ode_steps": 0, "ode_solves": 0, "blends": 0,
                      "exponential_steps": 0, "lockup_times": []}
        self.m0 = self.P.vehicle_mass + self.P.wheel_inertia / self.P.wheel_radius**2

    # -- reference y = v_d + blend
    def ref(self, t, order=None):
        order = self.R if order is None else order
        Y = self.drv.derivatives(t, order)
        if self.blend is not None:
            Y = [a + b for a, b in zip(Y, self.blend.terms(t, order))]
        return Y

    def ref_grid(self, lo, hi, order=None):
        order = self.R if order is None else order
        Y = [a[lo:hi] for a in self.vd_all[: order + 1]]
        if self.blend is not None and self.blend.t0 + self.blend.duration >= self.t[lo]:
            Y = [a + b for a, b in zip(Y, self.blend.terms(self.t[lo:hi], order))]
        return Y

    def start_blend(self, t0, xi):
        """Make the reference pass through the output derivatives xi at t0, then return onto v_d."""
        vd = [float(a[0]) for a in self.drv.derivatives([t0], len(xi) - 1)]
        e = tuple(a - b for a, b in zip(xi, vd))
        if all(abs(c) < _TINY * (1.0 + abs(b)) for c, b in zip(e, vd)):
            self.blend = None
            return
        self.blend = Blend(t0, e, self.rejoin_time)
        self.stats["blends"] += 1

    # -- helpers
    def ratio(self, gear):
        return float(sp.total_ratio(gear, self.P))

    def throttle_held(self, gear, clutch):
        return {"brake_force": 0.0, "drive_ratio": self.ratio(gear), **self.rules.held_states(clutch)}

    def brake_held(self, gear, clutch):
        area = self.rules.A_idle if gear == 0 else self.P.throttle_area_min
        return {"A_eff": area, "drive_ratio": self.ratio(gear), **self.rules.held_states(clutch)}

    def fill(self, idx, phase, gear, x, A, Fb, accel):
        o, P = self.out, self.P
        o["v"][idx], o["A_eff"][idx], o["brake_force"][idx] = x["v"], A, Fb
        o["p_i"][idx], o["gear"][idx], o["accel"][idx] = x["p_i"], gear, accel
        o["omega_e"][idx] = self.rules.engine_speed(x, self.ratio(gear))
        if "theta_d" in o:
            o["theta_d"][idx] = x["theta_d"]
        road, _ = sp.road_load(x["v"], P)
        o["F_wheel"][idx] = np.where(gear > 0, self.m0 * accel + road + Fb, 0.0)
        self.phase_of[idx] = phase

    def mids_between(self, t_lo, t_hi):
        """Indices i whose step midpoint t_i + dt/2 lies in [t_lo, t_hi)."""
        mid = self.t + 0.5 * self.dt
        return np.flatnonzero((mid >= t_lo - 1e-9 * self.dt) & (mid < t_hi - 1e-9 * self.dt))

    def first_grid_at_or_after(self, t):
        return int(np.searchsorted(self.t, t - 1e-9 * self.dt, side="left"))

    def scan_gear(self, k_from, k_to, gear, speeds, braking, wants_drive=None):
        """First grid index in [k_from, k_to) where the selector leaves ``gear`` (else k_to)."""
        for j in range(k_from, k_to):
            want = True if wants_drive is None else bool(wants_drive[j - k_from])
            if sp.select_gear(gear, speeds[j - k_from], braking, want, self.P) != gear:
                return j
        return k_to

    def ode(self, rhs, t0, t1, y0, t_eval, events=None, atol=None):
        sol = solve_ivp(rhs, (t0, t1), y0, method="LSODA", t_eval=t_eval, events=events,
                        rtol=self.rtol, atol=atol if atol is not None else 1e-6, dense_output=True)
        if sol.status < 0:
            raise RuntimeError(f"inverse simulation: ODE solver failed at t = {t0:.2f} s: {sol.message}")
        self.stats["ode_rhs_evaluations"] += sol.nfev
        self.stats["ode_solves"] += 1
        self.stats["ode_steps"] += len(sol.sol.ts) - 1 if sol.sol is not None else 0
        return sol

    def _atol(self, names):
        scale = {"v": 1e-7, "p_i": 1e-3, "omega_e": 1e-6, "theta_d": 1e-9}
        return [scale[n] for n in names]

    def _above_wide_open(self, x, A):
        """More than the wide-open throttle can give: A above the maximum, or a manifold
        pressure at or above ambient (no throttle reaches it; the formula's A turns negative)."""
        return (A > self.P.throttle_area_max) | (x["p_i"] >= self.P.ambient_pressure)

    # -- throttle phase: solution on a set of times from a start state
    def _throttle_path(self, mode, held, t0, eta0, times, Y):
        """States and throttle at ``times`` (>= t0, increasing) with eta starting at eta0 at t0.

        Without zero dynamics the state is static. With affine scalar zero dynamics
        eta' = J eta + b(t), each interval is stepped exactly for b quadratic in time
        (from b at both ends and the midpoint): an exponential integrator, stable for any
        stiffness and accurate to O(dt^4) in b.
        """
        if not mode.eta:
            x = mode.state({}, [Y], held)
            return x, mode.input(x, [Y], held)
        if len(mode.eta) != 1 or not mode.eta_affine:
            raise NotImplementedError(f"mode {mode.name}: only none or scalar affine zero dynamics in throttle phases")
        name = mode.eta[0]
        starts = np.concatenate([[t0], times[:-1]])
        h = times - starts
        Ym = self.ref(0.5 * (starts + times), mode.r)
        Y0 = self.ref(starts, mode.r)
        ref = {name: np.full(len(times), float(eta0))}
        b = []
        for YY in (Y0, Ym, Y):
            xx = mode.state(ref, [YY], held)
            s = np.asarray(mode.eta_rate(xx, [YY], held)[0], dtype=float)
            jac = np.broadcast_to(np.asarray(mode.jacobian(ref, [YY], held)[0], dtype=float), s.shape)
            b.append(s - jac * eta0)
        Jm = np.broadcast_to(np.asarray(mode.jacobian(ref, [Ym], held)[0], dtype=float), h.shape)
        b0, bm, b1 = b
        hs = np.where(h > 0, h, 1.0)
        c1 = (-3 * b0 + 4 * bm - b1) / hs
        c2 = 2 * (b0 - 2 * bm + b1) / hs**2
        z = Jm * h
        p1, p2, p3 = _phi(z)
        E = np.exp(z)
        forcing = h * p1 * b0 + h**2 * p2 * c1 + 2 * h**3 * p3 * c2
        eta = np.empty(len(times))
        e = float(eta0)
        for j in range(len(times)):
            e = E[j] * e + forcing[j]
            eta[j] = e
        self.stats["exponential_steps"] += len(times)
        x = mode.state({name: eta}, [Y], held)
        return x, mode.input(x, [Y], held)

    def _crossing(self, mode, held, t_cur, x_start, k, j, at, g):
        """Where g(state, throttle) changes sign between the grid point before j (or t_cur)
        and grid point j: the time and the state there, on the throttle phase's own path."""
        t_lo = max(t_cur, self.t[j - 1]) if j > 0 else t_cur
        x_lo = x_start if j == k else at(j - 1 - k)

        def point(tt):
            e0 = x_lo[mode.eta[0]] if mode.eta else None
            xt, At = self._throttle_path(mode, held, t_lo, e0, np.array([tt]), self.ref([tt], mode.r))
            return {key: float(np.ravel(val)[0]) for key, val in xt.items()}, float(np.ravel(At)[0])

        def f(tt):
            return g(*point(tt))

        t_x = brentq(f, t_lo, self.t[j], xtol=1e-10) if f(t_lo) * f(self.t[j]) < 0 else t_lo
        return t_x, point(t_x)[0]

    def throttle(self, t_cur, k, gear, clutch, x0, decided):
        P, n, rules = self.P, len(self.t), self.rules
        mode = rules.modes[rules.throttle_modes[clutch]]
        held = self.throttle_held(gear, clutch)
        x_start = dict(x0)
        while k < n:
            hi = min(n, k + _CHUNK)
            Y = self.ref_grid(k, hi, mode.r)
            eta0 = x_start[mode.eta[0]] if mode.eta else None
            mids = self.mids_between(t_cur, self.t[hi - 1] + self.dt)
            t_mid = self.t[mids] + 0.5 * self.dt
            times = np.concatenate([self.t[k:hi], t_mid])
            order = np.argsort(times, kind="stable")
            Y_all = [np.concatenate([a, b]) for a, b in zip(Y, self.ref(t_mid, mode.r))]
            x_all, A_all = self._throttle_path(mode, held, t_cur, eta0, times[order], [a[order] for a in Y_all])
            back = np.empty_like(order)
            back[order] = np.arange(len(order))
            grid_pos, mid_pos = back[: hi - k], back[hi - k:]
            x = {key: np.broadcast_to(val, times.shape)[grid_pos] for key, val in x_all.items()}
            A = np.broadcast_to(A_all, times.shape)[grid_pos]
            A_mid = np.broadcast_to(A_all, times.shape)[mid_pos]

            def keep_mids(t_end):
                use = t_mid < t_end - 1e-9 * self.dt
                self.mid["A_eff"][mids[use]] = A_mid[use]
                self.mid["brake_force"][mids[use]] = 0.0

            above = self._above_wide_open(x, A)
            bad = (A < P.throttle_area_min) | above
            margin = rules.lock_margin(x, held) if clutch == "slipping" else None
            lock = np.asarray(margin) >= 0.0 if margin is not None else np.zeros(len(A), bool)
            lock_idx = np.flatnonzero(lock)
            j_lock = k + lock_idx[0] if len(lock_idx) else hi
            bad_idx = np.flatnonzero(bad)
            j_bad = k + bad_idx[0] if len(bad_idx) else hi
            off = 1 if decided else 0
            j_gear = self.scan_gear(k + off, min(j_bad, j_lock), gear, Y[0][off:], braking=False)
            j_end = min(j_bad, j_gear, j_lock)
            m = j_end - k
            self.fill(slice(k, j_end), THROTTLE, gear, {key: np.broadcast_to(val, Y[0].shape)[:m] for key, val in x.items()},
                      A[:m], 0.0, Y[1][:m])

            def at(jj):
                return {key: float(np.broadcast_to(val, Y[0].shape)[jj]) for key, val in x.items()}

            if j_end == j_gear and j_gear < min(j_bad, j_lock):     # a gear change: decide it on arrival
                keep_mids(self.t[j_gear])
                return self.t[j_gear], j_gear, THROTTLE, gear, clutch, at(j_gear - k)
            if j_lock <= j_bad and j_lock < hi:                     # clutch lock-up
                def margin_at(xt, At):
                    return float(rules.lock_margin(xt, held))

                t_lock, xs = self._crossing(mode, held, t_cur, x_start, k, j_lock, at, margin_at)
                keep_mids(t_lock)
                xs, clutch = rules.lock_up(xs)                       # omega_e = idle = omega_c there
                self.stats["lockup_times"].append(t_lock)
                self.start_blend(t_lock, rules.modes[rules.throttle_modes[clutch]].xi(xs, self.throttle_held(gear, clutch)))
                return t_lock, j_lock, THROTTLE, gear, clutch, xs
            if j_bad < hi:
                jj = j_bad - k
                too_low = not above[jj]
                new_phase = BRAKE if too_low else SATURATED
                if j_bad == k and (decided or t_cur >= self.t[k] - 1e-9 * self.dt):
                    t_sw, xs = t_cur, x_start
                else:
                    def bound(xt, At):
                        if too_low:
                            return At - P.throttle_area_min
                        return 1.0 if xt["p_i"] >= P.ambient_pressure else At - P.throttle_area_max

                    t_sw, xs = self._crossing(mode, held, t_cur, x_start, k, j_bad, at, bound)
                keep_mids(t_sw)
                return t_sw, j_bad, new_phase, gear, clutch, xs
            keep_mids(self.t[hi - 1] if hi < n else np.inf)
            if hi == n:
                return self.t[-1], n, THROTTLE, gear, clutch, at(hi - 1 - k)
            # the next chunk starts from the last grid point of this one (the scan covered the
            # decision at every filled point)
            k, decided, t_cur, x_start = hi, True, self.t[hi - 1], at(hi - 1 - k)
        raise AssertionError("throttle phase entered past the end of the grid")

    # -- brake phase
    def brake(self, t_cur, k, gear, clutch, x0, decided):
        P, n, rules = self.P, len(self.t), self.rules
        neutral = gear == 0
        mode = rules.modes[rules.brake_modes[clutch]]
        held = self.brake_held(gear, clutch)
        hi = min(n, k + _CHUNK)
        Yg = self.ref_grid(k, hi, 2)
        y, y1 = Yg[0], Yg[1]
        start = k + 1 if decided else k
        off = start - k
        if neutral:
            road, _ = sp.road_load(y, P)
            wants = self.m0 * y1 + road > 0.0
            j_gear = self.scan_gear(start, hi, 0, y[off:], braking=True, wants_drive=wants[off:])
        else:
            j_gear = self.scan_gear(start, hi, gear, y[off:], braking=True)
        t_stop = self.t[j_gear] if j_gear < n else self.t[-1]

        # the reference between grid points: cubic Hermite in (y, y') and (y', y''); its error,
        # about dt^4 max|y^(4)| / 384, is far below the solver tolerance, at 1/50 of the cost
        # of evaluating the driver. A blend's derivatives are too large for that (FP's rejoin
        # is short): while one is active the reference is evaluated exactly.
        lo_i, hi_i = max(k - 1, 0), min(n, j_gear + 1)
        ref_at = _GridHermite(self.t[lo_i], self.dt, *self.ref_grid(lo_i, hi_i, 2))
        if self.blend is not None and self.blend.t0 + self.blend.duration > t_cur:
            grid_ref, blend_end = ref_at, self.blend.t0 + self.blend.duration

            def ref_at(tt):
                if tt >= blend_end:
                    return grid_ref(tt)
                y0, y1_ = self.ref([tt], 1)
                return float(y0[0]), float(y1_[0])
        names = mode.eta

        def full(tt, z):
            yy, yy1 = ref_at(tt)
            Y = [[yy, yy1]]
            return mode.state(dict(zip(names, z)), Y, held), Y

        def rates(tt, z):
            xx, Y = full(tt, z)
            return [float(r) for r in mode.eta_rate(xx, Y, held)]

        def released(tt, z):
            # the brake is released where the force it must give falls below -_RELEASE: the
            # margin makes a release right at the start of the phase (the throttle demand only
            # grazed the closed throttle) an event, which a crossing at exactly 0 is not
            xx, Y = full(tt, z)
            return float(mode.input(xx, Y, held)) + _RELEASE

        released.terminal, released.direction = True, -1.0
        z0 = [x0[name] for name in names]
        grid_eval = self.t[k:j_gear]
        grid_eval = grid_eval[grid_eval >= t_cur]
        mids = self.mids_between(t_cur, t_stop)
        t_mid = self.t[mids] + 0.5 * self.dt
        t_eval = np.concatenate([grid_eval, t_mid])
        is_grid = np.concatenate([np.ones(len(grid_eval), bool), np.zeros(len(t_mid), bool)])
        order = np.argsort(t_eval, kind="stable")
        t_eval, is_grid = t_eval[order], is_grid[order]
        mid_of = np.concatenate([np.full(len(grid_eval), -1), mids])[order]
        ended = False
        t_end, z_end = t_cur, z0
        z_grid = np.zeros((len(names), 0))
        if t_stop > t_cur:
            sol = self.ode(rates, t_cur, t_stop, z0, t_eval, events=None if neutral else [released],
                           atol=self._atol(names))
            z_all = np.atleast_2d(sol.y) if np.size(sol.y) else np.zeros((len(names), 0))
            done = z_all.shape[1]
            z_grid = z_all[:, is_grid[:done]]
            z_mid, i_mid = z_all[:, ~is_grid[:done]], mid_of[:done][~is_grid[:done]]
            if len(i_mid):
                Ym = [list(ref_at(tt)) for tt in self.t[i_mid] + 0.5 * self.dt]
                Ym = [[np.array([a for a, _ in Ym]), np.array([b for _, b in Ym])]]
                xm = mode.state(dict(zip(names, z_mid)), Ym, held)
                Fm = np.asarray(mode.input(xm, Ym, held), dtype=float)
                if neutral:
                    Fm = np.where(Ym[0][0] <= 0.0, np.maximum(Fm, P.brake_hold_force), Fm)
                self.mid["A_eff"][i_mid] = held["A_eff"]
                self.mid["brake_force"][i_mid] = np.maximum(Fm, 0.0)
            ended = (not neutral) and len(sol.t_events[0]) > 0
            if ended:
                t_end, z_end = float(sol.t_events[0][0]), list(sol.y_events[0][0])
            else:
                t_end, z_end = t_stop, list(sol.sol(t_stop)) if sol.sol is not None else z0
        m = z_grid.shape[1]
        k_first = self.first_grid_at_or_after(t_cur)
        if m:
            idx = slice(k_first, k_first + m)
            yy, yy1 = y[k_first - k: k_first - k + m], y1[k_first - k: k_first - k + m]
            Y = [[yy, yy1]]
            xx = mode.state(dict(zip(names, z_grid)), Y, held)
            Fb = np.asarray(mode.input(xx, Y, held), dtype=float)
            if neutral:
                Fb = np.where(yy <= 0.0, np.maximum(Fb, P.brake_hold_force), Fb)
            self.fill(idx, BRAKE, gear, xx, held["A_eff"], np.maximum(Fb, 0.0), yy1)
        x_end, Y_end = full(t_end, z_end)
        x_end = {key: float(val) for key, val in x_end.items()}
        if ended:
            tm = rules.modes[rules.throttle_modes[clutch]]
            self.start_blend(t_end, tm.xi(x_end, self.throttle_held(gear, clutch)))
            return t_end, k_first + m, THROTTLE, gear, clutch, x_end
        if j_gear >= n:
            return self.t[-1], n, BRAKE, gear, clutch, x_end
        return t_stop, j_gear, BRAKE, gear, clutch, x_end

    # -- saturated phase
    def saturated(self, t_cur, k, gear, clutch, x):
        """One grid interval at wide-open throttle, integrating the model forward."""
        P, n, rules = self.P, len(self.t), self.rules
        mode = rules.modes[rules.throttle_modes[clutch]]
        held = self.throttle_held(gear, clutch)
        names = [s for s in mode.solved + mode.eta]
        rhs_fn = rules.model.mode(mode.name).rhs or rules.model.rhs
        u = {"A_eff": P.throttle_area_max, "brake_force": 0.0, "drive_ratio": held["drive_ratio"]}

        def rates(tt, z):
            xx = dict(zip(names, z), **rules.held_states(clutch))
            r = rhs_fn(xx, u, P, NUMERIC)
            return [float(r[name]) for name in names]

        if t_cur >= self.t[k] - 1e-9 * self.dt:         # at a grid point: try to rejoin, else record it
            xi = mode.xi(x, held)
            old = self.blend
            self.start_blend(self.t[k], xi)
            hi = min(n, k + int(np.ceil(self.rejoin_time / self.dt)) + 1)
            Y = self.ref_grid(k, hi, mode.r)
            xw, Aw = self._throttle_path(mode, held, self.t[k], x[mode.eta[0]] if mode.eta else None,
                                         self.t[k:hi], Y)
            if not np.any(self._above_wide_open(xw, np.broadcast_to(Aw, Y[0].shape))):
                return self.t[k], k, THROTTLE, gear, clutch, x
            self.blend = old
            self.fill(k, SATURATED, gear, x, P.throttle_area_max, 0.0, xi[1] if len(xi) > 1 else rates(0, [x[s] for s in names])[0])
            self._note_saturation(self.t[k], abs(x["v"] - self.vd[k]))
            t_cur, k = self.t[k], k + 1
        if k >= n:
            return self.t[-1], n, SATURATED, gear, clutch, x
        for i in self.mids_between(t_cur, self.t[k]):
            self.mid["A_eff"][i], self.mid["brake_force"][i] = P.throttle_area_max, 0.0
        sol = self.ode(rates, t_cur, self.t[k], [x[s] for s in names], None, atol=self._atol(names))
        x = dict(x)
        x.update({s: float(sol.y[i][-1]) for i, s in enumerate(names)})
        return self.t[k], k, SATURATED, gear, clutch, x

    def _note_saturation(self, tt, dev):
        last = self.saturations[-1] if self.saturations else None
        if last is not None and tt - last.end <= 1.5 * self.dt:
            self.saturations[-1] = Interval(last.start, tt, max(last.max_deviation, dev))
        else:
            self.saturations.append(Interval(tt, tt, dev))

    # -- gear changes
    def switch_gear(self, k, old, new, phase, clutch, x):
        """Apply a gear change at grid point k with the rules' state continuity; returns (phase, clutch, x)."""
        rules, tk = self.rules, self.t[k]
        x, clutch = rules.change_gear(x, clutch, self.ratio(old), self.ratio(new))
        if new == 0:
            return BRAKE, clutch, x
        if phase == SATURATED:
            return SATURATED, clutch, x
        if phase == BRAKE and old != 0:     # engaging from neutral means the driver wants drive
            bm = rules.modes[rules.brake_modes[clutch]]
            held = self.brake_held(new, clutch)
            Y = [[float(a[0]) for a in self.ref([tk], 1)]]
            if float(bm.input(x, Y, held)) >= 0.0:
                return BRAKE, clutch, x
        tm = rules.modes[rules.throttle_modes[clutch]]
        self.start_blend(tk, tm.xi(x, self.throttle_held(new, clutch)))
        return THROTTLE, clutch, x

    def run(self):
        P, n, rules = self.P, len(self.t), self.rules
        t_cur, k, phase, gear, clutch, x = self.t[0], 0, BRAKE, 0, "open", rules.initial_state()
        guard = 0
        while k < n:
            at_grid = abs(t_cur - self.t[k]) <= 1e-9 * self.dt
            decided = False
            if at_grid:
                braking = phase == BRAKE
                wants = True
                if gear == 0:
                    y, y1 = (float(a[0]) for a in self.ref([self.t[k]], 1))
                    wants = self.m0 * y1 + sp.road_load(y, P)[0] > 0.0
                new = sp.select_gear(gear, x["v"], braking, wants, P)
                if new != gear:
                    phase, clutch, x = self.switch_gear(k, gear, new, phase, clutch, x)
                    gear = new
                decided = True
            prev = (t_cur, k, phase)
            if phase == THROTTLE:
                t_cur, k, phase, gear, clutch, x = self.throttle(t_cur, k, gear, clutch, x, decided)
            elif phase == BRAKE:
                t_cur, k, phase, gear, clutch, x = self.brake(t_cur, k, gear, clutch, x, decided)
            else:
                t_cur, k, phase, gear, clutch, x = self.saturated(t_cur, k, gear, clutch, x)
            guard = guard + 1 if (t_cur, k, phase) == prev else 0
            if guard > 3:
                raise RuntimeError(f"inverse simulation made no progress at t = {t_cur:.3f} s in phase {phase}")


def simulate_inverse(cycle: Cycle, params=None, *, a: float = 5.0, dt: float = 0.1,
                     rejoin_time: float | None = None, rtol: float = 1e-8) -> SimulationResult:
    """Inverse dynamic simulation of a power train over ``cycle``.

    Parameters
    ----------
    cycle : the drive cycle (raw, piecewise linear).
    params : power-train parameters; their type picks the model (``SPParams``: stiff,
        ``FPParams``: flexible driveshaft). Default: the stiff sedan.
    a : tracking time constant of the implicit driver. [s]
    dt : output grid step; gear decisions are taken on this grid. [s]
    rejoin_time : duration of the blend back onto the smoothed cycle after a disturbance
        (default: the model's, SP 2 s, FP 0.5 s). [s]
    rtol : relative tolerance of the ODE solves in brake and saturated phases.
    """
    P = params or sp.SPParams()
    if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
        raise ValueError(f"dt must be in (0, 1] s, got {dt}")
    started = _time.perf_counter()
    rules = _rules_for(P)
    rejoin_time = rules.rejoin_time if rejoin_time is None else rejoin_time
    if not (np.isfinite(rejoin_time) and rejoin_time > 0.0):
        raise ValueError(f"rejoin_time must be positive, got {rejoin_time}")
    cyc = with_rest_lead_in(cycle, a)
    driver = ImplicitDriver(cyc.time, cyc.speed, a)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    walker = _Walker(driver, t, rules, rejoin_time, rtol)
    walker.run()
    o = walker.out
    held = {name: step_means(o[name], walker.mid[name]) for name in ("A_eff", "brake_force")}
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
    stats = dict(walker.stats, wall_time=_time.perf_counter() - started, grid_points=n, model=rules.model.name,
                 modes={m: int(np.sum(walker.phase_of == m)) for m in (THROTTLE, BRAKE, SATURATED)},
                 tracking=tracking)
    return SimulationResult(t=t, v_ref=walker.vd, v=o["v"], A_eff=o["A_eff"], brake_force=o["brake_force"],
                            gear=o["gear"], omega_e=o["omega_e"], p_i=o["p_i"], F_wheel=o["F_wheel"],
                            fuel_rate=fuel, fuel_mass=fuel_mass, distance=distance, theta_d=o.get("theta_d"),
                            A_eff_hold=held["A_eff"], brake_force_hold=held["brake_force"],
                            saturations=walker.saturations, notes=notes, stats=stats)
