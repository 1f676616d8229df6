"""Command line: ``invdyn cycles | simulate | fmu-run``.

``fmu-run`` is the main job: the inverse FMU simulated through fmpy over a cycle, its fuel
figure printed, and (``--round-trip``) its inputs replayed open loop into the forward FMU.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

from . import sp
from .cycles import BUILTIN, CycleError, load_cycle
from .results import INVERSE_OUTPUTS

DEFAULT_FMU_DIR = Path("dist") / "fmus"


def _parse_settings(pairs: list[str]) -> sp.SPParams:
    """SPParams from ``name=value`` pairs (SI units as in SPParams; tuples comma separated)."""
    known = {f.name: f for f in fields(sp.SPParams)}
    changes = {}
    for pair in pairs:
        name, _, text = pair.partition("=")
        if name not in known or not text:
            raise ValueError(f"unknown or empty parameter {pair!r}; known: {', '.join(sorted(known))}")
        try:
            value = tuple(float(x) for x in text.split(",")) if isinstance(known[name].default, tuple) else float(text)
        except ValueError:
            raise ValueError(f"parameter {name}: {text!r} is not a number") from None
        changes[name] = value
    return sp.SPParams(**changes)


def _cmd_cycles(args) -> int:
    print(f"{'name':8s} {'duration s':>10s} {'distance km':>11s} {'max km/h':>8s}")
    for name in BUILTIN:
        c = load_cycle(name)
        print(f"{name:8s} {c.duration:10.0f} {c.distance / 1000:11.3f} {c.max_speed * 3.6:8.1f}")
    return 0


def _write_csv(path: Path, columns: dict):
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    print(f"wrote {path}")


def _plot(path: Path, t, v_ref, v, A_eff, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(11, 6))
    ax1.plot(t, np.asarray(v_ref) * 3.6, label="reference", lw=1)
    ax1.plot(t, np.asarray(v) * 3.6, "--", label="vehicle", lw=1)
    ax1.set_ylabel("speed [km/h]")
    ax1.legend()
    ax2.plot(t, np.asarray(A_eff) * 1e6, lw=1)
    ax2.set_ylabel("A_eff [mm2]")
    ax2.set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def _cmd_simulate(args) -> int:
    from .forward import simulate_forward_pid
    from .inverse import simulate_inverse

    params = _parse_settings(args.set)
    cycle = load_cycle(args.cycle)
    if args.method == "inverse":
        result = simulate_inverse(cycle, params, a=args.a, dt=args.dt)
    else:
        result = simulate_forward_pid(cycle, params, dt=args.dt, lead_in=args.a)
    print(f"{args.method} {cycle.name}: {result.fuel_l_per_100km(params.fuel_density):.3f} L/100 km over "
          f"{result.distance[-1] / 1000:.3f} km in {result.stats['wall_time'] * 1e3:.0f} ms")
    for note in result.notes:
        print("  " + note)
    if args.csv:
        _write_csv(Path(args.csv), {"time": result.t} | {n: getattr(result, n) for n, _, _ in INVERSE_OUTPUTS})
    if args.plot:
        _plot(Path(args.plot), result.t, result.v_ref, result.v, result.A_eff, f"SP {args.method}, {cycle.name}")
    return 0


def forward_input_signal(inverse) -> np.ndarray:
    """fmpy input signal for the forward FMU from the inverse FMU's recorded outputs."""
    signal = np.zeros(len(inverse), dtype=[("time", float), ("A_eff", float), ("brake_force", float), ("gear", np.int32)])
    for name in signal.dtype.names:
        signal[name] = inverse[name]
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
    sub.add_parser("cycles", help="list the built-in drive cycles").set_defaults(func=_cmd_cycles)

    sim = sub.add_parser("simulate", help="simulate the stiff power train in-process")
    sim.add_argument("--cycle", default="NEDC", help="built-in name or CSV path (default NEDC)")
    sim.add_argument("--method", choices=("inverse", "forward"), default="inverse")
    sim.add_argument("--a", type=float, default=5.0, help="tracking time constant of the implicit driver [s]")
    sim.add_argument("--dt", type=float, default=0.1, help="output and gear-selector grid [s]")
    sim.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="SPParams values in SI units, e.g. vehicle_mass=1700")
    sim.add_argument("--csv", help="write the time series to this CSV file")
    sim.add_argument("--plot", help="write a speed/throttle plot to this PNG file")
    sim.set_defaults(func=_cmd_simulate)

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
    try:
        return args.func(args)
    except (CycleError, ValueError, FileNotFoundError) as exc:
        print(f"invdyn: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
