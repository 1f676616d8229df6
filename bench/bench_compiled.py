"""Benchmark: one SP inverse run, SP's batch kernel vs the hybrid inverse, broken down, in one run.

Everything is measured in this process, on this machine, so the ratios are meaningful (never
compare with numbers from another run: the machines here are shared and noisy; the load
average is printed with the figures). Per cycle:

* ``first call``: the first :func:`invdyn.batch.simulate_inverse_compiled` in the process
  (loads the kernel from numba's cache, or compiles it if the cache is stale; builds the grid).
* ``compiled, grid kept``: warm calls with the grid of (cycle, a, dt) kept by
  :func:`invdyn.batch.shared_grid` (a repeated run, a design loop).
* ``compiled, grid built``: warm calls that build a new :class:`invdyn.batch.BatchGrid` each time.
* the parts: ``grid set-up`` (BatchGrid: smoothed cycle to the 4th derivative, midpoints,
  tolerance band, blend tables), ``kernel`` (run_kernel with the trace, case table included)
  and ``assembly`` (the SimulationResult from the trace: sp functions, step means, tracking
  report, notes).
* ``walker``: :func:`invdyn.inverse.simulate_inverse` (the compiled hybrid inverse every
  power train runs), the baseline.

Medians of ``--repeats`` runs (at least 7), minima in brackets.

Usage (from the project root)::

    .venv/bin/python bench/bench_compiled.py [--cycles NEDC FTP75] [--repeats 15] [--walker-repeats 7]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from _bench_common import timed  # noqa: E402
from invdyn import batch, sp
from invdyn.cycles import load_cycle
from invdyn.inverse import simulate_inverse


def fmt(times: list) -> str:
    return f"{statistics.median(times) * 1e3:9.2f} ms  [{min(times) * 1e3:8.2f}]"


def bench_cycle(name: str, P, a: float, dt: float, repeats: int, walker_repeats: int) -> None:
    """Print the figures of one cycle."""
    cycle = load_cycle(name)
    t0 = time.perf_counter()
    r = batch.simulate_inverse_compiled(cycle, P, a=a, dt=dt)
    first = time.perf_counter() - t0
    grid = batch.shared_grid(cycle, a, dt)
    kept = timed(lambda: batch.simulate_inverse_compiled(cycle, P, a=a, dt=dt), repeats)[0]
    built = timed(lambda: batch.simulate_inverse_compiled(cycle, P, a=a, dt=dt,
                                                          grid=batch.BatchGrid(cycle, a, dt)), repeats)[0]
    setup = timed(lambda: batch.BatchGrid(cycle, a, dt), repeats)[0]
    kernel = timed(lambda: batch.run_kernel(grid, [P], 2, trace=True), repeats)[0]
    out = batch.run_kernel(grid, [P], 2, trace=True)
    assembly = timed(lambda: batch._result_from_trace(grid, P, out[7][0], out[8][0], 2, 0.0), repeats)[0]
    walker = timed(lambda: simulate_inverse(cycle, P, a=a, dt=dt), walker_repeats)[0]
    w = simulate_inverse(cycle, P, a=a, dt=dt)
    wm = statistics.median(walker)
    print(f"\n{name}: {r.stats['grid_points']} grid points, engine {r.stats['engine']}, "
          f"fuel {r.fuel_l_per_100km(P.fuel_density):.4f} L/100 km (walker {w.fuel_l_per_100km(P.fuel_density):.4f})")
    print(f"  first call             {first * 1e3:9.2f} ms")
    print(f"  compiled, grid kept    {fmt(kept)}   walker / this {wm / statistics.median(kept):7.0f}x")
    print(f"  compiled, grid built   {fmt(built)}   walker / this {wm / statistics.median(built):7.0f}x")
    print(f"    grid set-up          {fmt(setup)}")
    print(f"    kernel (with trace)  {fmt(kernel)}")
    print(f"    assembly             {fmt(assembly)}")
    print(f"  walker                 {fmt(walker)}")
    st = r.stats
    print(f"  compiled: {st['ode_steps']} fixed steps, {st['ode_rhs_evaluations']} RHS evaluations, "
          f"{st['inversions']} static inversions; hybrid inverse: {w.stats['exponential_steps']} exponential "
          f"steps, {w.stats['forward_substeps']} forward RK4 sub-steps ({w.stats['ode_rhs_evaluations']} rate "
          f"evaluations)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", nargs="+", default=["NEDC", "FTP75"])
    ap.add_argument("--repeats", type=int, default=15, help="compiled runs per figure (at least 7)")
    ap.add_argument("--walker-repeats", type=int, default=7, help="walker runs (default 7)")
    ap.add_argument("--a", type=float, default=5.0)
    ap.add_argument("--dt", type=float, default=0.1)
    args = ap.parse_args(argv)
    repeats = max(7, args.repeats)
    P = sp.SPParams()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; a = {args.a} s, dt = {args.dt} s; "
          f"median [min] of {repeats} (walker {args.walker_repeats})")
    for name in args.cycles:
        bench_cycle(name, P, args.a, args.dt, repeats, args.walker_repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
