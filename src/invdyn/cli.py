"""Command line: ``invdyn cycles | params | simulate | check | compare | sweep | report | fmu-run``.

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
from dataclasses import fields
from pathlib import Path

import numpy as np

from . import sp
from .cycles import BUILTIN, CycleError, altitude_gained, load_cycle, rest_notes, with_rest_at_ends
from .registry import POWERTRAINS, REGISTRY
from .sweep import SweepError

DEFAULT_FMU_DIR = Path("dist") / "fmus"
KMH = 3.6
DEFAULT_DT = 0.1         # [s] the power trains' output and gear-selector grid
DE_DEFAULT_A = 1.0       # [s] the DE's set-point smoothing (its set-points change within seconds)
DE_DEFAULT_DT = 0.005    # [s] the DE's grid: its zero dynamics have eigenvalues of -6.8 and +15.8 1/s

def _model_help(names) -> str:
    """``--model`` help from the registry: each model's name and the head of its description."""
    return "; ".join(f"{n}: {REGISTRY[n].definition.description.split(':')[0].split(' (')[0]}" for n in names) + \
        " (default SP)"


_MODEL_HELP = _model_help(tuple(REGISTRY))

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
        print(f"{'name':10s} {'duration s':>10s} {'distance km':>11s} {'max km/h':>8s} {'mean km/h':>9s}  "
              f"{'gears':10s}  road")
        for name in BUILTIN:
            c = load_cycle(name)
            print(f"{name:10s} {c.duration:10.0f} {c.distance / 1000:11.3f} {c.max_speed * KMH:8.1f} "
                  f"{c.distance / c.duration * KMH:9.1f}  {'prescribed' if c.gear is not None else 'selector':10s}  "
                  f"{'level' if c.road_grade is None else f'climb {c.climb:.0f} m'}")
        return 0
    c = load_cycle(args.name)
    with_rest_at_ends(c, 0.0)     # what every simulation requires of a cycle
    moving = np.diff(c.time)[(c.speed[1:] > 0) | (c.speed[:-1] > 0)].sum()
    stops = int(np.sum((c.speed[1:] == 0) & (c.speed[:-1] > 0)))
    print(f"{c.name}: {c.source}")
    print(f"  duration {c.duration:.0f} s, distance {c.distance / 1000:.3f} km, max {c.max_speed * KMH:.1f} km/h, "
          f"mean {c.distance / c.duration * KMH:.1f} km/h")
    print(f"  {len(c.time)} samples, moving {moving:.0f} s ({moving / c.duration * 100:.0f} %), {stops} stops")
    print(f"  tolerance band: +-{c.speed_tolerance * KMH:.2f} km/h, +-{c.time_tolerance:.1f} s")
    print("  " + _gears_summary(c))
    print("  " + _road_summary(c))
    if args.plot:
        _plot_series(Path(args.plot), [("cycle", c.time, c.speed * KMH, "-")], f"{c.name}", "speed [km/h]",
                     _road_panel(c.time, c.speed, c.road_grade))
    return 0


def _road_summary(c) -> str:
    """The cycle's road: level, or its climb, the net altitude change, and the mean and largest
    grade along the distance driven."""
    if c.road_grade is None:
        return "road: level (no grade or altitude column)"
    grade = 100.0 * np.tan(c.road_grade)
    ds = 0.5 * (c.speed[1:] + c.speed[:-1]) * np.diff(c.time)          # distance per interval
    mean = float(np.sum(0.5 * (grade[1:] + grade[:-1]) * ds) / ds.sum()) if ds.sum() > 0 else 0.0
    i = int(np.argmax(np.abs(grade)))
    return (f"road: climb {c.climb:.1f} m, net {c.altitude()[-1]:+.1f} m; grade mean {mean:+.2f} % over the distance, "
            f"largest {grade[i]:+.2f} % at t = {c.time[i]:g} s")


def _gears_summary(c) -> str:
    """Whether the cycle prescribes its gears, which, and whether the default gearbox (SP's and
    FP's) can drive them."""
    if c.gear is None:
        return "gears: chosen by the speed-based selector (no gear column)"
    shifts = int(np.sum(np.diff(c.gear) != 0))
    try:
        sp.check_prescribed_gears(c, sp.SPParams())
        fits = f"the default {sp.SPParams().n_gears}-speed gearbox can drive them"
    except ValueError as exc:
        fits = f"not with the default gearbox: {exc}"
    return f"gears: prescribed (gear column), {c.gear.min()}..{c.gear.max()}, {shifts} shifts; {fits}"


