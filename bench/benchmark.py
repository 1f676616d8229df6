"""Benchmark suite: inverse vs forward dynamic simulation, the analogue of the paper's Table II.

Fröberg & Nielsen (2008, Sec. V-D) time 26 combinations of power-train model, driver model
and drive cycle. Ours: the stiff (SP) and flexible (FP) power trains, each for the default
sedan and a light car with a small engine, x three driver tunings (an implicit-driver
constant ``a`` for the inverse paired with PID gains for the forward method), x NEDC and
FTP-75 = 24 combinations, plus the diesel gas-flow model (DE) on its set-point table in three
set-ups (stable inversion against a forward replay of the inverse inputs) = 27.

For every run: wall time (median of the repeats), integration steps, right-hand-side
evaluations, the solver, fuel and tracking; for every combination the forward/inverse ratio
of wall time and steps, measured in the same run (the machines are noisy: never compare with
numbers from another run). The forward PID runs on the compiled forward step (RK4 sub-steps of
at most 10 ms, the driver sampled every 10 ms), as the compiled inverse is compiled: the
like-for-like pair. The continuous PID integrated by LSODA in Python (the oracle of
``tests/_lsoda_oracle.py``, the path the headline ratio used to quote) is a secondary row, SP
sedan on NEDC with the paper's tuning only, at ``--rtol``.
Then the FMUs through fmpy, each in a fresh Python process (``FMU2Slave``; the clock runs
from ``fmi2Instantiate`` through the last ``fmi2DoStep``, initialisation included, unzipping
and loading the binary excluded): the first run in the process ("cold", the FMU imports the
package) and the median of the later ones ("warm", what a host running many simulations sees).
Last, the issue's performance targets, each with the measured value.

Usage (from the project root; the FMUs from ``python build_fmus.py`` in dist/fmus)::

    .venv/bin/python bench/benchmark.py            # everything, 3 repeats (~20 min on 2 cores)
    .venv/bin/python bench/benchmark.py --quick    # 1 repeat, 5 combinations, SP FMU only (~1 min)

Writes bench/results/benchmark.json (everything), benchmark.csv (one row per run) and
benchmark.md (the tables; ``bench/make_results.py`` puts them into docs/results.md).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
FMU_DIR = ROOT / "dist" / "fmus"
FMU_STEP = 0.1          # [s] communication step of the SP/FP FMUs (the NEDC at 0.1 s)
DE_FMU_STEP = 0.01      # [s] DE: the set-point table lasts 20 s

sys.path.insert(0, str(ROOT / "src"))

from _bench_common import machine, timed  # noqa: E402


# --------------------------------------------------------------------------- the grid

@dataclass(frozen=True)
class Tuning:
    """A driver tuning: the implicit driver's ``a`` for the inverse, PID gains for the forward run."""
    name: str
    a: float        # [s]
    kp: float       # [m2/(m/s)]
    ki: float       # [m2/m]


#: D1 is the paper's (a = 5 s; Kp = 8e-5, Ki = 1e-6, Kd = 0); D2 tracks tighter, D3 looser,
#: the PID gains doubled / halved with a (bench/consistency.py measures how well they match).
TUNINGS = (Tuning("D1", 5.0, 8e-5, 1e-6), Tuning("D2", 3.0, 1.6e-4, 2e-6), Tuning("D3", 8.0, 4e-5, 5e-7))
CYCLES = ("NEDC", "FTP75")
#: the paper's parameter change: a 1.6 L engine in an 1100 kg car; the closed throttle leaks less
#: (5e-6 m2, default 6e-6), or the small FP engine could not hold idle (it needs 5.99e-6 m2)
LIGHT = {"engine_displacement": 1.6e-3, "vehicle_mass": 1100.0, "throttle_area_min": 5e-6}


def vehicles() -> dict:
    """Vehicle label -> (model, parameters)."""
    from invdyn.fp import FPParams
    from invdyn.sp import SPParams
    return {"SP sedan": ("SP", SPParams()), "SP light": ("SP", replace(SPParams(), **LIGHT)),
            "FP sedan": ("FP", FPParams()), "FP light": ("FP", replace(FPParams(), **LIGHT))}


