"""SP's batch kernel: the stiff power train's inverse for many parameter sets at once.

:func:`invdyn.inverse.simulate_inverse` runs every power train on the compiled hybrid inverse
(:mod:`invdyn.engine`). This module is an older, SP-only kernel of the same phase logic, kept
because it is still about 4 times faster on SP (its phases are specialised to SP's: relative
degree 2, no zero dynamics in traction, one clutch state), which SP sweeps and SP's inverse FMU
use; issue 13 replaces it by the engine once that is as fast. Its simplifications against the
engine:

* **Switch times between grid points**: throttle -> brake where the required throttle area,
  interpolated linearly between the grid points, crosses the closed throttle; brake ->
  throttle at the first grid point whose brake force is below -1e-3 N (the release margin);
  throttle -> wide open by bisection of the exact inverse on the reference interpolated
  (cubic Hermite) between the grid points. The engine bisects on its path for all three.
  The state is continuous across each switch, so the error is one of timing within a step.
* **Brake phases**: the manifold pressure (the zero dynamics, a 1-D ODE per case) is stepped
  by an exponential Rosenbrock-Euler scheme, ``substeps`` sub-steps per grid step, on the
  reference interpolated by cubic Hermite.
* **Saturated phases** (wide-open throttle): (v, p_i) integrated forward with ``8 substeps``
  sub-steps per grid step (explicit midpoint in v, exponential Rosenbrock-Euler in p_i); at
  each grid point the rejoin test (the throttle path along a blend from the present state
  stays below wide open for the rejoin time) decides the return. No closed-throttle clamp.

Everything else is the engine's: v = the reference (the smoothed cycle plus the blends)
outside saturation, SP's modes ``traction`` and ``braking`` as codegen printed them for the
compiler (``generated/sp_inverse_compiled.py``; the fuel flow and the wheel force from
``generated/sp_compiled.py``: no equation is written here), the sampled gear selector with its
braking/neutral rules, the blends, the brake phases at closed throttle (idle area in neutral,
the holding force at rest), the fuel integrand and the trapezoidal sums. A blend that is still
active at a brake release is continued from its value and slope there.

Two entry points share the kernel ``_march`` and the per-cycle :class:`BatchGrid` (the
smoothed cycle and its derivatives on the grid, the tolerance band, the blend tables):

* :func:`simulate_inverse_batch`: per-case figures (fuel, distance, tracking) for a sweep.
* :func:`simulate_inverse_compiled`: one case, the whole :class:`SimulationResult`.
  The kernel then also traces the inputs at the grid points and at each step's midpoint, from
  which the step means ``A_eff_hold`` / ``brake_force_hold`` follow by Simpson; engine speed,
  wheel force and fuel come from :mod:`invdyn.sp`'s vectorised functions. The grid depends
  only on (cycle, a, dt) and is kept across calls (:func:`shared_grid`; cycles are
  immutable). A single case runs on one thread.

Cases the kernel cannot finish (a non-finite state) come back flagged; both entry points rerun
them with :func:`invdyn.inverse.simulate_inverse`, and cases whose closed throttle leaks more
than idle needs are errors. FP runs on the engine.

Agreement with :func:`invdyn.inverse.simulate_inverse` (``tests/test_sweep_batch.py``,
``tests/test_compiled_inverse.py``; README *Design-space sweeps*): NEDC fuel within 1e-6
relative with and without saturation; heavily saturated US06/WLTC cases within 1e-4 (the
kernel has no closed-throttle clamp).
"""
from __future__ import annotations

import math
import time as _time
from collections import OrderedDict
from dataclasses import dataclass

import numba
import numpy as np

from . import sp
from .forward_kernel import param_vector
from .generated import sp_compiled as _fwd, sp_inverse_compiled as _inv
from .cycles import Cycle, rest_notes, with_rest_at_ends
from .driver import ImplicitDriver, smooth_step_down
from .inverse import saturation_intervals, simulate_inverse
from .results import SimulationResult, fuel_per_100km, step_means
from .tracking import band_report, tolerance_band


#: Flags of a batch case.
OK, FALLBACK, INVALID = 0, 1, 2
FLAG_NAMES = {OK: "ok", FALLBACK: "fallback", INVALID: "invalid"}

_RELEASE = 1e-3         # [N] as the engine's: brake force below -_RELEASE releases the brake
_TINY = 1e-9            # as the engine's: output mismatch below which no blend starts
_SP_REJOIN = sp.MODEL.hybrid.rejoin_time        # [s] SP's rejoin time
_STOP_SPEED = sp.STOP_SPEED  # [m/s] sp.brakes_to_a_stop: the smoothed speed that is a stop
_SHORTEST_NEUTRAL = sp.SHORTEST_NEUTRAL   # [s] sp.brakes_to_a_stop and the selector's stops
_SHORTEST_GEAR_HOLD = sp.SHORTEST_GEAR_HOLD   # [s] sp.select_gear's hold before a return

# ----------------------------------------------------------------------------- the model's code
# Every equation of SP comes from codegen: the modes ``traction`` and ``braking`` of
# generated/sp_inverse_compiled.py, the fuel flow and the wheel force of generated/sp_compiled.py,
# each module on its own parameter row per case (its PARAMS and derived parameters, read
# through its named indices).
# (tests/test_sweep_batch.py checks that these are SP's modes and that both modules agree)
_TRACTION, _BRAKING = "traction", "braking"
#: p_i and A_eff in the output of traction_solve (its solved states, then its inputs)
_TRACTION_P_I = _inv.MODES[_TRACTION]["solved"].index("p_i")
_TRACTION_A_EFF = len(_inv.MODES[_TRACTION]["solved"]) + _inv.MODES[_TRACTION]["free"].index("A_eff")
_V, _P_I = _inv.X_v, _inv.X_p_i
_A_MIN, _A_MAX = _inv.P_throttle_area_min, _inv.P_throttle_area_max
_P_AMB, _HOLD, _FINAL_DRIVE = _inv.P_ambient_pressure, _inv.P_brake_hold_force, _inv.P_final_drive_ratio
_DECLUTCH = _inv.P_declutch_speed
#: rows of a case's scratch array ``S`` (the generated functions work on arrays)
_N_SCRATCH_ROWS = 5
_X, _HT, _HB, _OUT, _U = range(_N_SCRATCH_ROWS)
_SCRATCH_WIDTH = max(len(_inv.STATES), len(_inv.HELD), len(_fwd.INPUTS), 2)


