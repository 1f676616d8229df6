"""Prescribed gears (a cycle's ``gear`` column): the inverse and the forward driver follow them
instead of the speed-based selector, in process and through the FMUs, and a sequence the
gearbox cannot drive is refused with the file and line at fault.

The built-in ``NEDC_gears`` is NEDC with UNECE R83's shift sequence for a manual gearbox.
"""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu

from invdyn import fp, sp
from invdyn.cli import forward_input_signal
from invdyn.cycles import CycleError, load_cycle, read_cycle_csv, with_rest_at_ends
from invdyn.cyclegen import PROFILES, generate_cycle, with_shift_sequence
from invdyn.forward_pid import simulate_forward_pid
from invdyn.inverse import simulate_inverse
from invdyn.properties import check_run

MODELS = {"SP": sp.SPParams(), "FP": fp.FPParams()}
STEP = 0.1      # [s] the FMUs' communication step, the inverse grid
A = 5.0         # [s] the implicit driver's default half-width
#: [m/s] the round trip's bound, the checker's (properties.ROUND_TRIP): a quarter of the band
ROUND_TRIP = 0.5 / 3.6


def _prescribed_on(t, cycle, a=A):
    return with_rest_at_ends(cycle, a).gear_at(t)


@pytest.mark.parametrize("model", MODELS)
def test_inverse_follows_the_nedc_shift_sequence(model):
    """The gear is the prescribed one at every grid point (moving or not), and every property of
    the checker holds. The sequence engages first gear 5 s before each launch (R83's K1), so the
    vehicle moves off with the smoothed cycle: no saturation."""
    cycle, P = load_cycle("NEDC_gears"), MODELS[model]
    r = simulate_inverse(cycle, P)
    np.testing.assert_array_equal(r.gear, _prescribed_on(r.t, cycle))
    check = check_run(r, cycle, P)
    assert check.ok, check.summary()
    assert not r.saturations


@pytest.mark.parametrize("model", MODELS)
def test_a_launch_prescribed_late_waits_in_neutral(tmp_path, model):
    """First gear prescribed only where the cycle itself moves off: the smoothed cycle moves up
    to a earlier, the vehicle cannot (neutral), so it waits at rest, brake off, reported as a
    saturation, and catches up once the gear is in; the run is trustworthy all the same."""
    path = tmp_path / "late.csv"
    path.write_text("time,speed,gear\n0,0,0\n10,0,1\n16,20,1\n30,20,1\n36,0,0\n50,0,0\n")
    cycle, P = read_cycle_csv(path), MODELS[model]
    r = simulate_inverse(cycle, P)
    np.testing.assert_array_equal(r.gear, _prescribed_on(r.t, cycle))
    waiting = (r.gear == 0) & (r.v_ref > 0.0) & (r.t < 12.0)
    assert waiting.sum() > 30 and np.all(r.v[waiting] < 1e-6) and np.all(r.brake_force[waiting] == 0.0)   # at rest
    assert r.saturations and r.saturations[0].start <= r.t[waiting][0] + 0.1
    check = check_run(r, cycle, P)
    assert check.ok, check.summary()


def test_forward_pid_follows_the_prescribed_gears():
    cycle = load_cycle("NEDC_gears")
    r = simulate_forward_pid(cycle, MODELS["SP"])
    np.testing.assert_array_equal(r.gear, with_rest_at_ends(cycle, 5.0).gear_at(r.t))


@pytest.mark.parametrize("pair", [("StiffPowertrainInverse", "StiffPowertrainForward"),
                                  ("FlexiblePowertrainInverse", "FlexiblePowertrainForward")])
