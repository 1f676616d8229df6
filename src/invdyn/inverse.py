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
  are integrated on the grid, vectorised in time (exponential steps of the linearised
  dynamics, iterated to convergence; LSODA where that does not converge). It ends when the
  brake force reaches zero, where the states are those the throttle mode needs, so nothing
  jumps.
* SATURATED: required throttle above wide open. The throttle is clamped, the model is
  integrated forward with the achieved speed (its compiled forward step, the forward FMU's,
  on sub-steps of :data:`CLAMPED_SUBSTEP`), and the run is reported.
* CLOSED: the same at the other end. Right after a brake release the throttle would have to
  close beyond closed (the manifold pressure, drawn down by the closed throttle, rises even
  there, or the engine brakes harder than the cycle asks), and the brake would have to push:
  neither input can follow. The throttle stays closed with the brake off, the model is
  integrated forward and the interval is reported as a saturation; at every grid point the
  throttle, then the brake, are tried again. (Without this the walker switched between brake
  and throttle every few hundredths of a second, restarting a blend each time, and drifted
  off the reference.)

Gear changes happen on the grid (a sampled gear selector, shared with the forward driver).
Where a gear change, a clutch lock-up or a saturation leaves the vehicle off the reference
(its output derivatives xi differ from those of y), the reference becomes v_d plus a blend
e(t) = p(t - t0) S((t - t0) / T), p the Taylor polynomial of the mismatch, S the driver's
smooth step: it starts at the achieved state and returns onto v_d after the rejoin time T
with all derivatives continuous; the inversion then follows that blend.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy.integrate import solve_ivp

from . import sp
# imported now, not on first use: a host may delete an FMU's extracted package folder after
# loading it, and a later import from there fails (see fmu_src/_slave_support.py)
from .generated import fp_inverse, sp_inverse  # noqa: F401
from .cycles import Cycle, rest_notes, with_rest_at_ends
from .driver import GAUSS3_NODES, GAUSS3_WEIGHTS, ImplicitDriver, SignalSmoother, smooth_step_down, smoothed_grade
from .forward_kernel import DrivelineStepper
from .hybrid import BoundRules, rules_for
from .results import SimulationResult, Interval
from .tracking import check_tracking
from .zero_dynamics import GridHermite, GridZeroDynamics, NoConvergence, linear_recurrence, phi_functions

THROTTLE, BRAKE, SATURATED, CLOSED = "throttle", "brake", "saturated", "closed"
_CHUNK = 512            # grid points inverted per vectorised block
_TINY = 1e-9            # relative size below which an output mismatch needs no blend
_RELEASE = 1e-3         # [N] brake force below -_RELEASE ends a brake phase
_CROSSING_CELLS = 256   # cells of a step searched at once for where a throttle phase ends
#: [m/s] the most a rejoin's blend may take the reference from the smoothed cycle, unless it
#: starts farther (the property checker's bound on a rejoin's departure,
#: invdyn.properties.REJOIN_DEPARTURE). Matching the closed throttle's y^(r) of a driveline that
#: shuffles (FP, first gear: a third derivative of the speed up to 70 m/s4) gave blends that
#: overshot the cycle by 5 km/h; such a rejoin is refused and the clamped phase goes on,
#: reported, to the next grid point
MAX_REJOIN_DEPARTURE = 2.0 / 3.6
_AT_REST = 1e-6         # [m/s] a speed that is rest (the smoothed cycle rises from 0 as exp(-1/s))
# relative: a throttle this close to closed is at closed. A rejoin from closed matches the closed
# throttle's output rate, so the throttle path starts at closed to round-off; every test of
# "below closed" must take the same side of that, or round-off decides the phase (it did: a
# 1e-16 difference sent a generated cycle into 3 s of closed-throttle coasting)
_AT_CLOSED = 1e-9
# 3-point Gauss-Legendre (driver.GAUSS3_*): the step means integrate each phase's input over its
# own part of every step, so a switch inside a step is a node, not a kink
_GAUSS_X, _GAUSS_W = GAUSS3_NODES, GAUSS3_WEIGHTS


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


def _held_at_rest(F, y):
    """The brake force a brake mode requires, ``F`` [N], where the reference speed ``y`` is at
    rest taken as its size: the dry-friction brake holds a vehicle at rest both ways, and on an
    uphill the force that keeps it from rolling back points forward (the mode's F < 0 there is
    no release)."""
    F = np.asarray(F, dtype=float)
    return np.where(np.asarray(y) <= 0.0, np.abs(F), F)


# ----------------------------------------------------------------------------- the walker
#: [s] longest sub-step of the compiled forward step in the clamped phases (SATURATED, CLOSED).
#: FP's fastest modes (driveshaft twist and shuffle, |lambda| up to about 100 1/s) then have
#: |lambda h| <= 0.1, and RK4's error per step, about (lambda h)^5 / 120, stays below 1e-7: the
#: accuracy of the other phases. The forward FMU's 10 ms (forward_kernel.MAX_SUBSTEP) is
#: enough for a replay but not here: a clamped phase's end state decides whether the throttle
#: rejoins or a clutch slips, and at 10 ms a generated stop-and-go cycle (Markov seed 144) went
#: another way than the LSODA solution did (round trip 0.53 km/h instead of 0.04).
CLAMPED_SUBSTEP = 1e-3


