"""Sweeps: grid and cases parsing, incremental rows, resume, the Dask path, the report."""
from __future__ import annotations

import csv

import pytest

from invdyn import sweep
from invdyn.fp import FPParams
from invdyn.sweep import SweepError


def _cases(n_mass=3, cycles=("NEDC",)):
    axes = [sweep.parse_grid_spec("SP", "a=4,5"), sweep.parse_grid_spec("SP", f"vehicle_mass=1100:1700:{n_mass}")]
    return sweep.grid_cases("SP", list(cycles), "inverse", axes)


def _strip(rows):
    """Rows keyed by case id without the timing columns."""
    return {r["case_id"]: {k: v for k, v in r.items() if k not in sweep.TIMING_FIELDS} for r in rows}


def test_grid_axes():
    assert sweep.parse_grid_spec("SP", "vehicle_mass=1000:2000:3") == ("vehicle_mass", [1000.0, 1500.0, 2000.0])
    assert sweep.parse_grid_spec("SP", "a=4, 5") == ("a", [4.0, 5.0])
    name, values = sweep.parse_grid_spec("SP", "gear_ratios=3.5,2,1.3,1,0.8;3.8,2.1,1.4,1,0.8")
    assert values == [(3.5, 2.0, 1.3, 1.0, 0.8), (3.8, 2.1, 1.4, 1.0, 0.8)]
    for bad in ("nonsense=1,2", "vehicle_mass=", "vehicle_mass=1:2", "vehicle_mass=heavy", "vehicle_mass=1:2:x"):
        with pytest.raises(SweepError):
            sweep.parse_grid_spec("SP", bad)
    cases = _cases()
    assert len(cases) == 6 and len({c.case_id for c in cases}) == 6
    assert cases[0].case_id == _cases()[0].case_id          # stable across runs
    with pytest.raises(SweepError):
        sweep.grid_cases("SP", ["no_such_cycle"], "inverse", [("a", [5.0])])


def test_cases_csv(tmp_path):
    path = tmp_path / "cases.csv"
    path.write_text("# two cars\nvehicle_mass,wheel_radius,cycle\n1200,0.3,NEDC\n1600,0.32,HWFET\n")
    cases = sweep.csv_cases("SP", [], "inverse", path)
    assert [(c.cycle, c.settings()) for c in cases] == [("NEDC", {"vehicle_mass": 1200.0, "wheel_radius": 0.3}),
                                                        ("HWFET", {"vehicle_mass": 1600.0, "wheel_radius": 0.32})]
    path.write_text("vehicle_mass\n1200\nheavy\n")
    with pytest.raises(SweepError, match="row 3"):
        sweep.csv_cases("SP", ["NEDC"], "inverse", path)


def test_invalid_case_is_a_row_with_its_reason(tmp_path):
    cases = sweep.grid_cases("SP", ["NEDC"], "inverse", [("vehicle_mass", [1500.0, 99.0])])
    rows = sweep.run_sweep(cases, tmp_path / "out.csv", progress=False).rows
    assert rows[0]["status"] == "ok" and rows[1]["status"].startswith("error: vehicle_mass = 99.0 kg is outside")