#: DE set-ups on the DE_DEMO set-point table: (label, a [s], grid step [s]).
DE_SETUPS = (("DE a=1.0 dt=5ms", 1.0, 0.005), ("DE a=0.5 dt=5ms", 0.5, 0.005), ("DE a=1.0 dt=2ms", 1.0, 0.002))


# --------------------------------------------------------------------------- measuring

def _tracking(result, cycle) -> dict:
    report = result.stats["tracking"]
    return {"inside_band": bool(report.inside), "band_excess_kmh": float(report.max_excess) * 3.6,
            "saturated_s": float(sum(s.end - s.start for s in result.saturations))}


def _row(case: dict, method: str, times: list, steps: int, rhs: int, solver: str, extra: dict) -> dict:
    return {**case, "method": method, "wall_s": statistics.median(times), "wall_all_s": times,
            "steps": int(steps), "rhs_evaluations": int(rhs), "solver": solver, **extra}


def run_powertrain(label: str, model: str, P, tuning: Tuning, cycle_name: str, repeats: int, rtol: float) -> list:
    """The inverse (the compiled hybrid inverse) and forward PID runs of one combination."""
    from invdyn.cycles import load_cycle
    from invdyn.forward_pid import PIDDriver, simulate_forward_pid
    from invdyn.inverse import InverseGrid, simulate_inverse

    cycle = load_cycle(cycle_name)
    case = {"combination": f"{label} / {tuning.name} / {cycle_name}", "model": model, "vehicle": label,
            "tuning": tuning.name, "cycle": cycle_name, "simulated_s": cycle.duration}
    rows = []

    simulate_inverse(cycle, P, a=tuning.a)           # compile or load the numba cache
    # timed with the grid (smoothed cycle, band) built in every call, as on a first run; a sweep
    # keeps it per (cycle, a, dt): grid_kept_wall_s
    times, r = timed(lambda: simulate_inverse(cycle, P, a=tuning.a), max(repeats, 7))
    grid = InverseGrid(cycle, tuning.a, 0.1, 3)
    kept, _ = timed(lambda: simulate_inverse(cycle, P, a=tuning.a, grid=grid), max(repeats, 7))
    st = r.stats
    rows.append(_row(case, "inverse", times, st["ode_steps"], st["ode_rhs_evaluations"],
                     "compiled hybrid inverse: exponential steps of the zero dynamics on the grid (throttle), "
                     "2 Rosenbrock sub-steps per grid step (brake); compiled forward step, RK4 on 1 ms sub-steps "
                     "(wide open, closed)",
                     {"driver": f"a = {tuning.a:g} s", "fuel_l_per_100km": r.fuel_l_per_100km(P.fuel_density),
                      "grid_points": st["grid_points"], "grid_kept_wall_s": statistics.median(kept),
                      **_tracking(r, cycle)}))
    driver = PIDDriver(kp=tuning.kp, ki=tuning.ki, kd=0.0)
    simulate_forward_pid(cycle, P, driver)          # compile or load the numba cache
    times, r = timed(lambda: simulate_forward_pid(cycle, P, driver), repeats)
    st = r.stats
    rows.append(_row(case, "forward PID", times, st["ode_steps"], st["ode_rhs_evaluations"], st["solver"],
                     {"driver": f"Kp = {tuning.kp:g}, Ki = {tuning.ki:g}, Kd = 0",
                      "fuel_l_per_100km": r.fuel_l_per_100km(P.fuel_density), "grid_points": st["grid_points"],
                      **_tracking(r, cycle)}))
    if label == "SP sedan" and tuning.name == "D1" and cycle_name == "NEDC":
        sys.path.insert(0, str(ROOT / "tests"))
        from _lsoda_oracle import continuous_pid_sp
        times, r = timed(lambda: continuous_pid_sp(cycle, P, driver, rtol=rtol), 1)
        st = r.stats
        rows.append(_row(case, "forward PID, LSODA", times, st["ode_steps"], st["ode_rhs_evaluations"],
                         f"LSODA rtol {rtol:g}, continuous PID in Python (tests/_lsoda_oracle.py)",
                         {"driver": f"Kp = {tuning.kp:g}, Ki = {tuning.ki:g}, Kd = 0",
                          "fuel_l_per_100km": r.fuel_l_per_100km(P.fuel_density), "grid_points": st["grid_points"],
                          **_tracking(r, cycle)}))
    return rows