@numba.njit(cache=True, fastmath=True)
def _at(v, p, S):
    """The state vector (v, p_i) in the scratch row for it."""
    x = S[_X]
    x[_V] = v
    x[_P_I] = p
    return x


@numba.njit(cache=True, fastmath=True)
def _traction_held(ratio, S):
    h = S[_HT]
    h[_inv.H_brake_force] = 0.0
    h[_inv.H_drive_ratio] = ratio
    h[_inv.H_road_grade] = 0.0         # level road: a grade runs on the engine
    h[_inv.H_road_grade_d1] = 0.0
    return h


@numba.njit(cache=True, fastmath=True)
def _braking_held(area, ratio, S):
    h = S[_HB]
    h[_inv.H_A_eff] = area
    h[_inv.H_drive_ratio] = ratio
    h[_inv.H_road_grade] = 0.0
    return h


@numba.njit(cache=True, fastmath=True)
def _traction(y0, y1, y2, ratio, P, Y, S):
    """Mode ``traction`` on the reference (y0, y1, y2): manifold pressure and throttle area."""
    Y[0, 0], Y[0, 1], Y[0, 2] = y0, y1, y2
    o = S[_OUT]
    _inv.traction_solve(S[_X], Y, _traction_held(ratio, S), P, o)
    return o[_TRACTION_P_I], o[_TRACTION_A_EFF]


@numba.njit(cache=True, fastmath=True)
def _accel_implied(v, p, ratio, P, Y, S):
    """dv/dt that state (v, p) implies with the brake released (traction's xi[1])."""
    o = S[_OUT]
    _inv.traction_xi(_at(v, p, S), Y, _traction_held(ratio, S), P, o)
    return o[1]


@numba.njit(cache=True, fastmath=True)
def _brake_force(v, a, p, ratio, P, Y, S):
    """Brake force that makes (v, p) follow acceleration a (mode ``braking``). [N]"""
    Y[0, 0], Y[0, 1] = v, a
    o = S[_OUT]
    _inv.braking_inputs(_at(v, p, S), Y, _braking_held(0.0, ratio, S), P, o)
    return o[0]


@numba.njit(cache=True, fastmath=True)
def _manifold_step(p, h, v_mid, area, ratio, P, Y, S):
    """One exponential Rosenbrock-Euler step of the zero dynamics of mode ``braking``
    (dp_i/dt at the throttle ``area``), the speed frozen at the sub-step's midpoint."""
    Y[0, 0] = v_mid
    x, hb, o = _at(v_mid, p, S), _braking_held(area, ratio, S), S[_OUT]
    _inv.braking_eta_rate(x, Y, hb, P, o)
    f = o[0]
    _inv.braking_zd_jacobian(x, Y, hb, P, o)
    z = o[0] * h
    phi1 = 1.0 + z / 2.0 + z * z / 6.0 + z * z * z / 24.0 if abs(z) < 1e-3 else math.expm1(z) / z
    return p + h * phi1 * f


@numba.njit(cache=True, fastmath=True)
def _fuel_rate(v, p, ratio, Pf, S):
    """The fuel flow with the idle floor (the forward model's; ``Pf`` its parameter row). [kg/s]"""
    u = S[_U]
    u[_fwd.U_A_eff] = 0.0               # the flow does not depend on the inputs but the ratio
    u[_fwd.U_brake_force] = 0.0
    u[_fwd.U_drive_ratio] = ratio
    u[_fwd.U_road_grade] = 0.0
    return _fwd.fuel_rate(0, _at(v, p, S), u, Pf)


@numba.njit(cache=True, fastmath=True)
def _hermite(s, dt, a0, a1, b0, b1):
    """Cubic Hermite value at fraction s of an interval from values a0, b0 and slopes a1, b1."""
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * a0 + h10 * dt * a1 + h01 * b0 + h11 * dt * b1


#: sp.select_gear's rule (sp.shift_rule, on arrays of shift speeds [km/h]), compiled into the
#: kernel and cached with it. Not cached by itself: numba keeps a function's cache next to its
#: source, and a host may have deleted the folder that an FMU's invdyn.sp was imported from by
#: the time this module is (another FMU's package copy); numba then refuses to cache it at all
_select_gear = numba.njit(fastmath=True)(sp.shift_rule)


@numba.njit(cache=True, fastmath=True)
def _wide_open(v, p, h_total, nsub, ratio, P, Y, S):
    """Integrate (v, p) forward at wide-open throttle over h_total: explicit midpoint in v,
    exponential Rosenbrock-Euler in p (the stiff state), nsub sub-steps."""
    h = h_total / nsub
    a_max = P[_A_MAX]
    for _ in range(nsub):
        a1 = _accel_implied(v, p, ratio, P, Y, S)
        vm = v + 0.5 * h * a1
        pn = _manifold_step(p, h, vm, a_max, ratio, P, Y, S)
        v = v + h * _accel_implied(vm, 0.5 * (p + pn), ratio, P, Y, S)
        p = pn
    return v, p


@numba.njit(cache=True, fastmath=True)
def _blend_ref(k, j, vd0, vd1, vd2, e0, e1, S0, S1, S2, dt):
    """v_d plus the blend (e0 + e1 s) S(s / T) at grid k, j grid steps after the blend's start."""
    if j < 0 or j >= S0.shape[0]:
        return vd0[k], vd1[k], vd2[k]
    s = j * dt
    pe = e0 + e1 * s
    return (vd0[k] + pe * S0[j], vd1[k] + e1 * S0[j] + pe * S1[j],
            vd2[k] + 2.0 * e1 * S1[j] + pe * S2[j])


@numba.njit(cache=True, fastmath=True)
def _can_rejoin(k, n, e0, e1, ratio, P, Y, S, vd0, vd1, vd2, S0, S1, S2, dt):
    """The rejoin test at a saturated grid point: does the throttle path along a blend
    from the present state stay below wide open for the whole rejoin time? Returns the
    verdict and the number of inversions it took."""
    hi = min(n, k + S0.shape[0])
    for kk in range(k, hi):
        y0, y1, y2 = _blend_ref(kk, kk - k, vd0, vd1, vd2, e0, e1, S0, S1, S2, dt)
        p_tr, A = _traction(y0, y1, y2, ratio, P, Y, S)
        if A > P[_A_MAX] or p_tr >= P[_P_AMB]:
            return False, kk - k + 1
    return True, hi - k