def _setpoint_parameter_table(model: str) -> list[tuple]:
    """(name, unit, default, min, max, description) of a set-point driven model's parameters
    (DE's) and its driver's."""
    rows = [(f.name, f.metadata["unit"], f.default, f.metadata.get("min"), f.metadata.get("max"),
             f.metadata["description"]) for f in fields(REGISTRY[model].params)]
    return rows + [("a", "s", DE_DEFAULT_A, None, None, "driver: half-width of the set-point smoothing kernel")]


def _cmd_params(args) -> int:
    from .sweep import parameter_table
    print(f"{'name':24s} {'unit':12s} {'default':>22s} {'range':>22s}  description")
    table = parameter_table(args.model) if args.model in POWERTRAINS else _setpoint_parameter_table(args.model)
    for name, unit, default, lo, hi, doc in table:
        rng = f"[{lo:g}, {hi:g}]" if lo is not None and hi is not None else ""
        dflt = ",".join(f"{x:g}" for x in default) if isinstance(default, tuple) else f"{default:g}"
        print(f"{name:24s} {unit:12s} {dflt:>22s} {rng:>22s}  {doc}")
    return 0


def _write_table(path: Path, columns: dict, units: dict):
    """Columns to CSV, with each CSV header naming its unit (``v [m/s]``), or to Parquet
    (pyarrow), with the units in the schema's field metadata."""
    names = list(columns)
    if path.suffix.lower() == ".parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ValueError("writing Parquet needs pyarrow (pip install pyarrow); or write .csv") from None
        schema = [pa.field(n, pa.array(np.asarray(columns[n])).type, metadata={"unit": units[n]}) for n in names]
        pq.write_table(pa.table({n: np.asarray(columns[n]) for n in names}, schema=pa.schema(schema)), path)
    else:
        data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
        header = ",".join(f"{n} [{units[n]}]" for n in names)
        np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.9g")
    print(f"wrote {path}")


