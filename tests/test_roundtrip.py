"""Round trip through the FMUs: the inverse FMU's inputs drive the forward FMU, open loop.

fmpy simulates the inverse FMU over a whole cycle at a 0.1 s communication step; its
``A_eff_hold``, ``brake_force_hold`` (the inputs' means over each step) and ``gear`` become the
forward FMU's input signal, which fmpy applies at the start of each step and holds over it. The forward speed must come back to the inverse
speed everywhere on the cycle.
"""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu

from invdyn.cli import forward_input_signal
from invdyn.cycles import load_cycle
from invdyn.forward_pid import simulate_forward_pid
from invdyn.inverse import simulate_inverse
from invdyn.sp import SPParams

import test_physics_oracles as oracles   # the textbook oracles (tests/ is on sys.path under pytest)

STEP = 0.1  # [s] communication step: the inverse grid, so every gear change lands on a step
# A quarter of the +-2 km/h tracking band. The replay differs from the inverse only through the
# zero-order hold of smooth inputs over 0.1 s (an O(h) error per step that telescopes) and the
# solver tolerance; a quasi-static treatment of braking drifts by ~1 m/s, 7x beyond this.
SPEED_TOL = 0.5 / 3.6  # [m/s]
# Fuel integrates the same p_i and omega_e; the inverse integrates its grid by the trapezoid
# rule, the forward FMU exactly with its state, and the held throttle shifts p_i by a
# fraction of a step at each transient: 0.5 % of the cycle's fuel covers both with margin.
FUEL_RTOL = 5e-3


def _inverse_fmu(fmu_paths, cycle):
    duration = load_cycle(cycle).duration
    return simulate_fmu(str(fmu_paths["StiffPowertrainInverse"]), start_time=0.0, stop_time=duration,
                        step_size=STEP, output_interval=STEP, start_values={"cycle": cycle},
                        output=["v", "A_eff", "brake_force", "A_eff_hold", "brake_force_hold", "gear",
                                "fuel_mass", "distance"])


def _forward_fmu(fmu_paths, inverse):
    return simulate_fmu(str(fmu_paths["StiffPowertrainForward"]), start_time=0.0, stop_time=inverse["time"][-1],
                        step_size=STEP, output_interval=STEP, input=forward_input_signal(inverse),
                        output=["v", "fuel_mass", "distance"])


@pytest.mark.parametrize("cycle", ["NEDC", "FTP75"])
def test_open_loop_round_trip_reproduces_the_inverse_speed(fmu_paths, cycle):
    inverse = _inverse_fmu(fmu_paths, cycle)
    forward = _forward_fmu(fmu_paths, inverse)
    assert np.array_equal(forward["time"], inverse["time"])
    error = np.abs(forward["v"] - inverse["v"])
    worst = int(np.argmax(error))
    assert error[worst] < SPEED_TOL, (
        f"{cycle}: forward speed off by {error[worst] * 3.6:.3f} km/h at t = {inverse['time'][worst]:.1f} s")
    assert forward["fuel_mass"][-1] == pytest.approx(inverse["fuel_mass"][-1], rel=FUEL_RTOL)
    # distance is the integral of the speed, so it inherits the speed tolerance over the cycle
    assert abs(forward["distance"][-1] - inverse["distance"][-1]) < SPEED_TOL * inverse["time"][-1]


def test_round_trip_fails_when_braking_is_dropped(fmu_paths):
    """The round trip can fail: without the brake input the forward car runs away."""
    inverse = _inverse_fmu(fmu_paths, "NEDC")
    inverse = inverse[inverse["time"] <= 200.0].copy()
    inverse["brake_force"] = inverse["brake_force_hold"] = 0.0
    forward = _forward_fmu(fmu_paths, inverse)
    assert np.abs(forward["v"] - inverse["v"]).max() > 2.0 / 3.6


