"""Round trip through the FMUs on every corpus cycle, SP and FP: how far the forward FMU, fed
open loop with the inverse FMU's step means and gear, ends up from the inverse FMU's speed.

    .venv/bin/python build_fmus.py                   # the FMUs in dist/fmus
    .venv/bin/python bench/corpus_round_trip.py [--fmu-dir dist/fmus] [--only NAME ...] [--hills SEED]

Each cycle: the inverse FMU through fmpy at 0.1 s communication steps (start value ``cycle`` =
the file), its ``A_eff_hold``, ``brake_force_hold`` and ``gear`` as the forward FMU's input
signal (held over each step), the worst |v_forward - v_inverse|; the property checker's figures
of the same run in process (band excess, saturation time, gear changes; ``check_run`` without
its own replay) and its verdict. Writes bench/results/corpus_round_trip.{json,md}; the table goes
into docs/results.md (``bench/make_results.py``). With ``--hills SEED`` every cycle runs on a
seeded hilly road instead (``cyclegen.with_hills``, grades to +-6 %, written as a cycle file with
a grade column; the grade's step means fed to the forward FMU too): corpus_round_trip_hills.*.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from fmpy import simulate_fmu

from invdyn import fp, sp
from invdyn.cli import forward_input_signal
from invdyn.cycles import KMH, builtin_names, load_cycle, read_cycle_csv
from invdyn.cyclegen import with_hills
from invdyn.inverse import simulate_inverse
from invdyn.properties import check_run

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
STEP = 0.1
PAIRS = {"SP": ("StiffPowertrainInverse", "StiffPowertrainForward", sp.SPParams()),
         "FP": ("FlexiblePowertrainInverse", "FlexiblePowertrainForward", fp.FPParams())}


def cycles(only):
    entries = [(name, name) for name in builtin_names()]
    entries += [(p.stem, str(p)) for p in sorted((ROOT / "cycles" / "corpus").glob("*.csv"))]
    return [(name, ref) for name, ref in entries if not only or name in only]


def hilly_file(ref: str, seed: int, folder: Path) -> str:
    """The cycle ``ref`` on a seeded hilly road, written as a cycle file with a grade column."""
    base = load_cycle(ref) if not ref.endswith(".csv") else read_cycle_csv(ref)
    cycle = with_hills(base, seed)
    path = folder / f"{cycle.name}.csv"
    rows = "\n".join(f"{float(t)!r},{float(v) / KMH!r},{100 * float(np.tan(g))!r}"
                     for t, v, g in zip(cycle.time, cycle.speed, cycle.road_grade))
    path.write_text(f"# {base.name} on cyclegen.with_hills(seed {seed})\ntime,speed,grade\n{rows}\n")
    return str(path)


def round_trip(fmu_dir: Path, model: str, ref: str):
    inverse_id, forward_id, _ = PAIRS[model]
    cycle = load_cycle(ref) if not ref.endswith(".csv") else read_cycle_csv(ref)
    inv = simulate_fmu(str(fmu_dir / f"{inverse_id}.fmu"), start_time=0.0, step_size=STEP, output_interval=STEP,
                       stop_time=cycle.duration + 60.0,     # past any idle added; the FMU holds its end
                       start_values={"cycle": ref},
                       output=["v", "A_eff_hold", "brake_force_hold", "road_grade_hold", "gear", "cycle_duration"])
    end = float(inv["cycle_duration"][-1])
    inv = inv[inv["time"] <= end + 1e-9]
    fwd = simulate_fmu(str(fmu_dir / f"{forward_id}.fmu"), start_time=0.0, stop_time=float(inv["time"][-1]),
                       step_size=STEP, output_interval=STEP, input=forward_input_signal(inv), output=["v"])
    gap = np.abs(fwd["v"] - inv["v"])
    return cycle, float(np.max(gap)) / KMH, float(inv["time"][int(np.argmax(gap))]), float(inv["v"][-1]) / KMH


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fmu-dir", type=Path, default=ROOT / "dist" / "fmus")
    parser.add_argument("--only", nargs="*", default=[], help="cycle names (default: every built-in and corpus cycle)")
    parser.add_argument("--hills", type=int, default=None, metavar="SEED",
                        help="run every cycle on the seeded hilly road cyclegen.with_hills(cycle, SEED)")
    args = parser.parse_args(argv)
    rows = []
    todo = cycles(args.only)
    stem = "corpus_round_trip" if args.hills is None else "corpus_round_trip_hills"
    if args.hills is not None:
        folder = Path(tempfile.mkdtemp(prefix="hills-"))
        todo = [(name, hilly_file(ref, args.hills, folder)) for name, ref in todo]
    started = time.perf_counter()
    for i, (name, ref) in enumerate(todo):
        for model in PAIRS:
            cycle, worst, at, end_kmh = round_trip(args.fmu_dir, model, ref)
            P = PAIRS[model][2]
            check = check_run(simulate_inverse(cycle, P), cycle, P, replay=False)
            f = check.figures
            rows.append({"cycle": name, "model": model, "round_trip_kmh": worst, "at_s": at, "end_kmh": end_kmh,
                         "band_excess_kmh": f["band_excess_kmh"], "saturation_s": f["saturation_s"],
                         "gear_changes": f["gear_changes"], "findings": [str(x) for x in check.findings]})
            print(f"[{i + 1}/{len(todo)} {time.perf_counter() - started:5.0f} s] {model} {name}: round trip "
                  f"{worst:.3f} km/h at {at:.1f} s, ends at {end_kmh:.3f} km/h; {len(check.findings)} finding(s)",
                  file=sys.stderr, flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps(rows, indent=1))
    lines = ["| cycle | SP round trip km/h | FP round trip km/h | band excess km/h (SP / FP) | saturated s (SP / FP) "
             "| gear changes (SP / FP) | findings |", "|---|---|---|---|---|---|---|"]
    by = {(r["cycle"], r["model"]): r for r in rows}
    for name, _ in todo:
        s, f = by[(name, "SP")], by[(name, "FP")]
        lines.append(f"| {name} | {s['round_trip_kmh']:.3f} | {f['round_trip_kmh']:.3f} | "
                     f"{s['band_excess_kmh']:.2f} / {f['band_excess_kmh']:.2f} | {s['saturation_s']:.1f} / "
                     f"{f['saturation_s']:.1f} | {s['gear_changes']} / {f['gear_changes']} | "
                     f"{len(s['findings']) + len(f['findings']) or 'none'} |")
    worst = {m: max((r for r in rows if r["model"] == m), key=lambda r: r["round_trip_kmh"]) for m in PAIRS}
    summary = ("Worst round trip through the FMUs: " + "; ".join(
        f"{m} {r['round_trip_kmh']:.3f} km/h ({r['cycle']})" for m, r in worst.items())
        + f"; every run ends at rest in the inverse FMU: {all(abs(r['end_kmh']) < 1e-3 for r in rows)}.")
    (RESULTS / f"{stem}.md").write_text(summary + "\n\n" + "\n".join(lines) + "\n")
    print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
