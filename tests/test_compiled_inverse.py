"""SP's batch kernel, one case (invdyn.batch.simulate_inverse_compiled), against the hybrid
inverse every power train runs (invdyn.inverse.simulate_inverse, on invdyn.engine).

Both walk the same phases on the same grid with the same static SP inverse; the batch kernel
differs in two ways only (invdyn.batch docstring): a switch between phases is placed inside
its grid step by interpolation, not bisection on the phase's path, and wide-open phases are
stepped by its own fixed-step scheme. Each tolerance below names which of the two it covers and
what was measured (the tolerances were set against the adaptive walker the hybrid inverse
replaced; the values measured against the hybrid inverse are the same or smaller, except where
said).
"""
from __future__ import annotations

import numpy as np
import pytest

from invdyn import batch, sp
from invdyn.cycles import load_cycle
from invdyn.forward import SPForwardStepper
from invdyn.inverse import simulate_inverse
from invdyn.results import SimulationResult

FIELDS = ("t", "v_ref", "v", "A_eff", "brake_force", "gear", "omega_e", "p_i", "F_wheel", "fuel_rate",
          "fuel_mass", "distance", "A_eff_hold", "brake_force_hold")


@pytest.fixture(scope="module", params=["NEDC", "FTP75"])
def pair(request):
    cycle = load_cycle(request.param)
    P = sp.SPParams()
    return cycle, P, batch.simulate_inverse_compiled(cycle, P), simulate_inverse(cycle, P)


def test_same_fields_notes_and_modes(pair):
    _, _, c, w = pair
    assert c.stats["engine"] == "compiled" and "Rosenbrock" in c.stats["solver"]
    for name in FIELDS:
        assert getattr(c, name).shape == getattr(w, name).shape, name
        assert np.all(np.isfinite(getattr(c, name))), name
    assert np.array_equal(c.t, w.t) and np.array_equal(c.v_ref, w.v_ref)     # same grid, same driver
    assert c.theta_d is None and not c.saturations and not w.saturations
    # the gear follows v on the grid, and v agrees to 1e-5 m/s: the same gear at every point
    assert np.array_equal(c.gear, w.gear)
    # a switch placed inside its step moves no grid point here (measured: identical counts)
    for mode in ("throttle", "brake", "saturated"):
        assert abs(c.stats["modes"][mode] - w.stats["modes"][mode]) <= 2, mode
    assert sum(c.stats["modes"].values()) == c.stats["grid_points"] == len(c.t)
    assert c.notes == w.notes          # idle note, tracking summary: same words, same numbers
    assert c.stats["tracking"].max_excess == pytest.approx(w.stats["tracking"].max_excess, abs=1e-6)


def test_states_and_inputs_agree_with_the_hybrid_inverse(pair):
    _, _, c, w = pair
    # v is the reference (smoothed cycle plus blends) in both; a blend after a gear change starts
    # from the manifold pressure that the brake phase before it left, fixed-step vs LSODA.
    # Measured 3.4e-7 (NEDC) and 7.0e-6 m/s (FTP-75).
    assert np.max(np.abs(c.v - w.v)) < 1e-4
    # A_eff on the grid: the same closed-form inverse on that reference. Measured 5e-11 and
    # 6e-10 m2 against a maximum of 2-4e-4 m2.
    assert np.max(np.abs(c.A_eff - w.A_eff)) < 1e-8
    # p_i in brake phases: exponential Rosenbrock-Euler (2 sub-steps per 0.1 s) against LSODA
    # at rtol 1e-8, and a throttle -> brake switch interpolated inside its step. Measured at
    # most 3.2 Pa (NEDC) and 29 Pa (FTP-75, one switch); 100 Pa is 0.1 % of ambient.
    assert np.max(np.abs(c.p_i - w.p_i)) < 100.0
    # the brake force is the engine braking from that p_i plus the road: measured 0.23 and
    # 0.94 N; 5 N is 0.25 % of the 2000 N holding force
    assert np.max(np.abs(c.brake_force - w.brake_force)) < 5.0
    assert np.max(np.abs(c.F_wheel - w.F_wheel)) < 5.0
    # fuel integrates the same omega_e and p_i by the same trapezoid rule: measured 6e-8 and 2e-7
    # relative at the end (the p_i differences sit at the idle-flow floor)
    assert c.fuel_mass[-1] == pytest.approx(w.fuel_mass[-1], rel=1e-5)
    assert c.distance[-1] == pytest.approx(w.distance[-1], rel=1e-8)      # v as above


