"""Peer benchmark: our stiff power-train (SP) inverse vs FASTSim's quasi-static run, both on UDDS.

The issue's target: "SP inverse per simulated second no slower than FASTSim's quasi-static UDDS
run". FASTSim (NREL, ``fastsim`` on PyPI, Rust core) is an optional benchmark dependency::

    pip install -e '.[bench]'          # pulls the pinned fastsim

Usage (from the project root)::

    .venv/bin/python bench/fastsim_peer.py [--repeats 5] [--fastsim-repeats 50]
                                           [--compiled-repeats 20] [--quick]
                                           [--json bench/results/fastsim.json]
                                           [--md bench/results/fastsim.md]

What is timed (wall clock, ``time.perf_counter``; medians, plus minima in the JSON):

* FASTSim: ``SimDrive(veh, cyc)`` + ``sd.run()`` on FASTSim's own ``udds.csv`` with its
  conventional ``2012_Ford_Fusion.yaml`` (1 s steps, default history recording). Loading the
  vehicle and cycle files is outside the timed region; one warm-up run first. A second row times
  ``run()`` alone (the ``SimDrive`` built outside the timer).
* Ours: ``invdyn.inverse.simulate_inverse(cycle)`` on the built-in UDDS, 0.1 s output grid
  (default) and 1.0 s (FASTSim's step); ``load_cycle("UDDS")`` is done once outside the timer,
  its time is reported separately.
* Ours, more repeats: the same at 0.1 s after one warm-up call (numba), with the grid (smoothed
  cycle, tolerance band) built in every call, as FASTSim builds its ``SimDrive`` (the
  like-for-like row the verdict uses), and kept per cycle, as in a sweep.

The repeats of all rows are interleaved round by round so that the machine's load (noisy, shared)
hits every row alike. Per-simulated-second figures divide by the cycle's duration (UDDS 1369 s)
for both tools, whatever idle the inverse prepends.

``--quick``: 1 repeat of ours, 5 of FASTSim, 3 of the grid rows. If fastsim is not
importable the script says how to install it, still times ours, writes the JSON with
``"fastsim": null`` and exits 0.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from _bench_common import machine  # noqa: E402
from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.inverse import InverseGrid, simulate_inverse  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402

FASTSIM_VEHICLE = "2012_Ford_Fusion.yaml"
FASTSIM_CYCLE = "udds.csv"
KWH_PER_GGE = 33.7          # FASTSim's gasoline gallon equivalent [kWh/gal]
L100_PER_MPG = 235.214583   # L/100 km = 235.2146 / mpg (US gallon)
M_PER_MILE = 1609.344
INSTALL_HINT = "fastsim is not installed: pip install -e '.[bench]' (optional benchmark dependency)"


def summary(times: list[float], duration: float, samples: int) -> dict:
    med = statistics.median(times)
    return {
        "repeats": len(times), "wall_s": med, "wall_min_s": min(times), "wall_all_s": times,
        "simulated_s": duration, "output_samples": samples,
        "wall_per_simulated_s": med / duration, "wall_per_sample_s": med / samples,
    }


# --------------------------------------------------------------------------- the runners

class FastSimRun:
    """FASTSim's UDDS with a conventional vehicle; files loaded once, outside the timer."""

    def __init__(self, fsim):
        self.fsim = fsim
        self.veh = fsim.Vehicle.from_resource(FASTSIM_VEHICLE)
        self.cyc = fsim.Cycle.from_resource(FASTSIM_CYCLE)
        self.sd = None

    def full(self) -> float:
        start = time.perf_counter()
        sd = self.fsim.SimDrive(self.veh, self.cyc)
        sd.run()
        elapsed = time.perf_counter() - start
        self.sd = sd
        return elapsed

    def run_only(self) -> float:
        sd = self.fsim.SimDrive(self.veh, self.cyc)
        start = time.perf_counter()
        sd.run()
        return time.perf_counter() - start

    def facts(self) -> dict:
        d = self.sd.to_dict()
        veh, cyc = d["veh"], d["cyc"]
        fc = veh["pt_type"]["Conv"]["fc"]
        fuel_j = fc["state"]["energy_fuel_joules"]
        dist_m = veh["state"]["dist_meters"]
        t = cyc["time_seconds"]
        mpgge = (dist_m / M_PER_MILE) / (fuel_j / 3.6e6 / KWH_PER_GGE)
        return {
            "vehicle": veh["name"], "vehicle_resource": FASTSIM_VEHICLE,
            "powertrain": self.veh.veh_type(), "test_mass_kg": veh["mass_kilograms"],
            "fc_pwr_out_max_kw": fc["pwr_out_max_watts"] / 1e3,
            "cycle_resource": FASTSIM_CYCLE, "cycle_points": len(t),
            "cycle_duration_s": t[-1] - t[0], "time_step_s": float(np.median(np.diff(t))),
            "distance_m": dist_m, "fuel_energy_j": fuel_j, "cyc_met": veh["state"]["cyc_met_overall"],
            "mpgge": mpgge, "fuel_l_per_100km": L100_PER_MPG / mpgge,
            "fuel_note": f"mpgge = miles / (fuel energy / {KWH_PER_GGE} kWh per gallon), FASTSim's "
                         "convention; L/100 km = 235.21 / mpgge",
        }