def _plot_series(path: Path, series, title, ylabel, *lower):
    """A figure of ``series`` [(label, t, y, style)] above the panels ``lower`` [(ylabel, series)];
    a None panel is left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(ylabel, series), *(p for p in lower if p is not None)]
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(11, 3.2 * len(panels) + 0.6), squeeze=False)
    for ax, (label_y, rows) in zip(axes[:, 0], panels):
        for label, t, y, style in rows:
            ax.plot(t, y, style, label=label, lw=1)
        ax.set_ylabel(label_y)
        ax.legend()
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def _road_panel(t, v, road_grade):
    """A plot panel of the altitude gained along a run [m] (cycles.altitude_gained) and of the
    grade [%]; None on level road."""
    if road_grade is None or not np.any(np.asarray(road_grade) != 0.0):
        return None
    altitude = altitude_gained(t, v, road_grade)
    return ("altitude [m], grade [%]", [("altitude gained", t, altitude, "-"),
                                        ("grade", t, 100.0 * np.tan(np.asarray(road_grade, dtype=float)), ":")])


def _plot(path: Path, result, title: str):
    t = result.t
    _plot_series(path, [("reference", t, np.asarray(result.v_ref) * KMH, "-"),
                        ("vehicle", t, np.asarray(result.v) * KMH, "--")],
                 title, "speed [km/h]", ("A_eff [mm2]", [("A_eff", t, np.asarray(result.A_eff) * 1e6, "-")]),
                 _road_panel(t, result.v, result.road_grade))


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


def _cmd_simulate_de(args) -> int:
    """The diesel gas flow: stable inversion over a set-point table, checked by a forward replay."""
    from dataclasses import fields

    from . import de
    from .de_simulation import load_setpoints, simulate_de_forward, simulate_de_inverse
    from .de_spec import DE_INVERSE

    if args.method != "inverse":
        raise ValueError("the DE runs the inverse method (stable inversion); every run replays its inputs forward")
    known = {f.name for f in fields(de.DEParams)}
    changes, a = {}, DE_DEFAULT_A if args.a is None else args.a
    for pair in args.set:
        name, sep, text = pair.partition("=")
        if not sep or (name not in known and name != "a"):
            raise ValueError(f"expected NAME=VALUE with a DE parameter name, got {pair!r}; "
                             "`invdyn params --model DE` lists them")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"parameter {name}: {text!r} is not a number") from None
        if name == "a":
            a = value
        else:
            changes[name] = value
    P = de.DEParams(**changes)
    table = load_setpoints(args.setpoints or "DE_DEMO")
    dt = DE_DEFAULT_DT if args.dt is None else args.dt
    inv = simulate_de_inverse(table, P, a=a, dt=dt)
    started = time.perf_counter()
    fwd = simulate_de_forward(inv.t, inv.inputs["u_egr"], inv.inputs["A_vgt"], P)
    replay = time.perf_counter() - started
    errors = {k: float(np.max(np.abs(fwd[k] - inv.reference[k]))) for k in ("lambda", "x_egr")}
    print(f"DE inverse {table.name} (a = {a:g} s, dt = {dt:g} s): run time {inv.seconds * 1e3:.0f} ms")
    print(f"  forward replay of the inputs ({replay * 1e3:.0f} ms): max |lambda - desired| = {errors['lambda']:.3g}, "
          f"max |x_egr - desired| = {errors['x_egr']:.3g}")
    for note in inv.notes:
        print("  " + note)
    out = args.out or args.csv
    if out:
        units = {"time": "s", **{v.name: v.unit for v in DE_INVERSE.variables if v.causality == "output"},
                 "lambda_forward": "1", "x_egr_forward": "1"}
        cols = {"time": inv.t, "lambda_ref": inv.reference["lambda"], "x_egr_ref": inv.reference["x_egr"],
                **{n: inv.states[n] for n in de.STATE_NAMES}, **{n: inv.inputs[n] for n in de.INPUT_NAMES},
                "lambda_forward": fwd["lambda"], "x_egr_forward": fwd["x_egr"]}
        _write_table(Path(out), cols, units)
    if args.plot:
        _plot_series(Path(args.plot), [("desired", inv.t, inv.reference["lambda"], "-"),
                                       ("forward, inverse inputs", inv.t, fwd["lambda"], "--")],
                     f"DE inverse, {table.name}", "lambda [-]",
                     ("x_egr [-]", [("desired", inv.t, inv.reference["x_egr"], "-"),
                                    ("forward, inverse inputs", inv.t, fwd["x_egr"], "--")]))
    return 0


def _cmd_simulate(args) -> int:
    if REGISTRY[args.model].driven_by == "setpoints":
        return _cmd_simulate_de(args)
    if args.setpoints is not None:
        raise ValueError("--setpoints is for --model DE; the power trains take --cycle")
    from .sweep import parse_settings
    settings = parse_settings(args.model, args.set)
    if args.a is not None:
        settings["a"] = args.a
    cycle = load_cycle(args.cycle)
    result, params, drv, figs = _run_case(args.model, args.cycle, args.method, settings, DEFAULT_DT if args.dt is None else args.dt)
    print(_summary(f"{args.model} {args.method} {cycle.name}", result, figs))
    for note in result.notes:
        print("  " + note)
    out = args.out or args.csv
    if out:
        outputs = REGISTRY[args.model].outputs
        cols, units = {"time": result.t}, {"time": "s"}
        for n, unit, _ in outputs:
            value = getattr(result, n, None)
            if value is not None:
                cols[n], units[n] = value, unit
        _write_table(Path(out), cols, units)
    if args.plot:
        _plot(Path(args.plot), result, f"{args.model} {args.method}, {cycle.name}")
    return 0


def _cmd_check(args) -> int:
    """Can a run be trusted? The property checker on one (model, cycle) run, exit 1 if not."""
    from .inverse import simulate_inverse
    from .properties import check_run

    settings = list(args.set) + ([f"a={args.a}"] if args.a is not None else [])
    params, drv = _parse_settings(settings, args.model)
    cycle = load_cycle(args.cycle)
    result = simulate_inverse(cycle, params, a=drv["a"], dt=DEFAULT_DT if args.dt is None else args.dt)
    check = check_run(result, cycle, params, replay=not args.no_replay)
    print(check.summary())
    for note in result.notes:
        print("  " + note)
    if args.plot:
        _plot(Path(args.plot), result, f"{args.model} inverse, {cycle.name}")
    return 0 if check.ok else 1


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
        runs[method] = _run_case(args.model, args.cycle, method, settings, DEFAULT_DT if args.dt is None else args.dt)
        print(_summary(f"{args.model} {method:7s} {cycle.name}", runs[method][0], runs[method][3]))
    inv, fwd = runs["inverse"][0], runs["forward"][0]
    f_inv, f_fwd = runs["inverse"][3]["fuel_l_per_100km"], runs["forward"][3]["fuel_l_per_100km"]
    print(f"fuel forward - inverse: {f_fwd - f_inv:+.3f} L/100 km ({(f_fwd / f_inv - 1) * 100:+.2f} %); "
          f"run time forward / inverse: {fwd.stats['wall_time'] / inv.stats['wall_time']:.1f}x")
    if args.plot:
        from .sweep import _cycle
        cyc = with_rest_at_ends(_cycle(args.cycle), runs["inverse"][2]["a"])
        _plot_series(Path(args.plot),
                     [("cycle", inv.t, cyc.speed_at(inv.t) * KMH, ":"), ("inverse", inv.t, inv.v * KMH, "-"),
                      ("forward (PID)", fwd.t, fwd.v * KMH, "--")],
                     f"{args.model} on {cycle.name}: inverse {f_inv:.3f} vs forward {f_fwd:.3f} L/100 km", "speed [km/h]",
                     ("A_eff [mm2]", [("inverse", inv.t, inv.A_eff * 1e6, "-"), ("forward", fwd.t, fwd.A_eff * 1e6, "--")]),
                     _road_panel(inv.t, inv.v, inv.road_grade))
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
    failed = [row for row in summary.rows if str(row["status"]).startswith("error")]
    if not args.no_report and len(failed) < len(summary.rows):
        stem = out.with_suffix("")
        print(write_report(out, png=args.report or f"{stem}.png", ranking_csv=f"{stem}_ranking.csv",
                           rank_by=args.rank_by, across=args.across))
    if failed:
        # the rows are in the CSV with their reasons; the exit status says that some failed
        print(f"invdyn: {len(failed)} of {len(summary.rows)} case(s) failed (status column of {out}); first: case "
              f"{failed[0]['case']}: {str(failed[0]['status'])[len('error: '):]}", file=sys.stderr)
        return 1
    return 0


def _cmd_report(args) -> int:
    from .sweep import write_report
    stem = Path(args.results).with_suffix("")
    print(write_report(args.results, png=args.png or f"{stem}.png", ranking_csv=f"{stem}_ranking.csv",
                       rank_by=args.rank_by, across=args.across))
    return 0


def forward_input_signal(inverse) -> np.ndarray:
    """fmpy input signal for the forward FMU from the inverse FMU's recorded outputs."""
    signal = np.zeros(len(inverse), dtype=[("time", float), ("A_eff", float), ("brake_force", float), ("gear", np.int32),
                                           ("road_grade", float)])
    names = inverse.dtype.names
    for name in signal.dtype.names:
        # the step means where recorded: the forward FMU holds each input over its step; a
        # recording without the road grade was made on level road (it stays 0)
        if name + "_hold" in names or name in names:
            signal[name] = inverse[name + "_hold"] if name + "_hold" in names else inverse[name]
        elif name != "road_grade":
            raise ValueError(f"the inverse recording has no {name!r} (nor {name}_hold) for the forward FMU's input")
    return signal


