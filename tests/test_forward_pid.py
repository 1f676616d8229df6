"""The forward PID simulation (invdyn.forward_pid): one sampled loop on the compiled forward step.

Checked against an independent path, a continuous-time PID integrated by LSODA on the numpy
model functions (``tests/_lsoda_oracle.continuous_pid_sp``), and against itself with the
control period and the sub-step halved (its convergence).
"""
from __future__ import annotations

import numpy as np
import pytest

import _lsoda_oracle as lsoda_oracle
from invdyn import de, fp, sp
from invdyn.cycles import KMH, Cycle, load_cycle
from invdyn.forward_pid import CONTROL_PERIOD, PIDDriver, simulate_forward_pid


def _first_two_ece_humps() -> Cycle:
    nedc = load_cycle("NEDC")
    keep = nedc.time <= 120.0                       # two launches, 15 and 32 km/h, two stops
    return Cycle("ECE-15, first 120 s", nedc.time[keep], nedc.speed[keep], source="NEDC")


@pytest.mark.parametrize("driver, fuel_bound, speed_bound", [
    # the paper's tuning. Measured: fuel 2e-5 relative, speed 0.028 km/h (at the first launch)
    (PIDDriver(), 1e-4, 0.1),
    # twice as fast, with a derivative term. Measured: fuel 5e-4 relative, speed 0.17 km/h (at
    # the first launch); the derivative term amplifies the launch difference explained below
    (PIDDriver(kp=1.6e-4, ki=2e-6, kd=4e-5), 2e-3, 0.4),
])
def test_the_sampled_pid_follows_the_continuous_one(driver, fuel_bound, speed_bound):
    """The 10 ms zero-order hold against a continuous PID (LSODA, rtol 1e-8), SP. The speed bound
    is set by the oracle, not by the sampling: LSODA's path releases the brake hold only at the
    start of a 0.1 s call, so its launches start up to 0.1 s late (at about 1 m/s2 at most,
    0.36 km/h); the sampled loop locates the release inside the step. Halving the control
    period does not move the difference (0.1655 against 0.1671 km/h with the derivative term)."""
    cycle = _first_two_ece_humps()
    P = sp.SPParams()
    ours, oracle = simulate_forward_pid(cycle, P, driver), lsoda_oracle.continuous_pid_sp(cycle, P, driver, rtol=1e-8)
    np.testing.assert_array_equal(ours.gear, oracle.gear)
    assert np.max(ours.v) > 30.0 * KMH and ours.v[-1] == 0.0
    assert abs(ours.fuel_mass[-1] / oracle.fuel_mass[-1] - 1.0) < fuel_bound
    assert np.max(np.abs(ours.v - oracle.v)) < speed_bound * KMH


@pytest.mark.parametrize("params", [sp.SPParams(), fp.FPParams()], ids=["SP", "FP"])
def test_halving_the_control_period_and_the_substep_changes_little(params):
    """NEDC with the control period and the RK4 sub-step both halved (10 -> 5 ms). Measured: fuel
    3e-5 (SP) and 1e-6 (FP) relative; speed 0.047 km/h (SP) and 0.083 km/h (FP), where a gear or
    clutch decision at its threshold moves by one 0.1 s sample. Bounds: fuel 2e-4 relative (a
    tenth of the 0.2 % that separates the paper's Table I tunings), speed 0.2 km/h (a tenth of the
    cycles' 2 km/h tolerance band)."""
    cycle = load_cycle("NEDC")
    base = simulate_forward_pid(cycle, params)
    fine = simulate_forward_pid(cycle, params, control_period=CONTROL_PERIOD / 2, max_substep=CONTROL_PERIOD / 2)
    assert abs(fine.fuel_mass[-1] / base.fuel_mass[-1] - 1.0) < 2e-4
    assert np.max(np.abs(fine.v - base.v)) < 0.2 * KMH
    # it did sub-step finer (FP less than twice: its driveshaft modes often set shorter sub-steps)
    assert fine.stats["ode_steps"] > 1.5 * base.stats["ode_steps"]


def test_one_loop_for_every_power_train_with_a_forward_model():
    """SP and FP run through the same function; FP's result carries its driveline; a parameter
    set without a forward stepper (DE's) or a bad control period is refused clearly."""
    cycle = _first_two_ece_humps()
    r_sp, r_fp = simulate_forward_pid(cycle, sp.SPParams()), simulate_forward_pid(cycle, fp.FPParams())
    assert r_sp.stats["model"] == "SP" and r_fp.stats["model"] == "FP"
    assert r_sp.theta_d is None and r_fp.theta_d is not None
    assert set(r_fp.stats["clutch"]) == set(fp.CLUTCH_STATES)            # open, slipping and locked
    assert r_fp.stats["lockups"] == len(r_fp.stats["lockup_times"]) >= 2  # one per launch
    # the two power trains share their vehicle: they follow the cycle within a km/h of each other
    assert np.max(np.abs(r_sp.v - r_fp.v)) < 1.0 * KMH
    with pytest.raises(TypeError, match="no forward stepper for parameters of type DEParams"):
        simulate_forward_pid(cycle, de.DEParams())
    with pytest.raises(ValueError, match="control_period"):
        simulate_forward_pid(cycle, sp.SPParams(), control_period=0.0)
