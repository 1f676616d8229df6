"""Every figure of the paper's evaluation (Froberg & Nielsen 2008, Sec. III and V), made with
our models, in one command.

Figs. 2-5 and the FTP-75 / WLTC overviews use the stiff power train (SP); Figs. 7-8 (FP) and
10-11 (DE) come from bench/fig_fp.py and bench/fig_de.py. Each PNG is written to the output
folder and its path printed; docs/figures/figures.json (in the output folder) gets, per figure,
its file name, a one-line caption and the numbers a caption would quote. With ``--only`` the
other entries already in figures.json are kept.

    python bench/figures.py                      # all figures into docs/figures/
    python bench/figures.py --only fig3 fig5     # a subset (names: see --help)
    python bench/figures.py --out /tmp/figs      # another folder
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from invdyn.cycles import KMH, load_cycle
from invdyn.driver import kernel
from invdyn.forward_pid import PIDDriver, simulate_forward_pid
from invdyn.inverse import simulate_inverse
from invdyn.sp import SPParams
from invdyn.tracking import tolerance_band

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
import fig_de
import fig_fp

DEFAULT_OUT = BENCH.parent / "docs" / "figures"
DPI = 120
PAPER_A = 5.0              # the paper's driver constant (Sec. V) [s]
FIG3_A = (1.0, 4.0)        # driver constants of Fig. 3 [s]: both inside the band on NEDC (a = 5 is not)
FIG3_WINDOW = (8.0, 32.0)  # zoom of Fig. 3: the first ECE-15 hill, cycle clock [s]
FIG4_WINDOW = (40.0, 200.0)  # part of NEDC for Fig. 4, cycle clock [s]
FIG5_A = 1.0               # the paper's Fig. 5 uses a = 1 [s]


def cycle_clock(result, cycle) -> np.ndarray:
    """The result's time on the cycle's own clock: idle or lead-in prepended by the simulation
    shifts the run, and both end with the cycle's last sample."""
    return result.t - float(result.t[-1]) + float(cycle.time[-1])


def tracking_summary(result) -> dict:
    report = result.stats["tracking"]
    return {"inside_band": bool(report.inside), "max_excess_kmh": round(report.max_excess / KMH, 3),
            "summary": report.summary()}


def run_numbers(result, P: SPParams) -> dict:
    """What a caption quotes about one run."""
    return {"fuel_l_per_100km": round(result.fuel_l_per_100km(P.fuel_density), 4),
            "fuel_g": round(float(result.fuel_mass[-1]) * 1e3, 2),
            "distance_km": round(float(result.distance[-1]) / 1e3, 4),
            "tracking": tracking_summary(result),
            "wall_time_s": round(float(result.stats["wall_time"]), 2),
            "notes": list(result.notes)}


def pid_gains(driver: PIDDriver) -> dict:
    return {"kp_m2_per_mps": driver.kp, "ki_m2_per_m": driver.ki, "kd_m2_per_mps2": driver.kd,
            "brake_gain_N_per_m2": driver.brake_gain}


