"""Tests of the implicit driver (bump-kernel smoothing of the drive cycle, paper eqs. 28-30).

Every reference value is computed here independently of the closed form in ``invdyn.driver``:
adaptive quadrature of the convolution integrals, finite differences of the kernel, composite
Simpson integration of the derivatives, or exact properties (compact support, symmetry).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_simpson, quad

from invdyn import driver as drv
from invdyn.cycles import load_cycle
from invdyn.driver import ImplicitDriver, SignalSmoother, kernel, smooth_step_down

KMH = 1.0 / 3.6

# ECE-15 urban cycle (the first 195 s of the NEDC), written out: [s], [km/h].
ECE_TIME = np.array([0, 11, 15, 23, 25, 28, 49, 54, 56, 61, 85, 93, 96, 117, 122, 124, 133,
                     135, 143, 155, 163, 176, 178, 185, 188, 195], dtype=float)
ECE_SPEED = KMH * np.array([0, 0, 15, 15, 10, 0, 0, 15, 15, 32, 32, 10, 0, 0, 15, 15, 35, 35,
                            50, 50, 35, 35, 32, 10, 0, 0], dtype=float)

# Times across the ECE cycle: at breakpoints, within a of one or two breakpoints, on plateaus,
# before the start and after the end.
ECE_PROBES = np.array([-1.0, 10.0, 12.3, 15.0, 24.0, 27.1, 55.0, 60.2, 133.9, 154.0, 177.0,
                       186.6, 196.0])


def _cycle_slope(time, speed, s):
    """Slope of the raw cycle (0 before the start and after the end). [m/s2]"""
    k = np.searchsorted(time, s, side="right") - 1
    if k < 0 or k >= len(time) - 1:
        return 0.0
    return (speed[k + 1] - speed[k]) / (time[k + 1] - time[k])


def _points_near(time, t, a):
    return [float(x) for x in time if t - a < x < t + a]


def _quad(f, t, a, time):
    """int_{t-a}^{t+a} f(s) ds with the cycle's breakpoints as break points of the integrand."""
    value, err = quad(f, t - a, t + a, points=_points_near(time, t, a) or None,
                      epsabs=1e-12, epsrel=1e-12, limit=200)
    assert err < 1e-10    # quadrature error far below the 1e-9 comparison tolerance
    return value


# ----------------------------------------------------------------------------- kernel
@pytest.mark.parametrize("a", [1.0, 5.0, 12.0])
def test_kernel_integrates_to_one(a):
    # quad's error estimate on this smooth integrand is ~1e-14; the normalisation constant is a
    # 40000-point Gauss-Legendre sum. 1e-10 is the required accuracy of the normalisation.
    value, err = quad(lambda s: float(kernel(s, a)), -a, a, epsabs=1e-13, epsrel=1e-13, limit=200)
    assert err < 1e-12
    assert value == pytest.approx(1.0, abs=1e-10)


@pytest.mark.parametrize("a", [1.0, 5.0])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_kernel_derivatives_match_finite_difference(a, order):
    # Central difference of k^(order-1) with step h: truncation h^2/6 max|k^(order+2)| and
    # round-off eps max|k^(order-1)|/h. In the scaled variable u = s/a the bump's derivatives
    # up to order 5 are below ~1e3, so with h = 1e-4 a the error is < 2e-6 of max|k^(order)|
    # (relative to the scale of the derivative, a = 1 and 5 alike). Tolerance 1e-5 of that scale.
    h = 1e-4 * a
    s = a * np.linspace(-0.999, 0.999, 2001)
    analytic = kernel(s, a, order)
    fd = (kernel(s + h, a, order - 1) - kernel(s - h, a, order - 1)) / (2.0 * h)
    scale = np.max(np.abs(analytic))
    assert scale > 0.0
    np.testing.assert_allclose(analytic, fd, rtol=0.0, atol=1e-5 * scale)


