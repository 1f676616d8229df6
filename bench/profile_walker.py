"""Where the inverse walker spends its time: wall time and share per phase.

Usage (from the project root)::

    PYTHONPATH=src .venv/bin/python bench/profile_walker.py [--cycle NEDC] [--model SP FP]
        [--repeats 5] [--cprofile N] [--accuracy [--step 0.1 0.05 0.025]]

Each phase is timed exclusively: a method of ``invdyn.inverse._Walker`` is wrapped with a
timer for the duration of the run, and time spent in a nested timed method is counted there,
not in its caller. The phases:

* throttle (vectorised)   ``throttle``: the chunked inversion on the grid, the selector scan
* exponential integrator  ``_throttle_path``: the zero dynamics of a throttle mode (and the
                          generated state/input calls it makes)
* throttle crossings      ``_crossing``: where a throttle phase ends inside a step (brentq)
* brake (walker)          ``brake``: setting up a brake phase and filling its outputs
* brake zero dynamics     ``_brake_path``: the grid solver (or LSODA), the release
                          located; ``ode``: LSODA wherever it runs
* saturated               ``saturated``
* gear switches/blends    ``switch_gear``, ``start_blend``
* reference               ``ref``, ``ref_grid``: driver derivatives and blends off the grid
* fill / mids             ``fill``, ``mids_between``
* walker loop             ``run`` itself (gear decisions at phase starts)
* setup and assembly      ``simulate_inverse`` outside ``run``: the driver on the grid,
                          step means, fuel, tracking check, the result

The timer costs about a microsecond per call, small against these phases. ``--cprofile N``
also prints cProfile's top N functions by tottime and by cumtime (with cProfile's own
overhead, which inflates call-heavy code). Wall times are medians over ``--repeats`` runs,
after one warm-up run.

``--accuracy`` instead checks the brake phases' grid solver: the largest differences of
brake force, p_i, fuel mass, v and omega_e from a reference run whose brake phases are
integrated by LSODA at rtol 1e-11 (the grid solver switched off), for LSODA at the default
rtol and for the grid solver with each longest step ``--step`` [s].
"""
from __future__ import annotations

import argparse
import cProfile
import functools
import pstats
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from invdyn import inverse, zero_dynamics  # noqa: E402
from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402

PHASES = {
    "throttle": "throttle (vectorised)",
    "_throttle_path": "exponential integrator",
    "_crossing": "throttle crossings",
    "brake": "brake (walker)",
    "_brake_path": "brake zero dynamics",
    "ode": "brake zero dynamics",
    "saturated": "saturated",
    "switch_gear": "gear switches/blends",
    "start_blend": "gear switches/blends",
    "ref": "reference",
    "ref_grid": "reference",
    "fill": "fill / mids",
    "mids_between": "fill / mids",
    "run": "walker loop",
}
PARAMS = {"SP": SPParams, "FP": FPParams}


class PhaseTimer:
    """Exclusive wall time per phase: a stack of running timers, the caller paused."""

    def __init__(self):
        self.total = {}
        self.stack = []          # [phase, start of the current exclusive slice]

    def wrap(self, fn, phase):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            now = time.perf_counter()
            if self.stack:
                caller = self.stack[-1]
                self.total[caller[0]] = self.total.get(caller[0], 0.0) + now - caller[1]
            self.stack.append([phase, now])
            try:
                return fn(*args, **kwargs)
            finally:
                end = time.perf_counter()
                done = self.stack.pop()
                self.total[done[0]] = self.total.get(done[0], 0.0) + end - done[1]
                if self.stack:
                    self.stack[-1][1] = end
        return timed


