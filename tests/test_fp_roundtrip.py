"""Round trip through the flexible power-train FMUs (FP), open loop, as for SP.

fmpy simulates ``FlexiblePowertrainInverse`` over a whole cycle at a 0.1 s communication step;
its ``A_eff_hold``, ``brake_force_hold`` (the inputs' means over each step) and ``gear`` drive
``FlexiblePowertrainForward``, which holds them over each step. Speed and driveshaft twist must
come back.
"""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu

from invdyn.cli import forward_input_signal
from invdyn.cycles import load_cycle

STEP = 0.1  # [s] communication step = the inverse grid, so every gear change lands on a step
# A quarter of the +-2 km/h band, as for SP: the replay differs from the inverse by holding
# the step means of the inputs (exact for the throttle's air flow only while p_i changes
# little within a step) and the solver tolerances. Measured: NEDC 0.08, FTP-75 0.39 km/h;
# the instantaneous values held instead give 0.34 and 0.63 (the slipping clutch at launch
# passes the small net engine torque at idle, which the half-step lag of a held input shifts).
SPEED_TOL = 0.5 / 3.6  # [m/s]
# theta_d follows the shaft torque, which the held inputs shift for a few tenths of a second
# after each lock-up (the shuffle mode rings at 2-8 Hz with 0.2-0.6 damping). Measured RMS
# difference: 0.4 % (NEDC) and 0.7 % (FTP-75) of the cycle's twist range; bound 2 %.
THETA_RMS_TOL = 0.02   # fraction of the cycle's twist range


def _run(fmu_paths, cycle):
    duration = load_cycle(cycle).duration
    inverse = simulate_fmu(str(fmu_paths["FlexiblePowertrainInverse"]), start_time=0.0, stop_time=duration,
                           step_size=STEP, output_interval=STEP, start_values={"cycle": cycle},
                           output=["v", "A_eff", "brake_force", "A_eff_hold", "brake_force_hold", "gear",
                                   "theta_d", "fuel_mass", "distance"])
    forward = simulate_fmu(str(fmu_paths["FlexiblePowertrainForward"]), start_time=0.0,
                           stop_time=inverse["time"][-1], step_size=STEP, output_interval=STEP,
                           input=forward_input_signal(inverse), output=["v", "theta_d", "fuel_mass"])
    return inverse, forward


@pytest.mark.parametrize("cycle", ["NEDC", "FTP75"])
def test_fp_open_loop_round_trip(fmu_paths, cycle):
    inverse, forward = _run(fmu_paths, cycle)
    assert np.array_equal(forward["time"], inverse["time"])
    error = np.abs(forward["v"] - inverse["v"])
    worst = int(np.argmax(error))
    assert error[worst] < SPEED_TOL, (
        f"{cycle}: forward speed off by {error[worst] * 3.6:.3f} km/h at t = {inverse['time'][worst]:.1f} s")
    twist = forward["theta_d"] - inverse["theta_d"]
    span = np.ptp(inverse["theta_d"])
    assert span > 0.05      # the shaft does twist over the cycle: the comparison means something
    rms = float(np.sqrt(np.mean(twist**2)))
    assert rms < THETA_RMS_TOL * span, f"{cycle}: theta_d RMS difference {rms:.4f} rad of a {span:.3f} rad range"
    # fuel integrates the same states (the inverse by the trapezoid rule on its grid): 0.5 %
    assert forward["fuel_mass"][-1] == pytest.approx(inverse["fuel_mass"][-1], rel=5e-3)
