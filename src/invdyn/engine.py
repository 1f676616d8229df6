"""The compiled hybrid inverse: one algorithm for every power train with hybrid rules.

``python -m invdyn.codegen`` instantiates this module's :data:`ENGINE` per model in
``generated/<model>_engine.py`` (as :mod:`invdyn.forward_kernel`'s kernel is instantiated in
``<model>_compiled.py``): plain Python functions whose free names the generated module binds:

* ``inv``: the model's compiled inverse module (its modes by index: ``solve``, ``inputs``,
  ``eta_rate``, ``zd_jacobian``, ``xi``; ``MODE_R``, ``MODE_ETA``, ``MODE_SOLVED`` and their
  ``MODE_N_*``, the held layout ``H_*``, the parameter indices ``P_*``);
* ``fwd``: its compiled forward module (``advance``, ``fuel_rate``, ``switch_margin``,
  ``on_switch``, ``wheel_force``, ``change_gear_rule``, ``U_*``);
* ``shift_rule``: the gear selector (:func:`invdyn.sp.shift_rule`);
* the hybrid rules as tables over the clutch states ``CLUTCH_STATES`` (open, slipping,
  locked): ``THROTTLE_MODE`` and ``BRAKE_MODE`` (the mode that solves for the throttle or for the
  brake, -1 for none), ``SWITCH_STATE`` (the driveline state whose switch margin applies, -1:
  none), ``DRIVELINE_OF`` / ``CLUTCH_OF``, ``HELD_AT_IDLE`` (the states the idle controller
  holds at idle), and ``N_STATES``, ``R`` (the highest relative degree), ``GRADE_AT`` (the held
  indices of the road grade and its time derivatives), ``X_V``, ``X_P_I``, and the constants below;
* ``numba`` (``prange``).

The entry points: :func:`run_case`, one parameter set (its traces), and :func:`run_cases`, a
batch of them in parallel (their figures). Everything but these two allocates nothing and is
compiled without numba's reference counting (``codegen.NO_RUNTIME``).

The phases, their modes and the rules between them are :mod:`invdyn.inverse`'s (its module
docstring); here is how each is stepped along the output grid, one step at a time, each step
in parts split where a phase ends:

* **THROTTLE**: the throttle mode's zero dynamics (none, or one affine state: FP's engine
  speed) are stepped exactly for a forcing quadratic in time (an exponential integrator), the
  states follow from psi^-1. The phase ends where the throttle leaves its range or the clutch's
  switch margin rises through 0, checked at each part's midpoint and end and located by
  bisection on the path.
* **BRAKE**: the brake mode's zero dynamics (one or more states) by exponential Rosenbrock
  sub-steps with the rates' time derivative (second order for any stiffness: the driveshaft's
  modes); ``substeps`` per grid step. It ends where the brake is released or the clutch
  switches, bisected inside the sub-step where that happens.
* **SATURATED / CLOSED**: the model's compiled forward step (``fwd.advance``, the forward
  FMU's) with the throttle clamped; at every grid point the throttle's return is tried along a
  blend over the rejoin time, at the grid points and the step midpoints.

The reference between grid points is the smoothed cycle's Hermite interpolant from its values
and derivatives on the grid (quintic: error about dt^6 |v_d^(j+6)| / 46080, round-off at
dt = 0.1 s) plus the blend, evaluated exactly (its smooth step from a table). The step means
of the inputs are Simpson sums over each part of a step.
"""
from __future__ import annotations

import math

import numpy as np

THROTTLE, BRAKE, SATURATED, CLOSED = 0, 1, 2, 3
#: [N] a brake force below -RELEASE releases the brake (a margin: a release right at a brake
#: phase's start, where the throttle demand only grazed closed, is then an event)
RELEASE = 1e-3
#: relative output mismatch below which no blend starts
TINY = 1e-9
#: relative: a throttle this close to closed is at closed (a rejoin from closed matches the
#: closed throttle's output rate, so its path starts at closed to round-off: every test of
#: "below closed" must take the same side of that)
AT_CLOSED = 1e-9
#: [m/s] a speed that is rest (the smoothed cycle rises from 0 as exp(-1/s))
AT_REST = 1e-6
#: [s] the clamped phases' longest forward sub-step: FP's fastest modes (driveshaft twist and
#: shuffle, |lambda| up to about 100 1/s) then have |lambda h| <= 0.1 and RK4's error per step
#: stays below 1e-7; a clamped phase's end state decides whether the throttle rejoins or a
#: clutch slips
CLAMPED_SUBSTEP = 1e-3
#: bisections that locate a phase's end inside a step (to 2^-36 of it: 1.5e-12 s at dt = 0.1 s)
BISECTIONS = 36
#: times a grid point's decisions may be taken again before the case is given up
MAX_VISITS = 12
#: switch times recorded per case (lock-ups, slips, rejoins)
MAX_EVENTS = 4096
#: rows of a case's trace
TRACE_ROWS = ("phase", "gear", "clutch", "A_eff", "brake_force", "accel", "fuel_rate", "parts")
N_TRACE = len(TRACE_ROWS)
#: a case's counters (run_case)
COUNTS = ("blends", "exponential_steps", "forward_substeps", "closed_throttle_entries", "events",
          "forward_rhs_evaluations")
N_COUNTS = len(COUNTS)
#: flags of a case
OK, FAILED = 0, 1
#: 1 / j! for j = 0 .. 10
INV_FACTORIAL = tuple(1.0 / math.factorial(j) for j in range(11))


# ----------------------------------------------------------------------------- numerics
def _phi123(z):
    """phi_1, phi_2, phi_3 of the exponential integrator: (e^z - 1) / z and the next two;
    their series sum_j z^j / (j + k)! to z^7 for |z| < 0.05 (truncation below 1e-15)."""
    if abs(z) < 0.05:
        p1 = INV_FACTORIAL[8]
        p2 = INV_FACTORIAL[9]
        p3 = INV_FACTORIAL[10]
        for j in range(6, -1, -1):
            p1 = p1 * z + INV_FACTORIAL[j + 1]
            p2 = p2 * z + INV_FACTORIAL[j + 2]
            p3 = p3 * z + INV_FACTORIAL[j + 3]
        return p1, p2, p3
    em1 = math.expm1(z)
    return em1 / z, (em1 - z) / (z * z), (em1 - z - 0.5 * z * z) / (z * z * z)