#: The forward FMU's outputs that ``fmu-run --round-trip`` records (prefixed ``forward_``)
_ROUND_TRIP_OUTPUTS = ("v", "omega_e", "p_i", "fuel_mass", "distance")


def _run_fmu(path: Path, stop_time: float, step: float, **options):
    """One fmpy run of an FMU with a progress bar on stderr (on a terminal) and the FMU's own
    messages collected: a failure is one line naming the FMU and its reason, a ValueError
    (bad input, exit 2) in initialisation and a RuntimeError (exit 1) while stepping."""
    from fmpy import simulate_fmu
    from tqdm import tqdm

    errors = []

    def logger(_env, _name, status, _category, message):
        text = message.decode("utf-8", "replace") if isinstance(message, bytes) else str(message)
        if status >= 3:
            errors.append(text.strip())
        elif status == 1:
            print(f"{path.name}: warning: {text.strip()}", file=sys.stderr)

    bar = tqdm(total=round(stop_time, 6), unit="s", desc=path.stem, file=sys.stderr, leave=False, disable=None,
               bar_format="{desc}: {percentage:3.0f}% |{bar}| {n:.0f}/{total:.0f} s simulated")

    def step_finished(time_now, _recorder):
        bar.update(time_now - bar.n)
        return True

    try:
        return simulate_fmu(str(path), start_time=0.0, stop_time=stop_time, step_size=step, output_interval=step,
                            debug_logging=True, logger=logger, step_finished=step_finished, **options)
    except Exception as exc:   # fmpy raises FMICallException; the FMU logged why (the traceback comes last)
        reasons = [e for e in errors if "Traceback" not in e] or [e.splitlines()[0] for e in errors]
        reason = reasons[0] if reasons else f"{path.name}: {exc}"
        kind = ValueError if "Initialization" in str(exc) or "Instantiate" in str(exc) else RuntimeError
        raise kind(reason) from None
    finally:
        bar.close()


