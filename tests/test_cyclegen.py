"""Synthetic drive cycles (invdyn.cyclegen): reproducibility, validity, features, rendering,
and logged-data artefacts against the CSV loader. Fast: a few seconds."""
from __future__ import annotations

import functools
import hashlib
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from _cycle_strategies import cycles, manoeuvres
from invdyn import cyclegen
from invdyn.cyclegen import (
    PROFILES,
    Manoeuvre,
    generate_cycle,
    markov_manoeuvres,
    render,
    to_csv_text,
    with_logging_artefacts,
)
from invdyn.cycles import KMH, Cycle, CycleError, read_cycle_csv

# Times are k * dt rounded to 1e-9 s and speeds are km/h * (1/3.6): a rate computed from the
# samples is off by (1e-9 s / dt) relative plus a few ulp, under 1e-6 m/s^2 for dt >= 0.01 s.
RATE_TOL = 1e-6
# Speeds are converted km/h -> m/s once; 150 km/h comes back as 150 up to an ulp.
SPEED_TOL = 1e-9

SEEDS = range(200)


@functools.cache
def _generated(seed: int, profile: str) -> Cycle:
    """generate_cycle(seed, 600 s, profile) at 1 Hz, made once for the validity and the
    feature tests."""
    return generate_cycle(seed, 600.0, profile=profile)


def _rates(c: Cycle) -> np.ndarray:
    return np.diff(c.speed) / np.diff(c.time)


def _assert_valid(c: Cycle, dt: float, *, a_max: float = cyclegen.ACCEL_MAX, at_rest_end: bool = True):
    assert isinstance(c, Cycle) and c.time.size >= 2
    assert c.time[0] == 0.0
    # times are rounded to 1e-9 s: the steps are dt to that
    np.testing.assert_allclose(np.diff(c.time), dt, rtol=0, atol=2e-9)
    assert c.speed[0] == 0.0
    if at_rest_end:
        assert c.speed[-1] == 0.0
    assert np.all(c.speed >= 0.0) and c.max_speed / KMH <= cyclegen.V_MAX_KMH + SPEED_TOL
    r = _rates(c)
    assert r.max() <= a_max + RATE_TOL and r.min() >= -cyclegen.DECEL_MAX - RATE_TOL


def _zero_runs(c: Cycle) -> list[tuple[int, int]]:
    """(first, last) sample index of each run of samples at rest."""
    z = np.concatenate(([False], c.speed == 0.0, [False])).astype(np.int8)
    d = np.diff(z)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


# --------------------------------------------------------------------------- reproducibility


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("dt", [1.0, 0.1])
def test_same_seed_same_cycle_other_seed_other_cycle(profile, dt):
    a, b = generate_cycle(5, 300.0, profile=profile, dt=dt), generate_cycle(5, 300.0, profile=profile, dt=dt)
    assert a.name == b.name
    assert np.array_equal(a.time, b.time) and np.array_equal(a.speed, b.speed)
    c = generate_cycle(6, 300.0, profile=profile, dt=dt)
    assert c.time.size == a.time.size and not np.array_equal(a.speed, c.speed)
    ms = markov_manoeuvres(np.random.default_rng(5), 300.0, profile, dt=dt)
    assert ms == markov_manoeuvres(np.random.default_rng(5), 300.0, profile, dt=dt)


def _fingerprint(c: Cycle) -> str:
    # little-endian bytes, so the digest is the same on any machine
    data = c.time.astype("<f8").tobytes() + c.speed.astype("<f8").tobytes()
    return hashlib.sha256(data).hexdigest()[:16]


# Digests of this generator's output. They change only when the generator is changed on
# purpose (then update them) or when numpy changes its PCG64 stream or random() (it promises
# not to for a given bit generator): a machine that gives other digests is a bug.
GOLDEN = {
    ("mixed", 0, 1.0): "4d02f38fcb073d25",
    ("urban", 1, 0.1): "13d7b883ff8f9b3d",
    ("motorway", 2, 1.0): "1ec612f0b034fa94",
}