def test_fmu_round_trip_with_the_nedc_shift_sequence(fmu_paths, pair):
    """Through the FMUs: the inverse FMU's gear is the prescribed one at every communication
    point where the vehicle moves, and its step means and gear fed open loop to the forward
    FMU give its speed back within the round-trip bound (measured in process: SP 0.008, FP 0.022
    km/h)."""
    inverse_fmu, forward_fmu = (str(fmu_paths[name]) for name in pair)
    cycle = load_cycle("NEDC_gears")
    stop = with_rest_at_ends(cycle, A).time[-1]
    inv = simulate_fmu(inverse_fmu, start_time=0.0, stop_time=stop, step_size=STEP, output_interval=STEP,
                       start_values={"cycle": "NEDC_gears"},
                       output=["v", "gear", "A_eff_hold", "brake_force_hold", "fuel_mass"])
    moving = inv["v"] > 0.0
    assert moving.sum() > 5000
    np.testing.assert_array_equal(inv["gear"][moving], _prescribed_on(inv["time"], cycle)[moving])
    fwd = simulate_fmu(forward_fmu, start_time=0.0, stop_time=inv["time"][-1], step_size=STEP,
                       output_interval=STEP, input=forward_input_signal(inv), output=["v"])
    error = np.abs(fwd["v"] - inv["v"])
    assert error.max() < ROUND_TRIP, f"round trip {error.max() * 3.6:.3f} km/h at t = {inv['time'][error.argmax()]:.1f} s"


@pytest.mark.parametrize("rows, line, fragment", [
    ("0,0,0\n5,20,7\n10,0,0\n", 4, "gear 7 is beyond the gearbox's 5 gears"),
    ("0,0,0\n5,20,0\n10,0,0\n", 3, r"neutral \(gear 0\) while the cycle accelerates from 0 to 20 km/h"),
    ("0,0,0\n5,0,1\n20,120,1\n30,0,0\n", 4, r"gear 1 at 120 km/h turns the engine at \d+ rpm, above max_engine_speed"),
])
@pytest.mark.parametrize("model", MODELS)
def test_a_sequence_the_gearbox_cannot_drive_names_file_and_line(tmp_path, rows, line, fragment, model):
    path = tmp_path / "shifts.csv"
    path.write_text("# prescribed gears\ntime,speed,gear\n" + rows)
    cycle = read_cycle_csv(path)
    assert path.read_text().splitlines()[line - 1].count(",") == 2        # the line named is a data row
    for run in (simulate_inverse, simulate_forward_pid):
        with pytest.raises(CycleError, match=rf"shifts\.csv:{line}: {fragment}"):
            run(cycle, MODELS[model])


GENERATED = 100
"""Markov cycles per power train run with a generated shift sequence (100 x 60 s, a few seconds)."""


@pytest.mark.parametrize("model", MODELS)
def test_generated_shift_sequences_are_trustworthy(model):
    """The robustness corpus's gear-prescribed variants: Markov cycles of every profile with the
    sequence a shift table gives them (cyclegen.with_shift_sequence at the selector's shift
    speeds: K1 before each launch, neutral in the last 10 km/h of a stop, gears held 2 s);
    every property of the checker holds and the gear is the prescribed one."""
    P, failed = MODELS[model], []
    for seed in range(GENERATED):
        cycle = with_shift_sequence(generate_cycle(seed, 60.0, profile=PROFILES[seed % len(PROFILES)]),
                                    P.upshift_speeds, P.downshift_speeds)
        r = simulate_inverse(cycle, P)
        assert np.array_equal(r.gear, _prescribed_on(r.t, cycle)), cycle.name
        check = check_run(r, cycle, P)
        if not check.ok:
            failed.append(check.summary())
    assert not failed, f"{len(failed)} of {GENERATED} fail:\n" + "\n".join(failed)


def test_a_launch_that_reaches_wide_open_before_the_lock_up_keeps_its_step_means_in_range():
    """US06 with first gear engaged only at each launch (no K1 lead): FP waits, then launches
    hard through the slipping clutch and reaches wide open in the step where the clutch locks,
    just before it does. The throttle phase ends at whichever comes first; before, it ended at
    the lock-up and the step mean took the throttle path past wide open (A_eff = -159 x closed
    at 135.5 s)."""
    P = MODELS["FP"]
    cycle = with_shift_sequence(load_cycle("US06"), P.upshift_speeds, P.downshift_speeds, launch_lead=0.0)
    r = simulate_inverse(cycle, P)
    check = check_run(r, cycle, P, replay=False)
    assert not [f for f in check.findings if f.property == "inputs"], check.summary()
    assert np.all(r.A_eff_hold >= P.throttle_area_min * (1 - 1e-9))
