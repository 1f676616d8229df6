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
    out = capsys.readouterr().out
    assert "duration 1180 s" in out and png.stat().st_size > 1000
    assert "gears: chosen by the speed-based selector" in out


def test_cycles_says_whether_gears_are_prescribed(tmp_path, capsys):
    assert main(["cycles"]) == 0
    rows = {line.split()[0]: line.split()[-2:] for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows["NEDC"] == ["selector", "level"] and rows["NEDC_gears"] == ["prescribed", "level"]
    assert main(["cycles", "NEDC_gears"]) == 0
    assert "gears: prescribed (gear column), 0..5, 48 shifts; the default 5-speed gearbox can drive them" \
        in capsys.readouterr().out
    too_high = tmp_path / "sixth.csv"
    too_high.write_text("time,speed,gear\n0,0,0\n5,20,6\n10,0,0\n")
    assert main(["cycles", str(too_high)]) == 0
    assert "not with the default gearbox: " + f"{too_high}:3: gear 6 is beyond" in capsys.readouterr().out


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


def _header(path):
    return path.read_text().splitlines()[0].split(",")


@pytest.mark.parametrize("argv, message", [
    (["fmu-run", "--cycle", "{notrest}"], "cycle must start at rest"),
    (["fmu-run", "--a", "-1"], "parameter a = -1 s is outside its range"),
    (["fmu-run", "--step", "0"], "--step must be a positive number"),
    (["fmu-run", "--cycle", "nowhere.csv"], "no such cycle file"),
    (["cycles", "{notrest}"], "cycle must start at rest"),
    (["sweep", "--grid", "vehicle_mass=1500,100000", "--out", "s.csv"], "vehicle_mass: 100000 kg is outside its range"),
    (["simulate", "--model", "DE", "--setpoints", "nowhere"], "built-in tables: DE_DEMO"),
    (["simulate", "--setpoints", "DE_DEMO"], "--setpoints is for --model DE"),
    (["simulate", "--model", "DE", "--set", "colour=red"], "invdyn params --model DE"),
])
def test_bad_input_to_the_newer_commands_is_one_line(argv, message, fmu_paths, capsys, tmp_path, monkeypatch):
    """Each input a newcomer got a traceback or a silent exit 0 for: one line, exit status 2,
    nothing else on stderr (the FMU's own log goes to the collecting logger)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notrest.csv").write_text("time,speed\n0,30\n10,40\n20,0\n30,0\n")
    argv = [a.format(notrest=tmp_path / "notrest.csv") for a in argv]
    if argv[0] == "fmu-run":
        argv += ["--fmu-dir", str(next(iter(fmu_paths.values())).parent)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("invdyn: error: ") and message in err and err.count("\n") == 1, err


def test_fmu_run_without_fmus_points_to_the_build_and_fmu_dir(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["fmu-run"]) == 2
    err = capsys.readouterr().err
    assert "python build_fmus.py" in err and "--fmu-dir" in err and err.count("\n") == 1


@pytest.mark.parametrize("model", ["SP", "FP"])
def test_fmu_run_round_trip_writes_both_results_with_units(fmu_paths, tmp_path, capsys, model):
    """--csv holds the inverse FMU's outputs in simulate --out's order, then the forward FMU's;
    every header names its unit; the console gives fuel, CO2 and both FMUs' run times. Each
    power train runs its own pair of FMUs (--model)."""
    csv_path, png = tmp_path / "fmu.csv", tmp_path / "fmu.png"
    assert main(["fmu-run", "--model", model, "--cycle", str(_short_cycle(tmp_path)), "--round-trip", "--csv", str(csv_path),
                 "--plot", str(png), "--fmu-dir", str(next(iter(fmu_paths.values())).parent)]) == 0
    text = capsys.readouterr().out
    assert "L/100 km" in text and "g CO2/km" in text and "round trip" in text
    assert ("Flexible" if model == "FP" else "Stiff") + "PowertrainForward.fmu" in text
    assert text.count(" s") >= 2 and png.stat().st_size > 1000
    header = _header(csv_path)
    assert header[:3] == ["time [s]", "v_ref [m/s]", "v [m/s]"]
    assert {"forward_v [m/s]", "forward_fuel_mass [kg]", "omega_e [rad/s]", "p_i [Pa]"} <= set(header)
    rows = list(csv.DictReader(open(csv_path)))
    # the open-loop replay follows the inverse speed (the round-trip tests bound it at 0.5 km/h)
    assert max(abs(float(r["forward_v [m/s]"]) - float(r["v [m/s]"])) for r in rows) < 0.5 / 3.6
    sim = tmp_path / "sim.csv"
    assert main(["simulate", "--model", model, "--cycle", str(_short_cycle(tmp_path)), "--out", str(sim)]) == 0
    assert _header(sim) == [h for h in header if not h.startswith("forward_")]


def test_sweep_with_failed_cases_exits_1_and_names_the_first(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text("vehicle_mass\n1500\n100000\n")
    out = tmp_path / "s.csv"
    assert main(["sweep", "--cases", str(cases), "--cycle", "NEDC", "--out", str(out), "--no-progress",
                 "--no-report"]) == 1
    err = capsys.readouterr().err
    assert "1 of 2 case(s) failed" in err and "vehicle_mass = 100000.0 kg is outside" in err
    assert [r["status"][:5] for r in csv.DictReader(open(out))] == ["ok", "error"]


def test_simulate_de_writes_states_inputs_and_the_forward_check(tmp_path, capsys):
    out, png = tmp_path / "de.csv", tmp_path / "de.png"
    assert main(["simulate", "--model", "DE", "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "DE inverse DE_DEMO" in text and "Picard iterations" in text and "forward replay" in text
    header = _header(out)
    assert {"u_egr [m2]", "A_vgt [m2]", "p_e [Pa]", "lambda_ref [1]", "lambda_forward [1]"} <= set(header)
    rows = list(csv.DictReader(open(out)))
    assert float(rows[-1]["time [s]"]) == pytest.approx(20.0)
    # the replay reproduces the set-points (test_de.py: 1e-4 of the set-point range 0.25)
    assert max(abs(float(r["lambda_forward [1]"]) - float(r["lambda_ref [1]"])) for r in rows) < 2.5e-5
    assert png.stat().st_size > 1000
    assert main(["params", "--model", "DE"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.split()[:2] == ["engine_speed", "rad/s"] for line in lines)
    assert any(line.split()[:2] == ["a", "s"] for line in lines)


def test_fmu_run_covers_the_idle_the_fmu_prepends(fmu_paths, tmp_path, capsys):
    """A cycle that rests 1 s: the FMU prepends 4 s of idle (a = 5 s); fmu-run runs to the end of
    the FMU's cycle_duration and checks tracking against the cycle as the FMU simulates it."""
    cycle = tmp_path / "shortrest.csv"
    cycle.write_text("time,speed\n0,0\n1,0\n10,30\n20,30\n30,0\n40,0\n")
    out = tmp_path / "run.csv"
    assert main(["fmu-run", "--cycle", str(cycle), "--csv", str(out),
                 "--fmu-dir", str(next(iter(fmu_paths.values())).parent)]) == 0
    text = capsys.readouterr().out
    assert "4.0 s of idle prepended" in text and "tracking: inside the tolerance band" in text
    rows = list(csv.DictReader(open(out)))
    assert float(rows[-1]["time [s]"]) == pytest.approx(44.0, abs=1e-9)