@numba.njit(cache=True, fastmath=True)
def _brake_steps(p, f0, nsub, dt, py0, py1, y0, y1, area, ratio, P, Y, S, want_mid):
    """The manifold pressure over the fraction [f0, 1] of a grid step at the closed throttle
    (or ``area``): ``nsub`` exponential Rosenbrock-Euler sub-steps, v on the reference's cubic
    Hermite between the grid points. With ``want_mid`` also p at the step's midpoint (fraction
    1/2): where a sub-step ends there, that value; else one extra part-step to it from the
    sub-step that spans it (off the path); NaN where f0 > 1/2 or not wanted. Returns (p at the end, p at the midpoint,
    extra part-steps)."""
    h = (1.0 - f0) * dt / nsub
    p_mid = np.nan
    extra = 0
    for q in range(nsub):
        s_lo = f0 + (1.0 - f0) * q / nsub
        s_hi = f0 + (1.0 - f0) * (q + 1) / nsub
        if not want_mid:
            pass
        elif s_lo == 0.5:
            p_mid = p
        elif s_lo < 0.5 < s_hi:
            vm = _hermite(0.5 * (s_lo + 0.5), dt, py0, py1, y0, y1)
            p_mid = _manifold_step(p, (0.5 - s_lo) * dt, vm, area, ratio, P, Y, S)
            extra += 1
        sm = f0 + (1.0 - f0) * (q + 0.5) / nsub
        vm = _hermite(sm, dt, py0, py1, y0, y1)
        p = _manifold_step(p, h, vm, area, ratio, P, Y, S)
    return p, p_mid, extra


@numba.njit(cache=True, fastmath=True)
def _held_brake_force(y0, y1, p, ratio, gear, P, Y, S):
    """Brake force on the reference (y0, y1) at manifold pressure p, as the engine reports it:
    at rest in neutral at least the holding force, never negative. [N]"""
    F = _brake_force(y0, y1, p, ratio, P, Y, S)
    if gear == 0 and y0 <= 0.0 and F < P[_HOLD]:
        F = P[_HOLD]
    return max(F, 0.0)


@numba.njit(cache=True, fastmath=True)
def _brake_force_mid(exact, m0, m1, py0, py1, py2, y0, y1, y2, dt, p, ratio, gear, P, Y, S):
    """The brake force at a step's midpoint as the engine takes it: on the reference's cubic
    Hermite between the grid points, on the exact reference (m0, m1) while a blend is active
    (the hold at rest switches on the sign of v there, so the two must not be mixed). [N]"""
    if exact:
        return _held_brake_force(m0, m1, p, ratio, gear, P, Y, S)
    return _held_brake_force(_hermite(0.5, dt, py0, py1, y0, y1), _hermite(0.5, dt, py1, py2, y1, y2), p,
                             ratio, gear, P, Y, S)


#: Rows of the kernel's per-case trace over the grid (``run_kernel(..., trace=True)``).
TRACE_ROWS = ("v", "p_i", "gear", "phase", "A_eff", "brake_force", "accel", "A_eff_mid", "brake_force_mid")
#: Columns of the kernel's per-case counters.
COUNT_NAMES = ("exponential_steps", "wide_open_substeps", "rhs_evaluations", "inversions", "blends")


