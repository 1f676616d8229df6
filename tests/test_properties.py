"""The property checker finds each fault it is meant to find: a trustworthy run, then the same
run with one fault put in, and the finding it must give (property and time)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from invdyn import fp, sp
from invdyn.cycles import KMH, Cycle
from invdyn.inverse import simulate_inverse
from invdyn.properties import ROUND_TRIP, check_run

P = sp.SPParams()
# launch, cruise at 50 km/h, a stop, a second trip: gears 1..3, brake phases and a stop at the end
CYCLE = Cycle("two trips", [0, 8, 20, 40, 52, 60, 72, 90, 102, 110],
              [0, 0, 50 * KMH, 50 * KMH, 0, 0, 35 * KMH, 35 * KMH, 0, 0], source="")


@pytest.fixture(scope="module")
def run():
    return simulate_inverse(CYCLE, P)


def _with(run, **arrays):
    changed = {name: np.array(value, dtype=float if name != "gear" else int) for name, value in arrays.items()}
    return dataclasses.replace(run, **changed)


def _found(check, prop):
    return [f for f in check.findings if f.property == prop]


def test_the_clean_run_is_trustworthy(run):
    check = check_run(run, CYCLE, P)
    assert check.ok, check.summary()
    assert check.figures["round_trip_kmh"] < 0.1 and check.figures["gear_changes"] >= 4


def test_a_step_mean_below_the_closed_throttle_is_found(run):
    k = int(np.flatnonzero((run.t > 25.0) & (run.gear > 0))[0])
    hold = run.A_eff_hold.copy()
    hold[k] = -1e-6
    findings = _found(check_run(_with(run, A_eff_hold=hold), CYCLE, P, replay=False), "inputs")
    assert findings and findings[0].t == pytest.approx(run.t[k]) and "step mean" in findings[0].message


def test_brake_with_open_throttle_is_found(run):
    k = int(np.argmax(run.A_eff))           # a grid point in the middle of a throttle phase
    brake = run.brake_force.copy()
    brake[k] = 200.0
    findings = _found(check_run(_with(run, brake_force=brake), CYCLE, P, replay=False), "inputs")
    assert any("brake applied with the throttle open" in f.message for f in findings)


def test_a_gear_that_comes_back_within_two_seconds_is_chatter(run):
    k = int(np.flatnonzero(run.gear == 2)[5])
    gear = run.gear.copy()
    gear[k:k + 10] = 3                      # 2 -> 3 for 1 s -> 2
    findings = _found(check_run(_with(run, gear=gear), CYCLE, P, replay=False), "chatter")
    assert findings and findings[0].t == pytest.approx(run.t[k]) and "2 -> 3 -> 2" in findings[0].message


def test_a_departure_outside_saturations_and_rejoins_is_found(run):
    quiet = np.ones(len(run.t), dtype=bool)      # away from every rejoin
    for t0, t1 in run.stats["rejoins"]:
        quiet &= (run.t < t0 - 1.0) | (run.t > t1 + 1.0)
    k = int(np.flatnonzero(quiet & (run.v > 40 * KMH))[0])
    v = run.v.copy()
    v[k:k + 5] += 1.0 * KMH
    findings = _found(check_run(_with(run, v=v), CYCLE, P, replay=False), "departure")
    assert findings and findings[0].t == pytest.approx(run.t[k])


def test_step_means_that_do_not_drive_the_car_back_fail_the_round_trip(run):
    hold = run.A_eff_hold * np.where((run.t > 10.0) & (run.t < 20.0), 0.8, 1.0)
    check = check_run(_with(run, A_eff_hold=hold), CYCLE, P)
    assert _found(check, "round_trip") and check.figures["round_trip_kmh"] > ROUND_TRIP / KMH


def test_a_run_that_does_not_end_at_rest_is_found(run):
    v = run.v.copy()
    v[-20:] = 3.0 * KMH
    findings = _found(check_run(_with(run, v=v), CYCLE, P, replay=False), "rest")
    assert findings and "3.00 km/h" in findings[0].message


def test_fp_runs_are_checked_with_their_own_forward_model():
    Pf = fp.FPParams()
    check = check_run(simulate_inverse(CYCLE, Pf), CYCLE, Pf)
    assert check.ok, check.summary()
    assert check.model == "FP" and "lockups" in check.figures


def test_an_engine_below_idle_is_found(run):
    k = int(np.flatnonzero(run.gear == 1)[3])
    omega = run.omega_e.copy()
    omega[k:k + 3] = 0.9 * P.idle_speed        # an engine dragged below idle in gear
    findings = _found(check_run(_with(run, omega_e=omega), CYCLE, P, replay=False), "engine")
    assert findings and findings[0].t == pytest.approx(run.t[k])


def test_a_clutch_that_slips_and_locks_again_at_once_is_chatter():
    Pf = fp.FPParams()
    run = simulate_inverse(CYCLE, Pf)
    first = float(run.stats["lockup_times"][0])
    # locked at `first`, slipping 1 s later (a driver's slip: no chatter), locked again 0.3 s after that
    stats = dict(run.stats, slip_times=[first + 1.0], lockup_times=[first, first + 1.3])
    findings = _found(check_run(dataclasses.replace(run, stats=stats), CYCLE, Pf, replay=False), "chatter")
    assert findings and "locked -> slipping -> locked within 0.3 s" in findings[0].message
    assert findings[0].t == pytest.approx(first + 1.0)