def _phi12_times(A, w, u, n, out, M, T, E):
    """out = phi_1(A) w + phi_2(A) u for the n x n matrix A: the last column of the exponential
    of [[A, u, w], [0, 0, 1], [0, 0, 0]] by scaling and squaring with Taylor to degree 10
    (relative error about 1e-11), after Osborne's balancing of A (three sweeps of a diagonal
    similarity: the zero dynamics mix units, Pa beside rad/s, and balancing cuts the squarings
    from about six to two). M, T, E: (n + 2, n + 2) scratch, T's first row also holds the
    balancing's scales."""
    m = n + 2
    for i in range(m):
        for j in range(m):
            M[i, j] = 0.0
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j]
        T[0, i] = 1.0
    for _sweep in range(3):
        for i in range(n):
            col = 0.0
            row = 0.0
            for j in range(n):
                if j != i:
                    col += abs(M[j, i])
                    row += abs(M[i, j])
            if col > 0.0 and row > 0.0:
                f = math.sqrt(row / col)
                T[0, i] *= f
                for j in range(n):
                    M[j, i] *= f
                    M[i, j] /= f
    norm = 1.0
    for i in range(n):
        M[i, n] = u[i] / T[0, i]
        M[i, n + 1] = w[i] / T[0, i]
        row = 0.0
        for j in range(m):
            row += abs(M[i, j])
        norm = max(norm, row)
    M[n, n + 1] = 1.0
    s = 0
    while norm > 0.5:
        norm *= 0.5
        s += 1
    scale = 0.5 ** s
    for i in range(n):
        out[i] = T[0, i]                # the scales, before T is overwritten
    for i in range(m):
        for j in range(m):
            M[i, j] *= scale
    # E = I + M (I + M/2 (I + M/3 (...))), Horner
    for i in range(m):
        for j in range(m):
            E[i, j] = (1.0 if i == j else 0.0) + M[i, j] / 10.0
    for q in range(9, 0, -1):
        for i in range(m):
            for j in range(m):
                acc = 0.0
                for l in range(m):
                    acc += M[i, l] * E[l, j]
                T[i, j] = acc / q
        for i in range(m):
            for j in range(m):
                E[i, j] = (1.0 if i == j else 0.0) + T[i, j]
    for _ in range(s):
        for i in range(m):
            for j in range(m):
                acc = 0.0
                for l in range(m):
                    acc += E[i, l] * E[l, j]
                T[i, j] = acc
        for i in range(m):
            for j in range(m):
                E[i, j] = T[i, j]
    for i in range(n):
        out[i] = E[i, n + 1] * out[i]


def _hermite5(s, h, f0, d0, c0, f1, d1, c1):
    """Quintic Hermite at fraction s of an interval of length h from the values, first and
    second derivatives at both ends."""
    s2 = s * s
    s3 = s2 * s
    s4 = s3 * s
    s5 = s4 * s
    return ((1.0 - 10.0 * s3 + 15.0 * s4 - 6.0 * s5) * f0 + (s - 6.0 * s3 + 8.0 * s4 - 3.0 * s5) * h * d0
            + (0.5 * s2 - 1.5 * s3 + 1.5 * s4 - 0.5 * s5) * h * h * c0 + (0.5 * s3 - s4 + 0.5 * s5) * h * h * c1
            + (-4.0 * s3 + 7.0 * s4 - 3.0 * s5) * h * d1 + (10.0 * s3 - 15.0 * s4 + 6.0 * s5) * f1)


def _hermite3(s, h, f0, d0, f1, d1):
    """Cubic Hermite at fraction s of an interval of length h from the values and first
    derivatives at both ends."""
    s2 = s * s
    s3 = s2 * s
    return (2.0 * s3 - 3.0 * s2 + 1.0) * f0 + (s3 - 2.0 * s2 + s) * h * d0 + (-2.0 * s3 + 3.0 * s2) * f1 \
        + (s3 - s2) * h * d1


def _signal(t, dt, A, order, out):
    """out[j] = the j-th derivative at time t (j <= order) of a signal given on the grid with
    its derivatives (A[j, k] at t_k = k dt); exact at grid points, between them quintic
    Hermite where A has the next two derivatives, cubic where it has one."""
    n = A.shape[1]
    rows = A.shape[0]
    u = t / dt
    k = int(math.floor(u + 0.5))
    if abs(u - k) <= 1e-9 or n == 1:
        k = min(max(k, 0), n - 1)
        for j in range(order + 1):
            out[j] = A[j, k]
        return
    k = min(max(int(math.floor(u)), 0), n - 2)
    s = u - k
    for j in range(order + 1):
        if j + 2 < rows:
            out[j] = _hermite5(s, dt, A[j, k], A[j + 1, k], A[j + 2, k], A[j, k + 1], A[j + 1, k + 1], A[j + 2, k + 1])
        else:
            out[j] = _hermite3(s, dt, A[j, k], A[j + 1, k], A[j, k + 1], A[j + 1, k + 1])


def _smooth(x, order, ST):
    """The order-th derivative of the driver's smooth step S from 1 at x = 0 to 0 at x = 1
    (invdyn.driver.smooth_step_down), from its table ST[order, j] at x = j / (columns - 1)."""
    if x <= 0.0:
        return 1.0 if order == 0 else 0.0
    if x >= 1.0:
        return 0.0
    m = ST.shape[1] - 1
    u = x * m
    j = min(int(u), m - 1)
    return _hermite3(u - j, 1.0 / m, ST[order, j], ST[order + 1, j], ST[order, j + 1], ST[order + 1, j + 1])


def _add_blend(t, B, ST, order, y):
    """Add the blend B (on, t0, T, number of coefficients, coefficients) and its derivatives up
    to ``order`` at time t to y: e(t) = p(s) S(s / T), s = t - t0, p(s) = sum_j c_j s^j / j!."""
    if B[0] == 0.0:
        return
    T = B[2]
    s = t - B[1]
    x = s / T
    if x < 0.0 or x > 1.0:
        return
    nc = int(B[3])
    for o in range(order + 1):
        e = 0.0
        binom = 1.0
        for kk in range(o + 1):
            m = o - kk
            p = 0.0
            fact = 1.0
            power = 1.0
            for j in range(m, nc):
                if j > m:
                    fact *= j - m
                    power *= s
                p += B[4 + j] * power / fact
            e += binom * p * _smooth(x, kk, ST) / T**kk
            binom = binom * (o - kk) / (kk + 1)
        y[o] += e


# ----------------------------------------------------------------------------- a case's context
# A case's context c is the tuple (dt, P, Pf, VD, G, ST, K, T): the grid step [s], the inverse
# and forward parameter rows, the smoothed cycle and the road grade on the grid with their
# derivatives, the smooth step's table, the workspace K and the rejoin time T [s]. K's rows:
# the reference (Y = K[0:1], output 0's derivatives), the held values h, the generated
# functions' output O, scratch W, and the blend B (on, t0, T, number of coefficients,
# coefficients). One workspace, not five arrays, and the hot leaves below take the arrays they
# need one by one: fewer arguments per call. (This was shaped when every array passed also cost
# numba's reference counting; codegen.NO_RUNTIME now compiles the engine without it.)

def _ref(t, order, dt, VD, ST, K):
    """The reference y = v_d + blend and its derivatives up to ``order`` at t, into K[0]."""
    y = K[0]
    _signal(t, dt, VD, order, y)
    if K[4, 0] != 0.0:                  # a blend is on (tested here: a call costs its array views)
        _add_blend(t, K[4], ST, order, y)