def save(fig, out: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(out / name, dpi=DPI)
    plt.close(fig)
    print(out / name)
    return name


def plot_band(ax, cycle, t, label=True):
    lower, upper = tolerance_band(cycle, t)
    ax.fill_between(t, lower / KMH, upper / KMH, color="0.85", lw=0,
                    label=(f"tolerance band (±{cycle.speed_tolerance / KMH:g} km/h, ±{cycle.time_tolerance:g} s)"
                           if label else None))


def fig2(out: Path) -> dict:
    cycle = load_cycle("NEDC")
    t = np.arange(cycle.time[0], cycle.time[-1] + 0.05, 0.1)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    plot_band(ax, cycle, t)
    ax.plot(cycle.time, cycle.speed / KMH, "k-", lw=0.9, label="NEDC")
    ax.set(xlabel="time [s]", ylabel="speed [km/h]", title="NEDC drive cycle with its tolerance band",
           xlim=(cycle.time[0], cycle.time[-1]))
    ax.legend(loc="upper left", fontsize=8)
    return {"file": save(fig, out, "fig2_nedc.png"),
            "caption": "The NEDC drive cycle (four ECE-15 urban segments and the EUDC) with its "
                       "±2 km/h / ±1 s tolerance band.",
            "cycle": cycle.name, "duration_s": cycle.duration, "distance_km": round(cycle.distance / 1e3, 4),
            "max_speed_kmh": round(cycle.max_speed / KMH, 2),
            "speed_tolerance_kmh": round(cycle.speed_tolerance / KMH, 6), "time_tolerance_s": cycle.time_tolerance}


def fig3(out: Path) -> dict:
    cycle, P = load_cycle("NEDC"), SPParams()
    runs = {a: simulate_inverse(cycle, P, a=a) for a in FIG3_A}
    paper = simulate_inverse(cycle, P, a=PAPER_A)
    zoom = np.linspace(*FIG3_WINDOW, 801)
    alert, calm = (np.interp(zoom, cycle_clock(runs[a], cycle), runs[a].v) for a in FIG3_A)
    fig, ax = plt.subplots(figsize=(7, 4))
    plot_band(ax, cycle, zoom)
    ax.plot(cycle.time, cycle.speed / KMH, color="0.4", lw=1, ls="--", label="NEDC")
    for (a, r), style in zip(runs.items(), ("C0-", "C3-")):
        ax.plot(cycle_clock(r, cycle), r.v / KMH, style, lw=1.4,
                label=f"inverse, a = {a:g} s: {r.fuel_l_per_100km(P.fuel_density):.3f} L/100 km")
    top = float(np.max(tolerance_band(cycle, zoom)[1])) / KMH + 3.0
    ax.set(xlabel="time [s]", ylabel="speed [km/h]", xlim=FIG3_WINDOW, ylim=(-1.0, top),
           title="Two NEDC trackings within the limits, different fuel (SP)")
    ax.legend(loc="best", fontsize=8)
    return {"file": save(fig, out, "fig3_two_trackings.png"),
            "caption": "Two inverse simulations of NEDC (SP) with driver constants "
                       f"a = {FIG3_A[0]:g} s and a = {FIG3_A[1]:g} s: both inside the tolerance band, "
                       "different fuel consumption (zoom on the first ECE-15 hill).",
            "cycle": cycle.name, "window_s": list(FIG3_WINDOW),
            "max_speed_gap_in_window_kmh": round(float(np.max(np.abs(alert - calm))) / KMH, 3),
            "runs": [dict(method="inverse", a_s=a, **run_numbers(r, P)) for a, r in runs.items()],
            "paper_a": dict(method="inverse", a_s=PAPER_A, **run_numbers(paper, P)),
            "a_choice": f"two a values that both stay inside the band (the paper's a = {PAPER_A:g} s does not quite "
                        "on NEDC, see paper_a), far enough apart to differ visibly in speed and fuel"}


def fig4(out: Path) -> dict:
    cycle, P, driver = load_cycle("NEDC"), SPParams(), PIDDriver()
    forward = simulate_forward_pid(cycle, P, driver)
    inverse = simulate_inverse(cycle, P, a=PAPER_A)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    band_t = np.linspace(*FIG4_WINDOW, 1601)
    for ax, r, title in ((axes[0], forward, "forward dynamic, PID driver"),
                         (axes[1], inverse, f"inverse dynamic, implicit driver (a = {PAPER_A:g} s)")):
        t = cycle_clock(r, cycle)
        win = (t >= FIG4_WINDOW[0]) & (t <= FIG4_WINDOW[1])
        plot_band(ax, cycle, band_t, label=ax is axes[0])
        ax.plot(cycle.time, cycle.speed / KMH, color="0.3", lw=0.9, ls="--", label="NEDC")
        ax.plot(t[win], r.v[win] / KMH, "C0-" if r is forward else "C3-", lw=1.2, label="vehicle speed")
        ax.set(xlabel="time on the cycle clock [s]", title=title, xlim=FIG4_WINDOW)
        ax.legend(loc="upper left", fontsize=7)
    axes[0].set_ylabel("speed [km/h]")
    fig.suptitle("Driver behaviour on part of NEDC (SP)", fontsize=11)
    return {"file": save(fig, out, "fig4_driver_behaviour.png"),
            "caption": f"Driver behaviour on NEDC {FIG4_WINDOW[0]:g}-{FIG4_WINDOW[1]:g} s (SP): forward "
                       "simulation with the PID driver (left) against inverse simulation with the "
                       f"implicit driver, a = {PAPER_A:g} s (right).",
            "cycle": cycle.name, "window_s": list(FIG4_WINDOW), "pid_gains": pid_gains(driver),
            "forward": dict(method="forward PID", **run_numbers(forward, P)),
            "inverse": dict(method="inverse", a_s=PAPER_A, **run_numbers(inverse, P))}


def fig5(out: Path) -> dict:
    s = np.linspace(-1.25 * FIG5_A, 1.25 * FIG5_A, 1001)
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for order, label in enumerate(("g", "g'", "g''", "g'''")):
        k = kernel(s, FIG5_A, order)
        ax.plot(s, k / np.max(np.abs(k)), lw=1.3, label=f"${label}$ / max|${label}$|")
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set(xlabel="time s [s]", ylabel="normalised value [-]",
           title=f"Bump kernel g(s) = exp(-a²/(a²-s²)) and derivatives, a = {FIG5_A:g} s")
    ax.legend(loc="lower left", fontsize=8)
    return {"file": save(fig, out, "fig5_kernel.png"),
            "caption": f"The implicit driver's convolution kernel g and its first three derivatives, "
                       f"each divided by its largest absolute value (a = {FIG5_A:g} s, compact support |s| < a).",
            "a_s": FIG5_A, "orders": [0, 1, 2, 3]}


def cycle_overview(out: Path, cycle_name: str, file_name: str) -> dict:
    """Speed, throttle, brake and cumulative fuel over a whole cycle: inverse and forward PID (SP)."""
    cycle, P, driver = load_cycle(cycle_name), SPParams(), PIDDriver()
    inverse = simulate_inverse(cycle, P, a=PAPER_A)
    forward = simulate_forward_pid(cycle, P, driver)
    fig, axes = plt.subplots(4, 1, figsize=(9, 8.5), sharex=True)
    axes[0].plot(cycle.time, cycle.speed / KMH, color="0.3", lw=1.6, label=cycle.name)
    runs = ((forward, "forward, PID driver", "C0", 0.6), (inverse, f"inverse, a = {PAPER_A:g} s", "C3", 0.9))
    for r, label, colour, lw in runs:
        t = cycle_clock(r, cycle)
        axes[0].plot(t, r.v / KMH, color=colour, lw=lw, label=label)
        axes[1].plot(t, r.A_eff * 1e6, color=colour, lw=lw, label=label)
        axes[2].plot(t, r.brake_force / 1e3, color=colour, lw=lw, label=label)
        axes[3].plot(t, r.fuel_mass * 1e3, color=colour, lw=lw + 0.4,
                     label=f"{label}: {r.fuel_l_per_100km(P.fuel_density):.3f} L/100 km")
    for ax, ylabel in zip(axes, ("speed [km/h]", "$A_{eff}$ [mm$^2$]", "brake force [kN]", "cumulative fuel [g]")):
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=3 if ax is axes[0] else 1)
    axes[-1].set(xlabel="time on the cycle clock [s]", xlim=(cycle.time[0], cycle.time[-1]))
    fig.suptitle(f"{cycle.name}: speed, throttle, brake and fuel, SP, inverse vs forward", fontsize=11)
    return {"file": save(fig, out, file_name),
            "caption": f"{cycle.name} with SP: speed, effective throttle area, brake force (the flat "
                       f"{P.brake_hold_force / 1e3:g} kN stretches are the standstill hold) and cumulative fuel of "
                       f"the inverse simulation (a = {PAPER_A:g} s) and the forward simulation with the PID driver.",
            "cycle": cycle.name, "duration_s": cycle.duration, "cycle_distance_km": round(cycle.distance / 1e3, 4),
            "pid_gains": pid_gains(driver),
            "saturations_inverse": len(inverse.saturations),
            "inverse": dict(method="inverse", a_s=PAPER_A, **run_numbers(inverse, P)),
            "forward": dict(method="forward PID", **run_numbers(forward, P))}


