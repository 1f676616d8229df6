"""The compiled forward step (invdyn.forward_kernel) against an independent integrator.

The oracle is LSODA (``tests/_lsoda_oracle.py``: ``integrate_with_stops`` for SP,
``integrate_fp`` for FP: scipy's solver with its own event location) at a tight tolerance, on
the numpy model functions rather than the generated scalar code; and the kernel itself with the
sub-step halved twice (its convergence).
"""
from __future__ import annotations

import numpy as np
import pytest

from invdyn import forward, fp, fp_forward, sp
import _lsoda_oracle as lsoda_oracle
from invdyn.forward_kernel import MAX_SUBSTEP

SP_P = sp.SPParams()
FP_P = fp.FPParams()

# a launch from rest, an upshift, full throttle, a brake to rest and a hold: every event
SCHEDULE = [(1.0, "idle", 2000.0, 0), (11.0, 6e-5, 0.0, 1), (19.0, 1.5e-4, 0.0, 2), (23.0, 3e-4, 0.0, 2),
            (27.0, "closed", 3000.0, 2), (40.0, "closed", 3000.0, 0)]
H = 0.2


def _inputs(t, P):
    for t_end, A, F, g in SCHEDULE:
        if t < t_end:
            break
    A = {"idle": sp.idle_state(P)[2], "closed": P.throttle_area_min}.get(A, A)
    return float(A), F, g


def _run_sp(max_substep):
    s = forward.SPForwardStepper(SP_P, max_substep=max_substep)
    out = []
    for k in range(int(SCHEDULE[-1][0] / H)):
        A, F, g = _inputs(k * H, SP_P)
        s.step(k * H, H, A, F, g)
        out.append(s.x.copy())
    return np.array(out)


def _oracle_sp():
    x = np.array([0.0, sp.idle_state(SP_P)[1], 0.0, 0.0])
    out = []
    for k in range(int(SCHEDULE[-1][0] / H)):
        A, F, g = _inputs(k * H, SP_P)

        def rhs(_, y, at_rest):
            r = lsoda_oracle.model_rhs(0.0 if at_rest else y[0], y[1], A, F, g, SP_P)
            return (0.0,) + r[1:] if at_rest else r

        def held(_, y):
            return float(sp.acceleration(0.0, y[1], g, F, SP_P)) == 0.0

        # this path releases the brake hold only at the start of a call: from rest, calls of 1 ms
        # (the kernel locates the release; 1 ms late costs at most a ~1e-5 m/s); moving, whole steps
        # (it stops by an event)
        calls = int(round(H / 1e-3)) if x[0] <= 0.0 else 1
        for j in range(calls):
            t0 = k * H + j * H / calls
            x, _, _ = lsoda_oracle.integrate_with_stops(rhs, held, x, t0, t0 + H / calls, 1e-11, lsoda_oracle.SP_ATOL * 1e-3)
        out.append(x.copy())
    return np.array(out)


def _run_fp(max_substep):
    s = fp_forward.FPForwardStepper(FP_P, max_substep=max_substep)
    out = []
    for k in range(int(SCHEDULE[-1][0] / H)):
        A, F, g = _inputs(k * H, FP_P)
        s.step(k * H, H, A, F, g)
        out.append(np.append(s.x.copy(), fp.CLUTCH_STATES.index(s.clutch)))
    return np.array(out)


def _oracle_fp():
    z = np.array([0.0, *fp.idle_state(FP_P)[:1], 0.0, fp.idle_state(FP_P)[1], 0.0, 0.0])
    clutch, gear, out = "open", 0, []
    for k in range(int(SCHEDULE[-1][0] / H)):
        A, F, g = _inputs(k * H, FP_P)
        if g != gear or clutch == "slipping":
            x, clutch = fp.change_gear(lsoda_oracle._x(z), clutch, float(sp.total_ratio(gear, FP_P)),
                                       float(sp.total_ratio(g, FP_P)), FP_P)
            z[:4] = [x[n] for n in ("v", "omega_e", "theta_d", "p_i")]
        gear = g
        z, clutch, _ = lsoda_oracle.integrate_fp(k * H, (k + 1) * H, z, clutch, float(sp.total_ratio(g, FP_P)),
                                               lambda *_: (A, F, ()), FP_P, 1e-11,
                                               np.array(lsoda_oracle.FP_ATOL) * 1e-3)
        out.append(np.append(z.copy(), fp.CLUTCH_STATES.index(clutch)))
    return np.array(out)


def test_sp_step_matches_lsoda_and_converges():
    """Measured: against a quarter of the sub-step v 5e-7 m/s, p_i 0.1 Pa; against LSODA at
    rtol 1e-11 v 1.1e-5 m/s (its release from rest is up to 1 ms late, see _oracle_sp), p_i
    0.12 Pa, distance 4e-5 m. Bounds: v 5e-5 m/s (0.2 mm/s, far below the round trip's
    0.5 km/h), p_i 2 Pa, fuel 1e-3 relative, distance 1 mm."""
    ours, fine, oracle = _run_sp(MAX_SUBSTEP), _run_sp(MAX_SUBSTEP / 4), _oracle_sp()
    assert np.max(ours[:, 0]) > 15.0 and ours[-1, 0] == 0.0            # moved, then stopped and held
    for other in (fine, oracle):
        err = np.abs(ours - other).max(axis=0)
        assert err[0] < 5e-5 and err[1] < 2.0, err
        assert err[2] < 1e-3 * ours[-1, 2] and err[3] < 1e-3, err