@numba.njit(cache=True, parallel=True, fastmath=True)
def _march(pp, pf, idle, ratios, ups, downs, ngears, dt, vd0, vd1, vd2, vm0, vm1, vm2, vc, lower, upper,
           S0, S1, S2, Sm0, Sm1, Sm2, substeps,
           fuel_out, dist_out, dev_out, excess_out, flag_out, brake_out, sat_out, count_out, trace):
    """The engine's phase logic on the grid, specialised to SP, one case per (parallel) loop iteration.

    Phases as in :mod:`invdyn.inverse`: THROTTLE (v = reference, static inverse), BRAKE
    (closed throttle, or the idle area in neutral; p integrated), SATURATED (wide open,
    (v, p) integrated forward, rejoin tested at each grid point as the engine does).
    ``vm*`` and ``Sm*`` are the smoothed cycle and the blend tables at the step midpoints:
    with ``trace`` the inputs there are recorded for the step means (rows ``TRACE_ROWS``).
    """
    ncase = pp.shape[0]
    n = vd0.shape[0]
    nS = S0.shape[0]
    nSm = Sm0.shape[0]
    want_mid = trace.shape[0] > 0       # the inputs at the step midpoints only for a trace
    for i in numba.prange(ncase):
        P = pp[i]
        ng = ngears[i]
        up = ups[i]
        down = downs[i]
        Pf = pf[i]
        p_idle, A_idle = idle[i, 0], idle[i, 1]
        declutch = P[_DECLUTCH]
        a_min, a_max, pa = P[_A_MIN], P[_A_MAX], P[_P_AMB]
        Y = np.zeros((1, 3))                # the reference and scratch rows the generated code works on
        S = np.zeros((_N_SCRATCH_ROWS, _SCRATCH_WIDTH))
        sat_sub = 8 * substeps
        # the driver's wish from v_d, not a blend, and whether he brakes to a stop (as
        # sp.brakes_to_a_stop: v_d comes to rest before he wants drive again, and he does not
        # for SHORTEST_NEUTRAL); he does not declutch that soon after engaging either (stops_at)
        wants = np.empty(n, dtype=np.bool_)
        stopping = np.empty(n, dtype=np.bool_)
        ahead = False
        k_want = n + n                  # the next grid point where he wants drive
        for k in range(n - 1, -1, -1):
            # at rest and at cruise v_d repeats itself exactly, and so does the wish
            if k == n - 1 or vd0[k] != vd0[k + 1] or vd1[k] != vd1[k + 1]:
                wants[k] = _fwd.wheel_force(vd0[k], vd1[k], 0.0, Pf) > 0.0
            else:
                wants[k] = wants[k + 1]
            if wants[k]:
                ahead = False
                k_want = k
            elif vd0[k] <= _STOP_SPEED:
                ahead = True
            stopping[k] = ahead and (k_want - k) * dt >= _SHORTEST_NEUTRAL - 1e-9
        engaged_at = -1e300
        left_gear, shifted_at = -1, -1e300      # the gear before the current one, and when it left
        # state
        gear = 0
        braking = True                  # BRAKE phase (closed throttle or idle area in neutral)
        sat = False                     # SATURATED phase (wide-open throttle, v its own state)
        p = p_idle
        v = 0.0
        b_on = False
        b_k0 = 0
        b_e0 = 0.0
        b_e1 = 0.0
        flag = 0
        fuel = 0.0
        dist = 0.0
        dev = 0.0
        excess = 0.0
        nbrake = 0
        nsat = 0
        n_exp = 0                       # exponential sub-steps of p in brake phases
        n_wo = 0                        # wide-open sub-steps of (v, p)
        n_inv = 0                       # evaluations of the static traction inverse
        n_blend = 0
        prev_f = 0.0
        prev_v = 0.0
        prev_p = 0.0
        prev_ratio = 0.0
        py0 = 0.0
        py1 = 0.0
        py2 = 0.0
        pA = 0.0
        pp_tr = 0.0
        c_y0 = c_y1 = c_y2 = c_ratio = c_p = c_A = np.nan      # traction cache
        s_pin = s_y0 = s_y1 = s_py0 = s_py1 = s_area = s_ratio = s_pout = s_pmid = np.nan   # brake-step cache
        for k in range(n):
            # reference at the midpoint of (t_{k-1}, t_k) with the blend active over that step
            m_0 = m_1 = m_2 = 0.0
            m_blend = False
            if k > 0 and want_mid:
                m_0, m_1, m_2 = vm0[k - 1], vm1[k - 1], vm2[k - 1]
                if b_on and 0 <= k - 1 - b_k0 < nSm:
                    m_blend = True
                    jm = k - 1 - b_k0
                    pe = b_e0 + b_e1 * (jm + 0.5) * dt
                    m_0, m_1, m_2 = (m_0 + pe * Sm0[jm], m_1 + b_e1 * Sm0[jm] + pe * Sm1[jm],
                                     m_2 + 2.0 * b_e1 * Sm1[jm] + pe * Sm2[jm])
            # reference at k with the active blend
            y0, y1, y2 = vd0[k], vd1[k], vd2[k]
            if b_on:
                j = k - b_k0
                if 0 <= j < nS:
                    y0, y1, y2 = _blend_ref(k, j, vd0, vd1, vd2, b_e0, b_e1, S0, S1, S2, dt)
                else:
                    b_on = False
            ratio = 0.0 if gear == 0 else ratios[i, gear - 1] * P[_FINAL_DRIVE]
            check_rejoin = False
            A_mid = F_mid = np.nan      # the inputs at the midpoint of (t_{k-1}, t_k)
            # (a) arrive at t_k in the current phase and gear
            if k > 0:
                if sat:
                    v, p = _wide_open(v, p, dt, sat_sub, ratio, P, Y, S)
                    n_wo += sat_sub
                    A_mid, F_mid = a_max, 0.0
                    check_rejoin = True
                elif not braking:
                    # a constant reference (cruise: v_d = v_c exactly) gives the same inverse:
                    # reuse it (exact, the same inputs give the same numbers)
                    if y0 == c_y0 and y1 == c_y1 and y2 == c_y2 and ratio == c_ratio:
                        p_tr, A = c_p, c_A
                    else:
                        p_tr, A = _traction(y0, y1, y2, ratio, P, Y, S)
                        n_inv += 1
                        c_y0, c_y1, c_y2, c_ratio, c_p, c_A = y0, y1, y2, ratio, p_tr, A
                    if not want_mid:
                        pass
                    elif m_0 == y0 and m_1 == y1 and m_2 == y2:
                        A_mid, F_mid = A, 0.0
                    else:
                        A_mid, F_mid = _traction(m_0, m_1, m_2, ratio, P, Y, S)[1], 0.0
                        n_inv += 1
                    if A > a_max or p_tr >= pa:     # wide open inside (t_{k-1}, t_k]
                        # A grows steeply towards wide open: bisect for the switch time on the
                        # reference interpolated between the grid points (the engine bisects on its path)
                        lo, hi = 0.0, 1.0
                        v, p = py0, pp_tr
                        for _ in range(30):
                            mid = 0.5 * (lo + hi)
                            m0_, m1_, m2_ = (_hermite(mid, dt, py0, py1, y0, y1), _hermite(mid, dt, py1, py2, y1, y2),
                                             py2 + mid * (y2 - py2))
                            pm, Am = _traction(m0_, m1_, m2_, ratio, P, Y, S)
                            if Am > a_max or pm >= pa:
                                hi = mid
                            else:
                                lo, v, p = mid, m0_, pm
                        n_inv += 30
                        if lo < 0.5:         # the midpoint is at wide open
                            A_mid, F_mid = a_max, 0.0
                        v, p = _wide_open(v, p, (1.0 - lo) * dt, sat_sub, ratio, P, Y, S)
                        n_wo += sat_sub
                        sat = True
                        check_rejoin = True
                    elif A < a_min:           # the throttle closes inside (t_{k-1}, t_k]
                        frac = (pA - a_min) / (pA - A) if pA - A > 0.0 else 0.0
                        frac = min(max(frac, 0.0), 1.0)
                        p = pp_tr + frac * (p_tr - pp_tr)
                        p, p_half, extra = _brake_steps(p, frac, substeps, dt, py0, py1, y0, y1, a_min, ratio, P, Y, S, want_mid)
                        n_exp += substeps + extra
                        if not math.isnan(p_half):  # the midpoint is in the brake phase
                            A_mid = a_min
                            F_mid = _brake_force_mid(m_blend, m_0, m_1, py0, py1, py2, y0, y1, y2, dt, p_half,
                                                     ratio, gear, P, Y, S)
                        braking = True
                    else:
                        p, pA, pp_tr = p_tr, A, p_tr
                else:
                    area = A_idle if gear == 0 else a_min
                    # at rest or at a steady state the step repeats itself: reuse it (exact)
                    if p == s_pin and y0 == s_y0 and y1 == s_y1 and py0 == s_py0 and py1 == s_py1 \
                            and area == s_area and ratio == s_ratio:
                        p, p_half = s_pout, s_pmid
                    else:
                        s_pin, s_y0, s_y1, s_py0, s_py1, s_area, s_ratio = p, y0, y1, py0, py1, area, ratio
                        p, p_half, extra = _brake_steps(p, 0.0, substeps, dt, py0, py1, y0, y1, area, ratio, P, Y, S, want_mid)
                        n_exp += substeps + extra
                        s_pout, s_pmid = p, p_half
                    if want_mid:
                        A_mid = area
                        F_mid = _brake_force_mid(m_blend, m_0, m_1, py0, py1, py2, y0, y1, y2, dt, p_half,
                                                 ratio, gear, P, Y, S)
                    if gear != 0 and _brake_force(y0, y1, p, ratio, P, Y, S) < -_RELEASE:
                        # released inside (t_{k-1}, t_k]: the state is continuous, throttle from here
                        if b_on:        # a blend still active continues from its value now
                            j = k - b_k0
                            s = j * dt
                            e0 = (b_e0 + b_e1 * s) * S0[j]
                            e1 = b_e1 * S0[j] + (b_e0 + b_e1 * s) * S1[j]
                            b_k0, b_e0, b_e1 = k, e0, e1
                            y2 = vd2[k]
                        braking = False
                        p_tr, A = _traction(y0, y1, y2, ratio, P, Y, S)
                        n_inv += 1
                        if A > a_max or p_tr >= pa:
                            sat = True
                            v = y0
                            check_rejoin = True
                        else:
                            p, pA, pp_tr = p_tr, max(A, a_min), p_tr
            if not sat:
                v = y0
            # (b) the gear decision at t_k
            stops = stopping[k] and k * dt >= engaged_at + _SHORTEST_NEUTRAL - 1e-9
            blocked = left_gear if k * dt - shifted_at < _SHORTEST_GEAR_HOLD - 1e-9 else -1
            new = _select_gear(gear, 3.6 * v, braking, wants[k], stops, ng, up, down, declutch, blocked)
            if new != gear:
                if gear == 0:
                    engaged_at = k * dt
                left_gear, shifted_at = gear, k * dt
                old = gear
                gear = new
                ratio = 0.0 if gear == 0 else ratios[i, gear - 1] * P[_FINAL_DRIVE]
                to_throttle = False
                if gear == 0:
                    braking = True
                elif sat:
                    to_throttle = False     # stays at wide open; the rejoin test follows
                elif not braking:
                    to_throttle = True
                elif old != 0 and _brake_force(y0, y1, p, ratio, P, Y, S) >= 0.0:
                    to_throttle = False
                else:
                    to_throttle = True
                if to_throttle:
                    braking = False
                    # blend: the reference passes through the state's output derivatives
                    e0 = y0 - vd0[k]
                    e1 = _accel_implied(y0, p, ratio, P, Y, S) - vd1[k]
                    if abs(e0) < _TINY * (1.0 + abs(vd0[k])) and abs(e1) < _TINY * (1.0 + abs(vd1[k])):
                        b_on = False
                        y0, y1, y2 = vd0[k], vd1[k], vd2[k]
                    else:
                        b_on, b_k0, b_e0, b_e1 = True, k, e0, e1
                        n_blend += 1
                        y0, y1, y2 = _blend_ref(k, 0, vd0, vd1, vd2, e0, e1, S0, S1, S2, dt)
                    p_tr, A = _traction(y0, y1, y2, ratio, P, Y, S)
                    n_inv += 1
                    if A > a_max or p_tr >= pa:     # decided at the grid point: wide open from here
                        sat = True
                        v = y0
                        check_rejoin = True
                    elif A < a_min:           # decided at the grid point: brake from here, state kept
                        braking = True
                    else:
                        p, pA, pp_tr = p_tr, A, p_tr
            # (c) at wide open: rejoin along a blend if the throttle path allows it, else stay
            if sat and check_rejoin:
                e0 = v - vd0[k]
                e1 = _accel_implied(v, p, ratio, P, Y, S) - vd1[k]
                tiny = abs(e0) < _TINY * (1.0 + abs(vd0[k])) and abs(e1) < _TINY * (1.0 + abs(vd1[k]))
                if tiny:
                    e0 = e1 = 0.0
                ok, tried = _can_rejoin(k, n, e0, e1, ratio, P, Y, S, vd0, vd1, vd2, S0, S1, S2, dt)
                n_inv += tried
                if ok:
                    sat = False
                    b_on, b_k0, b_e0, b_e1 = (not tiny), k, e0, e1
                    if not tiny:
                        n_blend += 1
                    y0, y1, y2 = _blend_ref(k, 0, vd0, vd1, vd2, e0, e1, S0, S1, S2, dt)
                    p_tr, A = _traction(y0, y1, y2, ratio, P, Y, S)
                    n_inv += 1
                    if A < a_min:
                        braking = True
                    else:
                        p, pA, pp_tr = p_tr, A, p_tr
                    v = y0
            if not (v == v) or not (p == p):
                flag = 1                    # not finite: leave it to the engine
                break
            if braking:
                nbrake += 1
            if sat:
                nsat += 1
            # (d) outputs at t_k
            if k == 0 or v != prev_v or p != prev_p or ratio != prev_ratio:      # else as at k - 1 (exact)
                f = _fuel_rate(v, p, ratio, Pf, S)
            else:
                f = prev_f
            if k > 0:
                fuel += 0.5 * (f + prev_f) * dt
                dist += 0.5 * (v + prev_v) * dt
            prev_f, prev_v, prev_p, prev_ratio = f, v, p, ratio
            if sat:
                py0, py1, py2 = v, _accel_implied(v, p, ratio, P, Y, S), 0.0
            else:
                py0, py1, py2 = y0, y1, y2
            if trace.shape[0]:
                trace[i, 0, k] = v
                trace[i, 1, k] = p
                trace[i, 2, k] = gear
                trace[i, 3, k] = 2 if sat else (1 if braking else 0)
                if sat:
                    trace[i, 4, k], trace[i, 5, k] = a_max, 0.0
                elif braking:
                    trace[i, 4, k] = A_idle if gear == 0 else a_min
                    trace[i, 5, k] = _held_brake_force(y0, y1, p, ratio, gear, P, Y, S)
                else:
                    trace[i, 4, k], trace[i, 5, k] = pA, 0.0
                trace[i, 6, k] = py1
                if k > 0:
                    trace[i, 7, k - 1] = A_mid
                    trace[i, 8, k - 1] = F_mid
                trace[i, 7, k] = np.nan
                trace[i, 8, k] = np.nan
            d = abs(v - vc[k])
            if d > dev:
                dev = d
            ex = max(lower[k] - v, v - upper[k], 0.0)
            if ex > excess:
                excess = ex
        fuel_out[i] = fuel
        dist_out[i] = dist
        dev_out[i] = dev
        excess_out[i] = excess
        flag_out[i] = flag
        brake_out[i] = nbrake
        sat_out[i] = nsat
        count_out[i, 0] = n_exp
        count_out[i, 1] = n_wo
        count_out[i, 2] = n_exp + 2 * n_wo
        count_out[i, 3] = n_inv
        count_out[i, 4] = n_blend