def _hold(area, brake, ratio, t, dt, G, K):
    """The held values at t into K[1]: throttle area [m2], brake force [N], drive ratio, the
    road grade [rad] and its time derivatives."""
    h = K[1]
    W = K[3]
    h[inv.H_A_eff] = area
    h[inv.H_brake_force] = brake
    h[inv.H_drive_ratio] = ratio
    ng = GRADE_AT.shape[0]
    if G.shape[1] == 1:                 # a constant grade (a level road): one column
        for j in range(ng):
            h[GRADE_AT[j]] = G[j, 0]
        return
    _signal(t, dt, G, ng - 1, W)
    for j in range(ng):
        h[GRADE_AT[j]] = W[j]


def _grade(t, dt, G, K):
    """The road grade at t. [rad]"""
    if G.shape[1] == 1:
        return G[0, 0]
    W = K[3]
    _signal(t, dt, G, 0, W)
    return W[0]


def _reference(c, t, order):
    _ref(t, order, c[0], c[3], c[5], c[6])


def _solve_on(m, t, x, ratio, area, dt, P, VD, G, ST, K):
    """Mode m at t on the reference, its eta taken from x: psi^-1 into x, the free input
    returned. A throttle mode holds the brake released, a brake mode the throttle at ``area``."""
    _ref(t, inv.MODE_R[m], dt, VD, ST, K)
    _hold(area, 0.0, ratio, t, dt, G, K)
    O = K[2]
    inv.solve(m, x, K[0:1], K[1], P, O)
    ns = inv.MODE_N_SOLVED[m]
    for i in range(ns):
        x[inv.MODE_SOLVED[m, i]] = O[i]
    return O[ns]


def _solve(c, m, t, x, ratio, area):
    return _solve_on(m, t, x, ratio, area, c[0], c[1], c[3], c[4], c[5], c[6])


def _brake_force(c, m, t, x, ratio, area):
    """The brake force that brake mode m requires of the state x at t on the reference, the
    vehicle held at rest both ways: the dry-friction brake holds it against a force either way. [N]"""
    dt, P, G, K = c[0], c[1], c[4], c[6]
    _ref(t, 1, dt, c[3], c[5], K)
    _hold(area, 0.0, ratio, t, dt, G, K)
    O = K[2]
    inv.inputs(m, x, K[0:1], K[1], P, O)
    return abs(O[0]) if K[0, 0] <= 0.0 else O[0]


def _xi(c, m, x, ratio, area, t, out):
    """The output derivatives that the state x implies in mode m, into out[:r] (r: the mode's
    relative degree); a vehicle at rest that its equations would roll back stays at rest."""
    P, K = c[1], c[6]
    _hold(area, 0.0, ratio, t, c[0], c[4], K)
    for j in range(K.shape[1]):
        K[0, j] = 0.0
    O = K[2]
    inv.xi(m, x, K[0:1], K[1], P, O)
    r = inv.MODE_R[m]
    for j in range(r):
        out[j] = O[j]
    if x[X_V] <= AT_REST and r > 1 and out[1] < 0.0:
        for j in range(1, r):
            out[j] = 0.0


def _margin_on(clutch, x, ratio, brake, t, dt, Pf, G, K, U):
    """The switch margin of the clutch state (a lock-up or a slip where it rises through 0);
    -1 where it never switches by itself."""
    d = SWITCH_STATE[clutch]
    if d < 0:
        return -1.0
    U[fwd.U_A_eff] = 0.0
    U[fwd.U_brake_force] = brake
    U[fwd.U_drive_ratio] = ratio
    U[fwd.U_road_grade] = _grade(t, dt, G, K)
    return fwd.switch_margin(d, x, U, Pf)


def _margin(c, clutch, x, ratio, brake, t, U):
    return _margin_on(clutch, x, ratio, brake, t, c[0], c[2], c[4], c[6], U)


def _blend_to(c, ev, t0, match, nc):
    """Make the reference pass through the output derivatives match[:nc] at t0, then return
    onto v_d over the rejoin time (no blend where they are v_d's to TINY)."""
    dt, VD, K, T = c[0], c[3], c[6], c[7]
    y = K[0]
    B = K[4]
    _signal(t0, dt, VD, nc - 1, y)
    tiny = True
    for j in range(nc):
        e = match[j] - y[j]
        B[4 + j] = e
        if abs(e) >= TINY * (1.0 + abs(y[j])):
            tiny = False
    if tiny:
        B[0] = 0.0
        return
    B[0], B[1], B[2], B[3] = 1.0, t0, T, nc
    ev[1][0] += 1
    _note(ev, 3, t0)


def _start_blend(c, ev, t0, m, x, ratio, area, match):
    """Blend from the output derivatives that x implies in mode m at t0 (match: scratch)."""
    _xi(c, m, x, ratio, area, t0, match)
    _blend_to(c, ev, t0, match, inv.MODE_R[m])


def _note(ev, kind, t):
    """Record an event: 1 a lock-up, 2 a slip, 3 a blend's start (a rejoin)."""
    events, counts = ev
    if counts[4] < events.shape[0]:
        events[counts[4], 0] = kind
        events[counts[4], 1] = t
        counts[4] += 1


def _save_blend(c, ev, Bold):
    B = c[6][4]
    for i in range(B.shape[0]):
        Bold[i] = B[i]
    Bold[B.shape[0]] = ev[1][0]
    Bold[B.shape[0] + 1] = ev[1][4]


def _restore_blend(c, ev, Bold):
    """Undo a blend started for a rejoin that was refused (and its records)."""
    B = c[6][4]
    for i in range(B.shape[0]):
        B[i] = Bold[i]
    ev[1][0] = int(Bold[B.shape[0]])
    ev[1][4] = int(Bold[B.shape[0] + 1])


def _hold_idle(x, clutch, omega_idle):
    """The states the idle controller holds in this clutch state, at idle."""
    for i in range(N_STATES):
        if HELD_AT_IDLE[clutch, i]:
            x[i] = omega_idle


def _switch_clutch(c, ev, clutch, x, t, xt):
    """The driveline's own switch at t (a lock-up, or the clutch starting to slip): the state
    reset by its ``on_switch``; returns the new clutch state."""
    d = SWITCH_STATE[clutch]
    fwd.on_switch(d, x, c[2], xt)
    for i in range(N_STATES):
        x[i] = xt[i]
    new = CLUTCH_OF[fwd.SWITCHES_TO[d]]
    _note(ev, 1 if new == LOCKED else 2, t)
    return new


def _closed_area(clutch, a_min, A_idle):
    """The closed throttle: its minimum with the clutch locked, the idle area where the idle
    controller holds the engine (slipping, open)."""
    return a_min if clutch == LOCKED else A_idle


def _above_wide_open(x, A, lim):
    """More than the wide-open throttle can give: A above its maximum, or a manifold pressure
    at or above ambient (no throttle reaches it; the formula's A turns negative)."""
    return A > lim[1] * (1.0 + 1e-9) or x[X_P_I] >= lim[2]


def _below_closed(clutch, A, lim):
    return A < _closed_area(clutch, lim[0], lim[3]) * (1.0 - AT_CLOSED)


def _throttle_bad(c, clutch, x, A, ratio, lim, t, U):
    """Why the throttle phase cannot go on at the state x with throttle A: 0 it can, 1 below
    closed, 2 above wide open (or the manifold at ambient), 3 the clutch switches."""
    if _above_wide_open(x, A, lim):
        return 2
    if _below_closed(clutch, A, lim):
        return 1
    if SWITCH_STATE[clutch] >= 0 and _margin(c, clutch, x, ratio, 0.0, t, U) >= 0.0:
        return 3
    return 0


