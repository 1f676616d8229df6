"""The console script: every command, --help, one-line errors with exit status 2."""
from __future__ import annotations

import csv

import pytest

from invdyn.cli import main

COMMANDS = ("cycles", "params", "simulate", "compare", "sweep", "report", "fmu-run")


@pytest.mark.parametrize("command", COMMANDS)
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert f"usage: invdyn {command}" in capsys.readouterr().out


def _short_cycle(tmp_path):
    """A 60 s cycle: 0 -> 30 km/h -> 0, so that forward runs take about a second."""
    path = tmp_path / "short.csv"
    path.write_text("time,speed\n0,0\n8,0\n20,30\n40,30\n52,0\n60,0\n")
    return path


def test_cycles_list_show_plot(tmp_path, capsys):
    assert main(["cycles"]) == 0
    out = capsys.readouterr().out
    nedc = next(line for line in out.splitlines() if line.startswith("NEDC"))
    assert nedc.split()[1:4] == ["1180", "11.013", "120.0"]
    png = tmp_path / "nedc.png"
    assert main(["cycles", "NEDC", "--plot", str(png)]) == 0
    assert "duration 1180 s" in capsys.readouterr().out and png.stat().st_size > 1000


def test_params_lists_units(capsys):
    assert main(["params", "--model", "FP"]) == 0
    out = capsys.readouterr().out
    assert any(line.split()[:2] == ["vehicle_mass", "kg"] for line in out.splitlines())
    assert any(line.split()[:2] == ["driveshaft_stiffness", "N.m/rad"] for line in out.splitlines())
    assert any(line.split()[:2] == ["a", "s"] for line in out.splitlines())


def test_simulate_writes_series_and_plot(tmp_path, capsys):
    out, png = tmp_path / "run.csv", tmp_path / "run.png"
    assert main(["simulate", "--set", "vehicle_mass=1700", "wheel_radius=0.32", "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "L/100 km" in text and "max |v - v_cycle|" in text and "run time" in text
    rows = list(csv.DictReader(open(out)))
    assert float(rows[-1]["time [s]"]) == pytest.approx(1180.0, abs=0.2) and "fuel_mass [kg]" in rows[0]
    assert png.stat().st_size > 1000


def test_compare_inverse_forward(tmp_path, capsys):
    png = tmp_path / "cmp.png"
    assert main(["compare", "--cycle", str(_short_cycle(tmp_path)), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "SP inverse" in text and "SP forward" in text and "fuel forward - inverse" in text
    assert png.stat().st_size > 1000


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--set", "colour=red"], "unknown parameter 'colour'"),
    (["simulate", "--set", "vehicle_mass=heavy"], "is not a number"),
    (["simulate", "--set", "vehicle_mass=10"], "outside"),
    (["simulate", "--cycle", "nowhere.csv"], "no such cycle file"),
    (["simulate", "--out", "x.parquet", "--cycle", "nowhere.csv"], "no such cycle file"),
    (["sweep", "--out", "x.csv"], "nothing to sweep"),
    (["sweep", "--grid", "mass=1,2"], "unknown parameter 'mass'"),
    (["sweep", "--grid", "a=4,5", "--cycle", "nowhere"], "no such cycle file"),
    (["report", "missing.csv"], "missing.csv"),
])
def test_bad_input_is_one_line_and_status_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("invdyn: error: ") and message in err and err.count("\n") == 1


def test_rank_by_needs_across(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--grid", "a=4,5", "--rank-by", "a"])
    assert exc.value.code == 2


def test_sweep_report_and_resume(tmp_path, capsys):
    out = tmp_path / "s.csv"
    argv = ["sweep", "--grid", "a=4,5", "wheel_radius=0.3,0.45", "--out", str(out), "--rank-by", "a",
            "--across", "wheel_radius", "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "computed 4 case(s)" in text and "ranking of a by fuel" in text
    assert (tmp_path / "s.png").stat().st_size > 1000 and (tmp_path / "s_ranking.csv").exists()
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 4 and all(r["status"] == "ok" and r["engine"] == "batch" for r in rows)
    assert all(float(r["co2_g_per_km"]) == pytest.approx(float(r["fuel_l_per_100km"]) * 0.745 * 31.7, rel=1e-9) for r in rows)
    assert main(argv) == 2 and "--resume" in capsys.readouterr().err
    assert main(argv + ["--resume", "--no-report"]) == 0
    assert "computed 0 case(s), skipped 4" in capsys.readouterr().out
    assert main(["report", str(out), "--rank-by", "a", "--across", "wheel_radius"]) == 0


def test_simulate_fp_short_cycle_and_parquet(tmp_path, capsys):
    cycle = _short_cycle(tmp_path)
    out = tmp_path / "fp.csv"
    assert main(["simulate", "--model", "FP", "--cycle", str(cycle), "--set", "driveshaft_stiffness=5000",
                 "--out", str(out)]) == 0
    assert "FP inverse short" in capsys.readouterr().out and "theta_d" in out.read_text().splitlines()[0]
    try:
        import pyarrow  # noqa: F401
        has_arrow = True
    except ImportError:
        has_arrow = False
    rc = main(["simulate", "--cycle", str(cycle), "--out", str(tmp_path / "run.parquet")])
    if has_arrow:
        assert rc == 0 and (tmp_path / "run.parquet").stat().st_size > 0
    else:
        assert rc == 2 and "needs pyarrow" in capsys.readouterr().err