# ----------------------------------------------------------------------------- Python side
@dataclass
class BatchResult:
    """Per-case results of :func:`simulate_inverse_batch` (arrays over the cases).

    Attributes
    ----------
    fuel_mass : fuel burnt over the cycle [kg]
    distance : distance travelled [m]
    fuel_l_per_100km : fuel consumption [L/100 km]
    max_deviation : largest |v - v_cycle| on the grid [m/s]
    band_excess : largest distance beyond the cycle's tolerance band, 0 inside [m/s]
    saturation_time : time at wide-open throttle (solo cases only; batch cases have none) [s]
    engine : "batch" or "solo" per case (solo: the batch path could not compute it)
    flags : why a case went solo ("ok" for batch cases, "saturated", "invalid")
    errors : per case, None or the one-line reason it has no result (NaN figures)
    brake_points : grid points in brake phases
    wall_time : seconds for the whole batch, and per case (solo runs: their own) [s]
    """

    fuel_mass: np.ndarray
    distance: np.ndarray
    fuel_l_per_100km: np.ndarray
    max_deviation: np.ndarray
    band_excess: np.ndarray
    saturation_time: np.ndarray
    engine: list
    flags: list
    errors: list
    brake_points: np.ndarray
    wall_time: float
    case_time: np.ndarray