class _Walker:
    """Walks the grid phase by phase; fills the output arrays of one inverse simulation."""

    def __init__(self, driver: ImplicitDriver, t: np.ndarray, rules: BoundRules, rejoin_time: float, rtol: float,
                 prescribed: np.ndarray | None = None, grade: SignalSmoother | None = None):
        self.drv, self.t, self.rules, self.P = driver, t, rules, rules.P
        self.prescribed = prescribed        # the cycle's gear on the grid, or None: the selector
        self.rejoin_time, self.rtol = rejoin_time, rtol
        self.dt = t[1] - t[0]
        self.R = max(m.r for m in rules.modes.values())     # highest derivative any mode needs
        n = len(t)
        # the road grade [rad] and its time derivatives, smoothed like the cycle (None: level road)
        self.grade = grade
        self.grade_names = tuple(rules.model.disturbance_rate("road_grade", j) for j in range(self.R + 1))
        self.grade_grid = grade.derivatives(t, 0)[0] if grade is not None else np.zeros(n)
        self.vd_all = driver.derivatives(t, self.R)
        self.vd = self.vd_all[0]
        self.out = {name: np.zeros(n) for name in rules.outputs}
        self.out["gear"] = np.zeros(n, dtype=int)
        self.out["closed_area"] = np.zeros(n)
        # the integrals of the inputs over each step [t_k, t_k + dt], summed phase by phase over
        # their parts of the step, and how much of each step they cover
        self.integral = {"A_eff": np.zeros(n), "brake_force": np.zeros(n)}
        self.covered = np.zeros(n)
        self.parts = np.zeros(n, dtype=int)     # phase parts per step: > 1 where a phase switches inside
        self.phase_of = np.empty(n, dtype=object)
        self.blend: Blend | None = None
        self.saturations: list[Interval] = []
        self.stats = {"ode_rhs_evaluations": 0, "ode_steps": 0, "ode_solves": 0, "blends": 0,
                      "exponential_steps": 0, "grid_solver_windows": 0, "grid_solver_sweeps": 0,
                      "grid_solver_steps": 0, "grid_solver_rhs_evaluations": 0, "grid_solver_fallbacks": 0,
                      "lockup_times": [], "slip_times": [], "rejoins": [], "closed_throttle_entries": 0}
        self.wants = self.wants_drive(slice(None))
        self.stopping = sp.brakes_to_a_stop(self.wants, self.vd, self.dt)
        self.engaged_at = -np.inf       # when the driver last engaged from neutral [s]
        self.left_gear, self.shifted_at = -1, -np.inf     # the gear before the current one, and when it left
        self.forward = DrivelineStepper(rules.model, self.P, CLAMPED_SUBSTEP)    # clamped phases run forward

    # -- reference y = v_d + blend
    def ref(self, t, order=None):
        order = self.R if order is None else order
        Y = self.drv.derivatives(t, order)
        if self.blend is not None:          # the blend is zero outside [t0, t0 + T]: add it where on
            t = np.atleast_1d(np.asarray(t, dtype=float))
            on = np.flatnonzero((t >= self.blend.t0) & (t <= self.blend.t0 + self.blend.duration))
            if len(on):
                Y = [np.array(a, dtype=float) for a in Y]
                for a, e in zip(Y, self.blend.terms(t[on], order)):
                    a[on] += e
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
        self.stats["rejoins"].append((float(t0), float(t0 + self.rejoin_time)))

    # -- helpers
    def _switch_clutch(self, t_sw, x, clutch):
        """The driveline's own switch at t_sw (omega_e = idle there: a lock-up or the clutch
        starting to slip), recorded in the stats."""
        x, clutch = self.rules.switch(x, clutch)
        self._note_switch(t_sw, clutch)
        return x, clutch

    @staticmethod
    def xi(mode, x, held) -> list:
        """The output derivatives (v, v', ...) that the state x implies in ``mode``: the mode's
        own, except for a vehicle at rest that its equations would roll back (on an uphill):
        the dry-friction brake holds it, so it stays at rest, all derivatives 0 (the forward
        step holds it so too)."""
        xi = mode.xi(x, held)
        if x["v"] <= _AT_REST and any(d < 0.0 for d in xi[1:2]):
            return [xi[0]] + [0.0] * (len(xi) - 1)
        return xi

    def _note_switch(self, t, clutch):
        """A clutch that became ``clutch`` at t [s], in the stats the checker reads: a lock-up, or
        a slip of a locked clutch (by itself or after a shift)."""
        self.stats["lockup_times" if clutch == "locked" else "slip_times"].append(float(t))

    def ratio(self, gear):
        return float(sp.total_ratio(gear, self.P))

    def throttle_held(self, gear, clutch):
        return {"brake_force": 0.0, "drive_ratio": self.ratio(gear), **self.rules.held_states(clutch)}

    def brake_held(self, gear, clutch):
        area = self.rules.closed_area(clutch)
        return {"A_eff": area, "drive_ratio": self.ratio(gear), **self.rules.held_states(clutch)}

    def held_at(self, held, times):
        """``held`` with the road grade and its derivatives at ``times`` (a time [s] or an array
        of them, as the reference the generated code gets with it); as it is on level road (the
        generated code takes an absent grade as 0)."""
        if self.grade is None:
            return held
        W = self.grade.derivatives(times, self.R)
        if np.ndim(times) == 0:
            W = [float(w[0]) for w in W]
        return dict(held, **dict(zip(self.grade_names, W)))

    def mean_grade(self, t0, t1):
        """The road grade's mean over [t0, t1] [rad], for a step that holds it."""
        if self.grade is None or t1 <= t0:
            return 0.0
        return float(self.grade.step_means(np.array([t0, t1]))[0])

    def fill(self, idx, phase, gear, clutch, x, A, Fb, accel):
        o, P = self.out, self.P
        o["closed_area"][idx] = self.rules.closed_area(clutch)
        o["v"][idx], o["A_eff"][idx], o["brake_force"][idx] = x["v"], A, Fb
        o["p_i"][idx], o["gear"][idx], o["accel"][idx] = x["p_i"], gear, accel
        o["omega_e"][idx] = self.rules.engine_speed(x, self.ratio(gear))
        if "theta_d" in o:
            o["theta_d"][idx] = x["theta_d"]
        o["F_wheel"][idx] = np.where(gear > 0, self.rules.hybrid.wheel_force(x["v"], accel, self.grade_grid[idx], P) + Fb, 0.0)
        self.phase_of[idx] = phase

    def pieces(self, t_lo, t_hi):
        """The parts of [t_lo, t_hi] in the grid steps: (step index, start, end) arrays and the
        Gauss nodes of each part, (parts, 3)."""
        tol = 1e-9 * self.dt
        if t_hi <= t_lo + tol:
            return np.zeros(0, dtype=int), np.zeros(0), np.zeros(0), np.zeros((0, 3))
        first = int(np.searchsorted(self.t, t_lo + tol, side="right")) - 1
        inner = self.t[first + 1: int(np.searchsorted(self.t, t_hi - tol, side="left"))]
        edges = np.concatenate([[t_lo], inner, [t_hi]])
        a, b = edges[:-1], edges[1:]
        return first + np.arange(len(a)), a, b, a[:, None] + (b - a)[:, None] * _GAUSS_X

    def accumulate(self, steps, a, b, A, F):
        """Add the Gauss sums of A and F at the nodes of parts (steps, a, b) to the step integrals."""
        w = (np.asarray(b) - np.asarray(a))[:, None] * _GAUSS_W
        np.add.at(self.integral["A_eff"], steps, np.sum(w * A, axis=1))
        np.add.at(self.integral["brake_force"], steps, np.sum(w * F, axis=1))
        np.add.at(self.covered, steps, np.asarray(b) - np.asarray(a))
        np.add.at(self.parts, steps, 1)

    def step_means(self, name):
        """The mean of input ``name`` over every step (the last entry keeps its value)."""
        out = np.array(self.out[name], dtype=float)
        out[:-1] = self.integral[name][:-1] / self.dt
        return out

    def wants_drive(self, idx):
        """The driver wants propulsion at grid points ``idx``: the smoothed cycle asks for a
        positive force at the wheels (sp.select_gear). The driver's wish, so v_d, not a blend: a
        blend is the vehicle's way back onto v_d, and engaging on it re-engages right after
        declutching."""
        # stopped (v_d at or below sp.STOP_SPEED) the brake holds the vehicle on any grade: the
        # grade does not make him want drive there (at the end of a stop on an uphill it would:
        # he engaged, and the blend from the engaging state rolled back)
        vd = self.vd_all[0][idx]
        grade = np.where(vd > sp.STOP_SPEED, self.grade_grid[idx], 0.0)
        return self.rules.hybrid.wheel_force(vd, self.vd_all[1][idx], grade, self.P) > 0.0

    def stops_at(self, k):
        """The driver brakes to a stop at grid point k (the ``stopping`` of sp.select_gear), and
        engaged at least sp.SHORTEST_NEUTRAL before."""
        return bool(self.stopping[k]) and self.t[k] >= self.engaged_at + sp.SHORTEST_NEUTRAL - 1e-9

    def first_grid_at_or_after(self, t):
        return int(np.searchsorted(self.t, t - 1e-9 * self.dt, side="left"))

    def scan_gear(self, k_from, k_to, gear, speeds, braking):
        """First grid index in [k_from, k_to) where the selector leaves ``gear`` (else k_to);
        the driver wants drive in a throttle phase, and as the cycle asks in a brake phase; where
        the cycle prescribes the gears, the first where its gear is another."""
        if self.prescribed is not None:      # in neutral also where the driver wants drive: coast
            leaves = self.prescribed[k_from:k_to] != gear
            if gear == 0 and braking:
                leaves |= self.wants[k_from:k_to]
            other = np.flatnonzero(leaves)
            return k_from + int(other[0]) if other.size else k_to
        for j in range(k_from, k_to):
            want = bool(self.wants[j]) if braking else True
            if sp.select_gear(gear, speeds[j - k_from], braking, want, self.P, self.stops_at(j), self.blocked(j)) != gear:
                return j
        return k_to

    def blocked(self, k):
        """The gear the selector may not return to at grid point k (sp.blocked_gear)."""
        return sp.blocked_gear(self.left_gear, self.t[k] - self.shifted_at)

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
        return (A > self.P.throttle_area_max * (1.0 + 1e-9)) | (x["p_i"] >= self.P.ambient_pressure)

    # -- throttle phase: solution on a set of times from a start state
    def _throttle_path(self, mode, held, t0, eta0, times, Y, from_start=False):
        """States and throttle at ``times`` (>= t0, increasing) with eta starting at eta0 at t0.

        Without zero dynamics the state is static. With affine scalar zero dynamics
        eta' = J eta + b(t), each interval is stepped exactly for b quadratic in time
        (from b at both ends and the midpoint): an exponential integrator, stable for any
        stiffness and accurate to O(dt^4) in b. The intervals run from one time to the
        next, or each from t0 (``from_start``: points inside one step, any order). ``Y``:
        the reference at ``times``, or None to evaluate it here (with the other times).
        """
        at_times = self.held_at(held, times)
        if not mode.eta:
            Y = self.ref(times, mode.r) if Y is None else Y
            x = mode.state({}, [Y], at_times)
            return x, mode.input(x, [Y], at_times)
        if len(mode.eta) != 1 or not mode.eta_affine:
            raise NotImplementedError(f"mode {mode.name}: only none or scalar affine zero dynamics in throttle phases")
        name = mode.eta[0]
        n = len(times)
        starts = np.full(n, float(t0)) if from_start else np.concatenate([[t0], times[:-1]])
        h = times - starts
        ref = {name: float(eta0)}

        def affine(YY, hh):     # J and b of eta' = J eta + b along the reference YY
            xx = mode.state(ref, [YY], hh)
            s = np.asarray(mode.eta_rate(xx, [YY], hh)[0], dtype=float)
            jac = np.broadcast_to(np.asarray(mode.jacobian(ref, [YY], hh)[0], dtype=float), s.shape)
            return jac, s - jac * eta0

        # at t0 and the midpoints (one evaluation of the driver) and at the times; the other
        # step starts are the times before
        t_new = [[t0], 0.5 * (starts + times)] + ([times] if Y is None else [])
        Ysm = self.ref(np.concatenate(t_new), mode.r)
        if Y is None:
            Y, Ysm = [a[n + 1:] for a in Ysm], [a[: n + 1] for a in Ysm]
        Jsm, bsm = affine(Ysm, self.held_at(held, np.concatenate(t_new[:2])))
        _, b1 = affine(Y, at_times)
        Jm, bm = Jsm[1:], bsm[1:]
        b0 = np.full(n, bsm[0]) if from_start else np.concatenate([bsm[:1], b1[:-1]])
        hs = np.where(h > 0, h, 1.0)
        c1 = (-3 * b0 + 4 * bm - b1) / hs
        c2 = 2 * (b0 - 2 * bm + b1) / hs**2
        z = Jm * h
        p1, p2, p3 = phi_functions(z)
        E = np.exp(z)
        forcing = h * p1 * b0 + h**2 * p2 * c1 + 2 * h**3 * p3 * c2
        if from_start:
            eta = E * float(eta0) + forcing
        else:
            eta = linear_recurrence(E[:, None, None], forcing[:, None], np.array([float(eta0)]))[:, 0]
        self.stats["exponential_steps"] += n
        x = mode.state({name: eta}, [Y], at_times)
        return x, mode.input(x, [Y], at_times)

    def _crossing(self, mode, held, t_cur, x_start, k, j, at, g, t_hi=None):
        """Where g(state, throttle) changes sign between the grid point before j (or t_cur)
        and grid point j (or ``t_hi`` before it): the time and the state there, on the throttle
        phase's own path.
        The first sign change on _CROSSING_CELLS cells of the interval (one vectorised
        evaluation) brackets it; that cell is cut again until it is shorter than 1e-8 s
        (three rounds for a grid of 0.1 s), and the root is interpolated linearly there
        (error about (1e-8 s)^2 |g''/g'| / 8)."""
        t_lo = max(t_cur, self.t[j - 1]) if j > 0 else t_cur
        x_lo = x_start if j == k else at(j - 1 - k)
        e0 = x_lo[mode.eta[0]] if mode.eta else None

        def points(tts):
            xt, At = self._throttle_path(mode, held, t_lo, e0, tts, None, from_start=True)
            cols = {key: np.broadcast_to(val, tts.shape).tolist() for key, val in xt.items()}
            At = np.broadcast_to(At, tts.shape).tolist()
            return [({key: col[i] for key, col in cols.items()}, At[i]) for i in range(len(tts))]

        a, b = t_lo, (self.t[j] if t_hi is None else t_hi)
        while True:
            cells = np.linspace(a, b, _CROSSING_CELLS + 1)
            gs = np.array([g(*p) for p in points(cells)])
            if a == t_lo and gs[0] * gs[-1] >= 0:               # no sign change (or g = 0 at t_lo)
                return t_lo, points(np.array([t_lo]))[0][0]
            i = int(np.flatnonzero((gs[:-1] * gs[1:] < 0) | (gs[1:] == 0))[0])
            a, b = cells[i], cells[i + 1]
            if gs[i + 1] == 0:
                t_x = b
                break
            if b - a < 1e-8:
                t_x = a - gs[i] * (b - a) / (gs[i + 1] - gs[i])
                break
        return t_x, points(np.array([t_x]))[0][0]

    def throttle(self, t_cur, k, gear, clutch, x0, decided):
        P, n, rules = self.P, len(self.t), self.rules
        mode = rules.modes[rules.throttle_modes[clutch]]
        held = self.throttle_held(gear, clutch)
        x_start = dict(x0)
        while k < n:
            hi = min(n, k + _CHUNK)
            Y = self.ref_grid(k, hi, mode.r)
            # the selector follows the reference: a gear change ends the chunk (the state there
            # is needed, the rest not)
            off = 1 if decided else 0
            j_shift = self.scan_gear(k + off, hi, gear, Y[0][off:], braking=False)
            if j_shift + 1 < hi:
                hi = j_shift + 1
                Y = [a[: hi - k] for a in Y]
            eta0 = x_start[mode.eta[0]] if mode.eta else None
            steps, pa, pb, t_node = self.pieces(t_cur, self.t[hi - 1])
            nodes = t_node.ravel()
            times = np.concatenate([self.t[k:hi], nodes])
            order = np.argsort(times, kind="stable")
            Y_all = [np.concatenate([a, b]) for a, b in zip(Y, self.ref(nodes, mode.r))]
            x_all, A_all = self._throttle_path(mode, held, t_cur, eta0, times[order], [a[order] for a in Y_all])
            back = np.empty_like(order)
            back[order] = np.arange(len(order))
            grid_pos, node_pos = back[: hi - k], back[hi - k:]
            x = {key: np.broadcast_to(val, times.shape)[grid_pos] for key, val in x_all.items()}
            A = np.broadcast_to(A_all, times.shape)[grid_pos]
            A_node = np.broadcast_to(A_all, times.shape)[node_pos]

            def at(jj):
                return {key: float(np.broadcast_to(val, Y[0].shape)[jj]) for key, val in x.items()}

            def keep(t_end):
                """The step integrals of this chunk's throttle up to t_end (the part of a step
                that t_end cuts: on the path from that step's start, at its own nodes)."""
                tol = 1e-9 * self.dt
                whole = pb <= t_end + tol
                self.accumulate(steps[whole], pa[whole], pb[whole], A_node.reshape(-1, 3)[whole], 0.0)
                cut = np.flatnonzero((pa < t_end - tol) & (pb > t_end + tol))
                if len(cut):
                    i = int(cut[0])
                    x_a = x_start if abs(pa[i] - t_cur) <= tol else at(int(steps[i]) - k)
                    tn = pa[i] + (t_end - pa[i]) * _GAUSS_X
                    _, An = self._throttle_path(mode, held, pa[i], x_a[mode.eta[0]] if mode.eta else None,
                                                tn, None, from_start=True)
                    self.accumulate(steps[i:i + 1], pa[i:i + 1], [t_end],
                                    np.broadcast_to(An, tn.shape)[None, :], 0.0)

            above = self._above_wide_open(x, A)
            closed = rules.closed_area(clutch)
            floor = closed * (1.0 - _AT_CLOSED)
            bad = (A < floor) | above
            margin = rules.switch_margin(x, held, clutch)     # the clutch locks or slips
            switches = (np.broadcast_to(np.asarray(margin) >= 0.0, A.shape) if margin is not None
                        else np.zeros(len(A), bool))
            switch_idx = np.flatnonzero(switches)
            j_switch = k + switch_idx[0] if len(switch_idx) else hi
            bad_idx = np.flatnonzero(bad)
            j_bad = k + bad_idx[0] if len(bad_idx) else hi
            # the throttle can leave its range between grid points and be back at the next one:
            # a step mean must not hold it, so the nodes count too (a bad node in step
            # i -> i + 1 ends the phase inside that step, bracketed by that part's start and it)
            x_node = {key: np.broadcast_to(val, times.shape)[node_pos] for key, val in x_all.items()}
            above_node = self._above_wide_open(x_node, A_node)
            bad_node = (A_node < floor) | above_node
            t_bracket = None
            if np.any(bad_node):
                first = int(np.flatnonzero(bad_node)[0])
                if steps[first // 3] + 1 < j_bad:
                    j_bad, t_bracket = int(steps[first // 3]) + 1, float(nodes[first])
                    above = above.copy()
                    above[j_bad - k] = bool(above_node[first])
            j_gear = min(j_shift, j_bad, j_switch)
            j_end = min(j_bad, j_gear, j_switch)
            m = j_end - k
            self.fill(slice(k, j_end), THROTTLE, gear, clutch, {key: np.broadcast_to(val, Y[0].shape)[:m] for key, val in x.items()},
                      A[:m], 0.0, Y[1][:m])

            if j_end == j_gear and j_gear < min(j_bad, j_switch):     # a gear change: decide it on arrival
                keep(self.t[j_gear])
                return self.t[j_gear], j_gear, THROTTLE, gear, clutch, at(j_gear - k)
            too_low = j_bad < hi and not above[j_bad - k]

            def bound(xt, At):          # > 0 where the throttle has left its range
                if too_low:
                    return At - floor
                return 1.0 if xt["p_i"] >= P.ambient_pressure else At - P.throttle_area_max

            if j_switch <= j_bad and j_switch < hi:                     # the clutch locks up or slips
                def margin_at(xt, At):
                    return float(rules.switch_margin(xt, held, clutch))

                t_sw, xs = self._crossing(mode, held, t_cur, x_start, k, j_switch, at, margin_at)
                # in the same step as a bound: the throttle may leave its range before the clutch
                # switches (a launch reaching wide open just before the lock-up); then that ends it
                if j_switch < j_bad or self._crossing(mode, held, t_cur, x_start, k, j_bad, at, bound,
                                                      t_bracket)[0] >= t_sw:
                    keep(t_sw)
                    xs, clutch = self._switch_clutch(t_sw, xs, clutch)
                    self.start_blend(t_sw, self.xi(rules.modes[rules.throttle_modes[clutch]], xs,
                                                   self.held_at(self.throttle_held(gear, clutch), t_sw)))
                    return t_sw, j_switch, THROTTLE, gear, clutch, xs
            if j_bad < hi:
                new_phase = BRAKE if too_low else SATURATED
                if j_bad == k and (decided or t_cur >= self.t[k] - 1e-9 * self.dt):
                    t_sw, xs = t_cur, x_start
                else:
                    # below closed from the phase's start (right after a brake release): the phase
                    # ends there, and the crossing search would find the way back up instead
                    _, A_start = self._throttle_path(mode, held, t_cur, eta0, np.array([t_cur]), None, from_start=True)
                    if too_low and float(np.ravel(A_start)[0]) < floor:
                        t_sw, xs, j_bad = t_cur, x_start, k
                    else:
                        t_sw, xs = self._crossing(mode, held, t_cur, x_start, k, j_bad, at, bound, t_bracket)
                keep(t_sw)
                return t_sw, j_bad, new_phase, gear, clutch, xs
            keep(self.t[hi - 1])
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
        j_gear = self.scan_gear(start, hi, gear, y[off:], braking=True)
        t_stop = self.t[j_gear] if j_gear < n else self.t[-1]

        # the reference between grid points (the release located inside a step, the step
        # means, the LSODA fallback): cubic Hermite in (y, y') and (y', y''); its error, about
        # dt^4 max|y^(4)| / 384, is far below the solver tolerance, at 1/50 of the cost of
        # evaluating the driver. A blend's derivatives are too large for that (FP's rejoin
        # is short): while one is active the reference is evaluated exactly.
        lo_i, hi_i = max(k - 1, 0), min(n, j_gear + 1)
        ref_at = grid_ref = GridHermite(self.t[lo_i], self.dt, *self.ref_grid(lo_i, hi_i, 2))
        blend_end = -np.inf
        if self.blend is not None and self.blend.t0 + self.blend.duration > t_cur:
            blend_end = self.blend.t0 + self.blend.duration

            def ref_at(tt):
                if tt >= blend_end:
                    return grid_ref(tt)
                y0, y1_ = self.ref([tt], 1)
                return float(y0[0]), float(y1_[0])

        def ref_many(tts):      # ref_at at an array of times
            yy, yy1 = grid_ref.many(tts)
            inside = tts < blend_end
            if np.any(inside):
                yy[inside], yy1[inside] = self.ref(tts[inside], 1)
            return yy, yy1
        names = mode.eta

        def full(tt, z):
            yy, yy1 = ref_at(tt)
            Y, hh = [[yy, yy1]], self.held_at(held, tt)
            return mode.state(dict(zip(names, z)), Y, hh), Y, hh

        def going_on(xx, Y, hh):
            # > 0 while the phase goes on. The brake is released where the force it must give
            # falls below -_RELEASE: the margin makes a release right at the start of the phase
            # (the throttle demand only grazed the closed throttle) an event, which a crossing
            # at exactly 0 is not. The clutch locks or slips where its switch margin rises
            # through 0.
            F = _held_at_rest(mode.input(xx, Y, hh), Y[0][0])
            margin = rules.switch_margin(xx, hh, clutch, np.maximum(F, 0.0))
            g = F + _RELEASE
            return g if margin is None else np.minimum(g, -np.asarray(margin, dtype=float))

        def released(tt, z):
            return float(going_on(*full(tt, z)))
        released.nodes = going_on

        z0 = [x0[name] for name in names]
        grid_eval = self.t[k:j_gear]
        grid_eval = grid_eval[grid_eval >= t_cur]
        ended = False
        t_end, z_end = t_cur, z0
        z_grid = np.zeros((len(names), 0))
        if t_stop > t_cur:
            path = self._brake_path(mode, held, names, t_cur, t_stop, j_gear, z0, full, released)
            ended, t_end, z_end = path.ended, path.t_end, list(path.z_end)
            if ended:                       # the outputs up to the release (t_eval's rule)
                grid_eval = grid_eval[grid_eval <= t_end]
            z_grid = path.states_at(grid_eval)
            steps, pa, pb, t_node = self.pieces(t_cur, t_end)
            if len(steps):
                nodes = t_node.ravel()
                Ym, hm = [list(ref_many(nodes))], self.held_at(held, nodes)
                xm = mode.state(dict(zip(names, path.states_at(nodes))), Ym, hm)
                Fm = np.broadcast_to(_held_at_rest(mode.input(xm, Ym, hm), Ym[0][0]), nodes.shape)
                if neutral:
                    Fm = np.where(Ym[0][0] <= 0.0, np.maximum(Fm, P.brake_hold_force), Fm)
                self.accumulate(steps, pa, pb, held["A_eff"], np.maximum(Fm, 0.0).reshape(-1, 3))
        m = z_grid.shape[1]
        # the grid points from k on (a phase that starts exactly on grid point k - 1 finds it
        # filled by the phase before)
        k_first = max(self.first_grid_at_or_after(t_cur), k)
        if m:
            idx = slice(k_first, k_first + m)
            yy, yy1 = y[k_first - k: k_first - k + m], y1[k_first - k: k_first - k + m]
            Y, hg = [[yy, yy1]], self.held_at(held, self.t[idx])
            xx = mode.state(dict(zip(names, z_grid)), Y, hg)
            Fb = _held_at_rest(mode.input(xx, Y, hg), yy)
            if neutral:
                Fb = np.where(yy <= 0.0, np.maximum(Fb, P.brake_hold_force), Fb)
            self.fill(idx, BRAKE, gear, clutch, xx, held["A_eff"], np.maximum(Fb, 0.0), yy1)
        x_end, Y_end, h_end = full(t_end, z_end)
        x_end = {key: float(val) for key, val in x_end.items()}
        F_end = float(_held_at_rest(mode.input(x_end, Y_end, h_end), Y_end[0][0]))
        margin = rules.switch_margin(x_end, h_end, clutch, max(F_end, 0.0))
        if ended and margin is not None and -float(margin) <= F_end + _RELEASE:
            x_end, clutch = self._switch_clutch(t_end, x_end, clutch)
            # the brake phase goes on, unless the new clutch state brakes harder than the
            # reference asks (a clutch that slips: the engine braking at idle): then drive
            bm, b_held = rules.modes[rules.brake_modes[clutch]], self.held_at(self.brake_held(gear, clutch), t_end)
            if float(bm.input(x_end, Y_end, b_held)) >= 0.0:
                return t_end, k_first + m, BRAKE, gear, clutch, x_end
            ended = True
        if ended and neutral:           # the brake would have to push: the vehicle coasts
            return t_end, k_first + m, CLOSED, gear, clutch, x_end
        if ended:
            tm = rules.modes[rules.throttle_modes[clutch]]
            self.start_blend(t_end, self.xi(tm, x_end, self.held_at(self.throttle_held(gear, clutch), t_end)))
            return t_end, k_first + m, THROTTLE, gear, clutch, x_end
        if j_gear >= n:
            return self.t[-1], n, BRAKE, gear, clutch, x_end
        return t_stop, j_gear, BRAKE, gear, clutch, x_end

    def _brake_path(self, mode, held, names, t_cur, t_stop, j_gear, z0, full, released):
        """The zero dynamics of a brake phase from z0 at t_cur to t_stop or the release:
        on the grid (:class:`GridZeroDynamics`); with LSODA if that does not converge.
        Either way the result has ``ended``, ``t_end``, ``z_end`` and ``states_at(times)``."""
        atol = self._atol(names)
        j_last = min(j_gear, len(self.t) - 1)
        grid = self.t[self.first_grid_at_or_after(t_cur): j_last + 1]
        grid = grid[grid > t_cur + 1e-9 * self.dt]
        major = np.concatenate([[t_cur], grid])
        sub = max(1, int(np.ceil(self.dt / GridZeroDynamics.step - 1e-9)))    # steps per interval
        if sub > 1 and len(major) > 1:
            frac = np.arange(sub) / sub
            major = np.concatenate([(major[:-1, None] + np.diff(major)[:, None] * frac).ravel(), major[-1:]])
        try:
            return GridZeroDynamics(self, mode, held, names, atol).solve(t_cur, z0, major, released)
        except NoConvergence:
            self.stats["grid_solver_fallbacks"] += 1

        def rates(tt, z):
            return [float(r) for r in mode.eta_rate(*full(tt, z))]

        events = None
        if released is not None:
            released.terminal, released.direction = True, -1.0
            events = [released]
        sol = self.ode(rates, t_cur, t_stop, z0, None, events=events, atol=atol)
        ended = released is not None and len(sol.t_events[0]) > 0

        def states_at(times):
            if not len(times):
                return np.zeros((len(z0), 0))
            return np.asarray(sol.sol(times), dtype=float).reshape(len(z0), len(times))
        return SimpleNamespace(ended=ended, t_end=float(sol.t_events[0][0]) if ended else t_stop,
                               z_end=list(sol.y_events[0][0]) if ended else list(sol.sol(t_stop)),
                               states_at=states_at)

    # -- neutral where the brake cannot follow
    def coasts(self, k, clutch, x) -> bool:
        """In neutral at grid point k: whether the vehicle must coast, the brake off, because the
        reference asks for more than rolling gives: the cycle prescribes neutral where the
        driver wants drive (the smoothed cycle moves off up to ``a`` before the gear the cycle
        engages at its launch), or the brake would have to push (a blend that catches up, a
        neutral prescribed while accelerating)."""
        if self.prescribed is not None and self.wants[k]:
            return True
        bm = self.rules.modes[self.rules.brake_modes[clutch]]
        Y = [[float(a[0]) for a in self.ref([self.t[k]], 1)]]
        F = _held_at_rest(bm.input(x, Y, self.held_at(self.brake_held(0, clutch), self.t[k])), Y[0][0])
        return float(F) < -_RELEASE

    def coast(self, t_cur, k, clutch, x):
        """Neutral with the brake off and the engine idling where the brake cannot follow
        (:meth:`coasts`), up to the next grid point: the vehicle rolls, and a whole interval is
        reported as a saturation (recorded at closed throttle: neither input can follow). From
        the state reached the reference blends back onto the cycle, for the brake (decided at
        the grid point) or the gear the cycle engages."""
        n, area = len(self.t), self.rules.closed_area(clutch)
        if t_cur >= self.t[k] - 1e-9 * self.dt:      # at grid point k: record it
            self.fill(k, CLOSED, 0, clutch, x, area, 0.0, 0.0)
            self._note_saturation(self.t[k], abs(x["v"] - self.vd[k]))
            t_cur, k = self.t[k], k + 1
        if k >= n:
            return self.t[-1], n, x
        x, _, _ = self._forward(t_cur, self.t[k], x, clutch, area, 0.0, stop_at_switch=False)
        if x["v"] <= _AT_REST and self.vd[k] <= sp.STOP_SPEED:
            # rolled to rest where the cycle comes to rest: the brake holds it; a blend from rest
            # onto the last of the cycle's stop would take the reference below 0
            self.blend = None
            return self.t[k], k, x
        bm = self.rules.modes[self.rules.brake_modes[clutch]]
        self.start_blend(self.t[k], self.xi(bm, x, self.held_at(self.brake_held(0, clutch), self.t[k])))
        return self.t[k], k, x

    def _forward(self, t0, t1, x, clutch, area, ratio, stop_at_switch):
        """The model run forward from x at t0 to t1 with the brake off and the throttle held at
        ``area`` [m2] (drive ratio ``ratio``), on the compiled forward step; the inputs' step
        means accumulated. Returns (the state, the clutch state at the end, the time of its
        last switch or None); with ``stop_at_switch`` the run ends at the first switch."""
        forward = self.forward
        state = dict(x, **self.rules.held_states(clutch))
        z = np.array([float(state[name]) for name in forward.states] + [0.0, 0.0])
        inputs = {"A_eff": area, "brake_force": 0.0, "drive_ratio": ratio, "road_grade": self.mean_grade(t0, t1)}
        evaluations = forward.evaluations
        end, _, t_switch = forward.advance(z, self.rules.driveline_state(clutch),
                                           np.array([inputs[name] for name in forward.inputs]), t1 - t0,
                                           stop_at_switch=stop_at_switch)
        switched_at = None if t_switch is None else t0 + t_switch     # the last switch
        t_end = switched_at if stop_at_switch and switched_at is not None else t1
        self.stats["ode_rhs_evaluations"] += forward.evaluations - evaluations
        self.stats["ode_solves"] += 1
        self.stats["ode_steps"] += max(1, int(np.ceil((t_end - t0) / CLAMPED_SUBSTEP - 1e-9)))    # at least
        steps, pa, pb, _ = self.pieces(t0, t_end)
        self.accumulate(steps, pa, pb, area, 0.0)
        x = dict(x)
        x.update({name: float(z[i]) for i, name in enumerate(forward.states)})
        return x, (clutch if switched_at is None else self.rules.clutch_of(end)), switched_at

    # -- saturated phase
    def saturated(self, t_cur, k, gear, clutch, x, low=False):
        """One grid interval with the throttle clamped, at wide open (SATURATED) or closed with
        the brake off (``low``: CLOSED). The inputs are known there, so the model runs forward:
        on its compiled forward step (:mod:`invdyn.forward_kernel`, the one the forward FMU and
        the replay run), up to the grid point or the driveline's own switch (a clutch locking
        or starting to slip), where the phase is decided again."""
        P, n, rules = self.P, len(self.t), self.rules
        mode = rules.modes[rules.throttle_modes[clutch]]
        held = self.held_at(self.throttle_held(gear, clutch), self.t[min(k, n - 1)])
        area = rules.closed_area(clutch) if low else P.throttle_area_max
        phase = CLOSED if low else SATURATED
        if t_cur >= self.t[k] - 1e-9 * self.dt:         # at a grid point: try to rejoin, else record it
            xi = self.xi(mode, x, held)
            verdict = self._rejoin(k, mode, held, x, xi, area if low else None)
            if verdict == "rejoins":
                return self.t[k], k, THROTTLE, gear, clutch, x
            if low and verdict == "above":              # fell behind: catch up at wide open
                return self.t[k], k, SATURATED, gear, clutch, x
            if low:                                     # the brake, if it now has to hold back
                bm = rules.modes[rules.brake_modes[clutch]]
                b_held = self.held_at(self.brake_held(gear, clutch), self.t[k])
                old = self.blend
                self.start_blend(self.t[k], self.xi(bm, x, b_held))
                if float(bm.input(x, [[float(a[0]) for a in self.ref([self.t[k]], 1)]], b_held)) > 0.0:
                    return self.t[k], k, BRAKE, gear, clutch, x
                self._drop_blend(old)
            self.fill(k, phase, gear, clutch, x, area, 0.0, xi[1])
            self._note_saturation(self.t[k], abs(x["v"] - self.vd[k]))
            t_cur, k = self.t[k], k + 1
        if k >= n:
            return self.t[-1], n, phase, gear, clutch, x
        x, clutch, t_switch = self._forward(t_cur, self.t[k], x, clutch, area, self.ratio(gear), stop_at_switch=True)
        if t_switch is not None:        # the driveline's own switch: record it, decide again there
            self._note_switch(t_switch, clutch)
            return t_switch, k, phase, gear, clutch, x
        return self.t[k], k, phase, gear, clutch, x

    def _rejoin(self, k, mode, held, x, xi, closed):
        """Whether the throttle can take over at grid point k: ``"rejoins"`` if with the blend
        from the achieved state its path over the rejoin time stays below wide open (and, from a
        closed-throttle interval, at or above closed, or over its first interval where the
        vehicle is behind the cycle; the blend is kept then), else ``"above"`` or ``"below"``:
        where it leaves its range first. The path is checked as the throttle phase checks its
        own (:meth:`_out_of_range`).

        The blend matches xi; if that is refused it also matches the output derivative y^(r)
        that the clamped throttle gives, so the throttle takes over from the clamp continuously
        (from closed this is the only way: matching xi alone asks for the cycle's own y^(r) at
        once, out of reach; from wide open it is the way when that is just beyond wide open)."""
        old = self.blend
        low = closed is not None
        area = closed if low else self.P.throttle_area_max
        tries = ([list(xi) + [self._output_rate_at(mode, held, x, xi, area)]] if low else
                 [list(xi), list(xi) + [self._output_rate_at(mode, held, x, xi, area)]])
        verdict = "above"
        for match in tries:
            self.start_blend(self.t[k], match)
            times, above, below = self._out_of_range(mode, held, self.t[k], x, self.rejoin_time, closed)
            # from closed with the vehicle behind the cycle, a path that falls below closed only
            # after its first interval (the end of a blend that catches up) hands over too: the
            # throttle phase meets that itself
            first_interval = k + 1 < len(self.t) and len(below) and times[below[0]] <= self.t[k + 1] + 1e-9 * self.dt
            if not len(above) and (not len(below) or (not first_interval and x["v"] < self.vd[k])) \
                    and not (low and self._blend_departs(times)):
                return "rejoins"
            self._drop_blend(old)
            verdict = "above" if len(above) and (not len(below) or above[0] < below[0]) else "below"
        return verdict

    def _blend_departs(self, times) -> bool:
        """Whether the current blend takes the reference farther from v_d at ``times`` than
        :data:`MAX_REJOIN_DEPARTURE`, or than the mismatch it starts from where that is larger
        (after a saturation: the checker counts the rejoin to it)."""
        if self.blend is None:
            return False
        farthest = float(np.max(np.abs(self.blend.terms(times, 0)[0])))
        return farthest > max(MAX_REJOIN_DEPARTURE, abs(self.blend.coeffs[0]) * (1.0 + 1e-9))

    def _out_of_range(self, mode, held, t0, x, duration, closed):
        """The throttle path from x at t0 along the reference over ``duration`` [s], at the grid
        points and at the Gauss nodes of every step (as the throttle phase checks its path: a
        path it would end inside the first step is not in range): (the times, the indices where it
        is above wide open, those where it is below ``closed``, none for None)."""
        k = self.first_grid_at_or_after(t0)
        hi = min(len(self.t), self.first_grid_at_or_after(t0 + duration) + 1)
        _, _, _, nodes = self.pieces(t0, self.t[hi - 1])
        grid = self.t[k:hi]
        times = np.sort(np.concatenate([grid[grid > t0 + 1e-9 * self.dt], [t0], nodes.ravel()]))
        xw, Aw = self._throttle_path(mode, held, t0, x[mode.eta[0]] if mode.eta else None,
                                     times, self.ref(times, mode.r))
        Aw = np.broadcast_to(Aw, times.shape)
        above = np.flatnonzero(self._above_wide_open(xw, Aw))
        below = np.flatnonzero(Aw < closed * (1.0 - _AT_CLOSED)) if closed is not None else np.zeros(0, dtype=int)
        return times, above, below

    @staticmethod
    def _output_rate_at(mode, held, x, xi, area):
        """y^(r) of the state x under the throttle ``area`` (the inverse is affine in it)."""
        a0 = float(mode.input(x, [list(xi) + [0.0]], held))
        a1 = float(mode.input(x, [list(xi) + [1.0]], held))
        return (area - a0) / (a1 - a0)

    def _drop_blend(self, old):
        """Undo a blend started for a rejoin that was refused."""
        if self.blend is not old:
            self.stats["blends"] -= 1
            self.stats["rejoins"].pop()
        self.blend = old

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
        before = clutch
        x, clutch = rules.change_gear(x, clutch, self.ratio(old), self.ratio(new))
        if before == "locked" and clutch == "slipping":     # a shift that leaves the engine below slip speed
            self._note_switch(tk, clutch)
        if new == 0:
            return BRAKE, clutch, x
        if phase == SATURATED:
            return SATURATED, clutch, x
        if phase == BRAKE and old != 0:     # engaging from neutral means the driver wants drive
            bm = rules.modes[rules.brake_modes[clutch]]
            held = self.held_at(self.brake_held(new, clutch), tk)
            Y = [[float(a[0]) for a in self.ref([tk], 1)]]
            if float(bm.input(x, Y, held)) >= 0.0:
                return BRAKE, clutch, x
        tm = rules.modes[rules.throttle_modes[clutch]]
        self.start_blend(tk, self.xi(tm, x, self.held_at(self.throttle_held(new, clutch), tk)))
        return THROTTLE, clutch, x

    def run(self):
        P, n, rules = self.P, len(self.t), self.rules
        t_cur, k, phase, gear, clutch, x = self.t[0], 0, BRAKE, 0, "open", rules.initial_state()
        guard, released_at = 0, None
        while k < n:
            at_grid = abs(t_cur - self.t[k]) <= 1e-9 * self.dt
            decided = False
            if at_grid:
                new = (int(self.prescribed[k]) if self.prescribed is not None else
                       sp.select_gear(gear, x["v"], phase == BRAKE, bool(self.wants[k]), P, self.stops_at(k),
                                      self.blocked(k)))
                if new != gear:
                    if gear == 0:
                        self.engaged_at = self.t[k]
                    self.left_gear, self.shifted_at = gear, self.t[k]
                    phase, clutch, x = self.switch_gear(k, gear, new, phase, clutch, x)
                    gear = new
                decided = True
            if at_grid and gear == 0 and phase in (BRAKE, CLOSED):
                phase = CLOSED if self.coasts(k, clutch, x) else BRAKE
            if gear == 0 and phase == CLOSED:
                t_cur, k, x = self.coast(t_cur, k, clutch, x)
                continue
            prev = (t_cur, k, phase)
            if phase == THROTTLE:
                t_cur, k, phase, gear, clutch, x = self.throttle(t_cur, k, gear, clutch, x, decided)
                if phase == BRAKE and prev[0] == released_at and t_cur - prev[0] < self.dt:
                    phase = CLOSED      # the throttle cannot take over from the brake: see CLOSED
                    self.stats["closed_throttle_entries"] += 1
            elif phase == BRAKE:
                t_cur, k, phase, gear, clutch, x = self.brake(t_cur, k, gear, clutch, x, decided)
                released_at = t_cur if phase == THROTTLE else None      # ended by its release
            else:
                t_cur, k, phase, gear, clutch, x = self.saturated(t_cur, k, gear, clutch, x, low=phase == CLOSED)
            guard = guard + 1 if (t_cur, k, phase) == prev else 0
            if guard > 3:
                raise RuntimeError(f"inverse simulation made no progress at t = {t_cur:.3f} s in phase {phase}")


def simulate_inverse(cycle: Cycle, params=None, *, a: float = 5.0, dt: float = 0.1,
                     rejoin_time: float | None = None, substeps: int = 8) -> SimulationResult:
    """Inverse dynamic simulation of a power train over ``cycle``, on the compiled hybrid
    inverse (:func:`invdyn.engine.simulate_inverse_engine`, whose arguments these are)."""
    from .engine import simulate_inverse_engine
    if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
        raise ValueError(f"dt must be in (0, 1] s, got {dt}")
    return simulate_inverse_engine(cycle, params or sp.SPParams(), a=a, dt=dt, rejoin_time=rejoin_time,
                                   substeps=substeps)


def simulate_inverse_walker(cycle: Cycle, params=None, *, a: float = 5.0, dt: float = 0.1,
                            rejoin_time: float | None = None, rtol: float = 1e-8) -> SimulationResult:
    """Inverse dynamic simulation of a power train over ``cycle``.

    Parameters
    ----------
    cycle : the drive cycle (raw, piecewise linear); where it prescribes the gears (its
        ``gear`` column) they replace the selector (checked: sp.check_prescribed_gears).
    params : power-train parameters; their type picks the model (``SPParams``: stiff,
        ``FPParams``: flexible driveshaft). Default: the stiff sedan.
    a : tracking time constant of the implicit driver. [s]
    dt : output grid step; gear decisions are taken on this grid. [s]
    rejoin_time : duration of the blend back onto the smoothed cycle after a disturbance
        (default: the model's, SP 2 s, FP 0.5 s). [s]
    rtol : relative tolerance of the grid solver's iteration in brake phases (its steps are
        fixed: see ``GridZeroDynamics.step``) and of the LSODA solve where that does not
        converge; the clamped phases run on fixed sub-steps (:data:`CLAMPED_SUBSTEP`).
    """
    P = params or sp.SPParams()
    if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
        raise ValueError(f"dt must be in (0, 1] s, got {dt}")
    started = _time.perf_counter()
    rules = rules_for(P)
    rejoin_time = rules.rejoin_time if rejoin_time is None else rejoin_time
    if not (np.isfinite(rejoin_time) and rejoin_time > 0.0):
        raise ValueError(f"rejoin_time must be positive, got {rejoin_time}")
    cyc = with_rest_at_ends(cycle, a)
    sp.check_prescribed_gears(cyc, P)
    driver = ImplicitDriver(cyc.time, cyc.speed, a)
    grade = smoothed_grade(cyc, a)
    n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    walker = _Walker(driver, t, rules, rejoin_time, rtol, prescribed=cyc.gear_at(t), grade=grade)
    walker.run()
    o = walker.out
    held = {name: walker.step_means(name) for name in ("A_eff", "brake_force")}
    fuel = sp.fuel_rate(o["omega_e"], o["p_i"], P)
    fuel_mass = np.concatenate([[0.0], np.cumsum(0.5 * (fuel[1:] + fuel[:-1]) * dt)])
    distance = np.concatenate([[0.0], np.cumsum(0.5 * (o["v"][1:] + o["v"][:-1]) * dt)])
    notes = rest_notes(cyc, a)
    tracking = check_tracking(cyc, t, o["v"])
    notes.append("tracking: " + tracking.summary())
    if walker.saturations:
        worst = max(s.max_deviation for s in walker.saturations)
        closed = int(np.sum(walker.phase_of == CLOSED))
        notes.append(f"throttle saturated at wide open in {len(walker.saturations)} interval(s), "
                     f"largest speed deviation {worst * 3.6:.2f} km/h"
                     + (f" ({closed * dt:.1f} s of it at closed throttle with the brake off: neither could follow)"
                        if closed else ""))
    stats = dict(walker.stats, wall_time=_time.perf_counter() - started, grid_points=n, model=rules.model.name,
                 rejoin_time=rejoin_time,
                 step_mean_coverage=float(np.max(np.abs(walker.covered[:-1] / dt - 1.0))) if n > 1 else 0.0,
                 switch_steps=np.flatnonzero(walker.parts[:-1] > 1),
                 modes={m: int(np.sum(walker.phase_of == m)) for m in (THROTTLE, BRAKE, SATURATED, CLOSED)},
                 closed_area=o["closed_area"],
                 tracking=tracking)
    return SimulationResult(t=t, v_ref=walker.vd, v=o["v"], A_eff=o["A_eff"], brake_force=o["brake_force"],
                            gear=o["gear"], omega_e=o["omega_e"], p_i=o["p_i"], F_wheel=o["F_wheel"],
                            fuel_rate=fuel, fuel_mass=fuel_mass, distance=distance, theta_d=o.get("theta_d"),
                            A_eff_hold=held["A_eff"], brake_force_hold=held["brake_force"],
                            road_grade=walker.grade_grid, road_grade_hold=grade.step_means(t) if grade is not None else np.zeros(n),
                            saturations=walker.saturations, notes=notes, stats=stats)