def test_fp_step_matches_lsoda_and_converges():
    """The same for FP, through the clutch's lock-up, a shift and a stop. Measured against both:
    v 1.4e-6 m/s, omega_e 4.6e-4 rad/s, theta_d 4.9e-6 rad (of up to 0.5 rad), p_i 0.21 Pa.
    Bounds: v 1e-5 m/s, omega_e 5e-3 rad/s, theta_d 5e-5 rad, p_i 2 Pa; the clutch state
    identical at every step."""
    ours, fine, oracle = _run_fp(MAX_SUBSTEP), _run_fp(MAX_SUBSTEP / 4), _oracle_fp()
    assert set(ours[:, -1]) == {0.0, 1.0, 2.0}                          # open, slipping and locked
    assert ours[-1, 0] == 0.0
    for other in (fine, oracle):
        np.testing.assert_array_equal(ours[:, -1], other[:, -1])
        err = np.abs(ours - other).max(axis=0)
        assert np.all(err[:4] < [1e-5, 5e-3, 5e-5, 2.0]), err
        assert err[4] < 1e-3 * ours[-1, 4] and err[5] < 1e-3, err


def test_a_very_stiff_driveshaft_takes_more_substeps_instead_of_blowing_up():
    """k = 100 x and c = 10 x the default: the fastest mode in 5th gear is about 600 1/s, which
    RK4 at the default sub-step (|lambda h| = 6) cannot integrate; the kernel sub-steps by the
    Jacobian's spectral radius and stays finite and on the LSODA answer."""
    P = fp.FPParams(driveshaft_stiffness=100 * FP_P.driveshaft_stiffness, driveshaft_damping=10 * FP_P.driveshaft_damping)
    x, u = fp.nominal(P)
    ratio = float(sp.total_ratio(5, P))
    x = dict(x, omega_e=ratio * x["v"] / P.wheel_radius)
    s = fp_forward.FPForwardStepper(P)
    s.x[:4] = [x[n] for n in ("v", "omega_e", "theta_d", "p_i")]
    s.gear, s.clutch = 5, "locked"
    z = s.x.copy()
    s.step(0.0, 0.5, 2.0 * u["A_eff"], 0.0, 5)
    assert np.all(np.isfinite(s.x))
    assert s.kernel.evaluations > 4 * 0.5 / MAX_SUBSTEP * 3             # it did sub-step more
    ref, _, _ = lsoda_oracle.integrate_fp(0.0, 0.5, z, "locked", ratio, lambda *_: (2.0 * u["A_eff"], 0.0, ()), P,
                                        1e-10, lsoda_oracle.FP_ATOL)
    assert s.x[0] == pytest.approx(ref[0], abs=1e-5)


def test_a_step_stopped_at_the_switch_continues_as_the_whole_step():
    """``stop_at_switch`` (the inverse's clamped phases) ends a step where the clutch locks, in
    the new state; the rest of the step from there gives what one whole step gives. The step
    is two of the schedule's, so the rest runs on other sub-steps than the whole step did;
    the two paths differ by RK4's error on 10 ms. Measured: v 2e-9 m/s, omega_e 5e-7 rad/s,
    theta_d 4e-10 rad, p_i 1e-4 Pa; allowed v 1e-6 m/s, omega_e 1e-3 rad/s, theta_d 1e-5 rad,
    p_i 1 Pa."""
    s = fp_forward.FPForwardStepper(FP_P)
    for k in range(int(SCHEDULE[-1][0] / H)):
        A, F, g = _inputs(k * H, FP_P)
        before, clutch_before = s.x.copy(), s.clutch
        s.step(k * H, H, A, F, g)
        if clutch_before == "slipping" and s.clutch == "locked":
            break
    else:
        pytest.fail("the schedule has no lock-up")
    u, h = np.array([A, F, float(sp.total_ratio(g, FP_P)), 0.0]), 2 * H      # level road
    whole = before.copy()
    assert s.kernel.advance(whole, "slipping", u, h)[0] == "locked"
    part = before.copy()
    state, _, t_switch = s.kernel.advance(part, "slipping", u, h, stop_at_switch=True)
    assert state == "locked" and 0.0 < t_switch < H
    assert not np.allclose(part[:4], whole[:4])                         # it did stop early
    assert s.kernel.advance(part, "locked", u, h - t_switch)[0] == "locked"
    print("switch at", t_switch, "s; stopped there, then the rest, vs the whole step:", np.abs(part - whole)[:4])
    assert np.all(np.abs(part - whole)[:4] < [1e-6, 1e-3, 1e-5, 1.0]), part - whole