# ----------------------------------------------------------------------------- THROTTLE
def _affine_on(m, t, x, ratio, eta0, dt, P, VD, G, ST, K):
    """(J, b) of the throttle mode's affine zero dynamics eta' = J eta + b along the reference
    at t (x: scratch; its eta is set to eta0)."""
    e = inv.MODE_ETA[m, 0]
    x[e] = eta0
    _solve_on(m, t, x, ratio, 0.0, dt, P, VD, G, ST, K)
    O = K[2]
    inv.eta_rate(m, x, K[0:1], K[1], P, O)
    s = O[0]
    inv.zd_jacobian(m, x, K[0:1], K[1], P, O)
    return O[0], s - O[0] * eta0


def _affine(c, m, t, x, ratio, eta0):
    return _affine_on(m, t, x, ratio, eta0, c[0], c[1], c[3], c[4], c[5], c[6])


def _throttle_step(m, t0, b0, t1, x, xm, ratio, dt, P, VD, G, ST, K):
    """The throttle path over one part [t0, t1] from the state x at t0 (b0: the zero dynamics'
    forcing there): the states at t1 into x and at the midpoint into xm. Exponential steps
    exact for a forcing quadratic in time (to t1: its values at t0, the midpoint and t1; to the
    midpoint: at t0, the quarter and the midpoint, which Simpson's step mean needs as accurate
    as the end), the Jacobian frozen at each step's midpoint. Returns (the throttle at t1, at
    the midpoint, the forcing at t1)."""
    e = inv.MODE_ETA[m, 0]
    tm = 0.5 * (t0 + t1)
    _copy(x, xm)
    b1 = 0.0
    if e >= 0 and t1 > t0:
        eta0 = x[e]
        hs = t1 - t0
        Jm, bm = _affine_on(m, tm, xm, ratio, eta0, dt, P, VD, G, ST, K)
        b1 = _affine_on(m, t1, xm, ratio, eta0, dt, P, VD, G, ST, K)[1]
        c1 = (-3.0 * b0 + 4.0 * bm - b1) / hs
        c2 = 2.0 * (b0 - 2.0 * bm + b1) / (hs * hs)
        x[e] = _exponential(Jm * hs, hs, eta0, b0, c1, c2)
        Jq, bq = _affine_on(m, t0 + 0.25 * hs, xm, ratio, eta0, dt, P, VD, G, ST, K)
        h2 = 0.5 * hs
        xm[e] = _exponential(Jq * h2, h2, eta0, b0, (-3.0 * b0 + 4.0 * bq - bm) / h2,
                             2.0 * (b0 - 2.0 * bq + bm) / (h2 * h2))
    Am = _solve_on(m, tm, xm, ratio, 0.0, dt, P, VD, G, ST, K)
    A1 = _solve_on(m, t1, x, ratio, 0.0, dt, P, VD, G, ST, K)
    return A1, Am, b1


def _exponential(z, tau, eta0, b0, c1, c2):
    """eta(tau) of eta' = J eta + b0 + c1 s + c2 s^2 from eta0, z = J tau."""
    p1, p2, p3 = _phi123(z)
    return math.exp(z) * eta0 + tau * p1 * b0 + tau * tau * p2 * c1 + 2.0 * tau**3 * p3 * c2


def _throttle_start(c, m, t, x, ratio, xt):
    """The throttle mode at t from x's eta: psi^-1 into x; returns (the throttle, the zero
    dynamics' forcing there)."""
    A = _solve(c, m, t, x, ratio, 0.0)
    b = 0.0
    if inv.MODE_ETA[m, 0] >= 0:
        _copy(x, xt)
        b = _affine(c, m, t, xt, ratio, x[inv.MODE_ETA[m, 0]])[1]
    return A, b


def _throttle_part(c, ev, t0, t1, x, clutch, ratio, lim, integ, k0, xt, xs, U, counts, A0, b0):
    """The throttle phase from the state x at t0 (psi^-1 there, throttle A0, forcing b0)
    towards t1. Returns (the time it ends, why: 0 at t1, else as _throttle_bad; the throttle
    and the forcing there); x is the state there; the throttle's integral over the part is
    added to integ[0, k0]. A phase that ends inside is located by bisection on its path to
    2^-BISECTIONS of the part."""
    dt, P, VD, G, ST, K = c[0], c[1], c[3], c[4], c[5], c[6]
    m = THROTTLE_MODE[clutch]
    why = _throttle_bad(c, clutch, x, A0, ratio, lim, t0, U)
    if why != 0:                        # out of range at its start: it ends there
        return t0, why, A0, b0
    _copy(x, xs)
    counts[1] += 1
    A1, Am, b1 = _throttle_step(m, t0, b0, t1, x, xt, ratio, dt, P, VD, G, ST, K)
    # the midpoint, then the end: the first out of range brackets the phase's end
    t_end = t1
    if _throttle_bad(c, clutch, xt, Am, ratio, lim, 0.5 * (t0 + t1), U) != 0:
        t_end = 0.5 * (t0 + t1)
    elif _throttle_bad(c, clutch, x, A1, ratio, lim, t1, U) == 0:
        integ[0, k0] += (t1 - t0) / 6.0 * (A0 + 4.0 * Am + A1)
        return t1, 0, A1, b1
    lo, hi = t0, t_end
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        _copy(xs, x)
        Ab = _throttle_step(m, t0, b0, mid, x, xt, ratio, dt, P, VD, G, ST, K)[0]
        if _throttle_bad(c, clutch, x, Ab, ratio, lim, mid, U) != 0:
            hi = mid
        else:
            lo = mid
    _copy(xs, x)
    A1, Am, b1 = _throttle_step(m, t0, b0, hi, x, xt, ratio, dt, P, VD, G, ST, K)
    why = _throttle_bad(c, clutch, x, A1, ratio, lim, hi, U)     # out of range at hi, as every hi was
    integ[0, k0] += (hi - t0) / 6.0 * (A0 + 4.0 * Am + A1)
    return hi, why, A1, b1


def _copy(src, dst):
    for i in range(src.shape[0]):
        dst[i] = src[i]


