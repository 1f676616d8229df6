"""The batch of the compiled hybrid inverse (invdyn.inverse.simulate_inverse_batch, the engine's
run_cases): many parameter sets of one power train in parallel, against one solo run
(simulate_inverse) of each.

Both call the same compiled run_case on the same grid and parameter rows, so the figures agree
to round-off: the batch sums nothing of its own except the largest deviations and band excess
over the same speeds (measured: identical). 1e-12 relative leaves room for a compiler that
specialises the two calls differently; a wrong parameter row or gear table for a case
moves fuel by 1e-4 or more.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from invdyn import fp, sp
from invdyn.cycles import load_cycle, with_rest_at_ends
from invdyn.cyclegen import generate_cycle, with_hills
from invdyn.inverse import InverseGrid, set_threads, simulate_inverse, simulate_inverse_batch

NEDC = load_cycle("NEDC")
ROUND_OFF = 1e-12

CASES = {
    "SP": [sp.SPParams(), sp.SPParams(vehicle_mass=1100.0), sp.SPParams(wheel_radius=0.45),
           sp.SPParams(engine_displacement=1.6e-3, final_drive_ratio=3.5),
           # wide open for about 30 s of the EUDC
           sp.SPParams(vehicle_mass=1900.0, wheel_radius=0.45, final_drive_ratio=3.4),
           # fewer gears than the others: the batch's gear tables are padded
           sp.SPParams(gear_ratios=(3.6, 2.1, 1.4, 1.0), upshift_speeds=(20.0, 40.0, 65.0),
                       downshift_speeds=(12.0, 30.0, 52.0))],
    "FP": [fp.FPParams(), fp.FPParams(vehicle_mass=1200.0), fp.FPParams(driveshaft_stiffness=0.5 * fp.FPParams().driveshaft_stiffness)],
}


def assert_figures_equal(res, i, solo, P, cycle, a=5.0):
    vc = with_rest_at_ends(cycle, a).speed_at(solo.t)
    assert res.errors[i] is None
    assert res.fuel_mass[i] == pytest.approx(solo.fuel_mass[-1], rel=ROUND_OFF)
    assert res.distance[i] == pytest.approx(solo.distance[-1], rel=ROUND_OFF)
    assert res.fuel_l_per_100km[i] == pytest.approx(solo.fuel_l_per_100km(P.fuel_density), rel=ROUND_OFF)
    assert res.max_deviation[i] == pytest.approx(float(np.max(np.abs(solo.v - vc))), rel=ROUND_OFF, abs=1e-15)
    assert res.band_excess[i] == pytest.approx(solo.stats["tracking"].max_excess, rel=ROUND_OFF, abs=1e-15)
    modes = solo.stats["modes"]
    assert res.saturation_time[i] == pytest.approx((modes["saturated"] + modes["closed"]) * 0.1, abs=1e-9)
    assert res.brake_points[i] == modes["brake"]


@pytest.mark.parametrize("model", sorted(CASES))
def test_batch_equals_solo_on_nedc(model):
    cases = CASES[model]
    res = simulate_inverse_batch(NEDC, cases)
    for i, P in enumerate(cases):
        assert_figures_equal(res, i, simulate_inverse(NEDC, P), P, NEDC)
    if model == "SP":                           # the saturating case is one
        assert res.saturation_time[4] > 10.0 and res.saturation_time[0] == 0.0


def test_batch_runs_grades_prescribed_gears_and_a_user_cycle():
    """The engine's road grade and prescribed gears reach every case of a batch."""
    hilly = with_hills(generate_cycle(4, 300.0, profile="suburban"), seed=4)
    for cycle in (hilly, load_cycle("NEDC_gears")):
        cases = [sp.SPParams(), sp.SPParams(vehicle_mass=1300.0)]
        res = simulate_inverse_batch(cycle, cases)
        for i, P in enumerate(cases):
            assert_figures_equal(res, i, simulate_inverse(cycle, P), P, cycle)


def test_the_figures_do_not_hang_on_the_threads_or_the_order():
    cases = CASES["SP"][:4]
    set_threads(1)
    try:
        one = simulate_inverse_batch(NEDC, cases)
    finally:
        set_threads(None)
    grid = InverseGrid(NEDC, 5.0, 0.1, 3)
    both = simulate_inverse_batch(NEDC, cases[::-1], grid=grid)
    again = simulate_inverse_batch(NEDC, cases[::-1], grid=grid)       # a grid serves many batches
    for name in ("fuel_mass", "distance", "max_deviation", "band_excess", "saturation_time"):
        assert np.array_equal(getattr(one, name), getattr(both, name)[::-1]), name
        assert np.array_equal(getattr(both, name), getattr(again, name)), name


def test_a_set_that_cannot_run_is_an_error_not_a_number():
    bad = sp.SPParams(engine_displacement=1.0e-3)     # the closed throttle leaks more than idle needs
    res = simulate_inverse_batch(NEDC, [sp.SPParams(), bad])
    assert res.errors[0] is None and math.isfinite(res.fuel_l_per_100km[0])
    assert "throttle_area_min" in res.errors[1] and math.isnan(res.fuel_l_per_100km[1])
    three = sp.SPParams(gear_ratios=(3.6, 2.1, 1.4), upshift_speeds=(20.0, 40.0), downshift_speeds=(12.0, 30.0))
    res = simulate_inverse_batch(load_cycle("NEDC_gears"), [sp.SPParams(), three])    # NEDC's sequence needs 5
    assert res.errors[0] is None and "gear" in res.errors[1]


def test_one_model_per_batch_and_the_grid_must_fit():
    with pytest.raises(TypeError, match="one model"):
        simulate_inverse_batch(NEDC, [sp.SPParams(), fp.FPParams()])
    with pytest.raises(ValueError, match="grid"):
        simulate_inverse_batch(NEDC, [sp.SPParams()], a=4.0, grid=InverseGrid(NEDC, 5.0, 0.1, 3))
    assert simulate_inverse_batch(NEDC, []).errors == []