def profile_once(cycle, params):
    """(wall time, {phase: exclusive seconds}, result) of one run with the phase timers in."""
    timer = PhaseTimer()
    originals = {}
    for name, phase in PHASES.items():
        if hasattr(inverse._Walker, name):
            originals[name] = getattr(inverse._Walker, name)
            setattr(inverse._Walker, name, timer.wrap(originals[name], phase))
    try:
        start = time.perf_counter()
        result = inverse.simulate_inverse(cycle, params)
        wall = time.perf_counter() - start
    finally:
        for name, fn in originals.items():
            setattr(inverse._Walker, name, fn)
    phases = dict(timer.total)
    phases["setup and assembly"] = wall - sum(phases.values())
    return wall, phases, result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", default="NEDC")
    ap.add_argument("--model", nargs="+", default=["SP", "FP"], choices=sorted(PARAMS))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cprofile", type=int, default=0, metavar="N")
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--step", type=float, nargs="+", default=[zero_dynamics.GridZeroDynamics.step])
    args = ap.parse_args(argv)
    cycle = load_cycle(args.cycle)
    if args.accuracy:
        return accuracy(cycle, args)
    for model in args.model:
        params = PARAMS[model]()
        inverse.simulate_inverse(cycle, params)                          # warm-up
        plain = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            inverse.simulate_inverse(cycle, params)
            plain.append(time.perf_counter() - start)
        runs = [profile_once(cycle, params) for _ in range(args.repeats)]
        wall = statistics.median(r[0] for r in runs)
        def share(phase, runs=runs):
            return statistics.median(r[1].get(phase, 0.0) for r in runs)

        names = sorted({p for r in runs for p in r[1]}, key=lambda p: -share(p))
        stats = runs[-1][2].stats
        print(f"\n## {model} on {args.cycle}: {stats['grid_points']} grid points, modes {stats['modes']}")
        print(f"wall time {statistics.median(plain) * 1e3:.1f} ms without timers, {wall * 1e3:.1f} ms with "
              f"(median of {args.repeats}); ODE: {stats['ode_solves']} solves, {stats['ode_steps']} steps, "
              f"{stats['ode_rhs_evaluations']} RHS evaluations; {stats['exponential_steps']} exponential steps"
              + "".join(f"; {k} {v}" for k, v in stats.items() if k.startswith("grid_solver")))
        print("| phase | wall ms | share |\n|---|---:|---:|")
        for p in names:
            ms = share(p) * 1e3
            print(f"| {p} | {ms:.1f} | {ms / (wall * 1e3):.0%} |")
        if args.cprofile:
            prof = cProfile.Profile()
            prof.enable()
            inverse.simulate_inverse(cycle, params)
            prof.disable()
            for key in ("tottime", "cumtime"):
                print(f"\ncProfile, {model}, sorted by {key}:")
                pstats.Stats(prof, stream=sys.stdout).strip_dirs().sort_stats(key).print_stats(args.cprofile)


FIELDS = ("brake_force", "brake_force_hold", "p_i", "fuel_mass", "v", "omega_e")


def accuracy(cycle, args):
    grid = zero_dynamics.GridZeroDynamics
    iterations, step = grid.iterations, grid.step
    print(f"max |run - reference| on {args.cycle}; reference: brake phases by LSODA at rtol 1e-11")
    print("| model | brake phases | " + " | ".join(FIELDS) + " |\n|---|---|" + "---:|" * len(FIELDS))
    try:
        for model in args.model:
            params = PARAMS[model]()
            grid.iterations = 0                            # the grid solver gives up: LSODA
            ref = inverse.simulate_inverse(cycle, params, rtol=1e-11)
            runs = [("LSODA rtol 1e-8", inverse.simulate_inverse(cycle, params))]
            grid.iterations = iterations
            for h in args.step:
                grid.step = h
                runs.append((f"grid, steps {h} s", inverse.simulate_inverse(cycle, params)))
            grid.step = step
            for label, run in runs:
                diffs = [abs(getattr(run, f) - getattr(ref, f)).max() for f in FIELDS]
                print(f"| {model} | {label} | " + " | ".join(f"{d:.1e}" for d in diffs) + " |")
    finally:
        grid.iterations, grid.step = iterations, step


if __name__ == "__main__":
    main()