@pytest.mark.parametrize("a", [1.0, 5.0])
def test_kernel_finite_and_compact_near_support_edge(a):
    edge = np.array([1.0 - 1e-12, 1.0 - 1e-15, np.nextafter(1.0, 0.0), 1.0, 1.0 + 1e-12, 2.0, 1e6])
    s = a * np.concatenate([edge, -edge])
    for order in range(4):
        k = kernel(s, a, order)
        assert np.all(np.isfinite(k)), (order, k)
        # exp(-1/(1-u^2)) underflows to 0 this close to the edge: the values are zero, not tiny
        assert np.all(k == 0.0), (order, k)
    u = np.array([np.nextafter(1.0, 0.0), -np.nextafter(1.0, 0.0)])
    for order in range(4):
        assert np.all(np.isfinite(drv.bump(u, order)))


# ----------------------------------------------------------------------------- v_d = k * v_c
@pytest.mark.parametrize("a", [2.0, 5.0])
def test_smoothed_speed_equals_brute_force_convolution(a):
    # quad error < 1e-10 (asserted); the closed form is exact up to the 1e-12 Hermite tables of
    # the kernel integrals times speeds of order 10 m/s, so 1e-9 m/s is a tight tolerance.
    d = ImplicitDriver(ECE_TIME, ECE_SPEED, a)
    vd = d(ECE_PROBES, 0)
    for t, value in zip(ECE_PROBES, vd):
        ref = _quad(lambda s: float(kernel(t - s, a)) * float(d.cycle_speed(s)), t, a, ECE_TIME)
        assert value == pytest.approx(ref, abs=1e-9), t


@pytest.mark.parametrize("a", [2.0, 5.0])
@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_derivatives_equal_convolution_with_cycle_slope(a, order):
    # v_c is continuous and piecewise linear, so v_d^(r) = k^(r-1) * v_c' exactly, with v_c' the
    # piecewise-constant slope (no Diracs). The integrand is smooth between breakpoints, so quad
    # with the breakpoints as `points` is accurate to < 1e-10 (asserted). The closed form is exact
    # up to the 1e-12 Hermite table (order 1) or evaluates k^(r-2) analytically (r >= 2); the
    # derivatives are O(1) in their units for a >= 2 s, so 1e-9 is tight.
    d = ImplicitDriver(ECE_TIME, ECE_SPEED, a)
    values = d(ECE_PROBES, order)
    for t, value in zip(ECE_PROBES, values):
        ref = _quad(lambda s: float(kernel(t - s, a, order - 1)) * _cycle_slope(ECE_TIME, ECE_SPEED, s),
                    t, a, ECE_TIME)
        assert value == pytest.approx(ref, abs=1e-9), (t, order)


@pytest.mark.parametrize("a", [2.0, 5.0])
def test_derivatives_are_consistent_by_integration(a):
    # v_d^(r)(t) - v_d^(r)(t0) = int_{t0}^{t} v_d^(r+1), orders 0..3, integrated by composite
    # Simpson on a 1 ms grid across breakpoints. Simpson's error (b - a) h^4/180 max|f^(4)| with
    # f^(4) = v_d^(r+5) = O(1e2..1e4) for a = 2 s is below 1e-9; tolerance 1e-8 per unit.
    d = ImplicitDriver(ECE_TIME, ECE_SPEED, a)
    t = np.arange(45.0, 65.0 + 1e-9, 1e-3)    # covers the breakpoints at 49, 54, 56, 61 s
    vals = d.derivatives(t, 4)
    for r in range(4):
        integral = cumulative_simpson(vals[r + 1], x=t, initial=0.0)
        np.testing.assert_allclose(vals[r] - vals[r][0], integral, rtol=0.0, atol=1e-8,
                                   err_msg=f"order {r}")


# ----------------------------------------------------------------------------- exactness
def test_exact_on_constant_stretches_and_at_rest():
    a = 3.0
    d = ImplicitDriver(ECE_TIME, ECE_SPEED, a)
    # farther than a from every breakpoint: plateau 61-85 s (32 km/h), rest 28-49 s and 0-11 s,
    # plateau 143-155 s (50 km/h)
    t = np.concatenate([np.linspace(61 + a + 1e-9, 85 - a - 1e-9, 37),
                        np.linspace(28 + a + 1e-9, 49 - a - 1e-9, 29),
                        np.linspace(0.0, 11 - a - 1e-9, 11),
                        np.linspace(143 + a + 1e-9, 155 - a - 1e-9, 13)])
    out = d.derivatives(t, 4)
    assert np.all(out[0] == d.cycle_speed(t))
    for r in range(1, 5):
        assert np.all(out[r] == 0.0), (r, out[r][out[r] != 0.0])
    before = np.array([-100.0, -a - 1e-9, -1.0])    # before the cycle: at rest
    out = d.derivatives(before, 4)
    assert np.all(out[0] == 0.0)


