"""Tests of the drive-cycle library: built-in data, the CSV loader and the rest lead-in."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from invdyn.cycles import (
    BUILTIN,
    KMH,
    MPH,
    Cycle,
    CycleError,
    builtin_names,
    load_cycle,
    read_cycle_csv,
    rest_at_end,
    rest_notes,
    with_rest_at_ends,
)

CYCLES_DIR = Path(__file__).resolve().parents[1] / "cycles"

# Published facts (DESIGN.md, "Drive-cycle facts"): duration [s], distance [km] (range),
# maximum speed [km/h].
FACTS = {
    "NEDC": (1180, (11.01, 11.02), 120.0),
    "NEDC_gears": (1180, (11.01, 11.02), 120.0),
    "UDDS": (1369, (11.99, 11.99), 91.2),
    "FTP75": (1874, (17.77, 17.77), 91.2),
    "HWFET": (765, (16.51, 16.51), 96.4),
    "US06": (600, (12.89, 12.89), 129.2),
    "WLTC3b": (1800, (23.27, 23.27), 131.3),
}

# The published distances are rounded to 0.01 km, and sources differ in the last digit
# depending on how they integrate per-second data (trapezoid vs. rectangle sums) and on
# mph/km/h rounding: 0.01 km is the resolution of the facts, not of our integration.
DISTANCE_TOL_KM = 0.01
# Published maxima are rounded to 0.1 km/h (EPA's are 0.1 mph converted: 56.7 mph = 91.25 km/h).
MAX_SPEED_TOL_KMH = 0.1


def _load_script(name: str):
    """Import a build script of cycles/ by file path (the package never imports them)."""
    spec = importlib.util.spec_from_file_location(f"_cycles_{name}", CYCLES_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------------------- built-ins


def test_builtin_names_match_registry():
    assert builtin_names() == list(BUILTIN) == list(FACTS)


@pytest.mark.parametrize("name", list(FACTS))
def test_builtin_matches_published_facts(name):
    duration, (d_lo, d_hi), vmax = FACTS[name]
    cycle = load_cycle(name)
    assert cycle.name == name
    assert cycle.time[0] == 0.0
    assert cycle.duration == duration
    assert d_lo - DISTANCE_TOL_KM <= cycle.distance / 1000.0 <= d_hi + DISTANCE_TOL_KM
    assert cycle.max_speed / KMH == pytest.approx(vmax, abs=MAX_SPEED_TOL_KMH)
    assert cycle.speed[0] == 0.0 and cycle.speed[-1] == 0.0
    assert Path(cycle.source).is_absolute() and Path(cycle.source).is_file()


def test_nedc_distance_within_its_range():
    # NEDC is given as a range: no rounding slack needed, it must lie inside it.
    assert 11.01 <= load_cycle("NEDC").distance / 1000.0 <= 11.02


@pytest.mark.parametrize(
    "name, tolerance",
    [("NEDC", 2 * KMH), ("WLTC3b", 2 * KMH), ("UDDS", 2 * MPH), ("FTP75", 2 * MPH),
     ("HWFET", 2 * MPH), ("US06", 2 * MPH)],
)
def test_builtin_tolerance_band(name, tolerance):
    cycle = load_cycle(name)
    assert cycle.speed_tolerance == pytest.approx(tolerance, rel=1e-12)
    assert cycle.time_tolerance == 1.0


@pytest.mark.parametrize("alias, name", [("nedc", "NEDC"), ("FTP-75", "FTP75"),
                                         ("ftp75", "FTP75"), ("WLTC", "WLTC3b"),
                                         ("wltc3B", "WLTC3b")])
def test_builtin_lookup_is_case_insensitive_with_aliases(alias, name):
    assert load_cycle(alias).name == name


def test_builtin_dir_argument(tmp_path):
    (tmp_path / "NEDC.csv").write_text("time,speed\n0,0\n10,36\n")
    cycle = load_cycle("NEDC", builtin_dir=tmp_path)
    assert cycle.duration == 10.0
    assert cycle.speed_tolerance == pytest.approx(2 * KMH)


def test_nedc_generated_from_table_equals_committed_file():
    make_nedc = _load_script("make_nedc")
    points = make_nedc.build_nedc(make_nedc.read_segments())
    assert make_nedc.format_csv(points) == (CYCLES_DIR / "NEDC.csv").read_text(encoding="utf-8")
    rows = make_nedc.with_gears(points, make_nedc.read_gears())
    assert make_nedc.format_gears_csv(rows) == (CYCLES_DIR / "NEDC_gears.csv").read_text(encoding="utf-8")
    # 4 x 195 s ECE + 400 s EUDC, parts joined at rest
    assert points[-1][0] == 1180.0
    ece = load_cycle("NEDC")
    np.testing.assert_array_equal(ece.speed_at(np.arange(0, 195)), ece.speed_at(np.arange(585, 780)))


def test_nedc_gears_is_nedc_with_the_regulations_shift_sequence():
    """The same speed trace as NEDC (rows added where a shift falls between breakpoints lie on
    its lines), with the gears of UNECE R83's operation tables: the urban part's third gear
    from 35 km/h, the EUDC's fifth at 70 km/h and above; at rest neutral, except first gear (the
    regulation's K1) in the 5 s before each launch of the urban part and the EUDC's first 20 s."""
    plain, shifted = load_cycle("NEDC"), load_cycle("NEDC_gears")
    assert plain.gear is None
    np.testing.assert_allclose(shifted.speed, plain.speed_at(shifted.time), atol=1e-12)
    assert set(plain.time) <= set(shifted.time)
    gear_at = dict(zip(shifted.time, shifted.gear))
    assert [gear_at[t] for t in (0, 11, 56, 135, 178, 185)] == [0, 1, 2, 3, 2, 0]     # first ECE part
    assert [gear_at[t] for t in (800, 807, 818, 828, 841, 895, 981, 1150)] == [1, 2, 3, 4, 5, 4, 5, 0]
    launches = shifted.time[np.flatnonzero((shifted.speed[:-1] == 0.0) & (shifted.speed[1:] > 0.0))]
    assert len(launches) == 13
    for launch in launches:
        assert shifted.gear_at(launch - 4.99) == 1 and shifted.gear_at(launch - 5.01) == (1 if launch > 780 else 0)
    at_rest = np.flatnonzero((shifted.speed[:-1] == 0.0) & (shifted.speed[1:] == 0.0))
    k1 = np.array([any(0.0 <= launch - shifted.time[i] <= 20.0 for launch in launches) for i in at_rest])
    assert np.all(shifted.gear[at_rest][~k1] == 0) and np.all(shifted.gear[at_rest][k1] <= 1)
    assert set(shifted.gear) == {0, 1, 2, 3, 4, 5}


def test_gear_column_is_read_and_held_between_samples(tmp_path):
    path = tmp_path / "shifts.csv"
    path.write_text("# a launch in first, then second\nTime,Speed,Gear\n0,0,0\n2,0,1\n6,20,2\n\n9,30,2\n")
    cycle = read_cycle_csv(path)
    assert cycle.gear.tolist() == [0, 1, 2, 2]
    assert cycle.row_lines.tolist() == [3, 4, 5, 7]
    assert cycle.gear_at([0.0, 1.99, 2.0, 5.9, 6.0, 20.0]).tolist() == [0, 0, 1, 1, 2, 2]
    padded = with_rest_at_ends(cycle, 5.0)          # 3 s of idle before it, in neutral
    assert padded.time.tolist() == [0.0, 3.0, 5.0, 9.0, 12.0]
    assert padded.gear.tolist() == [0, 0, 1, 2, 2] and padded.row_lines.tolist() == [3, 3, 4, 5, 7]
    assert read_cycle_csv(CYCLES_DIR / "NEDC.csv").gear is None


@pytest.mark.parametrize("text, line, fragment", [
    ("time,speed,gear\n0,0,0\n5,10,1.5\n", 3, "not a whole number"),
    ("time,speed,gear\n0,0,0\n5,10,-1\n", 3, "not a whole number"),
    ("time,speed,gear\n0,0,0\n5,10,x\n", 3, "non-numeric gear"),
    ("time,speed,gear,gear\n0,0,0,0\n5,10,1,1\n", 1, "more than once"),
])
def test_bad_gear_column_names_file_and_line(tmp_path, text, line, fragment):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(CycleError, match=rf"bad\.csv:{line}: .*{fragment}"):
        read_cycle_csv(path)


def test_ftp75_is_udds_plus_its_first_505_s():
    udds, ftp = load_cycle("UDDS"), load_cycle("FTP75")
    n = udds.time.size  # 0..1369 s
    np.testing.assert_array_equal(ftp.time[:n], udds.time)
    np.testing.assert_array_equal(ftp.speed[:n], udds.speed)
    head = udds.time <= 505.0
    np.testing.assert_array_equal(ftp.time[n - 1:], udds.time[head] + 1369.0)
    np.testing.assert_array_equal(ftp.speed[n - 1:], udds.speed[head])


def test_speed_at_interpolates_and_extends():
    cycle = Cycle("t", np.array([0.0, 10.0, 20.0]), np.array([0.0, 10.0, 4.0]), "")
    np.testing.assert_allclose(cycle.speed_at([-5.0, 0.0, 5.0, 15.0, 20.0, 99.0]),
                               [0.0, 0.0, 5.0, 7.0, 4.0, 4.0])
    assert cycle.distance == pytest.approx(50.0 + 70.0)
    assert cycle.max_speed == 10.0


def test_cycle_arrays_are_read_only():
    cycle = load_cycle("NEDC")
    with pytest.raises(ValueError):
        cycle.speed[0] = 1.0


# --------------------------------------------------------------------------- CSV format


def _write(tmp_path: Path, text: str, name: str = "cyc.csv", encoding: str = "utf-8") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode(encoding))
    return path


def test_bom_comments_blank_lines_and_extra_columns(tmp_path):
    text = ("# provenance\n\n  # indented comment\nTime , Grade, SPEED\n"
            "0, 0.1, 0\n# in between\n\n1.5, 0, 36\n3, 0, 18\n")
    path = _write(tmp_path, text, encoding="utf-8-sig")
    cycle = read_cycle_csv(path)
    assert cycle.name == "cyc"
    np.testing.assert_array_equal(cycle.time, [0.0, 1.5, 3.0])
    np.testing.assert_allclose(cycle.speed, [0.0, 10.0, 5.0])
    assert cycle.source == str(path.resolve())
    assert cycle.first_row_line == 5


def test_speed_mps_column(tmp_path):
    cycle = read_cycle_csv(_write(tmp_path, "time,speed_mps\n0,0\n1,2.5\n"))
    np.testing.assert_array_equal(cycle.speed, [0.0, 2.5])


def test_relative_path_resolved_against_cwd(tmp_path, monkeypatch):
    sub = tmp_path / "sub"
    sub.mkdir()
    _write(sub, "time,speed\n0,0\n1,3.6\n", name="mine.csv")
    monkeypatch.chdir(tmp_path)
    cycle = load_cycle("sub/mine.csv")
    assert cycle.name == "mine"
    assert cycle.source == str((sub / "mine.csv").resolve())
    assert cycle.speed_tolerance == pytest.approx(2 * KMH)


def test_missing_file(tmp_path):
    with pytest.raises(CycleError, match="no such cycle file.*NEDC"):
        load_cycle(tmp_path / "nope.csv")


@pytest.mark.parametrize(
    "text, line, reason",
    [
        ("", 1, "empty file"),
        ("# only comments\n\n", 1, "empty file"),
        ("0,0\n1,10\n", 1, "expected a header line"),
        ("# c\nt_s,speed\n0,0\n1,1\n", 2, "'t_s' has another unit"),
        ("# c\nclock,speed\n0,0\n1,1\n", 2, "missing 'time' column"),
        ("time,velocity_kmh\n0,0\n1,1\n", 1, "'speed' [km/h] or 'speed_mps' [m/s]"),
        ("time,grade\n0,0\n1,1\n", 1, "missing speed column"),
        ("time,grade\n0,0\n1,1\n", 1, "'speed' [km/h] or 'speed_mps' [m/s]"),
        ("time,speed_mph\n0,0\n1,1\n", 1, "'speed_mph' has another unit"),
        ("time,speed [mph]\n0,0\n1,1\n", 1, "'speed [mph]' has another unit"),
        ("time_min,speed\n0,0\n1,1\n", 1, "'time_min' has another unit"),
        ("time,speed,speed_mps\n0,0,0\n1,1,1\n", 1, "more than one speed column"),
        ("time,speed\n0,0\n1,1,7\n", 3, "wrong number of fields: 3, the header has 2"),
        ("time,speed\n0,0\n1\n", 3, "wrong number of fields: 1"),
        ("time,speed\n0,0\n\n# x\n1,fast\n", 5, "non-numeric speed value 'fast'"),
        ("time,speed\n0,0\nabc,1\n", 3, "non-numeric time value 'abc'"),
        ("time,speed\n0,0\n1,nan\n", 3, "speed value 'nan' is not finite"),
        ("time,speed\n0,0\ninf,1\n", 3, "time value 'inf' is not finite"),
        ("time,speed\n0,0\n1,-0.5\n", 3, "negative speed"),
        ("time,speed\n0,0\n1,1\n1,2\n", 4, "duplicate time 1 s (also on line 3)"),
        ("time,speed\n0,0\n2,1\n1,2\n", 4, "time decreases"),
        ("time,speed\n0,0\n", 2, "at least 2 data rows, found 1"),
        ("# c\ntime,speed\n", 2, "at least 2 data rows, found 0"),
    ],
)
def test_loader_errors_name_file_line_and_reason(tmp_path, text, line, reason):
    path = _write(tmp_path, text, name="bad_cycle.csv")
    with pytest.raises(CycleError) as info:
        read_cycle_csv(path)
    message = str(info.value)
    assert message.startswith(f"{path.resolve()}:{line}: "), message
    assert "bad_cycle.csv" in message
    assert reason in message, message


def test_not_utf8(tmp_path):
    path = tmp_path / "latin.csv"
    path.write_bytes("time,speed\n0,0\n1,1 \xb0\n".encode("latin-1"))
    with pytest.raises(CycleError, match="latin.csv: not UTF-8"):
        read_cycle_csv(path)


# --------------------------------------------------------------------------- rest lead-in


def test_hwfet_lead_in():
    hwfet = load_cycle("HWFET")
    # at rest at 0, 1 and 2 s; 2 mph at 3 s, so moving from just after t = 2 s
    assert hwfet.speed[2] == 0.0 and hwfet.speed[3] > 0.0
    longer = with_rest_at_ends(hwfet, 5.0)
    # 5 s of rest need 3 s more in front: speed is linear between 2 s and 3 s, so with only
    # 2 s prepended the vehicle would move from 4 s on, inside the 5 s.
    assert longer.idle_prepended == pytest.approx(3.0)
    assert longer.time[0] == 0.0
    # HWFET rests 2 s at its end: 3 s of idle appended
    assert rest_at_end(hwfet) == pytest.approx(2.0) and longer.idle_appended == pytest.approx(3.0)
    assert longer.duration == pytest.approx(hwfet.duration + 3.0 + 3.0)
    assert longer.distance == pytest.approx(hwfet.distance)
    t = np.linspace(0.0, 5.0, 501)
    assert np.all(longer.speed_at(t) == 0.0)
    assert longer.speed_at(5.0 + 1e-6) > 0.0
    np.testing.assert_allclose(longer.speed_at(hwfet.time + 3.0), hwfet.speed)


def test_rest_tail_appended_where_the_last_stop_is_short():
    """A cycle that stops 1 s before its end gets 4 s of idle for a = 5 s, so the smoothed speed
    ends at rest; one that ends moving keeps its end; one that rests long enough is kept."""
    short = Cycle("short", [0.0, 6.0, 20.0, 30.0, 31.0], [0.0, 0.0, 30.0 * KMH, 0.0, 0.0], source="")
    longer = with_rest_at_ends(short, 5.0)
    assert rest_at_end(short) == pytest.approx(1.0)
    assert longer.idle_appended == pytest.approx(4.0) and longer.idle_prepended == 0.0
    assert longer.time[-1] == pytest.approx(35.0) and longer.speed[-1] == 0.0
    assert longer.distance == pytest.approx(short.distance)
    assert rest_notes(longer, 5.0) == ["4.0 s of idle appended so that the cycle is at rest for a = 5 s before its end"]
    moving = Cycle("moving", [0.0, 6.0, 20.0], [0.0, 0.0, 30.0 * KMH], source="")
    assert with_rest_at_ends(moving, 5.0) is moving
    assert with_rest_at_ends(longer, 5.0) is longer


def test_lead_in_not_needed_returns_cycle():
    nedc = load_cycle("NEDC")  # at rest for 11 s
    assert with_rest_at_ends(nedc, 5.0) is nedc
    assert with_rest_at_ends(nedc, 0.0) is nedc
    assert with_rest_at_ends(nedc, 12.0).idle_prepended == pytest.approx(1.0)


def test_lead_in_rejects_cycle_not_starting_at_rest(tmp_path):
    path = _write(tmp_path, "# moving start\ntime,speed\n\n0,5\n1,6\n", name="rolling.csv")
    cycle = read_cycle_csv(path)
    with pytest.raises(CycleError) as info:
        with_rest_at_ends(cycle, 5.0)
    message = str(info.value)
    assert message.startswith(f"{path.resolve()}:4: ")
    assert "cycle must start at rest" in message


def test_lead_in_rejects_negative_rest():
    with pytest.raises(CycleError):
        with_rest_at_ends(load_cycle("NEDC"), -1.0)