class OursRun:
    def __init__(self, cycle, dt: float):
        self.cycle, self.dt, self.res = cycle, dt, None

    def __call__(self) -> float:
        start = time.perf_counter()
        self.res = simulate_inverse(self.cycle, dt=self.dt)
        return time.perf_counter() - start


class CompiledRun:
    """The SP inverse at 0.1 s; with ``fresh_grid`` the grid (smoothed cycle, tolerance band)
    is built in every call, as FASTSim builds its SimDrive; else it is kept per cycle, as in
    a sweep."""

    def __init__(self, cycle, fresh_grid: bool):
        self.cycle, self.fresh_grid, self.res = cycle, fresh_grid, None
        self.grid = InverseGrid(cycle, 5.0, 0.1, 3)

    def __call__(self) -> float:
        start = time.perf_counter()
        grid = InverseGrid(self.cycle, 5.0, 0.1, 3) if self.fresh_grid else self.grid
        self.res = simulate_inverse(self.cycle, grid=grid)
        return time.perf_counter() - start


def result_facts(res, P: SPParams) -> dict:
    out = {}
    t = getattr(res, "t", None)
    if t is not None:
        out["output_samples"] = int(len(t))
        out["grid_end_s"] = float(t[-1])
    if hasattr(res, "fuel_l_per_100km"):
        out["fuel_l_per_100km"] = float(res.fuel_l_per_100km(P.fuel_density))
    if getattr(res, "distance", None) is not None:
        out["distance_m"] = float(res.distance[-1])
    notes = getattr(res, "notes", None)
    if notes is not None:
        out["notes"] = list(notes)
    stats = getattr(res, "stats", None)
    if isinstance(stats, dict):
        out["ode_rhs_evaluations"] = stats.get("ode_rhs_evaluations")
        out["modes"] = stats.get("modes")
    return out


def interleave(tasks: dict, counts: dict) -> dict:
    """Run every task its count of times, one of each per round. {name: [seconds]}."""
    times = {name: [] for name in tasks}
    while any(len(times[n]) < counts[n] for n in tasks):
        for name, fn in tasks.items():
            if len(times[name]) < counts[name]:
                times[name].append(fn())
    return times


# --------------------------------------------------------------------------- report