def test_step_means_agree_with_the_hybrid_inverse(pair):
    """The batch kernel takes Simpson's rule from the grid values and the step midpoint; the
    hybrid inverse takes it over each phase's own part of the step (its brake sub-steps), so they
    differ where a step is not one smooth piece: a gear change at the step's end (Simpson weighs
    in the new gear's throttle, after the jump), a phase switch inside it, the standstill hold
    starting or ending inside it or at its end. The hold switches on the sign of the smoothed
    speed, which at the end of a stop and at a launch from rest is 1e-15 m/s at the step's
    midpoint: the two interpolants of it there differ in round-off, and one holds 2000 N where
    the other does not (Simpson: 2000 x 4/6 = 1333 N). Measured there up to 6.0e-6 m2 (FTP-75:
    the throttle jump at a shift over 6) and 1333 N; elsewhere up to 5.6e-10 m2 and 0.74 N.
    Bounds about 1.5 x those (the brake force's: the 1333 N of one hold's Simpson weight)."""
    _, _, c, w = pair
    dA = np.abs(c.A_eff_hold - w.A_eff_hold)[:-1]
    dF = np.abs(c.brake_force_hold - w.brake_force_hold)[:-1]
    special = np.zeros(len(dA), dtype=bool)
    special[w.stats["switch_steps"]] = True
    special |= np.diff(w.gear) != 0
    ends = np.maximum(w.brake_force[:-1], w.brake_force[1:])
    special |= w.brake_force_hold[:-1] > ends + 1.0            # the hold begins inside the step
    special |= np.abs(np.diff(w.brake_force)) > 1000.0         # or at its end (Simpson: 2000 N / 6)
    special |= (w.gear[:-1] == 0) & (np.minimum(w.v_ref[:-1], w.v_ref[1:]) < 1e-6)    # a stop's last step
    assert dA[special].max() < 1e-5 and dF[special].max() < 1400.0
    assert dA[~special].max() < 1e-9
    assert dF[~special].max() < 5.0


@pytest.mark.xfail(strict=True, reason="the batch kernel lacks the hybrid inverse's closed-throttle clamp (CLOSED) and its "
                   "input-continuous rejoin from a clamp, so their saturated intervals differ; issue 13 replaces "
                   "both by one engine")
def test_saturating_small_engine_on_us06():
    """A 1.6 L engine is at wide open for 78 s of US06. The kernel integrates the saturated
    phases forward and tests the rejoin as the hybrid inverse does (no fallback). Measured: the same 8
    intervals with the same bounds, the same saturated grid points (779), fuel within 5e-6.
    A brake release after a rejoin that lands on the neighbouring grid point moves v by up to
    0.15 m/s for a few seconds, hence the 0.3 m/s bound."""
    cycle, P = load_cycle("US06"), sp.SPParams(engine_displacement=1.6e-3)
    c, w = batch.simulate_inverse_compiled(cycle, P), simulate_inverse(cycle, P)
    assert c.stats["engine"] == "compiled"
    assert len(c.saturations) == len(w.saturations) >= 5
    for a, b in zip(c.saturations, w.saturations):
        assert a.start == pytest.approx(b.start, abs=0.35) and a.end == pytest.approx(b.end, abs=0.35)
        assert a.max_deviation == pytest.approx(b.max_deviation, abs=0.05)       # [m/s]
    assert c.stats["modes"]["saturated"] == pytest.approx(w.stats["modes"]["saturated"], abs=5)
    assert c.fuel_mass[-1] == pytest.approx(w.fuel_mass[-1], rel=1e-4)
    assert np.max(np.abs(c.v - w.v)) < 0.3
    assert c.A_eff.max() <= P.throttle_area_max and c.A_eff.min() >= P.throttle_area_min
    assert any("saturated at wide open" in note for note in c.notes)
    assert c.notes[0] == w.notes[0]                  # the tracking summary agrees word for word