# ----------------------------------------------------------------------------- BRAKE
def _rosenbrock(c, m, t0, hs, x, ratio, area, S, solved):
    """One exponential Rosenbrock step of brake mode m's zero dynamics eta' = s(t, eta) from
    the state x at t0 over hs: eta + hs phi_1(hs J) s + hs^2 phi_2(hs J) s_t, with J = ds/deta
    and s_t = ds/dt (a difference over the step at eta(t0)) at the start: exact for dynamics
    linear in eta and in t, second order for any stiffness (the driveshaft's modes).
    ``solved``: x is psi^-1's at t0 and the workspace holds t0's reference and held values
    (_brake_state there was the last to solve), so that solve is not repeated."""
    dt, P, VD, G, ST, K = c[0], c[1], c[3], c[4], c[5], c[6]
    J, f, g, M, T, E, f1 = S
    ne = inv.MODE_N_ETA[m]
    O = K[2]
    if not solved:
        _solve_on(m, t0, x, ratio, area, dt, P, VD, G, ST, K)
    inv.eta_rate(m, x, K[0:1], K[1], P, O)
    for i in range(ne):
        f[i] = O[i]
    inv.zd_jacobian(m, x, K[0:1], K[1], P, O)
    for i in range(ne):
        for j in range(ne):
            J[i, j] = O[i * ne + j] * hs
    _solve_on(m, t0 + hs, x, ratio, area, dt, P, VD, G, ST, K)
    inv.eta_rate(m, x, K[0:1], K[1], P, O)
    for i in range(ne):
        f1[i] = O[i]
    if ne == 1:
        p1, p2, _ = _phi123(J[0, 0])
        x[inv.MODE_ETA[m, 0]] += hs * p1 * f[0] + hs * p2 * (f1[0] - f[0])
        return
    for i in range(ne):
        f1[i] = hs * (f1[i] - f[i])     # hs^2 s_t
        f[i] *= hs
    _phi12_times(J, f, f1, ne, g, M, T, E)
    for i in range(ne):
        x[inv.MODE_ETA[m, i]] += g[i]


def _brake_state(c, m, t, x, ratio, area, neutral, hold, clutch, U):
    """psi^-1 of brake mode m at t into x; returns (the brake force it reports [N]: held at
    rest both ways, in neutral at rest at least the holding force, never negative; whether
    the phase goes on: the force above -RELEASE and the clutch's switch margin below 0;
    which ends it: 1 the release, 2 the clutch)."""
    dt, G, K = c[0], c[4], c[6]
    F = _solve_on(m, t, x, ratio, area, dt, c[1], c[3], G, c[5], K)
    y0 = K[0, 0]
    if y0 <= 0.0:                       # held at rest both ways
        F = abs(F)
    reported = F
    if neutral and y0 <= 0.0 and reported < hold:
        reported = hold
    reported = max(reported, 0.0)
    margin = _margin_on(clutch, x, ratio, max(F, 0.0), t, dt, c[2], G, K, U)
    if F + RELEASE < 0.0:
        return reported, 1
    if margin >= 0.0:
        return reported, 2
    return reported, 0


def _brake_run(c, m, t0, t1, nsub, x, ratio, area, neutral, hold, clutch, U, S, counts, integ, k0, stop):
    """Brake mode m from x at t0 to t1 in nsub (even) sub-steps; the force's Simpson sum over
    them added to integ[1, k0]. With ``stop`` it ends at the first sub-step whose end no longer
    goes on: returns (that sub-step's index or -1, why)."""
    hs = (t1 - t0) / nsub
    F0, _ = _brake_state(c, m, t0, x, ratio, area, neutral, hold, clutch, U)
    total = F0
    for i in range(nsub):
        ta = t0 + i * hs
        _rosenbrock(c, m, ta, hs, x, ratio, area, S, True)    # _brake_state solved at ta
        counts[1] += 1
        F, why = _brake_state(c, m, ta + hs, x, ratio, area, neutral, hold, clutch, U)
        if stop and why != 0:
            return i, why
        total += F * (4.0 if i % 2 == 0 else 2.0) if i < nsub - 1 else F
    integ[1, k0] += hs / 3.0 * total
    return -1, 0


def _even_substeps(substeps, span, dt):
    """Sub-steps over ``span`` [s] at ``substeps`` per grid step, even (Simpson) and at least 2."""
    return 2 * max(1, int(math.ceil(0.5 * substeps * span / dt - 1e-9)))


def _brake_part(c, ev, t0, t1, x, clutch, gear, ratio, lim, substeps, integ, k0, xs, xt, U, S, counts):
    """The brake phase from the state x at t0 towards t1, the throttle closed (the idle area
    where the idle controller holds the engine), ``substeps`` sub-steps per grid step. Returns
    (the time it ends, why: 0 at t1, 1 released, 2 the clutch switches); x is the state there.
    An end inside is bisected on one step of a fraction of the sub-step where it happens."""
    m = BRAKE_MODE[clutch]
    dt = c[0]
    area = _closed_area(clutch, lim[0], lim[3])
    hold = lim[4]
    neutral = gear == 0
    nsub = _even_substeps(substeps, t1 - t0, dt)
    _copy(x, xs)                        # the state at t0
    i, why = _brake_run(c, m, t0, t1, nsub, x, ratio, area, neutral, hold, clutch, U, S, counts, integ, k0, True)
    if why == 0:
        integ[0, k0] += area * (t1 - t0)
        return t1, 0
    hs = (t1 - t0) / nsub
    ta = t0 + i * hs
    _copy(xs, xt)                       # the state at the start of sub-step i
    for j in range(i):
        _rosenbrock(c, m, t0 + j * hs, hs, xt, ratio, area, S, False)
    lo, hi = 0.0, 1.0
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        _copy(xt, x)
        _rosenbrock(c, m, ta, mid * hs, x, ratio, area, S, False)
        if _brake_state(c, m, ta + mid * hs, x, ratio, area, neutral, hold, clutch, U)[1] != 0:
            hi = mid
        else:
            lo = mid
    t_end = ta + hi * hs
    # the part to its end again, in even sub-steps, for the force's integral and the end state
    _copy(xs, x)
    n_end = _even_substeps(substeps, t_end - t0, dt)
    _brake_run(c, m, t0, t_end, n_end, x, ratio, area, neutral, hold, clutch, U, S, counts, integ, k0, False)
    integ[0, k0] += area * (t_end - t0)
    return t_end, why


# ----------------------------------------------------------------------------- SATURATED, CLOSED
def _clamped_part(c, t0, t1, x, clutch, area, ratio, omega_idle, integ, k0, U, Z, counts):
    """The model run forward from x at t0 to t1 with the throttle clamped at ``area`` and the
    brake off (fwd.advance, the forward FMU's step), up to the driveline's own switch if one
    comes first. Returns (the time it ends, the clutch state there)."""
    Pf = c[2]
    _hold_idle(x, clutch, omega_idle)
    for i in range(N_STATES):
        Z[i] = x[i]
    Z[N_STATES] = 0.0
    Z[N_STATES + 1] = 0.0
    U[fwd.U_A_eff] = area
    U[fwd.U_brake_force] = 0.0
    U[fwd.U_drive_ratio] = ratio
    U[fwd.U_road_grade] = _grade(0.5 * (t0 + t1), c[0], c[4], c[6])
    end, _, evals, substeps, t_switch = fwd.advance(DRIVELINE_OF[clutch], Z, U, Pf, t1 - t0, 0.0, CLAMPED_SUBSTEP, True)
    counts[2] += substeps
    counts[5] += evals
    for i in range(N_STATES):
        x[i] = Z[i]
    if t_switch < 0.0:
        integ[0, k0] += area * (t1 - t0)
        return t1, clutch
    integ[0, k0] += area * t_switch
    return t0 + t_switch, CLUTCH_OF[end]