def _blend_tables(dt: float, T: float, offset: float = 0.0):
    """S(x), S'(x)/T, S''(x)/T^2 at x = (j + offset) dt / T for j = 0, 1, ... while x <= 1
    (offset 0: the grid points after a blend's start; 1/2: the step midpoints)."""
    m = max(int(np.floor(T / dt - offset + 1e-9)) + 1, 0)
    x = (np.arange(m) + offset) * dt / T
    return (smooth_step_down(x, 0), smooth_step_down(x, 1) / T, smooth_step_down(x, 2) / T**2)


def case_table(params: list) -> tuple:
    """Kernel arrays from a list of SPParams: (pp, pf, idle, ratios, ups, downs, ngears, invalid).

    ``pp``, ``pf``: one row per case, the parameter arrays of the generated inverse and forward
    code (:func:`invdyn.forward_kernel.param_vector`); ``idle``: the idle
    manifold pressure [Pa] and throttle area [m2] (sp.idle_state; NaN where that is invalid,
    a closed throttle that lets more air through than idle needs, flagged in ``invalid``)."""
    n = len(params)
    pp = np.array([param_vector(P, _inv) for P in params]).reshape(n, _inv.N_PARAMS + _inv.N_DERIVED)
    pf = np.array([param_vector(P, _fwd) for P in params]).reshape(n, _fwd.N_PARAMS + _fwd.N_DERIVED)
    idle = np.full((n, 2), np.nan)
    invalid = np.zeros(n, dtype=bool)
    for i, P in enumerate(params):
        try:
            idle[i] = sp.MODEL.hybrid.idle_state(P)[1:]
        except ValueError:
            invalid[i] = True
    ng = np.array([P.n_gears for P in params], dtype=np.int64)
    width = int(ng.max()) if n else 1
    ratios = np.zeros((n, width))
    ups = np.full((n, max(width - 1, 1)), np.inf)
    downs = np.full((n, max(width - 1, 1)), -np.inf)
    for i, P in enumerate(params):
        ratios[i, : P.n_gears] = P.gear_ratios
        ups[i, : P.n_gears - 1] = P.upshift_speeds
        downs[i, : P.n_gears - 1] = P.downshift_speeds
    return pp, pf, idle, ratios, ups, downs, ng, invalid


def _midpoints(f, f1, f2, h):
    """Quintic Hermite interpolant at the midpoint of each grid step from f, f' and f'' at both
    ends (exact for polynomials of degree 5)."""
    return (0.5 * (f[:-1] + f[1:]) + (5.0 / 32.0) * h * (f1[:-1] - f1[1:])
            + (h * h / 64.0) * (f2[:-1] + f2[1:]))


class BatchGrid:
    """The shared part of a batch on one cycle: grid, smoothed cycle (at the grid points and at
    the step midpoints, where the inputs are taken for the step means), band, blend tables.

    It depends on (cycle, a, dt) only; :func:`shared_grid` keeps recent ones. Its arrays are
    read by the kernel and shared between calls: do not modify them.
    """

    def __init__(self, cycle: Cycle, a: float = 5.0, dt: float = 0.1, rejoin_time: float = _SP_REJOIN):
        if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
            raise ValueError(f"dt must be in (0, 1] s, got {dt}")
        if cycle.gear is not None or cycle.road_grade is not None:
            raise ValueError(f"{cycle.name} {'prescribes its gears' if cycle.gear is not None else 'has a road grade'}, "
                             f"and the compiled kernel has the gear selector on level road only: run it with "
                             f"invdyn.inverse.simulate_inverse")
        self.cycle, self.a, self.dt, self.rejoin_time = cycle, a, dt, rejoin_time
        cyc = with_rest_at_ends(cycle, a)
        self.lead_cycle = cyc
        driver = ImplicitDriver(cyc.time, cyc.speed, a)
        n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
        self.t = np.arange(n) * dt
        Y = driver.derivatives(self.t, 4)
        self.vd0, self.vd1, self.vd2 = (np.ascontiguousarray(x) for x in Y[:3])
        # at the midpoints t_k + dt/2: quintic Hermite from the grid (each derivative from itself
        # and the next two; error about dt^6 |v_d^(r+6)| / 46080, round-off at dt = 0.1 s), at a
        # tenth of the cost of evaluating the driver there (which the engine does between grid points)
        self.vm0, self.vm1, self.vm2 = (_midpoints(Y[r], Y[r + 1], Y[r + 2], dt) for r in range(3))
        self.vc = np.ascontiguousarray(cyc.speed_at(self.t))
        self.lower, self.upper = (np.ascontiguousarray(x) for x in tolerance_band(cyc, self.t))
        self.S0, self.S1, self.S2 = (np.ascontiguousarray(x) for x in _blend_tables(dt, rejoin_time))
        self.Sm0, self.Sm1, self.Sm2 = (np.ascontiguousarray(x) for x in _blend_tables(dt, rejoin_time, 0.5))