def from_script(module, out: Path, files: list[str], caption: str) -> dict:
    """Run one of the other figure scripts into ``out``; keep what it prints as the numbers."""
    module.OUT = out                     # the scripts write to their module-level OUT
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        module.main([])
    lines = [line for line in printed.getvalue().splitlines() if line.strip()]
    for line in lines:
        print(line)
    return {"files": files, "caption": caption, "script": f"bench/{module.__name__}.py", "printed": lines}


FIGURES = {
    "fig2": fig2,
    "fig3": fig3,
    "fig4": fig4,
    "fig5": fig5,
    "fig7_8_fp": lambda out: from_script(
        fig_fp, out, ["fig7_fp_speed.png", "fig8_fp_throttle.png"],
        "Flexible power train (FP) on NEDC 40-200 s: vehicle speed (Fig. 7) and effective throttle area "
        "(Fig. 8), forward simulation with the PID driver against inverse simulation."),
    "fig10_11_de": lambda out: from_script(
        fig_de, out, ["fig10_de.png", "fig11_de.png"],
        "Diesel gas flow (DE) on the DE_DEMO set-points: desired and forward-simulated lambda and x_egr "
        "(Fig. 10) and the required inputs u_egr and A_vgt from the stable inversion (Fig. 11)."),
    "ftp75": lambda out: cycle_overview(out, "FTP75", "fig_ftp75_sp.png"),
    "wltc": lambda out: cycle_overview(out, "WLTC3b", "fig_wltc_sp.png"),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default docs/figures)")
    parser.add_argument("--only", nargs="+", choices=list(FIGURES), metavar="NAME",
                        help=f"make only these: {', '.join(FIGURES)}")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    index = args.out / "figures.json"
    entries = json.loads(index.read_text())["figures"] if index.exists() and args.only else {}
    for name in args.only or FIGURES:
        print(f"[{name}]", flush=True)
        started = time.perf_counter()
        entries[name] = FIGURES[name](args.out)
        print(f"  {time.perf_counter() - started:.1f} s", flush=True)
    ordered = {name: entries[name] for name in FIGURES if name in entries}
    index.write_text(json.dumps({"generated_by": "bench/figures.py", "figures": ordered}, indent=2) + "\n")
    print(index)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
