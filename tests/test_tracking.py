"""Tests of the tolerance-band check."""

from __future__ import annotations

import numpy as np
import pytest

from invdyn.cycles import KMH, Cycle, load_cycle
from invdyn.tracking import BandViolation, check_tracking, tolerance_band


def _ramp_cycle() -> Cycle:
    """Rest, a 10 km/h/s ramp to 100 km/h, a plateau, a ramp down: steep enough that a
    1.5 s lag (0.5 s beyond the time tolerance) costs 5 km/h, 3 km/h beyond the band."""
    t = np.array([0.0, 10.0, 20.0, 40.0, 60.0, 80.0])
    v = np.array([0.0, 0.0, 100.0, 100.0, 0.0, 0.0]) * KMH
    return Cycle("ramp", t, v, "", speed_tolerance=2 * KMH, time_tolerance=1.0)


def _brute_band(cycle: Cycle, t: np.ndarray, n: int = 2001):
    """Band by dense sampling of each window (exact at the sampled points only)."""
    offsets = np.linspace(-cycle.time_tolerance, cycle.time_tolerance, n)
    window = cycle.speed_at(t[:, None] + offsets[None, :])
    lower = np.maximum(window.min(axis=1) - cycle.speed_tolerance, 0.0)
    return lower, window.max(axis=1) + cycle.speed_tolerance


@pytest.mark.parametrize("name", ["NEDC", "US06", "WLTC3b"])
def test_band_matches_dense_sampling(name):
    cycle = load_cycle(name)
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(-3.0, cycle.time[-1] + 3.0, 3000))
    lower, upper = tolerance_band(cycle, t)
    b_lower, b_upper = _brute_band(cycle, t)
    # dense sampling misses the true extremes by at most slope * spacing (< 1 mm/s here);
    # the exact band can only be wider than the sampled one
    assert np.all(lower <= b_lower + 1e-12) and np.all(upper >= b_upper - 1e-12)
    np.testing.assert_allclose(lower, b_lower, atol=2e-3)
    np.testing.assert_allclose(upper, b_upper, atol=2e-3)


def test_band_contains_cycle_and_is_floored():
    cycle = load_cycle("NEDC")
    t = np.linspace(-5.0, 1190.0, 20001)
    lower, upper = tolerance_band(cycle, t)
    v = cycle.speed_at(t)
    assert np.all(lower >= 0.0)
    assert np.all(lower <= v) and np.all(v <= upper)
    # at rest the band is [0, 2 km/h]
    assert lower[0] == 0.0 and upper[0] == pytest.approx(2 * KMH)


def test_band_at_breakpoint_inside_window():
    # a peak at 20 s: within 1 s of it the upper edge is the peak + tolerance
    cycle = Cycle("peak", [0.0, 10.0, 20.0, 30.0], [0.0, 0.0, 10.0, 0.0], "",
                  speed_tolerance=0.5, time_tolerance=1.0)
    lower, upper = tolerance_band(cycle, np.array([19.5, 20.0, 20.9]))
    np.testing.assert_allclose(upper, 10.5)
    np.testing.assert_allclose(lower, [8.0, 8.5, 7.6])


def test_exact_cycle_is_inside():
    cycle = load_cycle("WLTC3b")
    t = np.linspace(0.0, cycle.time[-1], 20001)
    report = check_tracking(cycle, t, cycle.speed_at(t))
    assert report.inside and report.violations == () and report.max_excess == 0.0
    assert report.summary() == "inside the tolerance band"


def test_constant_offset_of_2_5_kmh_is_outside_by_0_5_kmh():
    cycle = load_cycle("NEDC")
    t = np.linspace(0.0, cycle.time[-1], 20001)
    report = check_tracking(cycle, t, cycle.speed_at(t) + 2.5 * KMH)
    assert not report.inside
    # outside wherever the speed is constant for longer than 2 s (idle, cruise): excess
    # 0.5 km/h; on ramps the band widens and the excess is smaller
    assert report.max_excess == pytest.approx(0.5 * KMH, rel=1e-9)
    assert all(0.0 < v.max_excess <= 0.5 * KMH + 1e-12 for v in report.violations)
    assert report.violations[0].start == 0.0
    assert "0.50 km/h" in report.summary()


def test_time_shift_within_tolerance_is_inside():
    cycle = load_cycle("US06")
    t = np.linspace(0.0, cycle.time[-1] + 1.0, 20001)
    for shift in (0.8, -0.8):
        assert check_tracking(cycle, t, cycle.speed_at(t - shift)).inside


def test_time_shift_beyond_tolerance_is_outside_on_a_ramp():
    cycle = _ramp_cycle()
    t = np.linspace(0.0, 80.0, 8001)
    report = check_tracking(cycle, t, cycle.speed_at(t - 1.5))
    assert not report.inside
    # lag 1.5 s on 10 km/h/s: 15 km/h behind, the band allows 10 km/h (1 s) + 2 km/h
    assert report.max_excess == pytest.approx(3.0 * KMH, rel=1e-6)
    first = report.violations[0]
    assert isinstance(first, BandViolation)
    assert 10.0 < first.start < 12.0 and 19.0 < first.end < 22.0
    # the same lag on the plateau alone is inside: violations are on the ramps only
    for v in report.violations:
        assert 10.0 < v.start and v.end < 62.0
        assert not (22.0 < v.start < 40.0)


def test_shift_beyond_tolerance_on_us06():
    cycle = load_cycle("US06")
    t = np.linspace(0.0, cycle.time[-1], 20001)
    assert not check_tracking(cycle, t, cycle.speed_at(t - 1.5)).inside


def test_violation_intervals_are_separate_runs():
    cycle = Cycle("flat", [0.0, 100.0], [10.0, 10.0], "", speed_tolerance=1.0,
                  time_tolerance=1.0)
    t = np.arange(0.0, 101.0)
    v = np.full_like(t, 10.0)
    v[10:13] = 11.5  # excess 0.5 at 10, 11, 12 s
    v[50] = 7.0  # excess 2.0 at 50 s
    report = check_tracking(cycle, t, v)
    assert report.violations == (BandViolation(10.0, 12.0, 0.5), BandViolation(50.0, 50.0, 2.0))
    assert report.max_excess == 2.0
    assert report.summary().startswith("outside the tolerance band in 2 intervals")


def test_input_checks():
    cycle = load_cycle("NEDC")
    with pytest.raises(ValueError):
        check_tracking(cycle, np.array([0.0, 1.0]), np.array([0.0]))
    with pytest.raises(ValueError):
        check_tracking(cycle, np.array([1.0, 0.0]), np.array([0.0, 0.0]))


def test_band_on_a_long_grid_is_the_band_at_each_point():
    """200001 points (a 10 ms grid over FTP-75) in one vectorised call give, point by point,
    what one-point calls give (speed is measured in bench/, never asserted here)."""
    cycle = load_cycle("FTP75")
    t = np.linspace(0.0, cycle.time[-1], 200_001)
    lower, upper = tolerance_band(cycle, t)
    for k in np.random.default_rng(7).choice(t.size, 200, replace=False):
        lo, up = tolerance_band(cycle, t[k:k + 1])
        assert (lower[k], upper[k]) == (lo[0], up[0])
