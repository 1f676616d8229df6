"""Command line: ``invdyn cycles | params | simulate | compare | sweep | report | fmu-run``.

``fmu-run`` is the main job: the inverse FMU simulated through fmpy over a cycle, its fuel
figure printed, and (``--round-trip``) its inputs replayed open loop into the forward FMU.
``sweep`` runs a design-space exploration (a parameter grid or a CSV of cases, times cycles)
in this process or on a Dask cluster, one row per case, resumable (:mod:`invdyn.sweep`).
Every command has ``--help``; bad input is a one-line error and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from . import sp
from .cycles import BUILTIN, CycleError, load_cycle
from .results import FP_INVERSE_OUTPUTS, INVERSE_OUTPUTS
from .sweep import SweepError

DEFAULT_FMU_DIR = Path("dist") / "fmus"
KMH = 3.6

_SET_HELP = ("parameter values NAME=VALUE in SI units (tuples comma separated), e.g. vehicle_mass=1700 "
             "wheel_radius=0.45; driver: a [s] (implicit driver), kp ki kd brake_gain (forward PID). "
             "`invdyn params` lists every name with its unit, default and range")


def _parse_settings(pairs: list[str], model: str = "SP"):
    """(model parameters, driver settings) from ``name=value`` pairs."""
    from .sweep import build, parse_settings
    return build(model, parse_settings(model, pairs))


def _cmd_cycles(args) -> int:
    if args.name is None:
        if args.plot:
            raise ValueError("--plot needs a cycle name: invdyn cycles NEDC --plot nedc.png")
        print(f"{'name':8s} {'duration s':>10s} {'distance km':>11s} {'max km/h':>8s} {'mean km/h':>9s}")
        for name in BUILTIN:
            c = load_cycle(name)
            print(f"{name:8s} {c.duration:10.0f} {c.distance / 1000:11.3f} {c.max_speed * KMH:8.1f} "
                  f"{c.distance / c.duration * KMH:9.1f}")
        return 0
    c = load_cycle(args.name)
    moving = np.diff(c.time)[(c.speed[1:] > 0) | (c.speed[:-1] > 0)].sum()
    stops = int(np.sum((c.speed[1:] == 0) & (c.speed[:-1] > 0)))
    print(f"{c.name}: {c.source}")
    print(f"  duration {c.duration:.0f} s, distance {c.distance / 1000:.3f} km, max {c.max_speed * KMH:.1f} km/h, "
          f"mean {c.distance / c.duration * KMH:.1f} km/h")
    print(f"  {len(c.time)} samples, moving {moving:.0f} s ({moving / c.duration * 100:.0f} %), {stops} stops")
    print(f"  tolerance band: +-{c.speed_tolerance * KMH:.2f} km/h, +-{c.time_tolerance:.1f} s")
    if args.plot:
        _plot_series(Path(args.plot), [("cycle", c.time, c.speed * KMH, "-")], f"{c.name}", "speed [km/h]")
    return 0


def _cmd_params(args) -> int:
    from .sweep import parameter_table
    print(f"{'name':24s} {'unit':12s} {'default':>22s} {'range':>22s}  description")
    for name, unit, default, lo, hi, doc in parameter_table(args.model):
        rng = f"[{lo:g}, {hi:g}]" if lo is not None and hi is not None else ""
        dflt = ",".join(f"{x:g}" for x in default) if isinstance(default, tuple) else f"{default:g}"
        print(f"{name:24s} {unit:12s} {dflt:>22s} {rng:>22s}  {doc}")
    return 0


def _write_table(path: Path, columns: dict):
    names = list(columns)
    if path.suffix.lower() == ".parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ValueError("writing Parquet needs pyarrow (pip install pyarrow); or write .csv") from None
        pq.write_table(pa.table({n: np.asarray(columns[n]) for n in names}), path)
    else:
        data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
        np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    print(f"wrote {path}")


_write_csv = _write_table


def _plot_series(path: Path, series, title, ylabel, lower=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 1 if lower is None else 2
    fig, axes = plt.subplots(panels, 1, sharex=True, figsize=(11, 3.2 * panels + 0.6), squeeze=False)
    for label, t, y, style in series:
        axes[0, 0].plot(t, y, style, label=label, lw=1)
    axes[0, 0].set_ylabel(ylabel)
    axes[0, 0].legend()
    if lower is not None:
        for label, t, y, style in lower[1]:
            axes[1, 0].plot(t, y, style, label=label, lw=1)
        axes[1, 0].set_ylabel(lower[0])
        axes[1, 0].legend()
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def _plot(path: Path, t, v_ref, v, A_eff, title: str):
    _plot_series(path, [("reference", t, np.asarray(v_ref) * KMH, "-"), ("vehicle", t, np.asarray(v) * KMH, "--")],
                 title, "speed [km/h]", ("A_eff [mm2]", [("A_eff", t, np.asarray(A_eff) * 1e6, "-")]))


def _run_case(model, cycle_name, method, settings, dt):
    """One solo simulation: (result, params, driver, case figures)."""
    from .sweep import Case, _cycle, figures, simulate_case
    case = Case(0, model, cycle_name, method, tuple(settings.items()), dt)
    result, params, drv = simulate_case(case)
    return result, params, drv, figures(result, _cycle(cycle_name), params, drv["a"])


def _summary(label, result, figs):
    return (f"{label}: {figs['fuel_l_per_100km']:.3f} L/100 km ({figs['co2_g_per_km']:.1f} g CO2/km) over "
            f"{result.distance[-1] / 1000:.3f} km; max |v - v_cycle| {figs['max_tracking_error_kmh']:.2f} km/h, "
            f"beyond the tolerance band {figs['band_excess_kmh']:.2f} km/h, saturated {figs['saturation_time_s']:.1f} s; "
            f"run time {result.stats['wall_time'] * 1e3:.0f} ms")


def _cmd_simulate(args) -> int:
    from .sweep import parse_settings
    settings = parse_settings(args.model, args.set)
    if args.a is not None:
        settings["a"] = args.a
    cycle = load_cycle(args.cycle)
    result, params, drv, figs = _run_case(args.model, args.cycle, args.method, settings, args.dt)
    print(_summary(f"{args.model} {args.method} {cycle.name}", result, figs))
    for note in result.notes:
        print("  " + note)
    out = args.out or args.csv
    if out:
        outputs = FP_INVERSE_OUTPUTS if args.model == "FP" else INVERSE_OUTPUTS
        cols = {"time": result.t}
        for n, _, _ in outputs:
            value = getattr(result, n, None)
            if value is not None:
                cols[n] = value
        _write_table(Path(out), cols)
    if args.plot:
        _plot(Path(args.plot), result.t, result.v_ref, result.v, result.A_eff, f"{args.model} {args.method}, {cycle.name}")
    return 0


def _cmd_compare(args) -> int:
    from .sweep import parse_settings
    settings = parse_settings(args.model, args.set)
    if args.a is not None:
        settings["a"] = args.a
    cycle = load_cycle(args.cycle)
    runs = {}
    for method in ("inverse", "forward"):
        if method == "forward":
            print("forward (PID) simulation running: about 10-20 s on NEDC ...", file=sys.stderr, flush=True)
        runs[method] = _run_case(args.model, args.cycle, method, settings, args.dt)
        print(_summary(f"{args.model} {method:7s} {cycle.name}", runs[method][0], runs[method][3]))
    inv, fwd = runs["inverse"][0], runs["forward"][0]
    f_inv, f_fwd = runs["inverse"][3]["fuel_l_per_100km"], runs["forward"][3]["fuel_l_per_100km"]
    print(f"fuel forward - inverse: {f_fwd - f_inv:+.3f} L/100 km ({(f_fwd / f_inv - 1) * 100:+.2f} %); "
          f"run time forward / inverse: {fwd.stats['wall_time'] / inv.stats['wall_time']:.1f}x")
    if args.plot:
        from .sweep import _cycle
        from .cycles import with_rest_lead_in
        cyc = with_rest_lead_in(_cycle(args.cycle), runs["inverse"][2]["a"])
        _plot_series(Path(args.plot),
                     [("cycle", inv.t, cyc.speed_at(inv.t) * KMH, ":"), ("inverse", inv.t, inv.v * KMH, "-"),
                      ("forward (PID)", fwd.t, fwd.v * KMH, "--")],
                     f"{args.model} on {cycle.name}: inverse {f_inv:.3f} vs forward {f_fwd:.3f} L/100 km", "speed [km/h]",
                     ("A_eff [mm2]", [("inverse", inv.t, inv.A_eff * 1e6, "-"), ("forward", fwd.t, fwd.A_eff * 1e6, "--")]))
    return 0


def _sweep_cases(args):
    from .sweep import csv_cases, grid_cases, parse_grid_spec
    cycles = args.cycle or ["NEDC"]
    if args.cases and args.grid:
        raise SweepError("give either --grid or --cases, not both")
    if args.cases:
        return csv_cases(args.model, args.cycle or [], args.method, args.cases, args.dt)
    if not args.grid:
        raise SweepError("nothing to sweep: give --grid NAME=VALUES ... or --cases FILE.csv")
    axes = [parse_grid_spec(args.model, spec) for spec in args.grid]
    return grid_cases(args.model, cycles, args.method, axes, args.dt)


def _cmd_sweep(args) -> int:
    from .sweep import run_sweep, write_report
    if args.workers < 1:
        raise SweepError("--workers must be at least 1")
    cases = _sweep_cases(args)
    out = Path(args.out)
    print(f"sweep: {len(cases)} cases ({args.model} {args.method}) -> {out}"
          + (f" on Dask at {args.scheduler}" if args.scheduler else
             f" on this machine (batch cases in this process, solo cases on {args.workers} local processes)"))
    try:
        summary = run_sweep(cases, out, resume=args.resume, overwrite=args.overwrite, scheduler=args.scheduler,
                            workers=args.workers, chunk_size=args.chunk_size, engine=args.engine,
                            progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the finished cases are in {out}; run the same command with --resume to continue",
              file=sys.stderr)
        return 130
    print(f"computed {summary.computed} case(s), skipped {summary.skipped} already in {out}; "
          f"{summary.wall_time:.1f} s, {summary.cases_per_minute:.0f} cases/min")
    if not args.no_report:
        stem = out.with_suffix("")
        print(write_report(out, png=args.report or f"{stem}.png", ranking_csv=f"{stem}_ranking.csv",
                           rank_by=args.rank_by, across=args.across))
    return 0


def _cmd_report(args) -> int:
    from .sweep import write_report
    stem = Path(args.results).with_suffix("")
    print(write_report(args.results, png=args.png or f"{stem}.png", ranking_csv=f"{stem}_ranking.csv",
                       rank_by=args.rank_by, across=args.across))
    return 0


def forward_input_signal(inverse) -> np.ndarray:
    """fmpy input signal for the forward FMU from the inverse FMU's recorded outputs."""
    signal = np.zeros(len(inverse), dtype=[("time", float), ("A_eff", float), ("brake_force", float), ("gear", np.int32)])
    names = inverse.dtype.names
    for name in signal.dtype.names:
        # the step means where recorded: the forward FMU holds each input over its step
        signal[name] = inverse[name + "_hold"] if name + "_hold" in names else inverse[name]
    return signal


