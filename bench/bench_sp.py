"""Benchmark: inverse vs forward (PID) simulation of the stiff power train, and the inverse FMU.

Everything is measured in one run, on one machine, so that the ratios are meaningful (never
compare with numbers from another run: the machines are noisy).

Usage (from the project root)::

    PYTHONPATH=src .venv/bin/python bench/bench_sp.py [--cycle NEDC] [--repeats 3] [--quick] [--json PATH]

``--quick`` runs each simulation once and skips the FMU part. Wall times are medians over the
repeats. The FMUs are taken from ``dist/fmus`` when they are newer than every source they are
built from, and otherwise built with ``build_fmus.build_all`` into a temporary folder.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy

ROOT = Path(__file__).resolve().parent.parent
SOURCES = (ROOT / "src" / "invdyn", ROOT / "fmu_src", ROOT / "cycles", ROOT / "build_fmus.py")
DIST_FMUS = ROOT / "dist" / "fmus"
INVERSE_FMU = "StiffPowertrainInverse"
FMU_STEP = 0.1  # [s]
FMU_OUTPUTS = ("v", "A_eff", "fuel_mass")

for _path in (ROOT / "src", ROOT):  # invdyn and build_fmus from this source tree
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.forward import simulate_forward_pid  # noqa: E402
from invdyn.inverse import simulate_inverse  # noqa: E402
from invdyn.results import fuel_per_100km  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402


# --------------------------------------------------------------------------- helpers

def timed(fn, repeats: int):
    """Run `fn` `repeats` times: (list of wall times [s], result of the last run)."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return times, result


def machine_info() -> dict:
    info = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
    try:
        import fmpy
        info["fmpy"] = fmpy.__version__
    except ImportError:
        info["fmpy"] = None
    return info


def tracking_notes(notes) -> str:
    return "; ".join(n.removeprefix("tracking: ") for n in notes if n.startswith("tracking:"))


# --------------------------------------------------------------------------- in-process runs

def bench_inverse(name: str, repeats: int, params: SPParams) -> dict:
    times, res = timed(lambda: simulate_inverse(load_cycle(name)), repeats)
    st = res.stats
    return {
        "wall_s": statistics.median(times), "wall_all_s": times,
        "ode_rhs_evaluations": st["ode_rhs_evaluations"], "ode_solves": st["ode_solves"],
        "ode_steps": st["ode_steps"], "modes": st["modes"], "grid_points": st["grid_points"],
        "fuel_l_per_100km": res.fuel_l_per_100km(params.fuel_density),
        "tracking": tracking_notes(res.notes), "notes": list(res.notes),
    }


def bench_forward(name: str, repeats: int, params: SPParams) -> dict:
    times, res = timed(lambda: simulate_forward_pid(load_cycle(name)), repeats)
    st = res.stats
    return {
        "wall_s": statistics.median(times), "wall_all_s": times,
        "ode_rhs_evaluations": st["ode_rhs_evaluations"], "solver": st["solver"],
        "grid_points": st["grid_points"],
        "fuel_l_per_100km": res.fuel_l_per_100km(params.fuel_density),
        "tracking": tracking_notes(res.notes), "notes": list(res.notes),
    }


# --------------------------------------------------------------------------- FMU

def _newest_source_mtime() -> float:
    newest = 0.0
    for src in SOURCES:
        files = [src] if src.is_file() else [p for p in src.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
        newest = max([newest, *(p.stat().st_mtime for p in files)])
    return newest


def inverse_fmu(build_dir: Path) -> tuple[Path, str, float]:
    """(path of the inverse FMU, where it came from, build time [s] or 0)."""
    existing = DIST_FMUS / f"{INVERSE_FMU}.fmu"
    if existing.is_file() and existing.stat().st_mtime > _newest_source_mtime():
        return existing, "dist/fmus (newer than the sources)", 0.0
    import build_fmus
    start = time.perf_counter()
    built = build_fmus.build_all(build_dir)
    return built[INVERSE_FMU], "built into a temp dir with build_fmus.build_all", time.perf_counter() - start


def _fmu_fuel(t: np.ndarray, v: np.ndarray, fuel_mass: np.ndarray, density: float) -> float:
    distance = float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))
    return fuel_per_100km(float(fuel_mass[-1]), distance, density)