def run_de(label: str, a: float, dt: float, repeats: int) -> list:
    """DE stable inversion and the forward replay of its inputs (LSODA, rtol 1e-9)."""
    from invdyn.de_simulation import load_setpoints, simulate_de_forward, simulate_de_inverse

    table = load_setpoints("DE_DEMO")
    case = {"combination": f"{label} / DE_DEMO", "model": "DE", "vehicle": "13 L diesel", "tuning": f"a = {a:g} s",
            "cycle": "DE_DEMO", "simulated_s": table.duration}
    times, inv = timed(lambda: simulate_de_inverse(table, a=a, dt=dt), repeats)
    n = len(inv.t)
    ranges = table.ranges
    rows = [_row(case, "inverse", times,
                 # the paper's count: the zero-dynamics sweeps plus the inputs' evaluation
                 inv.iterations * (n - 1) + n, (inv.iterations + 1) * n,
                 f"Devasia-Chen-Paden Picard iteration, exact modal steps on a {dt * 1e3:g} ms grid",
                 {"driver": f"a = {a:g} s", "grid_points": n, "picard_iterations": inv.iterations,
                  "residual": inv.residual})]
    times, fwd = timed(lambda: simulate_de_forward(inv.t, inv.inputs["u_egr"], inv.inputs["A_vgt"]), repeats)
    err = {name: float(np.max(np.abs(fwd[name] - inv.reference[name])) / ranges[name]) for name in ("lambda", "x_egr")}
    rows.append(_row(case, "forward replay", times, fwd["stats"]["ode_steps"], fwd["stats"]["ode_rhs_evaluations"],
                     fwd["stats"]["solver"] + ", rtol 1e-9", {"driver": "inverse inputs, open loop", "grid_points": n,
                                                              "replay_error_of_range": err}))
    return rows


def combinations(rows: list) -> list:
    """One entry per combination: forward/inverse ratios of wall time and steps."""
    out = {}
    for r in rows:
        out.setdefault(r["combination"], {"combination": r["combination"], "model": r["model"]})[r["method"]] = r
    table = []
    for c in out.values():
        fwd = c.get("forward PID") or c.get("forward replay")
        entry = {"combination": c["combination"], "model": c["model"]}
        if "inverse" in c and fwd:
            inv = c["inverse"]
            entry["inverse_wall_s"] = inv["wall_s"]
            entry["forward_over_inverse_wall"] = fwd["wall_s"] / inv["wall_s"]
            entry["forward_over_inverse_steps"] = fwd["steps"] / max(inv["steps"], 1)
        entry["forward_wall_s"] = fwd["wall_s"]
        if "forward PID, LSODA" in c and "inverse" in c:      # the secondary, Python-forward ratio
            entry["lsoda_forward_wall_s"] = c["forward PID, LSODA"]["wall_s"]
            entry["lsoda_forward_over_inverse_wall"] = c["forward PID, LSODA"]["wall_s"] / c["inverse"]["wall_s"]
        table.append(entry)
    return table


# --------------------------------------------------------------------------- FMUs (in a child process)

def fmu_plan(quick: bool) -> list:
    """(inverse FMU, forward FMU, start values, stop time, step) of each FMU benchmark."""
    plan = [("StiffPowertrainInverse", "StiffPowertrainForward", {"cycle": "NEDC"}, 1180.0, FMU_STEP)]
    if not quick:
        plan += [("FlexiblePowertrainInverse", "FlexiblePowertrainForward", {"cycle": "NEDC"}, 1180.0, FMU_STEP),
                 ("DieselGasFlowInverse", "DieselGasFlowForward", {"setpoints": "DE_DEMO"}, 20.0, DE_FMU_STEP)]
    return plan