def markdown(out: dict) -> str:
    rows = out["rows"]
    fs = out["fastsim"]
    lines = ["# SP inverse vs FASTSim on UDDS", ""]
    m = out["machine"]
    lines.append(f"One run, one machine ({m['cpu']}, {m['cpu_count']} CPUs, shared and noisy; "
                 f"Python {m['python']}, numpy {m['numpy']}, fastsim {m['fastsim']}). "
                 f"Medians; ratio = ours / FASTSim (construct + run) per simulated second. "
                 f"Simulated time = cycle duration {out['cycle_duration_s']:.0f} s for both.")
    lines.append("")
    lines.append("| run | step [s] | samples | repeats | wall [ms] | per sim. s [µs] | per sample [µs] | fuel [L/100 km] | ratio |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        fuel = "—" if r.get("fuel_l_per_100km") is None else f"{r['fuel_l_per_100km']:.2f}"
        ratio = "—" if r.get("ratio_vs_fastsim") is None else f"{r['ratio_vs_fastsim']:.3g}"
        lines.append(f"| {r['label']} | {r['time_step_s']:g} | {r['output_samples']} | {r['repeats']} | "
                     f"{r['wall_s'] * 1e3:.4g} | {r['wall_per_simulated_s'] * 1e6:.4g} | "
                     f"{r['wall_per_sample_s'] * 1e6:.4g} | {fuel} | {ratio} |")
    lines.append("")
    if fs is None:
        lines.append(f"FASTSim was not importable, so there is no peer row ({INSTALL_HINT}).")
    else:
        f = fs["facts"]
        lines.append(
            f"FASTSim {m['fastsim']} runs its own `{f['cycle_resource']}` with the conventional "
            f"`{f['vehicle_resource']}` ({f['test_mass_kg']:.0f} kg test mass, {f['fc_pwr_out_max_kw']:.1f} kW "
            f"engine; the real car's base engine is a 2.5 L I4); ours is the built-in 1500 kg, 2 L petrol "
            f"sedan (`SPParams()`) on the built-in UDDS. FASTSim's timed region is `SimDrive(veh, cyc)` + "
            f"`run()` (file loading excluded; history kept every step, its default); ours is "
            f"`simulate_inverse(cycle)` (cycle loading, {out['load_cycle_s'] * 1e3:.2f} ms, excluded). "
            f"FASTSim's fuel is its fuel energy in gasoline gallon equivalents ({f['mpgge']:.1f} mpgge), ours "
            f"is burnt fuel mass / 0.745 kg/L.")
        lines.append("")
        lines.append(
            "This is not like-for-like: FASTSim is quasi-static and backward (one algebraic power balance per "
            "1 s step, engine efficiency looked up from output power, no engine speed, gears, manifold "
            "or driver dynamics), while ours solves the intake-manifold pressure ODE, engine speed "
            "and gear logic with a tracking driver model (implicit driver, brake and saturated phases "
            "by ODE solves) and checks the result against the cycle's tolerance band. The vehicles "
            "differ too, so the fuel figures are a plausibility check, not a validation.")
        verdict = out.get("verdict")
        if verdict:
            lines.append("")
            lines.append(verdict)
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="repeats of each SP inverse row (>= 5 recommended)")
    ap.add_argument("--fastsim-repeats", type=int, default=50, help="repeats of FASTSim (>= 20)")
    ap.add_argument("--compiled-repeats", type=int, default=20, help="repeats of each compiled row")
    ap.add_argument("--quick", action="store_true", help="1 / 5 / 3 repeats: a smoke test")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "fastsim.json")
    ap.add_argument("--md", type=Path, default=ROOT / "bench" / "results" / "fastsim.md")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.fastsim_repeats, args.compiled_repeats = 1, 5, 3

    try:
        import fastsim as fsim
        fastsim_version = getattr(fsim, "__version__", None)
    except ImportError:
        fsim, fastsim_version = None, None
        print(INSTALL_HINT)

    P = SPParams()
    start = time.perf_counter()
    cycle = load_cycle("UDDS")
    load_s = time.perf_counter() - start
    duration = float(cycle.time[-1] - cycle.time[0])

    tasks, counts = {}, {}
    ours01, ours10 = OursRun(cycle, 0.1), OursRun(cycle, 1.0)
    tasks["sp_dt0.1"], counts["sp_dt0.1"] = ours01, args.repeats
    tasks["sp_dt1.0"], counts["sp_dt1.0"] = ours10, args.repeats
    compiled = CompiledRun(cycle, fresh_grid=True)
    compiled_kept = CompiledRun(cycle, fresh_grid=False)
    compiled_info = {"warmup_s": compiled()}  # numba: compile or load the cache
    tasks["compiled"], counts["compiled"] = compiled, args.compiled_repeats
    tasks["compiled_kept"], counts["compiled_kept"] = compiled_kept, args.compiled_repeats
    fs_run = None
    if fsim is not None:
        fs_run = FastSimRun(fsim)
        fs_run.full()  # warm-up
        per_round = max(1, -(-args.fastsim_repeats // max(args.repeats, 1)))
        # several FASTSim runs per round (they are ~ms), spread over the same rounds as ours
        tasks["fastsim"] = lambda: [fs_run.full() for _ in range(per_round)]
        tasks["fastsim_run_only"] = lambda: [fs_run.run_only() for _ in range(per_round)]
        counts["fastsim"] = counts["fastsim_run_only"] = -(-args.fastsim_repeats // per_round)
    raw = interleave(tasks, counts)
    for key in ("fastsim", "fastsim_run_only"):
        if key in raw:
            raw[key] = [x for chunk in raw[key] for x in chunk]

    rows = []
    fs_out = None
    if fs_run is not None:
        facts = fs_run.facts()
        n = facts["cycle_points"]
        fs_full = summary(raw["fastsim"], duration, n)
        fs_only = summary(raw["fastsim_run_only"], duration, n)
        fs_out = {"facts": facts, "construct_and_run": fs_full, "run_only": fs_only,
                  "timed_region": "SimDrive(veh, cyc) + run(); Vehicle/Cycle.from_resource excluded",
                  "api": ["fastsim.Vehicle.from_resource('2012_Ford_Fusion.yaml')",
                          "fastsim.Cycle.from_resource('udds.csv')",
                          "sd = fastsim.SimDrive(veh, cyc)", "sd.run()", "sd.to_dict()"]}
        rows.append({"label": "FASTSim: SimDrive + run", "time_step_s": facts["time_step_s"],
                     "fuel_l_per_100km": facts["fuel_l_per_100km"], **fs_full})
        rows.append({"label": "FASTSim: run only", "time_step_s": facts["time_step_s"],
                     "fuel_l_per_100km": facts["fuel_l_per_100km"], **fs_only})
    for key, runner, label in (("sp_dt0.1", ours01, "ours: SP inverse, dt 0.1 s"),
                               ("sp_dt1.0", ours10, "ours: SP inverse, dt 1.0 s"),
                               ("compiled", compiled, "ours: SP inverse, grid built per call"),
                               ("compiled_kept", compiled_kept, "ours: SP inverse, grid kept (a sweep)")):
        if key not in raw or runner is None:
            continue
        facts = result_facts(runner.res, P)
        samples = facts.get("output_samples") or int(round(duration / 0.1)) + 1
        step = runner.dt if isinstance(runner, OursRun) else (
            float(np.median(np.diff(runner.res.t))) if getattr(runner.res, "t", None) is not None else float("nan"))
        rows.append({"label": label, "time_step_s": step, **facts, **summary(raw[key], duration, samples)})
    ref = rows[0]["wall_per_simulated_s"] if fs_out is not None else None
    ref_min = fs_out["construct_and_run"]["wall_min_s"] if fs_out is not None else None
    for r in rows:
        r["ratio_vs_fastsim"] = None if ref is None else r["wall_per_simulated_s"] / ref
        r["ratio_of_minima_vs_fastsim"] = None if ref_min is None else r["wall_min_s"] / ref_min

    out = {
        "what": "wall time per simulated second on UDDS: SP inverse (invdyn) vs FASTSim quasi-static",
        "machine": machine(fastsim=fastsim_version),
        "cycle": "UDDS", "cycle_duration_s": duration, "load_cycle_s": load_s,
        "ours_params": "invdyn.sp.SPParams() (1500 kg, 2 L petrol sedan)",
        "ours_fuel_density_kg_per_l": P.fuel_density,
        "fastsim": fs_out, "compiled": compiled_info, "rows": rows,
    }
    if fs_out is not None:
        # the like-for-like timed region: FASTSim builds its SimDrive from vehicle and cycle
        # in every run, ours builds its grid from the cycle in every call
        fair = next(r for r in rows if r["label"] == "ours: SP inverse, grid built per call")
        met = fair["ratio_vs_fastsim"] <= 1.0
        out["target_met"] = met
        out["verdict"] = (f"Target (ours per simulated second no slower than FASTSim): "
                          f"{'met' if met else 'not met'}; `{fair['label']}` runs at "
                          f"{fair['ratio_vs_fastsim']:.3g}x FASTSim's wall time per simulated second "
                          f"({fair['ratio_of_minima_vs_fastsim']:.3g}x by the minima).")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2, default=str) + "\n")
    md = markdown(out)
    args.md.parent.mkdir(parents=True, exist_ok=True)
    args.md.write_text(md)
    print(md)
    print(f"wrote {args.json} and {args.md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