@pytest.mark.parametrize("profile,seed,dt", list(GOLDEN))
def test_golden_digest(profile, seed, dt):
    assert _fingerprint(generate_cycle(seed, 600.0, profile=profile, dt=dt)) == GOLDEN[profile, seed, dt]


def test_no_dependence_on_hash_seed():
    """Another process with another string hash seed gives the same cycle."""
    code = ("from invdyn.cyclegen import generate_cycle; import hashlib; c = generate_cycle(11, 400.0);"
            "print(hashlib.sha256(c.speed.astype('<f8').tobytes()).hexdigest())")
    here = hashlib.sha256(generate_cycle(11, 400.0).speed.astype("<f8").tobytes()).hexdigest()
    hash_seed = "2" if os.environ.get("PYTHONHASHSEED") == "1" else "1"
    env = dict(os.environ, PYTHONHASHSEED=hash_seed)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == here


def test_name_encodes_the_arguments():
    assert generate_cycle(42).name == "gen-mixed-s42-600s-1Hz"
    assert generate_cycle(3, 120.5, profile="urban", dt=0.1).name == "gen-urban-s3-120.5s-10Hz"
    assert generate_cycle(3, 90, profile="motorway", dt=0.3).name == "gen-motorway-s3-90s-dt0.3s"


# --------------------------------------------------------------------------- validity


@pytest.mark.parametrize("profile", PROFILES)
def test_every_generated_cycle_is_valid(profile):
    for seed in SEEDS:
        c = _generated(seed, profile)
        # the Markov chain's accelerations are at most 5 m/s^2 (A(v)), decelerations 4 m/s^2
        _assert_valid(c, 1.0, a_max=5.0)
        assert c.duration == 600.0 and c.source == ""


@pytest.mark.parametrize("profile", PROFILES)
def test_generated_cycles_at_10_hz(profile):
    for seed in range(20):
        c = generate_cycle(seed, 300.0, profile=profile, dt=0.1)
        _assert_valid(c, 0.1, a_max=5.0)
        assert c.time.size == 3001 and c.time[-1] == 300.0


@pytest.mark.parametrize("duration", [0.5, 1.0, 3.0, 7.0, 30.0])
def test_short_durations(duration):
    for seed in range(20):
        c = generate_cycle(seed, duration, profile="urban")
        _assert_valid(c, 1.0, a_max=5.0)
        assert c.duration == max(1.0, math.floor(duration + 0.5))


def test_bad_arguments():
    with pytest.raises(ValueError, match="profile"):
        generate_cycle(0, profile="rural")
    with pytest.raises(ValueError, match="dt"):
        generate_cycle(0, dt=0.0)
    with pytest.raises(ValueError, match="duration"):
        generate_cycle(0, 0.2)
    with pytest.raises(ValueError, match="kind"):
        Manoeuvre("reverse", 1.0)


# --------------------------------------------------------------------------- features


def _features(c: Cycle) -> dict[str, bool]:
    v, t = c.speed / KMH, c.time
    runs = _zero_runs(c)
    interior = [(i, j) for i, j in runs if i > 0 and j < v.size - 1]
    crawl_reaccel = False
    for k in np.flatnonzero((v[:-1] >= 2.0) & (v[:-1] <= 10.0) & (v[1:] == v[:-1])):
        after = v[k:]
        stop = np.flatnonzero(after == 0.0)
        # above any crawl speed before the next stop: re-acceleration without a stop
        if after[: stop[0] if stop.size else after.size].max() > 12.0:
            crawl_reaccel = True
            break
    last = runs[-1]
    return {
        "crawl then re-acceleration without a stop": crawl_reaccel,
        "stop of 1-3 s": any(1.0 <= t[j] - t[i] <= 3.0 for i, j in interior),
        "last stop shorter than 5 s": t[last[1]] - t[last[0]] < 5.0,
        "last stop of 0 s": last[0] == last[1],
        "moving from t = 0": v[1] > 0.0,
        "moving off after 1-4 s": 0 < runs[0][1] and t[runs[0][1]] < 5.0,
        "idle of 20 s or more": any(t[j] - t[i] >= 20.0 for i, j in interior),
        "acceleration above 4 m/s^2": _rates(c).max() > 4.0,
        "deceleration beyond 3.5 m/s^2": _rates(c).min() < -3.5,
        "above 120 km/h": v.max() > 120.0,
    }