#: forward input <- inverse output (the step means where the inverse has them)
_WIRING = {"A_eff": "A_eff_hold", "brake_force": "brake_force_hold", "gear": "gear", "road_grade": "road_grade_hold",
           "u_egr": "u_egr", "A_vgt": "A_vgt"}


def _fmu_worker(spec: dict) -> dict:
    """Run in a fresh interpreter: time the inverse FMU, then the forward FMU on its outputs."""
    import fmpy
    from fmpy.fmi2 import FMU2Slave

    def open_fmu(name, tmp):
        path = Path(spec["fmu_dir"]) / f"{name}.fmu"
        unzipped = fmpy.extract(str(path), unzipdir=os.path.join(tmp, name))
        md = fmpy.read_model_description(unzipped)
        return unzipped, md, {v.name: v for v in md.modelVariables}

    def run(unzipped, md, variables, starts, stop, step, inputs=None, record=()):
        slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName="bench")
        n = int(round(stop / step))
        real_out = [variables[name].valueReference for name in record if variables[name].type == "Real"]
        int_out = [variables[name].valueReference for name in record if variables[name].type == "Integer"]
        rows = np.empty((n + 1, len(real_out) + len(int_out)))

        def read():
            return list(slave.getReal(real_out)) + (list(slave.getInteger(int_out)) if int_out else [])
        start = time.perf_counter()
        slave.instantiate()
        slave.setupExperiment(startTime=0.0, stopTime=stop)
        slave.enterInitializationMode()
        for name, value in starts.items():
            slave.setString([variables[name].valueReference], [value])
        slave.exitInitializationMode()
        for k in range(n + 1):
            if inputs is not None:
                for name, column in inputs.items():
                    var = variables[name]
                    if var.type == "Integer":
                        slave.setInteger([var.valueReference], [int(column[k])])
                    else:
                        slave.setReal([var.valueReference], [float(column[k])])
            if k == n:
                break
            if record:
                rows[k] = read()
            slave.doStep(currentCommunicationPoint=k * step, communicationStepSize=step)
        if record:
            rows[n] = read()
        elapsed = time.perf_counter() - start
        slave.terminate()
        slave.freeInstance()
        names = [n_ for n_ in record if variables[n_].type == "Real"] + [n_ for n_ in record if variables[n_].type == "Integer"]
        return elapsed, {name: rows[:, j] for j, name in enumerate(names)}

    out = []
    with tempfile.TemporaryDirectory(prefix="bench_fmu_") as tmp:
        for inverse_id, forward_id, starts, stop, step in spec["plan"]:
            inv = open_fmu(inverse_id, tmp)
            fwd = open_fmu(forward_id, tmp)
            fwd_inputs = [name for name, v in fwd[2].items() if v.causality == "input"]
            record = [_WIRING[name] for name in fwd_inputs] + [n for n in ("v", "lambda_ref") if n in inv[2]]
            inv_times, fwd_times, outputs = [], [], None
            for _ in range(spec["repeats"]):
                seconds, outputs = run(*inv, starts, stop, step, record=record)
                inv_times.append(seconds)
            inputs = {name: outputs[_WIRING[name]] for name in fwd_inputs}
            for _ in range(spec["repeats"]):
                seconds, replay = run(*fwd, {}, stop, step, inputs=inputs,
                                      record=[n for n in ("v", "lambda") if n in fwd[2]])
                fwd_times.append(seconds)
            check = ("v", "v") if "v" in replay else ("lambda", "lambda_ref")
            out.append({"inverse_fmu": inverse_id, "forward_fmu": forward_id, "start_values": starts,
                        "stop_time_s": stop, "step_s": step, "steps": int(round(stop / step)),
                        "inverse_cold_s": inv_times[0], "inverse_warm_s": statistics.median(inv_times[1:] or inv_times),
                        "inverse_all_s": inv_times, "forward_cold_s": fwd_times[0],
                        "forward_warm_s": statistics.median(fwd_times[1:] or fwd_times), "forward_all_s": fwd_times,
                        # one step: set the inputs, fmi2DoStep, get an output
                        "forward_step_us": statistics.median(fwd_times[1:] or fwd_times) / round(stop / step) * 1e6,
                        "round_trip": {"quantity": check[0], "max_abs_difference": float(
                            np.max(np.abs(replay[check[0]] - outputs[check[1]])))}})
    return {"runs": out}


