"""The compiled SP batch inverse against the generated inverse and the hybrid inverse (invdyn.inverse)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from invdyn import batch, sp
from invdyn.cycles import load_cycle, with_rest_at_ends
from invdyn.generated import sp_inverse
from invdyn.inverse import simulate_inverse

NEDC = load_cycle("NEDC")


def test_the_kernel_runs_sps_own_modes():
    """The kernel calls SP's throttle and brake modes, and its inverse and forward modules agree
    on the parameters and states (the two rows of a case are built for each)."""
    h = sp.MODEL.hybrid
    assert h.throttle_modes["locked"] == batch._TRACTION and h.brake_modes["locked"] == h.brake_modes["open"] == batch._BRAKING
    assert batch._inv.PARAMS == batch._fwd.PARAMS and batch._inv.STATES == batch._fwd.STATES


@pytest.mark.parametrize("P", [sp.SPParams(), sp.SPParams(vehicle_mass=1100.0, wheel_radius=0.42, rolling_coefficient=0.013,
                                                          engine_displacement=1.6e-3)])
def test_the_kernels_calls_equal_the_generated_numpy_inverse(P):
    """The kernel's calls of the generated compiled modes (its scratch rows, held values and
    parameter row) against the numpy inverse of the same modes: round-off (1e-9 relative); the
    exponential step of the zero dynamics against their rate, to O(h |ds/deta|) over 10 us
    (|ds/deta| up to about 100 1/s at the closed throttle: 1e-3)."""
    pp = batch.case_table([P])[0][0]
    Y, S = np.zeros((1, 3)), np.zeros((5, batch._SCRATCH_WIDTH))
    rng = np.random.default_rng(3)
    for _ in range(200):
        y0, y1, y2 = rng.uniform(0.5, 35.0), rng.uniform(-1.0, 1.5), rng.uniform(-0.5, 0.5)
        gear = int(rng.integers(1, P.n_gears + 1))
        ratio = float(sp.total_ratio(gear, P))
        held = {"brake_force": 0.0, "drive_ratio": ratio}
        x = dict(zip(("v", "p_i"), sp_inverse.traction_state({}, [[y0, y1]], held, P)))
        A_gen = sp_inverse.traction_inputs(x, [[y0, y1, y2]], held, P)[0]
        p, A = batch._traction(y0, y1, y2, ratio, pp, Y, S)
        assert p == pytest.approx(x["p_i"], rel=1e-9, abs=1e-6)
        assert A == pytest.approx(A_gen, rel=1e-9, abs=1e-15)
        accel = sp_inverse.traction_xi(x, [[0.0, 0.0]], held, P)[1]
        assert batch._accel_implied(y0, x["p_i"], ratio, pp, Y, S) == pytest.approx(accel, rel=1e-9, abs=1e-12)
        pb = rng.uniform(2e4, 9e4)
        b_held = {"A_eff": P.throttle_area_min, "drive_ratio": ratio}
        Fb = sp_inverse.braking_inputs({"v": y0, "p_i": pb}, [[y0, y1]], b_held, P)[0]
        assert batch._brake_force(y0, y1, pb, ratio, pp, Y, S) == pytest.approx(Fb, rel=1e-9, abs=1e-8)
        rate = sp_inverse.braking_eta_rate({"v": y0, "p_i": pb}, [[y0, y1]], b_held, P)[0]
        step = batch._manifold_step(pb, 1e-5, y0, P.throttle_area_min, ratio, pp, Y, S) - pb
        assert step / 1e-5 == pytest.approx(rate, rel=1e-3, abs=1.0)


CASES = [sp.SPParams(), sp.SPParams(vehicle_mass=1100.0), sp.SPParams(wheel_radius=0.45),
         sp.SPParams(engine_displacement=1.6e-3, final_drive_ratio=3.5)]


@pytest.fixture(scope="module")
def solo_and_batch():
    solo = [simulate_inverse(NEDC, P) for P in CASES]
    res = batch.simulate_inverse_batch(NEDC, CASES)
    return solo, res


def test_batch_equals_solo_on_nedc(solo_and_batch):
    """Fuel within 1e-4 relative (measured: below 1e-6). The batch path walks the hybrid
    inverse's phases on the same grid; it differs only in the timing of a switch inside one
    grid step (interpolated, not bisected on the path) and in the brake-phase manifold pressure
    (its own exponential sub-steps), which enters the fuel mostly through the idle-flow floor. Distance within 1e-7 (v is the reference in both); brake-phase grid points
    within 2 of the solo count (one switch may land on the neighbouring grid point)."""
    solo, res = solo_and_batch
    assert res.engine == ["batch"] * len(CASES) and res.flags == ["ok"] * len(CASES)
    vc = with_rest_at_ends(NEDC, 5.0).speed_at(solo[0].t)
    for i, r in enumerate(solo):
        assert res.fuel_l_per_100km[i] == pytest.approx(r.fuel_l_per_100km(CASES[i].fuel_density), rel=1e-4)
        assert res.distance[i] == pytest.approx(r.distance[-1], rel=1e-7)
        assert abs(int(res.brake_points[i]) - r.stats["modes"]["brake"]) <= 2
        assert res.band_excess[i] == pytest.approx(r.stats["tracking"].max_excess, abs=1e-4)
        assert res.max_deviation[i] == pytest.approx(float(np.max(np.abs(r.v - vc))), abs=1e-4)


@pytest.mark.xfail(strict=True, reason="the batch kernel lacks the hybrid inverse's closed-throttle clamp (CLOSED) and its "
                   "input-continuous rejoin from a clamp: saturation time 30.8 s against the adaptive walker's 25.9 s; "
                   "issue 13 replaces both by one engine")
def test_saturating_case_on_the_batch_path():
    """A 1900 kg car on 0.45 m wheels with a long final drive cannot follow the EUDC: wide open
    for about 31 s. The batch path integrates the saturated phases forward and rejoins as the
    hybrid inverse does: fuel within 1e-4 (measured 8e-7), saturated time within 0.3 s (3 grid points)."""
    P = sp.SPParams(vehicle_mass=1900.0, wheel_radius=0.45, final_drive_ratio=3.4)
    res = batch.simulate_inverse_batch(NEDC, [sp.SPParams(), P])
    assert res.flags == ["ok", "ok"] and res.engine == ["batch", "batch"]
    solo = simulate_inverse(NEDC, P)
    sat = solo.stats["modes"]["saturated"] * 0.1
    assert sat > 10.0 and res.saturation_time[0] == 0.0
    assert res.saturation_time[1] == pytest.approx(sat, abs=0.3)
    assert res.fuel_l_per_100km[1] == pytest.approx(solo.fuel_l_per_100km(P.fuel_density), rel=1e-4)
    assert res.band_excess[1] == pytest.approx(solo.stats["tracking"].max_excess, abs=1e-3)


def test_cases_the_kernel_leaves_go_solo(monkeypatch):
    """A case the kernel flags (non-finite state) is rerun by the hybrid inverse."""
    real = batch.run_kernel

    def flag_second(grid, params, substeps=2, trace=False):
        out = real(grid, params, substeps, trace)
        out[4][1] = batch.FALLBACK
        return out

    monkeypatch.setattr(batch, "run_kernel", flag_second)
    P = sp.SPParams(vehicle_mass=1200.0)
    res = batch.simulate_inverse_batch(NEDC, [sp.SPParams(), P])
    assert res.engine == ["batch", "solo"] and res.flags == ["ok", "fallback"]
    assert res.fuel_l_per_100km[1] == simulate_inverse(NEDC, P).fuel_l_per_100km(P.fuel_density)


def test_invalid_idle_is_an_error_not_a_number():
    P = sp.SPParams(engine_displacement=1.0e-3)      # the closed throttle leaks more than idle needs
    res = batch.simulate_inverse_batch(NEDC, [P], fallback=True)
    assert res.flags == ["invalid"] and math.isnan(res.fuel_l_per_100km[0])
    assert "throttle_area_min" in res.errors[0]


def test_batch_takes_sp_only():
    from invdyn.fp import FPParams
    with pytest.raises(TypeError):
        batch.simulate_inverse_batch(NEDC, [FPParams()])