def _cmd_fmu_run(args) -> int:
    from fmpy import simulate_fmu

    from .tracking import check_tracking

    fmu_dir = Path(args.fmu_dir)
    inverse_fmu = fmu_dir / "StiffPowertrainInverse.fmu"
    if not inverse_fmu.exists():
        raise FileNotFoundError(f"{inverse_fmu} not found: build the FMUs first with `python build_fmus.py`")
    cycle = load_cycle(args.cycle)
    started = time.perf_counter()
    inv = simulate_fmu(str(inverse_fmu), start_time=0.0, stop_time=cycle.duration, step_size=args.step,
                       output_interval=args.step, start_values={"cycle": args.cycle, "a": args.a},
                       output=[n for n, _, _ in INVERSE_OUTPUTS])
    elapsed = time.perf_counter() - started
    density = sp.SPParams().fuel_density
    fuel = inv["fuel_mass"][-1] / density / (inv["distance"][-1] / 1e5)
    print(f"StiffPowertrainInverse.fmu on {cycle.name} (a = {args.a} s, step {args.step} s) through fmpy: "
          f"{fuel:.3f} L/100 km, {inv['distance'][-1] / 1000:.3f} km, {elapsed:.2f} s")
    print("  tracking: " + check_tracking(cycle, inv["time"], inv["v"]).summary())
    if args.round_trip:
        forward_fmu = fmu_dir / "StiffPowertrainForward.fmu"
        fwd = simulate_fmu(str(forward_fmu), start_time=0.0, stop_time=inv["time"][-1], step_size=args.step,
                           output_interval=args.step, input=forward_input_signal(inv), output=["v", "fuel_mass"])
        err = np.abs(fwd["v"] - inv["v"])
        print(f"  round trip (inverse inputs -> forward FMU, open loop): max |v_fwd - v_inv| = "
              f"{err.max() * 3.6:.3f} km/h at t = {inv['time'][err.argmax()]:.1f} s; "
              f"fuel {fwd['fuel_mass'][-1] * 1e3:.1f} g vs {inv['fuel_mass'][-1] * 1e3:.1f} g")
    if args.csv:
        _write_csv(Path(args.csv), {n: inv[n] for n in inv.dtype.names})
    if args.plot:
        _plot(Path(args.plot), inv["time"], inv["v_ref"], inv["v"], inv["A_eff"], f"StiffPowertrainInverse.fmu, {cycle.name}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="invdyn", description="Inverse dynamic drive-cycle simulation (Froberg & Nielsen 2008).")
    sub = parser.add_subparsers(dest="command", required=True)

    cyc = sub.add_parser("cycles", help="list the built-in drive cycles, show or plot one",
                         description="Without NAME: every built-in cycle with duration, distance, max and mean speed. "
                                     "With NAME (built-in or CSV path): its figures; --plot writes its speed trace.")
    cyc.add_argument("name", nargs="?", help="built-in cycle name or CSV path")
    cyc.add_argument("--plot", metavar="PNG", help="write the cycle's speed trace to this PNG file")
    cyc.set_defaults(func=_cmd_cycles)

    par = sub.add_parser("params", help="list a model's parameters with units, defaults and ranges")
    par.add_argument("--model", choices=("SP", "FP"), default="SP", help="SP stiff (default) or FP flexible power train")
    par.set_defaults(func=_cmd_params)

    def case_options(p):
        p.add_argument("--model", choices=("SP", "FP"), default="SP", help="SP stiff (default) or FP flexible power train")
        p.add_argument("--cycle", default="NEDC", help="built-in name or CSV path (default NEDC)")
        p.add_argument("--a", type=float, default=None, help="tracking time constant of the implicit driver [s] (default 5)")
        p.add_argument("--dt", type=float, default=0.1, help="output and gear-selector grid [s] (default 0.1)")
        p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help=_SET_HELP)
        p.add_argument("--plot", metavar="PNG", help="write a plot to this PNG file")

    sim = sub.add_parser("simulate", help="simulate one case in-process (inverse or forward)",
                         description="Simulate one case and print fuel [L/100 km], CO2 [g/km], tracking error and run time.")
    case_options(sim)
    sim.add_argument("--method", choices=("inverse", "forward"), default="inverse",
                     help="inverse (default) or forward with the paper's PID driver (slow on purpose)")
    sim.add_argument("--out", metavar="FILE", help="write the time series to FILE (.csv, or .parquet with pyarrow)")
    sim.add_argument("--csv", metavar="FILE", help=argparse.SUPPRESS)
    sim.set_defaults(func=_cmd_simulate)

    cmp_ = sub.add_parser("compare", help="inverse vs forward on the same case, one plot",
                          description="Run the inverse and the forward (PID) simulation of one case; print both and their "
                                      "differences; --plot draws the speeds and throttles in one figure.")
    case_options(cmp_)
    cmp_.set_defaults(func=_cmd_compare)

    swp = sub.add_parser("sweep", help="design-space sweep: a parameter grid or a CSV of cases x cycles",
                         description="Run many cases and write one row per case (fuel L/100 km, CO2 g/km, max tracking "
                                     "error, band excess, saturation time, engine, status, run time) to --out, as they "
                                     "finish; then a PNG of fuel vs the swept parameters and a ranking table. SP inverse "
                                     "cases run on the compiled batch path, the rest solo. Example: invdyn sweep --grid "
                                     "a=4,5 wheel_radius=0.28:0.36:5 --out sweep.csv",
                         )
    swp.add_argument("--model", choices=("SP", "FP"), default="SP", help="SP stiff (default) or FP flexible power train")
    swp.add_argument("--method", choices=("inverse", "forward"), default="inverse", help="inverse (default) or forward (PID)")
    swp.add_argument("--cycle", action="append", metavar="CYCLE",
                     help="built-in name or CSV path; repeat for several cycles (default NEDC)")
    swp.add_argument("--grid", nargs="+", metavar="NAME=VALUES",
                     help="grid axes in SI units: NAME=v1,v2,... or NAME=START:STOP:COUNT; tuple parameters "
                          "NAME=1,2,3;4,5,6; the cases are the cartesian product")
    swp.add_argument("--cases", metavar="CSV", help="cases file: one column per parameter, optional 'cycle' column")
    swp.add_argument("--dt", type=float, default=0.1, help="grid step [s] (default 0.1)")
    swp.add_argument("--out", default="sweep.csv", help="results CSV (default sweep.csv)")
    swp.add_argument("--resume", action="store_true", help="continue the sweep in --out: finished cases are skipped")
    swp.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    swp.add_argument("--scheduler", metavar="ADDRESS", nargs="?", const="local",
                     help="run on Dask: a scheduler address (tcp://host:8786), or 'local' (also --scheduler alone) "
                          "for a LocalCluster of --workers processes started here. Without it: this machine, "
                          "batch cases in this process, solo cases on --workers local processes")
    swp.add_argument("--workers", type=int, default=2,
                     help="local worker processes: the LocalCluster's, or the solo cases' without Dask (default 2)")
    swp.add_argument("--chunk-size", type=int, default=250, help="batch cases per unit of work (default 250)")
    swp.add_argument("--engine", choices=("auto", "batch", "solo"), default="auto",
                     help="auto/batch: SP inverse cases on the batch path (default); solo: every case on its own")
    swp.add_argument("--rank-by", metavar="NAME", help="report: rank this swept parameter's values by fuel ...")
    swp.add_argument("--across", metavar="NAME", help="... for each value of this one (consistency of the ranking)")
    swp.add_argument("--report", metavar="PNG", help="report plot (default: --out with .png)")
    swp.add_argument("--no-report", action="store_true", help="write no report")
    swp.add_argument("--no-progress", action="store_true", help="no progress bar")
    swp.set_defaults(func=_cmd_sweep)

    rep = sub.add_parser("report", help="report of a finished sweep: plot, ranking, consistency")
    rep.add_argument("results", help="sweep results CSV")
    rep.add_argument("--png", help="plot file (default: results with .png)")
    rep.add_argument("--rank-by", metavar="NAME", help="rank this swept parameter's values by fuel ...")
    rep.add_argument("--across", metavar="NAME", help="... for each value of this one")
    rep.set_defaults(func=_cmd_report)

    run = sub.add_parser("fmu-run", help="run the inverse FMU through fmpy and print the fuel consumption")
    run.add_argument("--cycle", default="NEDC", help="built-in name or CSV path (default NEDC)")
    run.add_argument("--a", type=float, default=5.0, help="tracking time constant of the implicit driver [s]")
    run.add_argument("--step", type=float, default=0.1, help="communication step [s]")
    run.add_argument("--fmu-dir", default=str(DEFAULT_FMU_DIR), help="folder with the built FMUs (default dist/fmus)")
    run.add_argument("--round-trip", action="store_true", help="also replay the inverse inputs into the forward FMU")
    run.add_argument("--csv", help="write the FMU outputs to this CSV file")
    run.add_argument("--plot", help="write a speed/throttle plot to this PNG file")
    run.set_defaults(func=_cmd_fmu_run)

    args = parser.parse_args(argv)
    if getattr(args, "rank_by", None) and not getattr(args, "across", None) or \
            getattr(args, "across", None) and not getattr(args, "rank_by", None):
        parser.error("--rank-by and --across go together")
    try:
        return args.func(args)
    except BrokenPipeError:         # output piped into head & co.
        sys.stderr.close()
        return 0
    except (CycleError, SweepError, ValueError, FileNotFoundError, TypeError) as exc:
        print(f"invdyn: error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    except RuntimeError as exc:       # a simulation that failed (not bad input): still one line
        print(f"invdyn: simulation failed: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