def _cmd_fmu_run(args) -> int:
    from .results import co2_per_km, fuel_per_100km
    from .tracking import check_tracking

    if not (np.isfinite(args.step) and args.step > 0.0):
        raise ValueError(f"--step must be a positive number of seconds, got {args.step:g}")
    fmu_dir = Path(args.fmu_dir)
    model = REGISTRY[args.model]
    outputs = model.outputs
    inverse_fmu, forward_fmu = (fmu_dir / f"{spec.model_identifier}.fmu" for spec in model.fmus)
    if not inverse_fmu.exists():
        raise FileNotFoundError(f"{inverse_fmu} not found: run `python build_fmus.py` in the project folder, or "
                                f"point --fmu-dir at the folder that holds the FMUs")
    cycle = load_cycle(args.cycle)
    # a cycle that cannot be simulated fails here, in one line; the FMU simulates the cycle with
    # idle added where it rests less than a at its start or end (its cycle_duration); an a out of
    # range is the FMU's to report
    simulated = with_rest_at_ends(cycle, max(args.a, 0.0))
    started = time.perf_counter()
    inv = _run_fmu(inverse_fmu, float(simulated.time[-1]), args.step, start_values={"cycle": args.cycle, "a": args.a},
                   output=[n for n, _, _ in outputs])
    elapsed = time.perf_counter() - started
    fuel_mass, distance = float(inv["fuel_mass"][-1]), float(inv["distance"][-1])
    fuel = fuel_per_100km(fuel_mass, distance, model.params().fuel_density)
    print(f"{inverse_fmu.name} on {cycle.name} (a = {args.a:g} s, step {args.step:g} s) through fmpy: "
          f"{fuel:.3f} L/100 km ({co2_per_km(fuel_mass, distance):.1f} g CO2/km), {distance / 1000:.3f} km, "
          f"{elapsed:.2f} s")
    for note in rest_notes(simulated, args.a):
        print(f"  {note} (the FMU's time axis includes it)")
    print("  tracking: " + check_tracking(simulated, inv["time"], inv["v"]).summary())
    columns = {"time": inv["time"], **{n: inv[n] for n, _, _ in outputs}}
    units = {"time": "s", **{n: u for n, u, _ in outputs}}
    series = [("reference", inv["time"], inv["v_ref"] * KMH, "-"), ("inverse FMU", inv["time"], inv["v"] * KMH, "--")]
    if args.round_trip:
        started = time.perf_counter()
        fwd = _run_fmu(forward_fmu, float(inv["time"][-1]), args.step, input=forward_input_signal(inv),
                       output=list(_ROUND_TRIP_OUTPUTS))
        elapsed = time.perf_counter() - started
        err = np.abs(fwd["v"] - inv["v"])
        print(f"  round trip (inverse inputs -> {forward_fmu.name}, open loop, {elapsed:.2f} s): max |v_fwd - v_inv| = "
              f"{err.max() * 3.6:.3f} km/h at t = {inv['time'][err.argmax()]:.1f} s; "
              f"fuel {fwd['fuel_mass'][-1] * 1e3:.1f} g vs {fuel_mass * 1e3:.1f} g")
        for n in _ROUND_TRIP_OUTPUTS:
            columns[f"forward_{n}"], units[f"forward_{n}"] = fwd[n], units[n]
        series.append(("forward FMU, inverse inputs", fwd["time"], fwd["v"] * KMH, ":"))
    if args.csv:
        _write_table(Path(args.csv), columns, units)
    if args.plot:
        _plot_series(Path(args.plot), series, f"{inverse_fmu.name}, {cycle.name}", "speed [km/h]",
                     ("A_eff [mm2]", [("A_eff", inv["time"], inv["A_eff"] * 1e6, "-")]),
                     _road_panel(inv["time"], inv["v"], inv["road_grade"]))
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
    par.add_argument("--model", choices=tuple(REGISTRY), default="SP", help=_MODEL_HELP)
    par.set_defaults(func=_cmd_params)

    def case_options(p, models=POWERTRAINS):
        p.add_argument("--model", choices=models, default="SP", help=_model_help(models))
        p.add_argument("--cycle", default="NEDC", help="built-in name or CSV path (default NEDC)")
        p.add_argument("--a", type=float, default=None,
                       help="tracking time constant of the implicit driver [s] (default 5; DE: 1)")
        p.add_argument("--dt", type=float, default=None, help=f"output and gear-selector grid [s] (default {DEFAULT_DT:g}"
                       + (f"; DE: {DE_DEFAULT_DT:g})" if models != POWERTRAINS else ")"))
        p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help=_SET_HELP)
        p.add_argument("--plot", metavar="PNG", help="write a plot to this PNG file")

    sim = sub.add_parser("simulate", help="simulate one case in-process (inverse or forward)",
                         description="Simulate one case and print fuel [L/100 km], CO2 [g/km], tracking error and run "
                                     "time. --model DE: the diesel gas flow over a set-point table (--setpoints), its "
                                     "stable inversion checked by a forward replay.")
    case_options(sim, models=tuple(REGISTRY))
    sim.add_argument("--setpoints", metavar="NAME|CSV", default=None,
                     help="DE only: built-in set-point table (DE_DEMO, the default) or a CSV of time, lambda, x_egr")
    sim.add_argument("--method", choices=("inverse", "forward"), default="inverse",
                     help="inverse (default) or forward with the paper's PID driver")
    sim.add_argument("--out", metavar="FILE", help="write the time series to FILE (.csv, or .parquet with pyarrow)")
    sim.add_argument("--csv", metavar="FILE", help=argparse.SUPPRESS)
    sim.set_defaults(func=_cmd_simulate)

    chk = sub.add_parser("check", help="can a run be trusted? every property of one inverse run",
                         description="Run the inverse on one cycle and check it: physical inputs at every grid point "
                                     "and step mean, no gear chatter, every departure from the smoothed cycle in a "
                                     "reported saturation or rejoin, the open-loop round trip into the forward model "
                                     "within 0.5 km/h, at rest at the end. Exit status 0: trustworthy; 1: findings "
                                     "(listed, with the time of the first); 2: bad input.")
    case_options(chk)
    chk.add_argument("--no-replay", action="store_true", help="skip the open-loop round trip (the slow part)")
    chk.set_defaults(func=_cmd_check)

    cmp_ = sub.add_parser("compare", help="inverse vs forward on the same case, one plot",
                          description="Run the inverse and the forward (PID) simulation of one case; print both and their "
                                      "differences; --plot draws the speeds and throttles in one figure.")
    case_options(cmp_)
    cmp_.set_defaults(func=_cmd_compare)

    swp = sub.add_parser("sweep", help="design-space sweep: a parameter grid or a CSV of cases x cycles",
                         description="Run many cases and write one row per case (fuel L/100 km, CO2 g/km, max tracking "
                                     "error, band excess, saturation time, engine, status, run time) to --out, as they "
                                     "finish; then a PNG of fuel vs the swept parameters and a ranking table. Inverse "
                                     "cases run as compiled batches, forward cases solo. Example: invdyn sweep --grid "
                                     "a=4,5 wheel_radius=0.28:0.36:5 --out sweep.csv",
                         )
    swp.add_argument("--model", choices=POWERTRAINS, default="SP", help=_model_help(POWERTRAINS))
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
                     help="auto/batch: inverse cases in compiled batches (default); solo: every case on its own")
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
    run.add_argument("--model", choices=POWERTRAINS, default="SP", help=_model_help(POWERTRAINS))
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