def test_inverse_and_pid_forward_agree_on_fuel_and_distance():
    """Two independent paths, the same model: the PID driver tracks the raw cycle, the inverse
    the smoothed one, so fuel differs by their driving styles only. Each run's fuel must be the
    textbook energy balance along its own speed and gear trace (test_physics_oracles), and so
    the difference between the runs is the difference the balance gives their two traces."""
    params = SPParams()
    cycle = load_cycle("NEDC")
    inverse = simulate_inverse(cycle, params)
    forward = simulate_forward_pid(cycle, params)
    # both drive the cycle's 11.01 km; the PID lags a little at the end
    assert inverse.distance[-1] == pytest.approx(cycle.distance, rel=1e-3)
    assert forward.distance[-1] == pytest.approx(cycle.distance, rel=1e-2)
    fuel_inverse = inverse.fuel_l_per_100km(params.fuel_density)
    fuel_forward = forward.fuel_l_per_100km(params.fuel_density)
    # parameter plausibility, not physics: DESIGN.md's 1500 kg, 2 L sedan on NEDC
    assert 6.0 < fuel_inverse < 10.0
    # was: the PID within 8 % of the inverse. Measured: inverse 0.13 % below its estimate, the PID
    # 0.01 % below, the PID 3.2 % above the inverse (2.2 % of it from holding part throttle against
    # the brake at standstill, which the estimate takes from the engine state, the rest from its
    # lag behind the raw cycle); FUEL_ESTIMATE_RTOL gives the sources of the estimate's error
    estimate_inverse = oracles.drive_cycle_fuel_estimate(inverse, params)
    estimate_forward = oracles.drive_cycle_fuel_estimate(forward, params)
    assert inverse.fuel_mass[-1] == pytest.approx(estimate_inverse, rel=oracles.FUEL_ESTIMATE_RTOL)
    assert forward.fuel_mass[-1] == pytest.approx(estimate_forward, rel=oracles.FUEL_ESTIMATE_RTOL)
    # the L/100 km of the two runs then differ as the estimates do, within both errors
    expected_ratio = (estimate_forward / forward.distance[-1]) / (estimate_inverse / inverse.distance[-1])
    assert fuel_forward / fuel_inverse == pytest.approx(expected_ratio, abs=2.0 * oracles.FUEL_ESTIMATE_RTOL)


def test_lighter_car_smaller_engine_keeps_inverse_tracking_identical():
    """Paper Sec. V-C: with the driver kept, the inverse tracking does not depend on the car."""
    cycle = load_cycle("NEDC")
    heavy = simulate_inverse(cycle, SPParams(vehicle_mass=1700.0, engine_displacement=2.3e-3))
    light = simulate_inverse(cycle, SPParams(vehicle_mass=1100.0, engine_displacement=1.6e-3))
    assert not heavy.saturations and not light.saturations
    assert np.array_equal(heavy.v_ref, light.v_ref)
    # v leaves v_ref only in the rejoin blends after gear changes, whose size depends on the car
    assert np.abs(heavy.v - heavy.v_ref).max() < 0.5 / 3.6
    assert np.abs(light.v - light.v_ref).max() < 0.5 / 3.6
    assert light.fuel_mass[-1] < heavy.fuel_mass[-1]


def test_saturation_is_clamped_reported_and_rejoined():
    """US06 asks for more than the 2 L engine gives: the throttle is clamped at wide open, the
    run reports where, and the achieved speed rejoins the smoothed cycle after the blend."""
    params = SPParams()
    result = simulate_inverse(load_cycle("US06"), params)
    assert result.saturations, "US06 should saturate the default engine"
    # a rejoin from wide open starts at wide open (the input continuous): to round-off
    assert result.A_eff.max() <= params.throttle_area_max * (1.0 + 1e-12)
    assert result.A_eff.min() >= params.throttle_area_min
    assert result.brake_force.min() >= 0.0
    assert any("saturated" in note for note in result.notes)
    for interval in result.saturations:
        inside = (result.t >= interval.start) & (result.t <= interval.end)
        assert np.allclose(result.A_eff[inside], params.throttle_area_max)
        assert np.max(np.abs(result.v - result.v_ref)[inside]) == pytest.approx(interval.max_deviation)
    # after the last saturation and its blend the vehicle is back on the smoothed cycle exactly
    settled = result.t > result.saturations[-1].end + 2.0 + 1.0   # rejoin_time, plus 1 s for a shift in the blend
    assert np.max(np.abs(result.v - result.v_ref)[settled]) < 1e-9
    # the rejoin is a blend, not a jump: the achieved speed changes no faster than a car can
    # accelerate or brake (5 m/s2, about 0.5 g; snapping back onto v_ref shows up as ~28 m/s2)
    assert np.max(np.abs(np.diff(result.v)) / np.diff(result.t)) < 5.0