def run_fmus(plan: list, repeats: int) -> dict:
    missing = [name for entry in plan for name in entry[:2] if not (FMU_DIR / f"{name}.fmu").is_file()]
    if missing:
        return {"skipped": f"not built: {', '.join(missing)} (run `python build_fmus.py` first)"}
    spec = {"fmu_dir": str(FMU_DIR), "plan": plan, "repeats": max(repeats, 2)}
    proc = subprocess.run([sys.executable, __file__, "--fmu-worker", json.dumps(spec)], capture_output=True,
                          text=True, cwd=ROOT, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"FMU benchmark process failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- targets

def targets(rows: list, combos: list, fmus: dict) -> list:
    """The performance targets of the one-engine issue against the measured values (sweeps,
    FASTSim and the re-initialisation memory come from their own scripts' results, where run)."""
    def row(vehicle, cycle, method, tuning="D1"):
        return next((r for r in rows if r["vehicle"] == vehicle and r["cycle"] == cycle and r["method"] == method
                     and r["tuning"] == tuning), None)

    out = []

    def add(target, measured, ok, how):
        out.append({"target": target, "measured": measured, "met": ok, "how": how})

    for vehicle, method, limit in (("SP sedan", "inverse", 0.002), ("FP sedan", "inverse", 0.010)):
        r = row(vehicle, "NEDC", method)
        if r:
            add(f"{vehicle.split()[0]} inverse, NEDC at 10 Hz, one call with the grid <= {limit * 1e3:g} ms",
                f"{r['wall_s'] * 1e3:.1f} ms ({method})", r["wall_s"] <= limit,
                "in process, median of the repeats, warm (numba cache loaded)")
    peer = RESULTS / "fastsim.json"
    if peer.is_file():
        data = json.loads(peer.read_text())
        ratio = next((x["ratio_vs_fastsim"] for x in data.get("rows", []) if "grid built per call" in x.get("label", "")), None)
        add("SP inverse on UDDS per simulated second, grid built per call, vs FASTSim <= 0.5x",
            "see fastsim.json" if ratio is None else f"{ratio:.2f}x", None if ratio is None else ratio <= 0.5,
            "bench/fastsim_peer.py (its own run, both measured there)")
    for run in fmus.get("runs", []):
        if "Powertrain" not in run["forward_fmu"]:
            continue
        add(f"{run['forward_fmu']}: one 0.1 s step through fmpy <= 20 us", f"{run['forward_step_us']:.0f} us",
            run["forward_step_us"] <= 20.0, "set the inputs, fmi2DoStep, get v; NEDC replay, median of the warm runs")
        add(f"{run['inverse_fmu']}: NEDC at 0.1 s, first run in a fresh process <= 0.5 s",
            f"{run['inverse_cold_s']:.2f} s (warm {run['inverse_warm_s']:.2f} s)", run["inverse_cold_s"] <= 0.5,
            "fmi2Instantiate .. last fmi2DoStep, fresh process (imports the package, loads numba's cache)")
    memory = RESULTS / "memory.json"
    if memory.is_file():
        for run in json.loads(memory.read_text())["runs"]:
            add(f"{run['fmu']} re-initialised on full cycles {run['cycles']} times: flat (<= 1 MB)",
                f"{run['growth_mb']:+.2f} MB from cycle 20 to {run['cycles']}", run["growth_mb"] <= 1.0,
                "bench/fmu_memory.py: instantiate, initialise on NEDC, 10 steps, free; resident set size")
    sweep = RESULTS / "sweep.json"
    if sweep.is_file():
        data = json.loads(sweep.read_text())
        for model, need in (("SP", 100000), ("FP", 20000)):
            value = data.get("throughput_per_min", {}).get(model)
            if value is not None:
                add(f"{model} sweep throughput, NEDC, 2 cores >= {need:,} cases/min", f"{value:,.0f} cases/min",
                    value >= need, "bench/bench_sweep.py")
    return out


# --------------------------------------------------------------------------- report

def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f}" if seconds < 10 else f"{seconds * 1e3:.0f}"