_GRIDS: OrderedDict = OrderedDict()     # (id(cycle), a, dt) -> BatchGrid, most recent last
_GRIDS_KEPT = 8


def shared_grid(cycle: Cycle, a: float = 5.0, dt: float = 0.1) -> BatchGrid:
    """The :class:`BatchGrid` of (cycle, a, dt), built on first use and kept for the next calls.

    A cycle is immutable (a frozen dataclass with read-only arrays), so its grid depends only
    on the cycle object, a and dt. The grid holds the cycle, so the id in the key cannot be
    reused while the entry lives; the last few grids are kept.
    """
    key = (id(cycle), float(a), float(dt))
    grid = _GRIDS.get(key)
    if grid is None or grid.cycle is not cycle:
        grid = BatchGrid(cycle, a, dt)
        _GRIDS[key] = grid
        while len(_GRIDS) > _GRIDS_KEPT:
            _GRIDS.popitem(last=False)
    else:
        _GRIDS.move_to_end(key)
    return grid


def set_threads(n: int | None):
    """Threads of the batch kernel (numba's thread pool; None: all it has)."""
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None
                          else max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


def run_kernel(grid: BatchGrid, params: list, substeps: int = 2, trace: bool = False):
    """Run the compiled kernel on SPParams ``params``; raw per-case arrays.

    Returns fuel [kg], distance [m], max |v - v_c| [m/s], band excess [m/s], flags, brake and
    saturated grid points, the trace and the counters (cases, ``COUNT_NAMES``): the brake
    phases' exponential sub-steps, the wide-open sub-steps, the right-hand-side evaluations of
    both (one of dp/dt per exponential step, two of (dv/dt, dp/dt) per wide-open sub-step),
    the evaluations of the traction inverse and the blends started. With ``trace`` the trace is
    an array (cases, ``len(TRACE_ROWS)``, grid) of v [m/s], p_i [Pa], gear, phase (0 throttle,
    1 brake, 2 saturated), A_eff [m2], brake force [N] and the reference acceleration (the
    model's at wide open) [m/s2] at the grid points, and A_eff and the brake force at the
    midpoint of the step that starts there (NaN at the last point); else an empty array.
    """
    pp, pf, idle, ratios, ups, downs, ng, invalid = case_table(params)
    n = len(params)
    out = [np.zeros(n) for _ in range(4)] + [np.zeros(n, dtype=np.int64) for _ in range(3)]
    counts = np.zeros((n, len(COUNT_NAMES)), dtype=np.int64)
    rows = len(TRACE_ROWS)
    tr = np.zeros((n, rows, len(grid.t)) if trace else (0, rows, 0))
    if n == 1 and numba.get_num_threads() > 1:
        # one case runs on one thread: waking the pool only adds latency (ms on a busy machine)
        threads = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            _march(pp, pf, idle, ratios, ups, downs, ng, grid.dt, grid.vd0, grid.vd1, grid.vd2, grid.vm0, grid.vm1, grid.vm2,
                   grid.vc, grid.lower, grid.upper, grid.S0, grid.S1, grid.S2, grid.Sm0, grid.Sm1, grid.Sm2,
                   int(substeps), *out, counts, tr)
        finally:
            numba.set_num_threads(threads)
    elif n:
        _march(pp, pf, idle, ratios, ups, downs, ng, grid.dt, grid.vd0, grid.vd1, grid.vd2, grid.vm0, grid.vm1, grid.vm2,
               grid.vc, grid.lower, grid.upper, grid.S0, grid.S1, grid.S2, grid.Sm0, grid.Sm1, grid.Sm2,
               int(substeps), *out, counts, tr)
    out[4][invalid] = INVALID
    return out + [tr, counts]


def simulate_inverse_batch(cycle: Cycle, params: list, *, a: float = 5.0, dt: float = 0.1, substeps: int = 2,
                           fallback: bool = True, grid: BatchGrid | None = None) -> BatchResult:
    """Inverse simulation of SP over ``cycle`` for every parameter set in ``params``.

    Parameters
    ----------
    cycle : the drive cycle.
    params : list of :class:`invdyn.sp.SPParams`.
    a : tracking time constant of the implicit driver. [s]
    dt : grid step. [s]
    substeps : exponential sub-steps of the manifold pressure per grid step in brake phases.
    fallback : rerun each case the batch path cannot compute (saturation, invalid idle) with
        :func:`invdyn.inverse.simulate_inverse`; else such cases stay NaN.
    grid : a prepared :class:`BatchGrid` for this cycle, a and dt (reused across calls).
    """
    for P in params:
        if type(P) is not sp.SPParams:
            raise TypeError(f"the batch path takes SPParams only, got {type(P).__name__}")
    started = _time.perf_counter()
    grid = grid or BatchGrid(cycle, a, dt)
    fuel, dist, dev, excess, flags, nbrake, nsat = run_kernel(grid, params, substeps)[:7]
    n = len(params)
    density = np.array([P.fuel_density for P in params])
    with np.errstate(divide="ignore", invalid="ignore"):
        l100 = fuel / density / (dist / 1e5)
    batch_time = _time.perf_counter() - started
    engine = ["batch"] * n
    sat = nsat * dt
    case_time = np.full(n, batch_time / max(n, 1))
    flag_names = [FLAG_NAMES[int(f)] for f in flags]
    errors = [None] * n
    for i in np.flatnonzero(flags != OK):
        if not fallback or flags[i] == INVALID:
            fuel[i] = dist[i] = l100[i] = dev[i] = excess[i] = sat[i] = np.nan
            if flags[i] == INVALID:
                try:
                    sp.idle_state(params[i])
                    errors[i] = "invalid idle operating point"
                except ValueError as exc:
                    errors[i] = str(exc)
            continue
        t0 = _time.perf_counter()
        try:
            r = simulate_inverse(cycle, params[i], a=a, dt=dt)
        except (ValueError, RuntimeError) as exc:
            fuel[i] = dist[i] = l100[i] = dev[i] = excess[i] = sat[i] = np.nan
            errors[i] = str(exc)
            engine[i] = "solo"
            continue
        finally:
            case_time[i] = _time.perf_counter() - t0
        fuel[i], dist[i] = r.fuel_mass[-1], r.distance[-1]
        l100[i] = fuel_per_100km(fuel[i], dist[i], params[i].fuel_density)
        vc = with_rest_at_ends(cycle, a).speed_at(r.t)
        dev[i] = float(np.max(np.abs(r.v - vc)))
        excess[i] = r.stats["tracking"].max_excess
        sat[i] = r.stats["modes"]["saturated"] * dt
        nbrake[i] = r.stats["modes"]["brake"]
        engine[i] = "solo"
    return BatchResult(fuel_mass=fuel, distance=dist, fuel_l_per_100km=l100, max_deviation=dev, band_excess=excess,
                       saturation_time=sat, engine=engine, flags=flag_names, errors=errors, brake_points=nbrake,
                       wall_time=_time.perf_counter() - started, case_time=case_time)