def test_plateau_after_two_slopes_has_exactly_zero_slope():
    # Two ramps of slopes 0.5 and 1.1/7 m/s2, then a plateau at 2.6 m/s from 20 s on. The cycle's
    # own slope there is 0, so v_d' must be 0.0 exactly farther than a from 20 s, as v_d == v_c
    # is; a slope built as a running sum of slope changes leaves round-off (~1e-17) instead.
    time = np.array([0.0, 10.0, 13.0, 20.0, 40.0, 60.0])
    speed = np.array([0.0, 0.0, 1.5, 2.6, 2.6, 2.6])
    d = ImplicitDriver(time, speed, 2.0)
    t = np.linspace(20.0 + 2.0 + 1e-6, 80.0, 9)
    v, dv, ddv = d.derivatives(t, 2)
    assert np.all(v == 2.6)
    assert np.all(ddv == 0.0)
    assert np.all(dv == 0.0), dv


def test_ramp_far_from_its_ends_is_reproduced():
    # A symmetric kernel reproduces a linear function exactly; the closed form reproduces it
    # trivially (no breakpoint within a). Round-off: the speed from np.interp and the slope as a
    # running sum of slope changes, both within a few ulp of values of order 10 m/s and 0.2 m/s2.
    a = 4.0
    time = np.array([0.0, 10.0, 110.0, 130.0])
    speed = np.array([0.0, 0.0, 20.0, 20.0])
    d = ImplicitDriver(time, speed, a)
    t = np.linspace(10.0 + a + 1e-9, 110.0 - a - 1e-9, 51)
    v, dv, ddv, dddv = d.derivatives(t, 3)
    np.testing.assert_allclose(v, 0.2 * (t - 10.0), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(dv, 0.2, rtol=1e-14)
    assert np.all(ddv == 0.0) and np.all(dddv == 0.0)


@pytest.mark.parametrize("end_speed", [0.0, 7.5])
def test_cycle_end_holds_last_value(end_speed):
    # The cycle ends on a ramp (10 -> end_speed m/s) and holds its last value afterwards.
    a = 3.0
    time = np.array([0.0, 5.0, 25.0, 40.0])
    speed = np.array([0.0, 0.0, 10.0, end_speed])
    d = ImplicitDriver(time, speed, a)
    t = np.array([40.0 + a + 1e-9, 50.0, 1e4])
    out = d.derivatives(t, 4)
    assert np.all(out[0] == end_speed)
    for r in range(1, 5):
        assert np.all(out[r] == 0.0)
    # and just before the end, still smoothing: not yet at the held value
    assert d(np.array([40.0]), 0)[0] != pytest.approx(end_speed, abs=1e-3)


def test_cost_linear_in_cycle_length(monkeypatch):
    # Count the (sample, breakpoint) pairs the closed form evaluates, through a pass-through spy
    # on the compiled sum over them (no timing). With compact support the count is bounded per
    # sample, so 4x the cycle with 4x the samples costs 4x, not 16x.
    calls = []
    original = drv._kernel_sums

    def spy(t, lo, hi, *rest):
        calls.append(int(np.sum(hi - lo)))
        return original(t, lo, hi, *rest)

    monkeypatch.setattr(drv, "_kernel_sums", spy)
    a, period = 5.0, ECE_TIME[-1]

    def pairs(repeats):
        time = np.concatenate([ECE_TIME[:-1] + k * period for k in range(repeats)] + [[repeats * period]])
        speed = np.concatenate([ECE_SPEED[:-1]] * repeats + [[0.0]])
        t = np.arange(0.0, repeats * period, 0.1)
        calls.clear()
        ImplicitDriver(time, speed, a).derivatives(t, 2)
        assert len(calls) == 1
        return calls[0], len(t), len(time)

    n1, samples1, bps1 = pairs(1)
    n4, samples4, bps4 = pairs(4)
    assert n4 == 4 * n1      # the repeated cycle has the same breakpoint pattern per period
    assert n1 < 0.2 * samples1 * bps1   # far from the dense sample x breakpoint product


def test_smaller_a_tracks_tighter_on_nedc():
    c = load_cycle("NEDC")
    t = np.arange(c.time[0] - 10.0, c.time[-1] + 10.0, 0.05)
    errors = [np.max(np.abs(ImplicitDriver(c.time, c.speed, a)(t, 0) - c.speed_at(t)))
              for a in (8.0, 5.0, 3.0, 1.0)]
    assert all(e1 > e2 for e1, e2 in zip(errors, errors[1:])), errors
    assert errors[-1] > 0.0


# ----------------------------------------------------------------------------- smooth step
def test_smooth_step_down():
    assert smooth_step_down(0.0) == pytest.approx(1.0, abs=1e-12)
    assert smooth_step_down(1.0) == pytest.approx(0.0, abs=1e-12)
    ends = np.array([0.0, 1.0])
    for order in (1, 2, 3):
        assert np.all(np.abs(smooth_step_down(ends, order)) < 1e-12), order
    x = np.linspace(0.0, 1.0, 20001)
    s = smooth_step_down(x)
    # S = 1 - Phi0 with Phi0 a 4000-panel cumulative quadrature sum normalised to 1: its last
    # digits are round-off of about sqrt(4000) eps = 1.4e-14 (S dips to -1.6e-15 near x = 0.99),
    # far below the documented 1e-12 table error. Monotone and in [0, 1] up to 1e-13.
    assert np.all(np.diff(s) <= 1e-13)
    assert np.all((s >= -1e-13) & (s <= 1.0 + 1e-13))
    assert s[0] - s[-1] == pytest.approx(1.0, abs=1e-12)
    assert np.all(smooth_step_down(x, 1) <= 0.0)
    # order 1 is the derivative of order 0: central difference, h = 1e-5, truncation h^2/6 max|S'''|
    # ~ 1e-10 * 1e2, round-off 1e-16/1e-5; tolerance 1e-7
    h, xi = 1e-5, np.linspace(0.01, 0.99, 99)
    fd = (smooth_step_down(xi + h) - smooth_step_down(xi - h)) / (2 * h)
    np.testing.assert_allclose(smooth_step_down(xi, 1), fd, rtol=0.0, atol=1e-7)
    # the step is symmetric about x = 1/2: S(x) + S(1 - x) = 1 (Hermite table error 1e-12)
    np.testing.assert_allclose(s + s[::-1], 1.0, rtol=0.0, atol=1e-11)


# ----------------------------------------------------------------------------- input checks
@pytest.mark.parametrize("a", [0.0, -1.0, np.nan])
def test_nonpositive_time_constant_rejected(a):
    with pytest.raises(ValueError, match="positive"):
        ImplicitDriver(ECE_TIME, ECE_SPEED, a)


@pytest.mark.parametrize("time", [[0.0, 1.0, 1.0, 2.0], [0.0, 2.0, 1.0, 3.0]])
def test_non_increasing_time_rejected(time):
    with pytest.raises(ValueError, match="increasing"):
        ImplicitDriver(time, [0.0, 1.0, 1.0, 0.0], 2.0)


def test_cycle_not_starting_at_rest_rejected():
    with pytest.raises(ValueError, match="rest"):
        ImplicitDriver([0.0, 10.0], [1.0, 2.0], 2.0)


def test_a_signal_without_breakpoints_smooths_to_itself():
    # a set-point column that never changes: at rest throughout (no breakpoint to convolve)
    t = np.array([0.0, 3.0, 12.0])
    zero = ImplicitDriver([0.0, 10.0], [0.0, 0.0], a=1.0).derivatives(t, 2)
    assert all(np.all(d == 0.0) for d in zero)
    held = SignalSmoother([0.0, 10.0], [1.745, 1.745], a=1.0).derivatives(t, 1)
    assert np.all(held[0] == 1.745) and np.all(held[1] == 0.0)