def markdown(data: dict) -> str:
    m = data["machine"]
    lines = [f"Machine: {m['cpu'] or m['platform']}, {m['cpu_count']} CPUs, load {m['load_average_1min']:.1f} at the start; "
             f"Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, numba {m['numba']}, fmpy {m['fmpy']}; "
             f"{m['date']}. {data['repeats']} repeat(s), median; rtol {data['rtol']:g} for the LSODA row.",
             "", "### Every run", "",
             "| combination | method | driver | wall [ms] | steps | RHS evals | solver | fuel [L/100 km] | in band |",
             "|---|---|---|---:|---:|---:|---|---:|---|"]
    for r in data["rows"]:
        fuel = f"{r['fuel_l_per_100km']:.3f}" if r.get("fuel_l_per_100km") is not None else "–"
        band = "–" if "inside_band" not in r else ("yes" if r["inside_band"] else f"no (+{r['band_excess_kmh']:.2f} km/h)")
        if r.get("saturated_s"):
            band += f", wide open {r['saturated_s']:.0f} s"
        lines.append(f"| {r['combination']} | {r['method']} | {r['driver']} | {_ms(r['wall_s'])} | {r['steps']} | "
                     f"{r['rhs_evaluations']} | {r['solver']} | {fuel} | {band} |")
    lines += ["", "### Forward / inverse, per combination (same run)", "",
              "| combination | forward [ms] | inverse [ms] | wall ratio | steps ratio |",
              "|---|---:|---:|---:|---:|"]
    for c in data["combinations"]:
        lines.append(f"| {c['combination']} | {_ms(c['forward_wall_s'])} | {_ms(c['inverse_wall_s'])} | "
                     f"{c['forward_over_inverse_wall']:.1f}x | {c['forward_over_inverse_steps']:.1f}x |")
    lines += ["", "Forward is the PID on the compiled forward step (RK4, 10 ms sub-steps, the driver sampled every "
              "10 ms); inverse is the compiled hybrid inverse (invdyn.inverse) with the grid built in the call: "
              "the like-for-like pair, both compiled, same model, same cycle."]
    for c in data["combinations"]:
        if "lsoda_forward_wall_s" in c:
            lines.append(f"Secondary row, {c['combination']}: the continuous PID integrated by LSODA in Python "
                         f"(the former forward path, now the tests' oracle) takes {_ms(c['lsoda_forward_wall_s'])} ms, "
                         f"{c['lsoda_forward_over_inverse_wall']:.0f}x the compiled inverse.")
    fmus = data["fmus"]
    lines += ["", "### Through the FMUs (fmpy FMU2Slave, fresh process)", ""]
    if "skipped" in fmus:
        lines.append(f"Skipped: {fmus['skipped']}.")
    else:
        lines += ["| inverse FMU | steps | inverse cold [s] | inverse warm [s] | forward FMU on its outputs, warm [s] | "
                  "round trip max abs diff |", "|---|---:|---:|---:|---:|---|"]
        for run in fmus["runs"]:
            rt = run["round_trip"]
            unit = " km/h" if rt["quantity"] == "v" else ""
            value = rt["max_abs_difference"] * (3.6 if unit else 1.0)
            lines.append(f"| {run['inverse_fmu']} ({', '.join(f'{k}={v}' for k, v in run['start_values'].items())}, "
                         f"step {run['step_s']:g} s) | {run['steps']} | {run['inverse_cold_s']:.3f} | "
                         f"{run['inverse_warm_s']:.3f} | {run['forward_warm_s']:.3f} | {rt['quantity']}: {value:.3g}{unit} |")
    lines += ["", "### Performance targets", "", "| target | measured | met | how |", "|---|---|---|---|"]
    for t in data["targets"]:
        met = {True: "yes", False: "**no**", None: "–"}[t["met"]]
        lines.append(f"| {t['target']} | {t['measured']} | {met} | {t['how']} |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list):
    keys = ["combination", "model", "vehicle", "tuning", "cycle", "method", "driver", "wall_s", "steps",
            "rhs_evaluations", "solver", "fuel_l_per_100km", "grid_points", "inside_band", "band_excess_kmh",
            "saturated_s", "simulated_s"]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


# --------------------------------------------------------------------------- main

def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 repeat, tuning D1, SP/FP sedan on NEDC and FTP-75, one DE "
                                                         "set-up, the SP FMUs only")
    ap.add_argument("--repeats", type=int, default=3, help="repeats per run; medians reported (default 3)")
    ap.add_argument("--rtol", type=float, default=1e-6, help="relative tolerance of inverse and forward (default 1e-6)")
    ap.add_argument("--no-fmu", action="store_true", help="skip the FMU part")
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default bench/results)")
    ap.add_argument("--from-json", type=Path, metavar="PATH", help="no runs: the targets and the Markdown again "
                                                                    "from a saved benchmark.json (after fastsim_peer.py)")
    ap.add_argument("--fmu-worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats = 1
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.fmu_worker:
        print(json.dumps(_fmu_worker(json.loads(args.fmu_worker))))
        return 0
    if args.from_json:
        data = json.loads(args.from_json.read_text())
        data["targets"] = targets(data["rows"], data["combinations"], data["fmus"])
        write(data, args.out)
        return 0
    started = time.perf_counter()
    info = machine()
    tunings = TUNINGS[:1] if args.quick else TUNINGS
    chosen = {k: v for k, v in vehicles().items() if not args.quick or k.endswith("sedan")}
    setups = DE_SETUPS[:1] if args.quick else DE_SETUPS
    total = len(chosen) * len(tunings) * len(CYCLES) + len(setups)
    rows, done = [], 0
    for label, (model, P) in chosen.items():
        for tuning in tunings:
            for cycle_name in CYCLES:
                done += 1
                print(f"[{done}/{total}] {label} / {tuning.name} / {cycle_name} ...", flush=True)
                rows += run_powertrain(label, model, P, tuning, cycle_name, args.repeats, args.rtol)
    for label, a, dt in setups:
        done += 1
        print(f"[{done}/{total}] {label} ...", flush=True)
        rows += run_de(label, a, dt, args.repeats)
    combos = combinations(rows)
    fmus = {"skipped": "--no-fmu"} if args.no_fmu else None
    if fmus is None:
        print("FMUs through fmpy (child process) ...", flush=True)
        fmus = run_fmus(fmu_plan(args.quick), args.repeats)
    data = {"machine": info, "quick": args.quick, "repeats": args.repeats, "rtol": args.rtol, "rows": rows,
            "combinations": combos, "fmus": fmus, "targets": targets(rows, combos, fmus),
            "benchmark_wall_s": time.perf_counter() - started}
    write(data, args.out)
    return 0


def write(data: dict, out: Path):
    out.mkdir(parents=True, exist_ok=True)
    (out / "benchmark.json").write_text(json.dumps(data, indent=1, default=str) + "\n")
    write_csv(out / "benchmark.csv", data["rows"])
    text = markdown(data)
    (out / "benchmark.md").write_text(text)
    print(text)
    print(f"wrote {out / 'benchmark.json'}, benchmark.csv, benchmark.md (benchmark {data['benchmark_wall_s']:.0f} s)")


if __name__ == "__main__":
    sys.exit(main())