def _output_rate(c, m, x, ratio, area, t, xi, out):
    """out[:r + 1] = xi and the y^(r) that the throttle ``area`` gives from x (the inverse is
    affine in it)."""
    P, K = c[1], c[6]
    Y, h, O = K[0:1], K[1], K[2]
    r = inv.MODE_R[m]
    _hold(0.0, 0.0, ratio, t, c[0], c[4], K)
    for j in range(r):
        Y[0, j] = xi[j]
    Y[0, r] = 0.0
    inv.inputs(m, x, Y, h, P, O)
    a0 = O[0]
    Y[0, r] = 1.0
    inv.inputs(m, x, Y, h, P, O)
    a1 = O[0]
    for j in range(r):
        out[j] = xi[j]
    out[r] = (area - a0) / (a1 - a0)


def _path_in_range(c, k, n, x, clutch, ratio, low, lim, xs, xt):
    """The test of a rejoin at grid point k (the blend set): the throttle path from x
    along the reference over the rejoin time, at the grid points and the step midpoints.
    Returns (the first time above wide open or -1, the first below closed or -1 (only ``low``),
    the blend's largest departure from v_d [m/s])."""
    dt, B, T = c[0], c[6][4], c[7]
    m = THROTTLE_MODE[clutch]
    t0 = k * dt
    k_end = min(n - 1, int(math.ceil((t0 + T) / dt - 1e-9)))
    _copy(x, xs)
    t_above, t_below, depart = -1.0, -1.0, abs(B[4]) if B[0] != 0.0 else 0.0
    A, b = _throttle_start(c, m, t0, xs, ratio, xt)
    for j in range(k, k_end + 1):
        if j > k:                       # the step to grid point j: its midpoint, then its end
            A, Am, b = _throttle_step(m, (j - 1) * dt, b, j * dt, xs, xt, ratio, dt, c[1], c[3], c[4], c[5], c[6])
            for tt, xx, AA in ((j * dt - 0.5 * dt, xt, Am), (j * dt, xs, A)):
                if t_above < 0.0 and _above_wide_open(xx, AA, lim):
                    t_above = tt
                if low and t_below < 0.0 and _below_closed(clutch, AA, lim):
                    t_below = tt
                if B[0] != 0.0:
                    depart = max(depart, abs(_blend_value(c, tt)))
        else:
            if _above_wide_open(xs, A, lim):
                t_above = t0
            if low and _below_closed(clutch, A, lim):
                t_below = t0
        if t_above >= 0.0 and (not low or t_below >= 0.0):
            break
    return t_above, t_below, depart


def _blend_value(c, t):
    """The blend's value at t [m/s]."""
    W = c[6][3]
    W[0] = 0.0
    _add_blend(t, c[6][4], c[5], 0, W)
    return W[0]


def _rejoin(c, ev, k, n, x, clutch, ratio, low, lim, xs, xt, Bold, match, max_departure):
    """Whether the throttle can take over at grid point k from a clamped phase: 0 it rejoins
    (the blend from the achieved state kept), 1 its path goes above wide open first, 2 below
    closed first. The blend matches the output derivatives x implies;
    if that is refused (and from closed always) also the y^(r) that the clamped throttle gives."""
    dt = c[0]
    m = THROTTLE_MODE[clutch]
    r = inv.MODE_R[m]
    tk = k * dt
    area = _closed_area(clutch, lim[0], lim[3]) if low else lim[1]
    _xi(c, m, x, ratio, 0.0, tk, match)
    verdict = 1
    for attempt in range(2):
        if low and attempt == 0:
            continue
        _save_blend(c, ev, Bold)
        if attempt == 0:
            _blend_to(c, ev, tk, match, r)
        else:
            _output_rate(c, m, x, ratio, area, tk, match, match[r + 1:])
            _blend_to(c, ev, tk, match[r + 1:], r + 1)
        t_above, t_below, depart = _path_in_range(c, k, n, x, clutch, ratio, low, lim, xs, xt)
        first_interval = t_below >= 0.0 and t_below <= (k + 1) * dt + 1e-9 * dt and k + 1 < n
        B = c[6][4]
        departs = low and B[0] != 0.0 and depart > max(max_departure, abs(B[4]) * (1.0 + 1e-9))
        if t_above < 0.0 and (t_below < 0.0 or (not first_interval and x[X_V] < c[3][0, k])) and not departs:
            return 0
        _restore_blend(c, ev, Bold)
        verdict = 1 if t_above >= 0.0 and (t_below < 0.0 or t_above < t_below) else 2
    return verdict


def _coasts(c, k, x, clutch, lim, prescribed, wants):
    """In neutral at grid point k: whether the vehicle must coast with the brake off: the cycle
    prescribes neutral where the driver wants drive, or the brake would have to push."""
    if prescribed.shape[0] and wants[k]:
        return True
    area = _closed_area(clutch, lim[0], lim[3])
    return _brake_force(c, BRAKE_MODE[clutch], k * c[0], x, 0.0, area) < -RELEASE


# ----------------------------------------------------------------------------- one case
def _ratio(ratios, gear):
    """The total drive ratio of a gear; 0 in neutral."""
    return ratios[gear - 1] if gear > 0 else 0.0


def run_case(P, Pf, ratios, ups, downs, ng, idle, x0, dt, VD, G, ST, prescribed, wants, stopping, rejoin_time,
             substeps, max_departure, trace, X_out, integ, events, counts):
    """The hybrid inverse of one parameter set on the grid t_k = k dt.

    ``P``, ``Pf``: the inverse and forward modules' parameter rows; ``ratios``: the total drive
    ratio of each gear; ``ups``, ``downs``: the shift speeds [km/h]; ``ng``: gears; ``idle``:
    (omega_idle [rad/s], p_idle [Pa], A_idle [m2]); ``x0``: the state at rest; ``VD``, ``G``:
    the smoothed cycle [m/s] and road grade [rad] on the grid with their time derivatives (rows
    0 .. R + 2); ``ST``: the smooth step's table (:func:`_smooth`); ``prescribed``: the cycle's
    gear at each grid point, or empty for the selector; ``wants``, ``stopping``: the driver wants
    drive, and brakes to a stop, at each grid point (:func:`invdyn.sp.select_gear`'s
    ``wants_drive`` and ``stopping``); ``rejoin_time`` [s]; ``substeps``: brake
    sub-steps per grid step; ``max_departure`` [m/s]: the farthest a blend from closed throttle
    may take the reference from v_d (invdyn.inverse.MAX_REJOIN_DEPARTURE).

    Writes ``trace`` (TRACE_ROWS x grid), ``X_out`` (states x grid) and ``integ`` (the integrals of A_eff and the brake force over the step from each grid
    point); ``events`` (kind, time) rows (:func:`_note`); ``counts``: :data:`COUNTS` (blends,
    exponential steps: throttle parts and brake sub-steps, two rate evaluations each; the forward
    step's RK4 sub-steps; closed-throttle entries; events; the forward step's rate evaluations).
    Returns (flag, fuel [kg], distance [m], largest |v - v_d| [m/s], clamped grid points, brake
    grid points).
    """
    ns = N_STATES
    lim = np.array([P[inv.P_throttle_area_min], P[inv.P_throttle_area_max], P[inv.P_ambient_pressure], idle[2],
                    P[inv.P_brake_hold_force]])
    K = np.zeros((5, max(ns * ns + 2 * ns + 4, len(inv.HELD), 4 + R + 2)))
    S = (np.zeros((ns, ns)), np.zeros(ns), np.zeros(ns), np.zeros((ns + 2, ns + 2)), np.zeros((ns + 2, ns + 2)),
         np.zeros((ns + 2, ns + 2)), np.zeros(ns))
    scratch = (x0.copy(), np.empty(ns), np.empty(ns), np.zeros(len(fwd.INPUTS)), np.zeros(ns + 2), S,
               np.zeros(K.shape[1] + 2), np.zeros(2 * R + 4))
    return _march((dt, P, Pf, VD, G, ST, K, rejoin_time), (events, counts), ratios, ups, downs, ng, idle, lim,
                  prescribed, wants, stopping, substeps, max_departure, trace, X_out, integ, scratch)