# The counts are deterministic (fixed seeds); the floors are a third to a half of the
# counts seen when this was written, so that a deliberate retuning of the distributions
# does not fail the test, but a feature that disappears does. Seen, of 200: mixed 128 crawl
# re-accelerations, 167 with a 1-3 s stop, 57 last stops < 5 s, 15 of 0 s, 41 moving from
# t = 0, 42 after 1-4 s, 141 idles, 27 above 4 m/s^2, 25 beyond -3.5 m/s^2, 66 above
# 120 km/h; urban 151, 191, 41, -, -, -, 197, 65; stop_and_go 197, 196, 46; motorway
# above 120 km/h 193.
FLOORS = {
    "mixed": {"crawl then re-acceleration without a stop": 40, "stop of 1-3 s": 40,
              "last stop shorter than 5 s": 20, "last stop of 0 s": 5, "moving from t = 0": 20,
              "moving off after 1-4 s": 20, "idle of 20 s or more": 40,
              "acceleration above 4 m/s^2": 20, "deceleration beyond 3.5 m/s^2": 20,
              "above 120 km/h": 20},
    "urban": {"crawl then re-acceleration without a stop": 40, "stop of 1-3 s": 60,
              "last stop shorter than 5 s": 20, "idle of 20 s or more": 40,
              "acceleration above 4 m/s^2": 20},
    "stop_and_go": {"crawl then re-acceleration without a stop": 100, "stop of 1-3 s": 60,
                    "last stop shorter than 5 s": 20},
    "motorway": {"above 120 km/h": 100},
}


@pytest.mark.parametrize("profile", list(FLOORS))
def test_stressful_features_appear(profile):
    counts = dict.fromkeys(FLOORS[profile], 0)
    for seed in SEEDS:
        found = _features(_generated(seed, profile))
        for name in counts:
            counts[name] += found[name]
    low = {name: n for name, n in counts.items() if n < FLOORS[profile][name]}
    assert not low, f"{profile}: features too rare over {len(SEEDS)} seeds: {low} (all: {counts})"


def test_crawl_speeds_are_2_to_10_kmh():
    for seed in range(50):
        ms = markov_manoeuvres(np.random.default_rng(seed), 600.0, "stop_and_go")
        crawls = [m.target_speed for m in ms if m.kind == "crawl"]
        assert crawls and all(2.0 <= s <= 10.0 for s in crawls)
        # ms[0] is the lead-in, ms[-1] the closing stop, ms[-2] may be cut or held longer to
        # fit the duration; a 1-3 s stop is 1, 2 or 3 samples at 1 Hz
        assert all(1.0 <= m.duration <= 3.0 for m in ms[1:-2] if m.kind == "stop")
        assert all(20.0 <= m.duration for m in ms[1:-2] if m.kind == "idle")


# --------------------------------------------------------------------------- render