def test_interrupted_sweep_resumes_without_recomputing(tmp_path):
    cases = _cases()
    full = sweep.run_sweep(cases, tmp_path / "full.csv", chunk_size=2, progress=False)
    assert full.computed == 6

    out = tmp_path / "part.csv"

    def stop(n):
        if n >= 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(cases, out, chunk_size=2, progress=False, on_chunk=stop)
    header, rows = sweep.read_rows(out)
    assert len(rows) == 2                                     # what finished is on disk
    with pytest.raises(SweepError, match="--resume"):
        sweep.run_sweep(cases, out, progress=False)
    with open(out, "a") as fh:                                # a row torn by a kill mid-write
        fh.write("deadbeef,3,SP,NE")
    seen = []
    real = sweep.run_chunk

    def counting(chunk, *args, **kwargs):
        seen.extend(c.case_id for c in chunk)
        return real(chunk, *args, **kwargs)

    sweep.run_chunk = counting
    try:
        resumed = sweep.run_sweep(cases, out, resume=True, chunk_size=2, progress=False)
    finally:
        sweep.run_chunk = real
    assert resumed.skipped == 2 and resumed.computed == 4
    assert not set(seen) & {r["case_id"] for r in rows}       # finished cases were not recomputed
    _, merged = sweep.read_rows(out)
    _, reference = sweep.read_rows(tmp_path / "full.csv")
    assert len(merged) == 6 and _strip(merged) == _strip(reference)
    again = sweep.run_sweep(cases, out, resume=True, progress=False)
    assert again.computed == 0 and again.skipped == 6


def test_resume_refuses_another_sweeps_file(tmp_path):
    out = tmp_path / "out.csv"
    sweep.run_sweep(_cases(1), out, progress=False)
    other = sweep.grid_cases("SP", ["NEDC"], "inverse", [("wheel_radius", [0.3])])
    with pytest.raises(SweepError, match="different sweep"):
        sweep.run_sweep(other, out, resume=True, progress=False)


def test_dask_local_cluster_gives_the_serial_rows(tmp_path):
    """A LocalCluster of 2 worker processes; chunks of 2 so both workers get work. Batch
    cases (SP inverse on NEDC) and solo cases (FP inverse on a 60 s cycle) both."""
    from distributed import LocalCluster

    short = tmp_path / "short.csv"
    short.write_text("time,speed\n0,0\n8,0\n20,30\n40,30\n52,0\n60,0\n")
    sweeps = {"sp": _cases(),
              "fp": sweep.grid_cases("FP", [str(short)], "inverse", [("driveshaft_damping", [60.0, 85.0, 120.0])])}
    serial = {k: sweep.run_sweep(c, tmp_path / f"{k}_serial.csv", progress=False) for k, c in sweeps.items()}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dist = {k: sweep.run_sweep(c, tmp_path / f"{k}_dask.csv", scheduler=cluster.scheduler_address, chunk_size=2,
                                   progress=False) for k, c in sweeps.items()}
    for k in sweeps:
        assert dist[k].computed == serial[k].computed == len(sweeps[k])
        _, a = sweep.read_rows(tmp_path / f"{k}_serial.csv")
        _, b = sweep.read_rows(tmp_path / f"{k}_dask.csv")
        assert _strip(a) == _strip(b)
        assert {r["engine"] for r in a} == {"batch"}
        assert all(r["status"] == "ok" for r in a)


def test_consistency_and_report(tmp_path):
    header = ["case_id", "case", "model", "cycle", "method", "a", "wheel_radius", *sweep.RESULT_FIELDS]
    fuel = {("inverse", "4", "0.3"): 8.595, ("inverse", "5", "0.3"): 8.627, ("inverse", "4", "0.45"): 7.265,
            ("inverse", "5", "0.45"): 7.271, ("forward", "4", "0.3"): 8.619, ("forward", "5", "0.3"): 8.634,
            ("forward", "4", "0.45"): 7.315, ("forward", "5", "0.45"): 7.293}     # the paper's Table I
    path = tmp_path / "t1.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for i, ((method, a, r), f) in enumerate(fuel.items()):
            w.writerow([f"id{i}", i, "SP", "NEDC", method, a, r, f, 0, 0, 0, 0, "batch", "ok", 0.001])
    h, rows = sweep.load_results(path)
    entries = {e["method"]: e for e in sweep.consistency(rows, h, "a", "wheel_radius")}
    assert entries["inverse"]["consistent"] and not entries["forward"]["consistent"]
    text = sweep.write_report(path, png=tmp_path / "t1.png", ranking_csv=tmp_path / "rank.csv", rank_by="a",
                              across="wheel_radius")
    assert "NOT consistent" in text and (tmp_path / "t1.png").stat().st_size > 1000
    ranked = list(csv.DictReader(open(tmp_path / "rank.csv")))
    assert ranked[0]["rank"] == "1" and float(ranked[0]["fuel_l_per_100km"]) == 7.293
    with pytest.raises(SweepError):
        sweep.consistency(rows, h, "vehicle_mass", "a")