def _march(c, ev, ratios, ups, downs, ng, idle, lim, prescribed, wants, stopping, substeps, max_departure, trace,
           X_out, integ, scratch):
    """run_case's march along the grid, on its scratch (x: the state, starting at rest; xs,
    xt: states; U: the forward inputs; Z: the forward step's state; S: the Rosenbrock step's;
    Bold: a saved blend; match: output derivatives)."""
    dt, P, Pf, VD, G, K = c[0], c[1], c[2], c[3], c[4], c[6]
    counts = ev[1]
    x, xs, xt, U, Z, S, Bold, match = scratch
    n = VD.shape[1]
    ns = N_STATES
    a_min, a_max = lim[0], lim[1]
    declutch = P[inv.P_declutch_speed]
    omega_idle, A_idle = idle[0], idle[2]
    B = K[4]
    phase, gear, clutch = BRAKE, 0, OPEN
    engaged_at, left_gear, shifted_at = -1e300, -1, -1e300
    released_at = -1e300            # where the last brake phase handed over to the throttle
    throttle_from = -1e300          # where the present throttle phase started
    fuel = dist = dev = 0.0
    n_clamped = n_brake = 0
    prev_f = prev_v = 0.0
    # the throttle and its zero dynamics' forcing at the present state, while they hold (a
    # throttle part that reached t_k and nothing changed since)
    A_cur = b_cur = 0.0
    cur_ok = False
    flag = OK
    for k in range(n):
        tk = k * dt
        # (a) from t_{k-1} to t_k, phase by phase
        if k > 0:
            t = (k - 1) * dt
            parts = 0
            while t < tk - 1e-9 * dt:
                parts += 1
                if parts > 16:
                    flag = FAILED
                    break
                ratio = _ratio(ratios, gear)
                if phase == THROTTLE:
                    if not cur_ok:
                        A_cur, b_cur = _throttle_start(c, THROTTLE_MODE[clutch], t, x, ratio, xt)
                    t, why, A_cur, b_cur = _throttle_part(c, ev, t, tk, x, clutch, ratio, lim, integ, k - 1, xs, xt,
                                                          U, counts, A_cur, b_cur)
                    cur_ok = why == 0
                    if why == 1:        # below closed: the brake (CLOSED right after a release)
                        if throttle_from == released_at and t - throttle_from < dt:
                            phase = CLOSED
                            counts[3] += 1
                        else:
                            phase = BRAKE
                    elif why == 2:
                        phase = SATURATED
                    elif why == 3:      # the clutch locks or slips: blend from there
                        clutch = _switch_clutch(c, ev, clutch, x, t, xt)
                        _start_blend(c, ev, t, THROTTLE_MODE[clutch], x, ratio, 0.0, match)
                        throttle_from = t
                elif phase == BRAKE:
                    t, why = _brake_part(c, ev, t, tk, x, clutch, gear, ratio, lim, substeps, integ, k - 1, xs, xt,
                                         U, S, counts)
                    if why == 2:
                        clutch = _switch_clutch(c, ev, clutch, x, t, xt)
                        # the brake goes on unless the new clutch state brakes harder than the
                        # reference asks (a clutch that slips: the engine braking at idle)
                        if _brake_force(c, BRAKE_MODE[clutch], t, x, ratio, _closed_area(clutch, a_min, A_idle)) < 0.0:
                            why = 1
                    if why == 1:        # released: the throttle, or in neutral the vehicle coasts
                        if gear == 0:
                            phase = CLOSED
                        else:
                            phase = THROTTLE
                            _start_blend(c, ev, t, THROTTLE_MODE[clutch], x, ratio, 0.0, match)
                            released_at = throttle_from = t
                else:
                    area = a_max if phase == SATURATED else _closed_area(clutch, a_min, A_idle)
                    t, new_clutch = _clamped_part(c, t, tk, x, clutch, area, ratio, omega_idle, integ, k - 1, U, Z,
                                                  counts)
                    if new_clutch != clutch:
                        _note(ev, 1 if new_clutch == LOCKED else 2, t)
                        clutch = new_clutch
                    if gear == 0 and t >= tk - 1e-9 * dt:
                        # coasting in neutral: at rest where the cycle rests the brake holds it
                        # (a blend from rest would take the reference below 0); else the
                        # reference blends back from the state reached
                        if x[X_V] <= AT_REST and VD[0, k] <= STOP_SPEED:
                            B[0] = 0.0
                        else:
                            _start_blend(c, ev, tk, BRAKE_MODE[clutch], x, 0.0, _closed_area(clutch, a_min, A_idle),
                                         match)
            if flag != OK:
                break
            trace[7, k - 1] = parts
        # (b) the decisions at t_k: the gear, neutral's coasting, the phase's own at a grid point
        A_k = F_k = acc_k = 0.0
        visits = 0
        while True:
            visits += 1
            if visits > MAX_VISITS:
                flag = FAILED
                break
            if visits > 1 or phase != THROTTLE:
                cur_ok = False
            if prescribed.shape[0]:
                new = prescribed[k]
            else:
                stops = stopping[k] and tk >= engaged_at + SHORTEST_NEUTRAL - 1e-9
                blocked = left_gear if tk - shifted_at < SHORTEST_GEAR_HOLD - 1e-9 else -1
                new = shift_rule(gear, 3.6 * x[X_V], phase == BRAKE, wants[k], stops, ng, ups, downs, declutch, blocked)
            if new != gear:
                cur_ok = False
                if gear == 0:
                    engaged_at = tk
                left_gear, shifted_at = gear, tk
                old, gear = gear, new
                r_old = _ratio(ratios, old)
                ratio = _ratio(ratios, gear)
                before = clutch
                clutch = fwd.change_gear_rule(clutch, x, r_old, ratio, Pf, xt)
                _copy(xt, x)
                _hold_idle(x, clutch, omega_idle)
                if before == LOCKED and clutch == SLIPPING:
                    _note(ev, 2, tk)
                if gear == 0:
                    phase = BRAKE
                elif phase == SATURATED:
                    pass
                elif phase == BRAKE and old != 0 and _brake_force(
                        c, BRAKE_MODE[clutch], tk, x, ratio, _closed_area(clutch, a_min, A_idle)) >= 0.0:
                    pass
                else:
                    phase = THROTTLE
                    _start_blend(c, ev, tk, THROTTLE_MODE[clutch], x, ratio, 0.0, match)
                    throttle_from = tk
            ratio = _ratio(ratios, gear)
            if gear == 0 and (phase == BRAKE or phase == CLOSED):
                phase = CLOSED if _coasts(c, k, x, clutch, lim, prescribed, wants) else BRAKE
            if gear == 0 and phase == CLOSED:
                A_k = _closed_area(clutch, a_min, A_idle)
                break
            if phase == THROTTLE:
                if not cur_ok:
                    A_cur, b_cur = _throttle_start(c, THROTTLE_MODE[clutch], tk, x, ratio, xt)
                    cur_ok = True
                why = _throttle_bad(c, clutch, x, A_cur, ratio, lim, tk, U)
                if why == 0:
                    _reference(c, tk, 1)
                    A_k, acc_k = A_cur, K[0, 1]
                    break
                cur_ok = False
                if why == 3:
                    clutch = _switch_clutch(c, ev, clutch, x, tk, xt)
                    _start_blend(c, ev, tk, THROTTLE_MODE[clutch], x, ratio, 0.0, match)
                    throttle_from = tk
                elif why == 1 and throttle_from == released_at and tk - throttle_from < dt:
                    phase = CLOSED
                    counts[3] += 1
                else:
                    phase = BRAKE if why == 1 else SATURATED
                continue
            if phase == BRAKE:
                m = BRAKE_MODE[clutch]
                area = _closed_area(clutch, a_min, A_idle)
                F, _ = _brake_state(c, m, tk, x, ratio, area, gear == 0, lim[4], clutch, U)
                A_k, F_k, acc_k = area, F, K[0, 1]
                break
            # SATURATED, or CLOSED in gear: the throttle's return, else (CLOSED) the brake's
            low = phase == CLOSED
            verdict = _rejoin(c, ev, k, n, x, clutch, ratio, low, lim, xs, xt, Bold, match, max_departure)
            if verdict == 0:
                phase = THROTTLE
                throttle_from = tk
                continue
            if low and verdict == 1:    # fell behind: catch up at wide open
                phase = SATURATED
                continue
            if low:                     # the brake, if it now has to hold back
                bm = BRAKE_MODE[clutch]
                area = _closed_area(clutch, a_min, A_idle)
                _save_blend(c, ev, Bold)
                _start_blend(c, ev, tk, bm, x, ratio, area, match)
                if _brake_force(c, bm, tk, x, ratio, area) > 0.0:
                    phase = BRAKE
                    continue
                _restore_blend(c, ev, Bold)
            _xi(c, THROTTLE_MODE[clutch], x, ratio, 0.0, tk, match)
            A_k, acc_k = (_closed_area(clutch, a_min, A_idle) if low else a_max), match[1]
            break
        if flag != OK:
            break
        # (c) the outputs at t_k
        v = x[X_V]
        if not (v == v and x[X_P_I] == x[X_P_I]):
            flag = FAILED
            break
        U[fwd.U_A_eff] = A_k
        U[fwd.U_brake_force] = F_k
        U[fwd.U_drive_ratio] = ratio
        U[fwd.U_road_grade] = _grade(tk, dt, G, K)
        f = fwd.fuel_rate(DRIVELINE_OF[clutch], x, U, Pf)
        if k > 0:
            fuel += 0.5 * (f + prev_f) * dt
            dist += 0.5 * (v + prev_v) * dt
        prev_f, prev_v = f, v
        if phase == SATURATED or phase == CLOSED:
            n_clamped += 1
        if phase == BRAKE:
            n_brake += 1
        dev = max(dev, abs(v - VD[0, k]))
        trace[0, k] = phase
        trace[1, k] = gear
        trace[2, k] = clutch
        trace[3, k] = A_k
        trace[4, k] = F_k
        trace[5, k] = acc_k
        trace[6, k] = f
        for i in range(ns):
            X_out[i, k] = x[i]
    return flag, fuel, dist, dev, n_clamped, n_brake