def test_render_rules():
    # empty: two samples at rest
    c = render([])
    assert c.time.tolist() == [0.0, 1.0] and c.speed.tolist() == [0.0, 0.0]
    # 36 km/h = 10 m/s at 2.5 m/s^2: 4 s, at 1 Hz and 10 Hz alike; end_at_rest brakes after
    c1 = render([Manoeuvre("launch", 2.0, 36.0, 2.5)])
    assert c1.speed[:7].tolist() == pytest.approx([0, 2.5, 5, 7.5, 10, 10, 10])
    assert c1.speed[-1] == 0.0 and _rates(c1).min() >= -1.5 - RATE_TOL   # default stop rate
    c10 = render([Manoeuvre("launch", 2.0, 36.0, 2.5)], dt=0.1)
    np.testing.assert_allclose(c10.speed_at(c1.time[:7]), c1.speed[:7], atol=1e-12)
    # clipping: crawl to [2, 10] km/h, speed to 150 km/h, rates to 5.5 / 4 m/s^2, NaN and
    # negative durations to 0
    c = render([Manoeuvre("crawl", 5.0, 0.5, 1.0)], end_at_rest=False)
    assert c.speed[-1] == pytest.approx(2.0 * KMH)
    c = render([Manoeuvre("accelerate", 1.0, 400.0, 99.0), Manoeuvre("stop", float("nan"), 50.0, -99.0)])
    assert c.max_speed == pytest.approx(150.0 * KMH)
    assert _rates(c).max() <= 5.5 + RATE_TOL and _rates(c).min() >= -4.0 - RATE_TOL
    assert c.speed[-2] > 0.0      # the stop's NaN dwell is 0: the cycle ends on reaching 0
    c = render([Manoeuvre("idle", -5.0), Manoeuvre("cruise", 3.0, 18.0, float("nan"))], end_at_rest=False)
    assert c.speed[1] > 0.0       # a negative idle is no idle: moving from t = 0
    # ramps round up to whole samples: 10 km/h at 1 m/s^2 is 2.78 s -> 3 samples
    c = render([Manoeuvre("launch", 0.0, 10.0, 1.0)], end_at_rest=False)
    assert c.time.size == 4 and _rates(c).max() <= 1.0
    # holds round to the nearest sample: 1.5 s is 2 samples at 1 Hz, 15 at 10 Hz
    for dt, n in [(1.0, 2), (0.1, 15)]:
        c = render([Manoeuvre("launch", 0.0, 3.6, 5.0), Manoeuvre("stop", 1.5, 0.0, 4.0),
                    Manoeuvre("launch", 0.0, 3.6, 5.0)], dt=dt)
        assert [j - i for i, j in _zero_runs(c)][1] == n


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(manoeuvres(max_size=8, wild=True), st.sampled_from([1.0, 0.1]), st.booleans())
def test_render_of_any_list_is_a_valid_cycle(ms, dt, end_at_rest):
    c = render(ms, dt=dt, end_at_rest=end_at_rest)
    _assert_valid(c, dt, at_rest_end=end_at_rest)


@settings(max_examples=25, deadline=None)
@given(cycles(dt=1.0))
def test_cycles_strategy_gives_valid_cycles(c):
    _assert_valid(c, 1.0)


# --------------------------------------------------------------------------- logged data


@pytest.fixture
def urban():
    return generate_cycle(7, 300.0, profile="urban")


def test_loader_accepts_noise_and_dropouts(urban, tmp_path):
    t, v = with_logging_artefacts(urban, 1, gps_noise_kmh=0.5, dropouts=3, duplicates=0)
    assert np.any(np.diff(t) > 1.5)                       # gaps
    assert np.any(v < 0.0)                                # noise at rest goes below 0
    # Irwin-Hall noise has variance 1: the sample standard deviation of ~280 draws is
    # within 20 % of 0.5 km/h (about 5 standard errors of 4.2 %; rounding to 0.01 km/h
    # adds 0.003 km/h)
    assert np.std(v - urban.speed_at(t) / KMH) == pytest.approx(0.5, rel=0.2)
    # a logger reporting |v| (or a cleaning step) would not write negatives: clip them here
    v = np.maximum(v, 0.0)
    path = tmp_path / "logged.csv"
    path.write_text(to_csv_text(t, v, comment="gps log\nwith gaps"))
    c = read_cycle_csv(path)
    assert np.array_equal(c.time, t)
    np.testing.assert_allclose(c.speed / KMH, v, rtol=1e-15, atol=0)   # the km/h -> m/s factor
    # a dropout is a gap, interpolated linearly
    k = int(np.argmax(np.diff(t)))
    mid = 0.5 * (t[k] + t[k + 1])
    assert c.speed_at(mid) / KMH == pytest.approx(0.5 * (v[k] + v[k + 1]), abs=1e-12)