def test_cases_times_cycles(tmp_path):
    """Every case on every cycle: one batch group per cycle, rows in case order."""
    cases = sweep.grid_cases("SP", ["NEDC", "HWFET"], "inverse", [("vehicle_mass", [1200.0, 1500.0])])
    rows = sweep.run_sweep(cases, tmp_path / "two.csv", progress=False).rows
    assert [(r["cycle"], r["vehicle_mass"]) for r in rows] == [("NEDC", 1200.0), ("NEDC", 1500.0),
                                                              ("HWFET", 1200.0), ("HWFET", 1500.0)]
    assert all(r["engine"] == "batch" and r["status"] == "ok" for r in rows)
    nedc, hwfet = rows[0]["fuel_l_per_100km"], rows[2]["fuel_l_per_100km"]
    assert 4.0 < hwfet < nedc < 10.0          # steady highway driving burns less per km than NEDC


def test_solo_cases_on_local_processes_equal_one_process(tmp_path):
    """Without Dask, solo cases (here FP's inverse with ``engine="solo"``) run on local
    processes: same rows as one process, and as the batch."""
    short = tmp_path / "short.csv"
    short.write_text("time,speed\n0,0\n8,0\n20,30\n40,30\n52,0\n60,0\n")
    cases = sweep.grid_cases("FP", [str(short)], "inverse", [("driveshaft_stiffness", [3000.0, 3600.0, 5000.0])])
    one = sweep.run_sweep(cases, tmp_path / "one.csv", workers=1, progress=False, engine="solo")
    two = sweep.run_sweep(cases, tmp_path / "two.csv", workers=2, progress=False, engine="solo")
    batch = sweep.run_sweep(cases, tmp_path / "batch.csv", progress=False)
    assert one.computed == two.computed == batch.computed == 3
    _, a = sweep.read_rows(tmp_path / "one.csv")
    _, b = sweep.read_rows(tmp_path / "two.csv")
    _, c = sweep.read_rows(tmp_path / "batch.csv")
    assert _strip(a) == _strip(b) and {r["engine"] for r in a} == {"solo"} and {r["engine"] for r in c} == {"batch"}
    for solo, batched in zip(a, c):     # the same compiled run_case: round-off (tests/test_inverse_batch.py)
        for name in ("fuel_l_per_100km", "max_tracking_error_kmh", "band_excess_kmh", "saturation_time_s"):
            assert float(batched[name]) == pytest.approx(float(solo[name]), rel=1e-12, abs=1e-12), name


def test_batch_and_solo_rows_count_the_same_clamped_time(tmp_path):
    """FP on FTP-75 has two grid points at closed throttle with the brake off (CLOSED) and none
    at wide open: both kinds of row count them as clamped, 0.2 s."""
    cases = sweep.grid_cases("FP", ["FTP75"], "inverse", [("vehicle_mass", [FPParams().vehicle_mass])])
    solo = sweep.run_sweep(cases, tmp_path / "solo.csv", progress=False, engine="solo", workers=1).rows
    batch = sweep.run_sweep(cases, tmp_path / "batch.csv", progress=False).rows
    assert solo[0]["engine"] == "solo" and batch[0]["engine"] == "batch"
    assert solo[0]["saturation_time_s"] == pytest.approx(0.2, abs=1e-9)
    assert batch[0]["saturation_time_s"] == pytest.approx(solo[0]["saturation_time_s"], abs=1e-9)