#: columns of run_cases' per-case figures
CASE_FIGURES = ("flag", "fuel", "distance", "deviation", "cycle_deviation", "band_excess", "clamped_points",
                "brake_points")


def run_cases(PP, PF, RATIOS, UPS, DOWNS, NG, IDLE, X0, dt, VD, G, ST, prescribed, WANTS, STOPPING, rejoin_time,
              substeps, max_departure, vc, lower, upper, figures):
    """run_case for a batch of parameter sets on one grid, in parallel: case i from row i of
    every capitalised array (the gear arrays padded to the most gears), its figures into
    figures[i] (CASE_FIGURES: the flag, fuel [kg], distance [m], the largest |v - v_d| and
    |v - vc| (vc: the cycle's speed on the grid) [m/s], the largest distance beyond the
    tolerance band [lower, upper] [m/s], the clamped and the brake grid points). Each case's
    traces live only while it runs."""
    n = VD.shape[1]
    for i in numba.prange(PP.shape[0]):
        trace = np.zeros((N_TRACE, n))
        X = np.zeros((N_STATES, n))
        integ = np.zeros((2, n))
        events = np.zeros((MAX_EVENTS, 2))
        counts = np.zeros(N_COUNTS, dtype=np.int64)
        flag, fuel, dist, dev, n_clamped, n_brake = run_case(
            PP[i], PF[i], RATIOS[i], UPS[i], DOWNS[i], NG[i], IDLE[i], X0[i], dt, VD, G, ST, prescribed, WANTS[i],
            STOPPING[i], rejoin_time, substeps, max_departure, trace, X, integ, events, counts)
        dev_c = 0.0
        excess = 0.0
        for k in range(n):
            v = X[X_V, k]
            dev_c = max(dev_c, abs(v - vc[k]))
            excess = max(excess, lower[k] - v, v - upper[k])
        figures[i, 0] = flag
        figures[i, 1] = fuel
        figures[i, 2] = dist
        figures[i, 3] = dev
        figures[i, 4] = dev_c
        figures[i, 5] = excess
        figures[i, 6] = n_clamped
        figures[i, 7] = n_brake


#: the engine's functions, in the order codegen writes them
ENGINE = (_phi123, _phi12_times, _hermite5, _hermite3, _signal, _smooth, _add_blend, _ref, _hold, _grade,
          _reference, _solve_on, _solve, _brake_force, _xi, _margin_on, _margin, _blend_to, _start_blend, _note,
          _save_blend, _restore_blend, _hold_idle, _switch_clutch, _closed_area, _above_wide_open, _below_closed, _throttle_bad, _affine_on, _affine,
          _throttle_step, _exponential, _throttle_start, _throttle_part, _copy, _rosenbrock, _brake_state,
          _brake_run, _even_substeps, _brake_part, _clamped_part, _output_rate, _path_in_range, _blend_value, _rejoin, _coasts, _ratio,
          _march, run_case, run_cases)
