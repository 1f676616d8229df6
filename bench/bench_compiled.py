"""Benchmark: one inverse run on the compiled hybrid inverse, SP and FP, broken down, in one run.

Everything is measured in this process, on this machine, so the ratios are meaningful (never
compare with numbers from another run: the machines here are shared and noisy; the load
average is printed with the figures). Per model and cycle:

* ``first call``: the first :func:`invdyn.inverse.simulate_inverse` in the process (loads the
  engine from numba's cache, or compiles it if the cache is stale; builds the grid).
* ``grid kept``: warm calls with a prepared :class:`invdyn.inverse.InverseGrid` (a repeated
  run, a design loop, a sweep).
* ``grid built``: warm calls that build the grid each time (a first run).
* the parts: ``grid set-up`` (the smoothed cycle and its derivatives, the tolerance band),
  ``driver's wish`` (where the driver wants drive and brakes to a stop: numpy, per parameter
  set), ``engine`` (the compiled ``run_case``) and the rest, the assembly of the
  SimulationResult (engine speed, wheel force, step means, tracking report, notes).
* ``batch, per case``: :func:`invdyn.inverse.simulate_inverse_batch` of ``--batch`` copies,
  the wall time over the cases (numba's threads, all of them).

Medians of ``--repeats`` runs (at least 7), minima in brackets.

Usage (from the project root)::

    .venv/bin/python bench/bench_compiled.py [--cycles NEDC FTP75] [--repeats 15] [--batch 16]
"""
from __future__ import annotations

import argparse
import importlib
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from _bench_common import timed  # noqa: E402
from invdyn import fp, inverse, sp  # noqa: E402
from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.engine import COUNTS, MAX_EVENTS, TRACE_ROWS  # noqa: E402
from invdyn.hybrid import rules_for  # noqa: E402


def fmt(times: list) -> str:
    return f"{statistics.median(times) * 1e3:9.2f} ms  [{min(times) * 1e3:8.2f}]"


def engine_call(cycle, P, grid):
    """run_case alone on the prepared arrays, as simulate_inverse calls it."""
    rules = rules_for(P)
    gen = importlib.import_module(rules.model.engine)
    pp, pf, ratios, ups, downs, idle, x0 = inverse._case_arrays(gen, rules, P)
    wants, stopping = inverse._driver_wish(rules, grid, P)
    n = len(grid.t)

    def run():
        gen.run_case(pp, pf, ratios, ups, downs, int(P.n_gears), idle, x0, grid.dt, grid.VD, grid.G, grid.ST,
                     grid.prescribed, wants, stopping, rules.rejoin_time, 2, inverse.MAX_REJOIN_DEPARTURE,
                     np.zeros((len(TRACE_ROWS), n)), np.zeros((gen.N_STATES, n)), np.zeros((2, n)),
                     np.zeros((MAX_EVENTS, 2)), np.zeros(len(COUNTS), dtype=np.int64))
    return run, (lambda: inverse._driver_wish(rules, grid, P))


def bench_cycle(name: str, model: str, P, a: float, dt: float, repeats: int, batch: int) -> None:
    """Print the figures of one model on one cycle."""
    cycle = load_cycle(name)
    t0 = time.perf_counter()
    r = inverse.simulate_inverse(cycle, P, a=a, dt=dt)
    first = time.perf_counter() - t0
    grid = inverse.InverseGrid(cycle, a, dt, 3)
    kept = timed(lambda: inverse.simulate_inverse(cycle, P, a=a, dt=dt, grid=grid), repeats)[0]
    built = timed(lambda: inverse.simulate_inverse(cycle, P, a=a, dt=dt), repeats)[0]
    setup = timed(lambda: inverse.InverseGrid(cycle, a, dt, 3), repeats)[0]
    run, wish = engine_call(cycle, P, grid)
    engine = timed(run, repeats)[0]
    wishes = timed(wish, repeats)[0]
    rest = [statistics.median(kept) - statistics.median(engine) - statistics.median(wishes)]
    inverse.simulate_inverse_batch(cycle, [P] * 2, a=a, dt=dt, grid=grid)       # compile or load the cache
    many = timed(lambda: inverse.simulate_inverse_batch(cycle, [P] * batch, a=a, dt=dt, grid=grid), 3)[0]
    per_case = [t / batch for t in many]
    st = r.stats
    print(f"\n{model} on {name}: {st['grid_points']} grid points, fuel {r.fuel_l_per_100km(P.fuel_density):.4f} L/100 km")
    print(f"  first call             {first * 1e3:9.2f} ms")
    print(f"  grid kept              {fmt(kept)}")
    print(f"  grid built             {fmt(built)}")
    print(f"    grid set-up          {fmt(setup)}")
    print(f"    driver's wish        {fmt(wishes)}")
    print(f"    engine (run_case)    {fmt(engine)}")
    print(f"    the rest (assembly)  {rest[0] * 1e3:9.2f} ms")
    print(f"  batch of {batch}, per case {fmt(per_case)}   = {60.0 / statistics.median(per_case):,.0f} cases/min")
    print(f"  {st['exponential_steps']} exponential steps, {st['forward_substeps']} forward RK4 sub-steps "
          f"({st['ode_rhs_evaluations']} rate evaluations), {st['blends']} blends")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", nargs="+", default=["NEDC", "FTP75"])
    ap.add_argument("--repeats", type=int, default=15, help="runs per figure (at least 7)")
    ap.add_argument("--batch", type=int, default=16, help="cases of the batch figure (default 16)")
    ap.add_argument("--a", type=float, default=5.0)
    ap.add_argument("--dt", type=float, default=0.1)
    args = ap.parse_args(argv)
    repeats = max(7, args.repeats)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; a = {args.a} s, dt = {args.dt} s; "
          f"median [min] of {repeats}")
    for name in args.cycles:
        for model, P in (("SP", sp.SPParams()), ("FP", fp.FPParams())):
            bench_cycle(name, model, P, args.a, args.dt, repeats, args.batch)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