# ----------------------------------------------------------------------------- one case, whole result
def simulate_inverse_compiled(cycle: Cycle, params=None, *, a: float = 5.0, dt: float = 0.1,
                              grid: BatchGrid | None = None, substeps: int = 2) -> SimulationResult:
    """Inverse simulation of SP over ``cycle`` through the compiled kernel: the result of
    :func:`invdyn.inverse.simulate_inverse`, with its fields, notes and statistics.

    The kernel walks the engine's phases on the same grid with the fixed-step schemes of this
    module (module docstring: the differences are the switch times inside a grid step and the
    fixed-step brake and wide-open phases). A case it cannot finish (a non-finite state) or
    whose idle is invalid is rerun by the engine, and so is a cycle that prescribes its gears or
    has a road grade (the kernel has the selector on level road only); ``stats["engine"]`` says
    which ran (``"compiled"``, ``"hybrid inverse (fallback)"``, ``"hybrid inverse (prescribed gears)"`` or
    ``"hybrid inverse (road grade)"``).

    Parameters
    ----------
    cycle : the drive cycle.
    params : :class:`invdyn.sp.SPParams` (default: the stiff sedan); other models: TypeError.
    a : tracking time constant of the implicit driver. [s]
    dt : grid step. [s]
    grid : a prepared :class:`BatchGrid` of this cycle, a and dt; default :func:`shared_grid`.
    substeps : exponential sub-steps of the manifold pressure per grid step in brake phases
        (wide open: 8 times as many).
    """
    P = sp.SPParams() if params is None else params
    if type(P) is not sp.SPParams:
        raise TypeError(f"the compiled inverse takes SPParams only, got {type(P).__name__} "
                        f"(other power trains: invdyn.inverse.simulate_inverse)")
    started = _time.perf_counter()
    if cycle.gear is not None or cycle.road_grade is not None:     # the kernel: selector, level road
        r = simulate_inverse(cycle, P, a=a, dt=dt)
        r.stats.update(engine="hybrid inverse (prescribed gears)" if cycle.gear is not None else "hybrid inverse (road grade)",
                       wall_time=_time.perf_counter() - started)
        return r
    if grid is None:
        grid = shared_grid(cycle, a, dt)
    elif grid.cycle is not cycle or grid.a != a or grid.dt != dt or grid.rejoin_time != _SP_REJOIN:
        raise ValueError("grid was prepared for another cycle, a or dt")
    out = run_kernel(grid, [P], substeps, trace=True)
    flag, trace, counts = int(out[4][0]), out[7][0], out[8][0]
    if flag != OK:
        r = simulate_inverse(cycle, P, a=a, dt=dt)
        r.stats.update(engine="hybrid inverse (fallback)", fallback_reason=FLAG_NAMES[flag],
                       wall_time=_time.perf_counter() - started)
        return r
    return _result_from_trace(grid, P, trace, counts, substeps, started)


def _result_from_trace(grid: BatchGrid, P: sp.SPParams, trace, counts, substeps: int, started: float):
    """The :class:`SimulationResult` from one case's kernel trace and counters."""
    v, p_i, gear, phase, A_eff, brake_force, accel, A_mid, F_mid = trace
    gear = gear.astype(int)
    t, dt, a = grid.t, grid.dt, grid.a
    omega_e = sp.engine_speed_at(v, sp.total_ratio(gear, P), P)[0]
    F_wheel = np.where(gear > 0, sp.MODEL.hybrid.wheel_force(v, accel, 0.0, P) + brake_force, 0.0)
    fuel = sp.fuel_rate(omega_e, p_i, P)
    fuel_mass = np.concatenate([[0.0], np.cumsum(0.5 * (fuel[1:] + fuel[:-1]) * dt)])
    distance = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    saturations = saturation_intervals(t, np.abs(v - grid.vd0), phase == 2)
    notes = rest_notes(grid.lead_cycle, a)
    tracking = band_report(t, v, grid.lower, grid.upper)
    notes.append("tracking: " + tracking.summary())
    if saturations:
        worst = max(s.max_deviation for s in saturations)
        notes.append(f"throttle saturated at wide open in {len(saturations)} interval(s), "
                     f"largest speed deviation {worst * 3.6:.2f} km/h")
    n_exp, n_wo, n_rhs, n_inv, n_blend = (int(c) for c in counts)
    modes = np.bincount(phase.astype(np.intp), minlength=3)
    stats = {"engine": "compiled",
             "solver": (f"fixed-step exponential Rosenbrock-Euler, {substeps} substeps per grid step (brake); "
                        f"explicit midpoint in v with exponential Rosenbrock-Euler in p_i, {8 * substeps} "
                        f"substeps (wide open); static inverse elsewhere"),
             "ode_steps": n_exp + n_wo, "ode_rhs_evaluations": n_rhs, "ode_solves": 0,
             "exponential_steps": n_exp, "wide_open_substeps": n_wo, "inversions": n_inv,
             "blends": n_blend, "lockup_times": [], "grid_points": len(t), "model": "SP",
             "modes": {"throttle": int(modes[0]), "brake": int(modes[1]), "saturated": int(modes[2])},
             "tracking": tracking}
    result = SimulationResult(t=t.copy(), v_ref=grid.vd0.copy(), v=v, A_eff=A_eff, brake_force=brake_force, gear=gear,
                              omega_e=omega_e, p_i=p_i, F_wheel=F_wheel, fuel_rate=fuel, fuel_mass=fuel_mass,
                              distance=distance, A_eff_hold=step_means(A_eff, A_mid),
                              brake_force_hold=step_means(brake_force, F_mid), road_grade=np.zeros(len(t)),
                              road_grade_hold=np.zeros(len(t)), saturations=saturations, notes=notes, stats=stats)
    stats["wall_time"] = _time.perf_counter() - started
    return result