def test_loader_rejects_duplicates_with_file_and_line(urban, tmp_path):
    t, v = with_logging_artefacts(urban, 2, gps_noise_kmh=0.0, dropouts=1, duplicates=2)
    i = int(np.flatnonzero(np.diff(t) == 0.0)[0]) + 1
    path = tmp_path / "dup.csv"
    path.write_text(to_csv_text(t, v))
    with pytest.raises(CycleError) as err:
        read_cycle_csv(path)
    # line 1 is the header; sample i is on line 2 + i, the one it repeats on line 1 + i
    assert str(err.value).startswith(f"{path.resolve()}:{2 + i}: duplicate time")
    assert f"also on line {1 + i}" in str(err.value)


def test_loader_rejects_negative_speed_with_file_and_line(urban, tmp_path):
    t, v = with_logging_artefacts(urban, 3, gps_noise_kmh=0.5, dropouts=0, duplicates=0)
    i = int(np.flatnonzero(v < 0.0)[0])
    path = tmp_path / "neg.csv"
    path.write_text(to_csv_text(t, v, comment="one comment line"))
    with pytest.raises(CycleError, match="negative speed") as err:
        read_cycle_csv(path)
    assert str(err.value).startswith(f"{path.resolve()}:{3 + i}: negative speed")


def test_artefacts_are_reproducible_and_keep_the_ends(urban):
    a = with_logging_artefacts(urban, 4, dropouts=4, duplicates=3)
    b = with_logging_artefacts(urban, 4, dropouts=4, duplicates=3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    t, _ = a
    assert t[0] == urban.time[0] and t[-1] == urban.time[-1]
    assert np.sum(np.diff(t) == 0.0) == 3
    # without artefacts the CSV round trip is exact
    t0, v0 = with_logging_artefacts(urban, 4, gps_noise_kmh=0.0, dropouts=0, duplicates=0)
    assert np.array_equal(t0, urban.time)
    # logged to 0.01 km/h: off by half of that at most, plus the m/s -> km/h round trip (ulps)
    np.testing.assert_allclose(v0, urban.speed / KMH, rtol=0, atol=0.005 + 1e-9)


def test_raw_log_with_all_artefacts_is_rejected_at_a_line(urban, tmp_path):
    t, v = with_logging_artefacts(urban, 5)   # defaults: noise, dropouts and a duplicate
    path = tmp_path / "raw.csv"
    path.write_text(to_csv_text(t, v))
    with pytest.raises(CycleError, match=r"^.*raw\.csv:\d+: (negative speed|duplicate time)"):
        read_cycle_csv(path)


@pytest.mark.parametrize("seed", range(6))
def test_shift_sequence_variant(seed):
    """with_shift_sequence: the same speed trace; first gear over the 5 s before every launch
    (a sample at rest added where none is); neutral elsewhere at rest; gears 0..5; every gear
    other than the neutral of a stop held at least 2 s."""
    from invdyn.cyclegen import with_shift_sequence
    up, down = (17.0, 34.0, 53.0, 73.0), (11.0, 27.0, 45.0, 62.0)
    cycle = generate_cycle(seed, 120.0, profile=PROFILES[seed % len(PROFILES)])
    shifted = with_shift_sequence(cycle, up, down)
    fine = np.linspace(0.0, cycle.time[-1], 4001)
    np.testing.assert_allclose(shifted.speed_at(fine), cycle.speed_at(fine), atol=1e-12)
    g, v, t = shifted.gear, shifted.speed, shifted.time
    assert g.min() >= 0 and g.max() <= 5
    launches = t[np.flatnonzero((v[:-1] == 0.0) & (v[1:] > 0.0))]
    for launch in launches[launches > 0.0]:     # (a cycle that moves off at once has no time before)
        assert np.all(shifted.gear_at(np.linspace(max(launch - 4.99, 0.0), launch - 1e-3, 50)) == 1)
    rest = np.flatnonzero((v[:-1] == 0.0) & (v[1:] == 0.0))
    lead = np.array([any(0.0 <= L - t[i] <= 5.0 + 1e-9 for L in launches) for i in rest], dtype=bool)
    assert np.all(g[rest][~lead] == 0)
    changes = np.flatnonzero(np.diff(g) != 0) + 1
    for a, b in zip(changes[:-1], changes[1:]):
        assert g[a] == 0 or t[b] - t[a] >= 2.0 - 1e-9, (t[a], t[b], g[a])