def run_simulate_fmu(fmu: Path, name: str, stop_time: float):
    """``fmpy.simulate_fmu`` end to end (unzip, load, simulate, clean up).

    For co-simulation fmpy ignores ``step_size`` and communicates every ``output_interval``,
    which by default it doubles until there are at most 1000 steps (1.6 s on NEDC); it is
    set to ``FMU_STEP`` so that both FMU timings make the same 0.1 s steps.
    """
    import fmpy
    return fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=stop_time, step_size=FMU_STEP,
                             output_interval=FMU_STEP, start_values={"cycle": name}, output=list(FMU_OUTPUTS))


def run_fmu2slave(unzipdir: str, md, name: str, stop_time: float) -> tuple[float, np.ndarray]:
    """One co-simulation with fmpy's FMU2Slave on an already extracted FMU.

    Loading the shared library is excluded; the time covers instantiate, setupExperiment,
    enter/exit initialisation (where the inverse simulation runs), every doStep with the
    outputs read after it, and terminate. Returns (seconds, outputs as rows).
    """
    from fmpy.fmi2 import FMU2Slave
    vr = {v.name: v.valueReference for v in md.modelVariables}
    out_vrs = [vr[n] for n in FMU_OUTPUTS]
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
    n_steps = int(round(stop_time / FMU_STEP))
    rows = np.empty((n_steps + 1, len(out_vrs)))
    start = time.perf_counter()
    slave.instantiate()
    slave.setupExperiment(startTime=0.0, stopTime=stop_time)
    slave.enterInitializationMode()
    slave.setString([vr["cycle"]], [name])
    slave.exitInitializationMode()
    rows[0] = slave.getReal(out_vrs)
    for k in range(n_steps):
        slave.doStep(currentCommunicationPoint=k * FMU_STEP, communicationStepSize=FMU_STEP)
        rows[k + 1] = slave.getReal(out_vrs)
    slave.terminate()
    elapsed = time.perf_counter() - start
    slave.freeInstance()
    return elapsed, rows


def bench_fmu(name: str, repeats: int, params: SPParams) -> dict:
    import fmpy
    from fmpy import read_model_description

    stop_time = load_cycle(name).duration
    with tempfile.TemporaryDirectory(prefix="bench_sp_") as tmp:
        fmu, origin, build_s = inverse_fmu(Path(tmp) / "fmus")
        total_times, res = timed(lambda: run_simulate_fmu(fmu, name, stop_time), repeats)
        unzipdir = fmpy.extract(str(fmu), unzipdir=str(Path(tmp) / "unzipped"))
        md = read_model_description(unzipdir)
        core_times, rows = [], None
        for _ in range(repeats):
            seconds, rows = run_fmu2slave(unzipdir, md, name, stop_time)
            core_times.append(seconds)
    v_col, fuel_col = FMU_OUTPUTS.index("v"), FMU_OUTPUTS.index("fuel_mass")
    t_grid = np.arange(len(rows)) * FMU_STEP
    return {
        "fmu": origin, "build_s": build_s, "stop_time_s": stop_time, "steps": int(round(stop_time / FMU_STEP)),
        "simulate_fmu_points": len(res),
        "simulate_fmu_wall_s": statistics.median(total_times), "simulate_fmu_wall_all_s": total_times,
        "fmu2slave_wall_s": statistics.median(core_times), "fmu2slave_wall_all_s": core_times,
        "fuel_l_per_100km_simulate_fmu": _fmu_fuel(res["time"], res["v"], res["fuel_mass"], params.fuel_density),
        "fuel_l_per_100km_fmu2slave": _fmu_fuel(t_grid, rows[:, v_col], rows[:, fuel_col], params.fuel_density),
    }


# --------------------------------------------------------------------------- report

def _fmt_times(times) -> str:
    return ", ".join(f"{t:.3f}" for t in times)


