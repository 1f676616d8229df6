"""Benchmark: cases per minute of SP and FP inverse NEDC sweeps, solo vs batch vs Dask, in one run.

Everything is measured in one run, on one machine, so that the ratios are meaningful (never
compare with numbers from another run: the machines here are shared and noisy; the load
average is printed with the figures). The baseline is the solo run
(:func:`invdyn.inverse.simulate_inverse`), one case after another in this process.

Usage (from the project root)::

    .venv/bin/python bench/bench_sweep.py [--cases 4000] [--solo 6] [--fp-cases 400] [--dask-cases 4000] [--workers 2]
                                          [--json PATH]  (default bench/results/sweep.json)

Measured:

* ``solo``: ``--solo`` cases through the solo run.
* ``batch``: ``--cases`` cases through :func:`invdyn.inverse.simulate_inverse_batch` (the
  compiled hybrid inverse's ``run_cases``, all cores), after a warm-up call that compiles or
  loads the cache; also its CPU time per case (process time of all threads), the figure an
  idle machine shows.
* ``sweep, this process``: the same cases through :func:`invdyn.sweep.run_sweep` (parameter
  sets built and validated, rows written to CSV): what ``invdyn sweep`` costs per case.
* ``sweep, Dask``: ``--dask-cases`` cases on a LocalCluster of ``--workers`` processes
  (1 thread each), cluster start-up timed apart.
* ``FP sweep, this process``: ``--fp-cases`` FP cases through :func:`invdyn.sweep.run_sweep`
  (the same batch path).

The JSON's ``throughput_per_min`` holds what ``invdyn sweep`` achieves per model (the
``sweep, this process`` rows): ``bench/benchmark.py`` reads it for the targets table.

The cases are a grid over vehicle mass, wheel radius and final drive ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from invdyn import sweep  # noqa: E402
from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.inverse import InverseGrid, simulate_inverse, simulate_inverse_batch  # noqa: E402


def grid(n: int, model: str = "SP") -> list:
    """About n cases: mass x wheel radius x final drive (cube root of n values each)."""
    k = max(2, int(round(n ** (1 / 3))))
    axes = [("vehicle_mass", list(np.linspace(1100.0, 1700.0, k))), ("wheel_radius", list(np.linspace(0.28, 0.36, k))),
            ("final_drive_ratio", list(np.linspace(3.6, 4.4, k)))]
    return sweep.grid_cases(model, ["NEDC"], "inverse", axes)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=4000, help="batch and serial sweep cases (default 4000)")
    ap.add_argument("--solo", type=int, default=6, help="solo runs (default 6)")
    ap.add_argument("--dask-cases", type=int, default=4000, help="Dask sweep cases (default 4000; 0 skips)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    ap.add_argument("--fp-cases", type=int, default=400, help="FP sweep cases (default 400; 0 skips)")
    ap.add_argument("--json", default=str(ROOT / "bench" / "results" / "sweep.json"),
                    help="write the figures to this JSON file (default bench/results/sweep.json)")
    args = ap.parse_args(argv)

    cycle = load_cycle("NEDC")
    cases = grid(args.cases)
    params = [sweep.build("SP", c.settings())[0] for c in cases]
    rows = []

    def record(name, n, wall, cpu=None, note=""):
        rows.append({"name": name, "cases": n, "wall_s": wall, "cases_per_min": n / wall * 60.0,
                     "cpu_ms_per_case": None if cpu is None else cpu / n * 1e3, "note": note})

    # solo baseline
    started, cpu0 = time.perf_counter(), time.process_time()
    for P in params[: args.solo]:
        simulate_inverse(cycle, P)
    record("solo", args.solo, time.perf_counter() - started, time.process_time() - cpu0)

    # the batch
    grid_ = InverseGrid(cycle, 5.0, 0.1, 3)
    simulate_inverse_batch(cycle, params[:8], grid=grid_)            # compile / load the cache
    started, cpu0 = time.perf_counter(), time.process_time()
    res = simulate_inverse_batch(cycle, params, grid=grid_)
    record("batch", len(params), time.perf_counter() - started, time.process_time() - cpu0,
           f"{sum(e is not None for e in res.errors)} errors")

    with tempfile.TemporaryDirectory() as tmp:
        started, cpu0 = time.perf_counter(), time.process_time()
        s = sweep.run_sweep(cases, Path(tmp) / "serial.csv", progress=False)
        record("sweep, this process", s.computed, time.perf_counter() - started, time.process_time() - cpu0,
               "incl. parameter validation and CSV")
        throughput = {"SP": rows[-1]["cases_per_min"]}
        if args.fp_cases:
            fcases = grid(args.fp_cases, "FP")[: args.fp_cases]
            fparams = [sweep.build("FP", c.settings())[0] for c in fcases[:2]]
            simulate_inverse_batch(cycle, fparams, grid=grid_)            # compile / load the cache
            started = time.perf_counter()
            f = sweep.run_sweep(fcases, Path(tmp) / "fp.csv", progress=False, workers=args.workers)
            record("FP sweep, this process", f.computed, time.perf_counter() - started,
                   note="the batch path, incl. parameter validation and CSV")
            throughput["FP"] = rows[-1]["cases_per_min"]
        if args.dask_cases:
            from distributed import LocalCluster
            dcases = grid(args.dask_cases)
            t0 = time.perf_counter()
            with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster:
                startup = time.perf_counter() - t0
                started = time.perf_counter()
                d = sweep.run_sweep(dcases, Path(tmp) / "dask.csv", scheduler=cluster.scheduler_address,
                                    progress=False)
                record(f"sweep, Dask LocalCluster {args.workers}x1", d.computed, time.perf_counter() - started,
                       note=f"cluster start-up {startup:.1f} s not included")

    base = rows[0]["cases_per_min"]
    load = os.getloadavg()
    print(f"inverse NEDC, dt = 0.1 s; {os.cpu_count()} CPUs, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    print("| run | cases | wall s | cases/min | vs solo | CPU ms/case | note |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        cpu = f"{r['cpu_ms_per_case']:.2f}" if r["cpu_ms_per_case"] is not None else "-"
        print(f"| {r['name']} | {r['cases']} | {r['wall_s']:.2f} | {r['cases_per_min']:.0f} | "
              f"{r['cases_per_min'] / base:.0f}x | {cpu} | {r['note']} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"load_average": load, "rows": rows, "throughput_per_min": throughput},
                                              indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