def test_a_flagged_case_is_rerun_by_the_hybrid_inverse(monkeypatch):
    real = batch.run_kernel

    def flagged(grid, params, substeps=2, trace=False):
        out = real(grid, params, substeps, trace)
        out[4][0] = batch.FALLBACK
        return out

    monkeypatch.setattr(batch, "run_kernel", flagged)
    cycle, P = load_cycle("NEDC"), sp.SPParams(vehicle_mass=1200.0)
    r = batch.simulate_inverse_compiled(cycle, P)
    assert r.stats["engine"] == "hybrid inverse (fallback)" and r.stats["fallback_reason"] == "fallback"
    assert np.array_equal(r.fuel_mass, simulate_inverse(cycle, P).fuel_mass)


def test_invalid_idle_is_the_hybrid_inverses_error():
    with pytest.raises(ValueError, match="throttle_area_min"):
        batch.simulate_inverse_compiled(load_cycle("NEDC"), sp.SPParams(engine_displacement=1.0e-3))


def test_other_models_are_refused():
    from invdyn.fp import FPParams
    with pytest.raises(TypeError, match="SPParams"):
        batch.simulate_inverse_compiled(load_cycle("NEDC"), FPParams())


def test_shared_grid_is_reused_and_the_result_is_not():
    cycle = load_cycle("NEDC")
    assert batch.shared_grid(cycle) is batch.shared_grid(cycle)
    assert batch.shared_grid(cycle, a=4.0) is not batch.shared_grid(cycle)
    first = batch.simulate_inverse_compiled(cycle)
    first.v_ref[:] = -1.0                       # a caller's edit must not reach the shared grid
    first.t[:] = -1.0
    fresh = batch.simulate_inverse_compiled(cycle, grid=batch.BatchGrid(cycle))
    again = batch.simulate_inverse_compiled(cycle)
    for name in FIELDS:
        assert np.array_equal(getattr(again, name), getattr(fresh, name)), name
    with pytest.raises(ValueError):
        batch.simulate_inverse_compiled(cycle, a=4.0, grid=batch.shared_grid(cycle))


def test_counts_are_those_of_the_fixed_step_schemes():
    r = batch.simulate_inverse_compiled(load_cycle("US06"))
    st = r.stats
    assert st["ode_steps"] == st["exponential_steps"] + st["wide_open_substeps"]
    assert st["ode_rhs_evaluations"] == st["exponential_steps"] + 2 * st["wide_open_substeps"]
    # 16 wide-open sub-steps for each step that starts or ends at wide open (the first one
    # may start inside its step)
    assert st["wide_open_substeps"] >= 16 * (st["modes"]["saturated"] - len(r.saturations))
    # 2 exponential sub-steps for each step inside a brake phase, plus the part-steps to a
    # midpoint that no sub-step ends on; steps that repeat themselves at rest are reused
    assert 0 < st["exponential_steps"] <= 3 * st["modes"]["brake"]
    assert st["ode_solves"] == 0 and isinstance(r, SimulationResult)


def test_open_loop_replay_of_the_step_means_returns_the_speed():
    """The forward model, fed the compiled result's step means and gear over the first ECE-15
    (195 s), comes back to its speed as closely as it does for the hybrid inverse's inputs: measured
    9.8e-3 m/s for both. Held instantaneous inputs drift to 5.1e-2 m/s, beyond 2e-2."""
    cycle, P = load_cycle("NEDC"), sp.SPParams()
    c = batch.simulate_inverse_compiled(cycle, P)
    stepper = SPForwardStepper(P)
    n = 1950
    v = np.empty(n + 1)
    v[0] = stepper.x[0]
    for k in range(n):
        stepper.step(c.t[k], c.t[k + 1] - c.t[k], c.A_eff_hold[k], c.brake_force_hold[k], c.gear[k])
        v[k + 1] = stepper.x[0]
    assert np.max(np.abs(v - c.v[: n + 1])) < 2e-2
    assert stepper.x[2] == pytest.approx(c.fuel_mass[n], rel=2e-3)    # measured 3.8e-4