def report(data: dict) -> str:
    m, inv, fwd, fmu = data["machine"], data["inverse"], data["forward"], data.get("fmu")
    lines = [
        f"## SP benchmark: cycle {data['cycle']}, {data['repeats']} repeat(s)",
        "",
        f"Machine: {m['platform']} ({m['machine']}), {m['cpu_count']} CPUs; Python {m['python']}, "
        f"numpy {m['numpy']}, scipy {m['scipy']}, fmpy {m['fmpy']}",
        "",
        "| run | wall [s] (median) | wall, each repeat [s] | ODE RHS evals | ODE solves | grid points | fuel [L/100 km] |",
        "|---|---:|---|---:|---:|---:|---:|",
        f"| inverse (in-process) | {inv['wall_s']:.3f} | {_fmt_times(inv['wall_all_s'])} | "
        f"{inv['ode_rhs_evaluations']} | {inv['ode_solves']} | {inv['grid_points']} | {inv['fuel_l_per_100km']:.3f} |",
        f"| forward PID ({fwd['solver']}) | {fwd['wall_s']:.3f} | {_fmt_times(fwd['wall_all_s'])} | "
        f"{fwd['ode_rhs_evaluations']} | – | {fwd['grid_points']} | {fwd['fuel_l_per_100km']:.3f} |",
    ]
    if fmu:
        lines += [
            f"| inverse FMU, `fmpy.simulate_fmu` (total) | {fmu['simulate_fmu_wall_s']:.3f} | "
            f"{_fmt_times(fmu['simulate_fmu_wall_all_s'])} | – | – | {fmu['simulate_fmu_points']} | "
            f"{fmu['fuel_l_per_100km_simulate_fmu']:.3f} |",
            f"| inverse FMU, FMU2Slave instantiate→terminate | {fmu['fmu2slave_wall_s']:.3f} | "
            f"{_fmt_times(fmu['fmu2slave_wall_all_s'])} | – | – | {fmu['steps'] + 1} | "
            f"{fmu['fuel_l_per_100km_fmu2slave']:.3f} |",
        ]
    r = data["ratios"]
    lines += [
        "",
        "| ratio (same run) | value |",
        "|---|---:|",
        f"| forward / inverse, wall time | {r['forward_over_inverse_wall']:.2f} |",
        f"| forward / inverse, ODE RHS evaluations | {r['forward_over_inverse_rhs']:.2f} |",
    ]
    if fmu:
        lines += [
            f"| FMU `simulate_fmu` / in-process inverse, wall time | {r['simulate_fmu_over_inverse_wall']:.2f} |",
            f"| FMU instantiate→terminate / in-process inverse, wall time | {r['fmu2slave_over_inverse_wall']:.2f} |",
        ]
    modes = ", ".join(f"{k} {v}" for k, v in inv["modes"].items())
    lines += [
        "",
        f"- inverse: {inv['ode_steps']} ODE steps; grid points per mode: {modes}",
        f"- inverse tracking: {inv['tracking']}",
        f"- forward tracking: {fwd['tracking']}",
    ]
    if fmu:
        build = f", build {fmu['build_s']:.1f} s (not timed above)" if fmu["build_s"] else ""
        lines.append(f"- FMU: {fmu['fmu']}{build}; stop time {fmu['stop_time_s']:g} s (cycle duration), "
                     f"step {FMU_STEP} s (`output_interval` too), outputs {', '.join(FMU_OUTPUTS)}; `simulate_fmu` includes unzipping "
                     f"and loading, the FMU2Slave time excludes them; FMU fuel uses the distance integrated from v")
    return "\n".join(lines)


# --------------------------------------------------------------------------- main

def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycle", default="NEDC", help="built-in cycle name or CSV path (default NEDC)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats per measurement; median reported (default 3)")
    ap.add_argument("--quick", action="store_true", help="1 repeat and no FMU part")
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the numbers as JSON to PATH")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats = 1
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    params = SPParams()
    inv = bench_inverse(args.cycle, args.repeats, params)
    fwd = bench_forward(args.cycle, args.repeats, params)
    ratios = {
        "forward_over_inverse_wall": fwd["wall_s"] / inv["wall_s"],
        "forward_over_inverse_rhs": fwd["ode_rhs_evaluations"] / inv["ode_rhs_evaluations"],
    }
    fmu = None
    if not args.quick:
        fmu = bench_fmu(args.cycle, args.repeats, params)
        ratios["simulate_fmu_over_inverse_wall"] = fmu["simulate_fmu_wall_s"] / inv["wall_s"]
        ratios["fmu2slave_over_inverse_wall"] = fmu["fmu2slave_wall_s"] / inv["wall_s"]
    data = {"cycle": args.cycle, "repeats": args.repeats, "quick": args.quick, "machine": machine_info(),
            "inverse": inv, "forward": fwd, "fmu": fmu, "ratios": ratios}
    print(report(data))
    if args.json:
        args.json.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
