"""Consistency for parameter exploration, inverse vs forward (Froberg & Nielsen 2008, Sec. V-C).

Two experiments of the paper, rerun with this package's models on NEDC:

1. **Table I analogue** (stiff power train SP): fuel [L/100 km] for two driver tunings per
   method at wheel radius 0.3 m and 0.45 m; is the ranking of the tunings by fuel the same at
   both radii? Besides the 2 x 2 x 2 core table, a scan of forward PID gains and inverse
   tracking constants ``a``, every pair of tunings checked for a flip, and each fuel gap
   compared with the numerical noise of the method (one case rerun with a tighter tolerance or sub-step).
2. **Parameter change with the driver kept** (SP and the flexible power train FP): heavy
   (2.3 L engine, 1700 kg) vs light (1.6 L, 1100 kg). The inverse speed is the smoothed cycle
   in both cases wherever the throttle is not saturated; the forward speed depends on the
   vehicle. Reported: heavy-light speed differences, tracking errors against the cycle, an
   oscillation measure of each run, fuel, saturated time.

Every run's tracking is reported (tolerance band of the cycle, RMS and max speed error on the
cycle's own clock): a ranking only means something for runs that track within the band.

Usage (from the project root)::

    .venv/bin/python bench/consistency.py [--quick] [--json PATH] [--md PATH] [--plot PATH | --no-plot]

``--quick``: only the 2 x 2 x 2 core table (no scan, no noise runs, no mass/engine part).
Writes ``bench/results/consistency.json`` (every number, the machine, each run's wall time)
and ``bench/results/consistency.md`` (tables and findings for docs/results.md), and the plot
``docs/figures/consistency_mass_engine.png`` (full run only). Wall times are of one shared,
noisy machine: compare them within one run only.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))


from _bench_common import machine  # noqa: E402
from invdyn.cycles import KMH, load_cycle  # noqa: E402
from invdyn.forward_pid import PIDDriver, simulate_forward_pid  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.inverse import simulate_inverse  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402

CYCLE = "NEDC"
RADII = (0.30, 0.45)

#: Core table tunings (Table I analogue): (label, settings). Forward: the paper's gains and the
#: same PID twice as fast (integral time kp/ki = 80 s kept); inverse: the paper's a = 5 s and a
#: tighter a = 3 s. Faster PID <-> smaller a: each method's second tuning tracks more tightly.
CORE_FORWARD = (("kp8e-5", dict(kp=8e-5, ki=1e-6, kd=0.0)), ("kp1.6e-4", dict(kp=1.6e-4, ki=2e-6, kd=0.0)))
CORE_INVERSE = (("a5", dict(a=5.0)), ("a3", dict(a=3.0)))

#: Scan: kp doubled step by step with ki = kp/80 s (the paper's integral time), plus the paper's
#: kp with a faster and a slower integral and with a derivative term.
SCAN_FORWARD = (
    ("kp2e-5", dict(kp=2e-5, ki=2.5e-7, kd=0.0)),
    ("kp4e-5", dict(kp=4e-5, ki=5e-7, kd=0.0)),
    ("kp8e-5", dict(kp=8e-5, ki=1e-6, kd=0.0)),
    ("kp1.6e-4", dict(kp=1.6e-4, ki=2e-6, kd=0.0)),
    ("kp3.2e-4", dict(kp=3.2e-4, ki=4e-6, kd=0.0)),
    ("kp8e-5,ki4e-6", dict(kp=8e-5, ki=4e-6, kd=0.0)),
    ("kp8e-5,ki2.5e-7", dict(kp=8e-5, ki=2.5e-7, kd=0.0)),
    ("kp8e-5,kd4e-5", dict(kp=8e-5, ki=1e-6, kd=4e-5)),
)
SCAN_INVERSE = tuple((f"a{a:g}", dict(a=float(a))) for a in (2, 3, 4, 5))

#: Noise runs: (method, tuning label, radius, solver settings of the reference runs, tighter ones).
NOISE_CASES = (
    ("forward", "kp8e-5", 0.30, dict(), dict(control_period=0.005, max_substep=0.0025)),
    ("forward", "kp8e-5", 0.45, dict(), dict(control_period=0.005, max_substep=0.0025)),
    ("inverse", "a5", 0.30, dict(substeps=2), dict(substeps=4)),
    ("inverse", "a5", 0.30, dict(dt=0.1), dict(dt=0.05)),
)

#: Part 2 cases. The closed-throttle area is lowered from the default 6e-6 m2 to 5e-6 m2 in
#: both cases: with 6e-6 m2 the 1.6 L FP engine cannot hold idle (idle needs 5.99e-6 m2), and
#: FPParams/idle_state reject it. Only mass and displacement differ between the cases.
MASS_ENGINE = {"heavy": dict(engine_displacement=2.3e-3, vehicle_mass=1700.0),
               "light": dict(engine_displacement=1.6e-3, vehicle_mass=1100.0)}
MASS_ENGINE_COMMON = dict(throttle_area_min=5e-6)
MASS_ENGINE_FORWARD = ("kp8e-5", dict(kp=8e-5, ki=1e-6, kd=0.0))
MASS_ENGINE_INVERSE = ("a5", dict(a=5.0))
SATURATION_MARGIN = 2.0
"""Time after a saturated interval excluded from the inverse heavy-light comparison: the
blend back onto the smoothed cycle (SP 2 s, FP 0.5 s). [s]"""
ON_REFERENCE = 1e-9
"""|v - v_ref| below which an inverse run is on its smoothed cycle (round-off only). [m/s]"""
ACCEL_DEADBAND = 0.02
"""Accelerations smaller than this do not count for the sign-change measure. [m/s2]"""


# ----------------------------------------------------------------------------- runs
def simulate(method: str, model: str, cycle, params, tuning: dict, solver: dict):
    """One simulation; returns (result, wall time [s])."""
    started = time.perf_counter()
    if method == "inverse":
        result = simulate_inverse(cycle, params, a=tuning["a"], **solver)
    else:
        result = simulate_forward_pid(cycle, params, driver=PIDDriver(**tuning), **solver)
    return result, time.perf_counter() - started


def on_cycle_clock(result, cycle, dt: float = 0.1):
    """(t_c, v) of a result resampled on the cycle's own clock 0..duration every dt.

    The inverse result has idle prepended when the cycle rests for less than a at its start,
    the forward one a lead-in; both end at the cycle's end, so t_c = t - (t[-1] - duration).
    """
    offset = result.t[-1] - cycle.duration
    tc = np.arange(int(round(cycle.duration / dt)) + 1) * dt
    return tc, np.interp(tc, result.t - offset, result.v), offset


def tracking_figures(result, cycle, method: str) -> dict:
    """Band check (as the simulation reported it) and speed error against the raw cycle; for
    the inverse also the time off its smoothed cycle (the blend back onto v_ref after a gear
    change or a switch from braking to traction, and saturations)."""
    report = result.stats["tracking"]
    tc, v, offset = on_cycle_clock(result, cycle)
    err = v - cycle.speed_at(tc + cycle.time[0])
    dt = float(result.t[1] - result.t[0])
    off = np.abs(result.v - result.v_ref) if method == "inverse" else None
    return {"off_smoothed_cycle_s": None if off is None else float(np.count_nonzero(off > ON_REFERENCE) * dt),
            "max_off_smoothed_cycle_kmh": None if off is None else float(off.max()) / KMH,
            "inside_band": bool(report.inside), "max_excess_kmh": report.max_excess / KMH,
            "violations": len(report.violations),
            "time_outside_s": float(sum(w.end - w.start for w in report.violations)),
            "rms_error_kmh": float(np.sqrt(np.mean(err**2))) / KMH, "max_abs_error_kmh": float(np.max(np.abs(err))) / KMH,
            "clock_offset_s": float(offset), "summary": report.summary()}


def oscillation_figures(result, cycle, params) -> dict:
    """How busy a run is: sign changes of the acceleration per km (|dv/dt| below ACCEL_DEADBAND
    ignored), throttle travel per km in full strokes, and the mean |second difference| of
    A_eff on the 0.1 s grid."""
    dt = float(result.t[1] - result.t[0])
    km = result.distance[-1] / 1e3
    acc = np.diff(result.v) / dt
    signs = np.sign(acc[np.abs(acc) > ACCEL_DEADBAND])
    changes = int(np.count_nonzero(np.diff(signs) != 0))
    stroke = params.throttle_area_max - params.throttle_area_min
    return {"accel_sign_changes_per_km": changes / km,
            "throttle_strokes_per_km": float(np.sum(np.abs(np.diff(result.A_eff)))) / stroke / km,
            "mean_abs_d2_A_eff_m2": float(np.mean(np.abs(np.diff(result.A_eff, 2))))}


def run_record(runs: list, method, model, cycle, params, label, tuning, solver=None, part="", case="") -> tuple:
    """Simulate, print one progress line, append the record to ``runs``; returns (record, result)."""
    solver = dict(solver or {})
    result, wall = simulate(method, model, cycle, params, tuning, solver)
    saturated = float(sum(s.end - s.start + (result.t[1] - result.t[0]) for s in result.saturations))
    rec = {"id": f"{part}:{model}:{method}:{label}:{case}:" + ",".join(f"{k}={v:g}" for k, v in solver.items()),
           "part": part, "model": model, "method": method, "tuning": label, "tuning_values": dict(tuning),
           "case": case, "solver": solver, "wheel_radius_m": params.wheel_radius,
           "vehicle_mass_kg": params.vehicle_mass, "engine_displacement_m3": params.engine_displacement,
           "throttle_area_min_m2": params.throttle_area_min,
           "fuel_l_per_100km": float(result.fuel_l_per_100km(params.fuel_density)),
           "distance_km": float(result.distance[-1] / 1e3), "wall_s": wall,
           "saturated_s": saturated, "saturations": len(result.saturations),
           "tracking": tracking_figures(result, cycle, method), "oscillation": oscillation_figures(result, cycle, params),
           "notes": list(result.notes)}
    runs.append(rec)
    print(f"  {model} {method:7s} {label:16s} {case:10s} {rec['fuel_l_per_100km']:.4f} L/100km  "
          f"rms {rec['tracking']['rms_error_kmh']:.3f} km/h, band excess {rec['tracking']['max_excess_kmh']:.2f} km/h"
          f"  ({wall:.1f} s)", flush=True)
    return rec, result


# ----------------------------------------------------------------------------- part 1
def radius_runs(runs, cycle, method, tunings, part) -> dict:
    """Fuel of each tuning at each radius: {label: {radius: record}}."""
    base = SPParams()
    table = {}
    for label, tuning in tunings:
        for r in RADII:
            rec, _ = run_record(runs, method, "SP", cycle, dataclasses.replace(base, wheel_radius=r), label, tuning,
                                part=part, case=f"r={r:g}")
            table.setdefault(label, {})[r] = rec
    return table


def order_at(table: dict, r: float) -> list:
    """Tunings best (least fuel) first at radius r."""
    return sorted(table, key=lambda label: table[label][r]["fuel_l_per_100km"])


def pair_analysis(table: dict, noise: float | None) -> list[dict]:
    """For every pair of tunings: fuel gaps at both radii, flip or not, gaps in noise units."""
    out = []
    for i, j in itertools.combinations(table, 2):
        gaps = {r: table[i][r]["fuel_l_per_100km"] - table[j][r]["fuel_l_per_100km"] for r in RADII}
        inside = all(table[x][r]["tracking"]["inside_band"] for x in (i, j) for r in RADII)
        flip = bool(np.sign(gaps[RADII[0]]) != np.sign(gaps[RADII[1]]))
        smallest = min(abs(g) for g in gaps.values())
        out.append({"first": i, "second": j, "gap_l_per_100km": {f"{r:g}": g for r, g in gaps.items()},
                    "ranking_flips": flip, "all_four_runs_inside_band": inside,
                    "smallest_gap_over_noise": None if not noise else smallest / noise})
    return out


def noise_runs(runs, cycle, tables) -> list[dict]:
    """Fuel change when the solver is tightened (or the grid refined) on one case each."""
    base = SPParams()
    out = []
    for method, label, r, ref_solver, tight in NOISE_CASES:
        tuning = dict((SCAN_FORWARD if method == "forward" else SCAN_INVERSE))[label]
        P = dataclasses.replace(base, wheel_radius=r)
        ref = tables[method][label][r]
        rec, _ = run_record(runs, method, "SP", cycle, P, label, tuning, solver=tight, part="noise", case=f"r={r:g}")
        out.append({"method": method, "tuning": label, "wheel_radius_m": r, "reference_solver": ref_solver,
                    "tight_solver": tight, "fuel_reference": ref["fuel_l_per_100km"],
                    "fuel_tight": rec["fuel_l_per_100km"],
                    "abs_change_l_per_100km": abs(rec["fuel_l_per_100km"] - ref["fuel_l_per_100km"])})
    return out


def noise_level(noise: list, method: str) -> float | None:
    """Largest fuel change of a method's noise runs (its run-to-run numerical noise). [L/100 km]"""
    values = [n["abs_change_l_per_100km"] for n in noise if n["method"] == method]
    return max(values) if values else None


def part1(cycle, quick: bool, runs: list) -> dict:
    print("Part 1: wheel radius 0.3 vs 0.45 m, SP, NEDC", flush=True)
    fwd_tunings = CORE_FORWARD if quick else SCAN_FORWARD
    inv_tunings = CORE_INVERSE if quick else SCAN_INVERSE
    tables = {"forward": radius_runs(runs, cycle, "forward", fwd_tunings, "table1"),
              "inverse": radius_runs(runs, cycle, "inverse", inv_tunings, "table1")}
    noise = [] if quick else noise_runs(runs, cycle, tables)
    out = {"tables": {m: {label: {f"{r:g}": rec["id"] for r, rec in row.items()} for label, row in t.items()}
                      for m, t in tables.items()},
           "noise": noise, "core": {}, "pairs": {}, "orders": {}}
    for method, core in (("forward", CORE_FORWARD), ("inverse", CORE_INVERSE)):
        sub = {label: tables[method][label] for label, _ in core}
        out["core"][method] = {"tunings": [label for label, _ in core],
                               "orders": {f"{r:g}": order_at(sub, r) for r in RADII},
                               "ranking_preserved": order_at(sub, RADII[0]) == order_at(sub, RADII[1])}
        out["pairs"][method] = pair_analysis(tables[method], noise_level(noise, method))
        out["orders"][method] = {f"{r:g}": order_at(tables[method], r) for r in RADII}
        out["noise_level_l_per_100km"] = {m: noise_level(noise, m) for m in ("forward", "inverse")}
    return out, tables


# ----------------------------------------------------------------------------- part 2
def mass_engine_params(model: str, case: str):
    """Validated parameter set of one case (construction validates; idle must be holdable)."""
    cls = SPParams if model == "SP" else FPParams
    return cls(**MASS_ENGINE_COMMON, **MASS_ENGINE[case])


def saturated_mask(tc, results_offsets) -> np.ndarray:
    """True on the cycle clock where any of the runs is saturated or rejoining after it."""
    mask = np.zeros(tc.shape, dtype=bool)
    for result, offset in results_offsets:
        for s in result.saturations:
            mask |= (tc >= s.start - offset - 1e-9) & (tc <= s.end - offset + SATURATION_MARGIN)
    return mask


def heavy_light_difference(res: dict, cycle, method: str) -> dict:
    """Speed difference heavy - light on the cycle clock, over the whole cycle and (inverse)
    outside saturated intervals."""
    (tc, vh, oh), (_, vl, ol) = (on_cycle_clock(res[c], cycle) for c in ("heavy", "light"))
    d = np.abs(vh - vl)
    sat = saturated_mask(tc, [(res["heavy"], oh), (res["light"], ol)])
    both_on = None
    if method == "inverse":                    # there v_ref is the smoothed cycle, the same in both cases
        on = [np.interp(tc, r.t - o, (np.abs(r.v - r.v_ref) <= ON_REFERENCE).astype(float)) == 1.0
              for r, o in ((res["heavy"], oh), (res["light"], ol))]
        both = on[0] & on[1]
        both_on = {"max_abs_dv_both_on_smoothed_cycle_mps": float(d[both].max()) if np.any(both) else None,
                   "time_either_off_smoothed_cycle_s": float(np.count_nonzero(~both) * (tc[1] - tc[0]))}
    return {"inverse_on_smoothed_cycle": both_on,
            "max_abs_dv_kmh": float(d.max()) / KMH, "rms_dv_kmh": float(np.sqrt(np.mean(d**2))) / KMH,
            "max_abs_dv_outside_saturation_kmh": float(d[~sat].max()) / KMH if np.any(~sat) else None,
            "max_abs_dv_outside_saturation_mps": float(d[~sat].max()) if np.any(~sat) else None,
            "excluded_s": float(np.count_nonzero(sat) * (tc[1] - tc[0]))}


def part2(cycle, runs: list) -> tuple[dict, dict]:
    print("Part 2: heavy (2.3 L, 1700 kg) vs light (1.6 L, 1100 kg), driver kept", flush=True)
    out, results = {}, {}
    for model in ("FP", "SP"):
        for method, (label, tuning) in (("forward", MASS_ENGINE_FORWARD), ("inverse", MASS_ENGINE_INVERSE)):
            res = {}
            for case in MASS_ENGINE:
                P = mass_engine_params(model, case)
                rec, res[case] = run_record(runs, method, model, cycle, P, label, tuning, part="mass_engine", case=case)
            results[(model, method)] = res
            out[f"{model}:{method}"] = {"tuning": label, "runs": {c: f"mass_engine:{model}:{method}:{label}:{c}:"
                                                                   for c in MASS_ENGINE},
                                        "heavy_minus_light": heavy_light_difference(res, cycle, method)}
    return out, results


def busiest_window(result, cycle, width: float) -> float:
    """Start [s, cycle clock] of the window of ``width`` with the most acceleration sign changes."""
    offset = result.t[-1] - cycle.duration
    acc = np.diff(result.v) / np.diff(result.t)
    idx = np.flatnonzero(np.abs(acc) > ACCEL_DEADBAND)
    changes = result.t[idx[1:][np.diff(np.sign(acc[idx])) != 0]] - offset
    starts = np.arange(0.0, cycle.duration - width + 1e-9, 5.0)
    counts = [np.count_nonzero((changes >= s0) & (changes < s0 + width)) for s0 in starts]
    return float(starts[int(np.argmax(counts))])


def plot_mass_engine(results: dict, cycle, path: Path) -> str | None:
    """Speed error against the cycle, acceleration and throttle, forward and inverse FP, both
    cases, over the 120 s window where the forward light run's acceleration changes sign most."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    lo = busiest_window(results[("FP", "forward")]["light"], cycle, 120.0)
    fig, (ax1, ax3, ax2) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for method, style in (("forward", "-"), ("inverse", "--")):
        for case, colour in (("heavy", "C0"), ("light", "C3")):
            r = results[("FP", method)][case]
            t, v, offset = on_cycle_clock(r, cycle)
            w = (t >= lo) & (t <= lo + 120.0)
            ax1.plot(t[w], (v[w] - cycle.speed_at(t[w] + cycle.time[0])) / KMH, style, color=colour, lw=1,
                     label=f"{method} {case}")
            tt = r.t - offset
            w2 = (tt >= lo) & (tt <= lo + 120.0)
            ax2.plot(tt[w2], r.A_eff[w2] * 1e6, style, color=colour, lw=1, label=f"{method} {case}")
            ax3.plot(tt[w2][:-1], np.diff(r.v[w2]) / np.diff(r.t[w2]), style, color=colour, lw=1)
    ax1.axhline(2.0, color="0.6", lw=0.6)
    ax1.axhline(-2.0, color="0.6", lw=0.6)
    ax1.set_ylabel("v - v_cycle [km/h]")
    ax1.legend(ncol=2, fontsize=8)
    ax1.set_title("FP on NEDC, driver kept: heavy (2.3 L, 1700 kg) vs light (1.6 L, 1100 kg)")
    ax3.set_ylabel("dv/dt [m/s2]")
    ax2.set_ylabel("A_eff [mm2]")
    ax2.set_xlabel("cycle time [s]")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


# ----------------------------------------------------------------------------- report
def find(runs, **keys):
    for r in runs:
        if all(r.get(k) == v for k, v in keys.items()):
            return r
    raise KeyError(keys)


def fmt_tuning(label, values) -> str:
    if "a" in values:
        return f"a = {values['a']:g} s"
    return f"Kp {values['kp']:.2g}, Ki {values['ki']:.2g}, Kd {values['kd']:.2g}"


def md_core(runs, p1) -> list[str]:
    lines = ["| method | driver tuning | r = 0.3 m | r = 0.45 m | ranking kept? |", "|---|---|---|---|---|"]
    for method, core in (("forward", CORE_FORWARD), ("inverse", CORE_INVERSE)):
        kept = "yes" if p1["core"][method]["ranking_preserved"] else "**no**"
        for label, tuning in core:
            cells = []
            for r in RADII:
                rec = find(runs, part="table1", method=method, tuning=label, case=f"r={r:g}")
                cells.append(f"{rec['fuel_l_per_100km']:.3f}" + ("" if rec["tracking"]["inside_band"] else "*"))
            lines.append(f"| {method} | {fmt_tuning(label, tuning)} | {cells[0]} | {cells[1]} | {kept} |")
    lines.append("")
    lines.append("Fuel in L/100 km, SP on NEDC. * = the run leaves the cycle's tolerance band (±2 km/h, ±1 s) "
                 "somewhere (see the scan table). Paper, Table I: forward 8.619 / 8.634 at 0.3 m and "
                 "7.315 / 7.293 at 0.45 m (ranking reversed), inverse 8.595 / 8.627 and 7.265 / 7.271 (kept).")
    return lines


def md_scan(runs, p1) -> list[str]:
    lines = ["| method | tuning | fuel 0.3 m | fuel 0.45 m | RMS err 0.3 / 0.45 [km/h] | band excess 0.3 / 0.45 [km/h] | wall [s] |",
             "|---|---|---|---|---|---|---|"]
    for method in ("forward", "inverse"):
        for label in p1["tables"][method]:
            recs = [find(runs, part="table1", method=method, tuning=label, case=f"r={r:g}") for r in RADII]
            lines.append(f"| {method} | {fmt_tuning(label, recs[0]['tuning_values'])} | "
                         f"{recs[0]['fuel_l_per_100km']:.3f} | {recs[1]['fuel_l_per_100km']:.3f} | "
                         f"{recs[0]['tracking']['rms_error_kmh']:.2f} / {recs[1]['tracking']['rms_error_kmh']:.2f} | "
                         f"{recs[0]['tracking']['max_excess_kmh']:.2f} / {recs[1]['tracking']['max_excess_kmh']:.2f} | "
                         f"{recs[0]['wall_s']:.1f} / {recs[1]['wall_s']:.1f} |")
    return lines


def md_pairs(p1) -> list[str]:
    lines = ["| method | pairs | ranking flips (gap first − second at 0.3 / 0.45 m) | flips with all 4 runs inside the band | "
             "numerical noise [L/100 km] | smallest gap / noise |", "|---|---|---|---|---|---|"]
    for method in ("forward", "inverse"):
        pairs = p1["pairs"][method]
        flips = [p for p in pairs if p["ranking_flips"]]
        noise = p1["noise_level_l_per_100km"][method]
        ratios = [p["smallest_gap_over_noise"] for p in pairs if p["smallest_gap_over_noise"] is not None]
        names = "; ".join(f"{p['first']} vs {p['second']} ({p['gap_l_per_100km']['0.3']:+.3f} / "
                          f"{p['gap_l_per_100km']['0.45']:+.3f})" for p in flips) or "none"
        lines.append(f"| {method} | {len(pairs)} | {len(flips)}: {names} | "
                     f"{sum(p['all_four_runs_inside_band'] for p in flips)} | "
                     f"{'-' if noise is None else f'{noise:.1e}'} | {'-' if not ratios else f'{min(ratios):.0f}'} |")
    lines += ["", "<details><summary>All pairs</summary>", "",
              "| method | first | second | gap 0.3 m | gap 0.45 m | flips | all 4 inside band | smallest gap / noise |",
              "|---|---|---|---|---|---|---|---|"]
    for method in ("forward", "inverse"):
        for p in p1["pairs"][method]:
            ratio = p["smallest_gap_over_noise"]
            lines.append(f"| {method} | {p['first']} | {p['second']} | {p['gap_l_per_100km']['0.3']:+.4f} | "
                         f"{p['gap_l_per_100km']['0.45']:+.4f} | {'**yes**' if p['ranking_flips'] else 'no'} | "
                         f"{'yes' if p['all_four_runs_inside_band'] else 'no'} | {'-' if ratio is None else f'{ratio:.0f}'} |")
    lines += ["", "</details>"]
    return lines


def md_noise(p1) -> list[str]:
    lines = ["| method | tuning | radius | reference → tight | fuel ref | fuel tight | change |", "|---|---|---|---|---|---|---|"]
    for n in p1["noise"]:
        change = " → ".join(", ".join(f"{k}={v:g}" for k, v in s.items()) for s in (n["reference_solver"], n["tight_solver"]))
        lines.append(f"| {n['method']} | {n['tuning']} | {n['wheel_radius_m']:g} m | {change} | {n['fuel_reference']:.5f} | "
                     f"{n['fuel_tight']:.5f} | {n['abs_change_l_per_100km']:.1e} |")
    return lines


def md_mass_engine(runs, p2) -> list[str]:
    lines = ["| model | method | case | fuel [L/100 km] | RMS / max err [km/h] | band | off v_ref [s] (max km/h) | "
             "saturated [s] | accel sign changes /km | throttle strokes /km |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key in p2:
        model, method = key.split(":")
        for case in MASS_ENGINE:
            r = find(runs, part="mass_engine", model=model, method=method, case=case)
            tr, osc = r["tracking"], r["oscillation"]
            band = "inside" if tr["inside_band"] else f"out {tr['time_outside_s']:.1f} s, {tr['max_excess_kmh']:.2f} km/h"
            off = "-" if tr["off_smoothed_cycle_s"] is None else \
                f"{tr['off_smoothed_cycle_s']:.1f} ({tr['max_off_smoothed_cycle_kmh']:.2f})"
            lines.append(f"| {model} | {method} | {case} | {r['fuel_l_per_100km']:.3f} | {tr['rms_error_kmh']:.3f} / "
                         f"{tr['max_abs_error_kmh']:.2f} | {band} | {off} | {r['saturated_s']:.1f} | "
                         f"{osc['accel_sign_changes_per_km']:.1f} | {osc['throttle_strokes_per_km']:.2f} |")
    lines += ["", "| model | method | max \\|v_heavy − v_light\\| [km/h] | RMS [km/h] | max outside saturation [m/s] | "
              "max where both on v_ref [m/s] | time either off v_ref [s] |", "|---|---|---|---|---|---|---|"]
    for key, d in p2.items():
        model, method = key.split(":")
        h = d["heavy_minus_light"]
        outside, on = h["max_abs_dv_outside_saturation_mps"], h["inverse_on_smoothed_cycle"]
        on_cells = "- | -" if on is None else (f"{on['max_abs_dv_both_on_smoothed_cycle_mps']:.1e} | "
                                               f"{on['time_either_off_smoothed_cycle_s']:.1f}")
        lines.append(f"| {model} | {method} | {h['max_abs_dv_kmh']:.3g} | {h['rms_dv_kmh']:.3g} | "
                     f"{'-' if outside is None else f'{outside:.1e}'} | {on_cells} |")
    lines += ["", "Off v_ref: time the inverse speed is not on the smoothed cycle (the inverse's blend back onto it after a "
              "gear change, a clutch lock-up or a switch from braking to traction; blend time SP 2 s, FP 0.5 s). "
              f"Accel sign changes: of dv/dt on the 0.1 s grid, |dv/dt| < {ACCEL_DEADBAND} m/s2 ignored. "
              "Throttle strokes: total travel of A_eff over the full throttle range."]
    return lines


def closest_forward(runs, labels, target_rms: float) -> str:
    """Forward tuning whose mean RMS speed error (both radii) is closest to ``target_rms``."""
    def rms(label):
        return np.mean([find(runs, part="table1", method="forward", tuning=label, case=f"r={r:g}")["tracking"]["rms_error_kmh"]
                        for r in RADII])
    return min(labels, key=lambda label: abs(rms(label) - target_rms))


def findings(runs, p1, p2) -> list[str]:
    """Data-driven sentences (facts the numbers above show; the paper comparison is stated as such)."""
    def rec(method, label, r):
        return find(runs, part="table1", method=method, tuning=label, case=f"r={r:g}")

    def fuel(method, label, r):
        return rec(method, label, r)["fuel_l_per_100km"]

    core = p1["core"]
    (f1, _), (f2, _) = CORE_FORWARD
    (i1, _), (i2, _) = CORE_INVERSE
    matched = dict(SCAN_FORWARD + CORE_FORWARD)[closest_forward(runs, list(p1["tables"]["forward"]),
                                                                 rec("inverse", i1, 0.3)["tracking"]["rms_error_kmh"])]
    s = [f"Driver tunings: forward PID with the paper's gains (Kp 8e-5, Ki 1e-6, Kd 0) and twice those gains (integral "
         f"time Kp/Ki = 80 s kept), inverse a = 5 s (the paper's) and a = 3 s, so that each method's second tuning "
         f"tracks more tightly than its first; in our model the paper's gains track with an RMS speed error of "
         f"{rec('forward', f1, 0.3)['tracking']['rms_error_kmh']:.2f} km/h against "
         f"{rec('inverse', i1, 0.3)['tracking']['rms_error_kmh']:.2f} km/h for a = 5 s, so the response-matched pair is "
         f"a = 5 s with Kp {matched['kp']:.2g}, Ki {matched['ki']:.2g}."]
    gaps = {m: [fuel(m, b, r) - fuel(m, a, r) for r in RADII] for m, a, b in (("forward", f1, f2), ("inverse", i1, i2))}
    s.append("Both methods keep the ranking of their two core tunings between r = 0.3 m and 0.45 m "
             if core["forward"]["ranking_preserved"] and core["inverse"]["ranking_preserved"] else
             f"Core table: the forward method {'keeps' if core['forward']['ranking_preserved'] else 'reverses'} the "
             f"ranking and the inverse method {'keeps' if core['inverse']['ranking_preserved'] else 'reverses'} it ")
    s[-1] += (f"(tighter tracking costs fuel: forward +{gaps['forward'][0]:.3f} / +{gaps['forward'][1]:.3f}, inverse "
              f"+{gaps['inverse'][0]:.3f} / +{gaps['inverse'][1]:.3f} L/100 km), so, unlike the paper's Table I, our "
              f"forward method does not reverse the paper-gain comparison.") if gaps["forward"][0] > 0 and gaps["forward"][1] > 0 \
        else "."
    if p1["noise"]:
        fp_, ip_ = p1["pairs"]["forward"], p1["pairs"]["inverse"]
        flips = [p for p in fp_ if p["ranking_flips"]]
        noise = p1["noise_level_l_per_100km"]
        flip_ratio = min((p["smallest_gap_over_noise"] for p in flips), default=None)
        s.append(f"In the scan, {len(flips)} of {len(fp_)} forward pairs flip between the radii"
                 + (f" ({'; '.join(p['first'] + ' vs ' + p['second'] for p in flips)}, gaps at least "
                    f"{flip_ratio:.0f} times the forward solver noise of {noise['forward']:.1e} L/100 km, so real, and "
                    f"{'none' if not any(p['all_four_runs_inside_band'] for p in flips) else 'some'} with all four runs "
                    f"inside the tolerance band)" if flips else "")
                 + f", against {sum(p['ranking_flips'] for p in ip_)} of {len(ip_)} inverse pairs (inverse noise "
                 f"{noise['inverse']:.1e} L/100 km, the grid-step sensitivity of the fuel integral; every inverse gap is at least "
                 f"{min(p['smallest_gap_over_noise'] for p in ip_):.0f} times it).")
        out_fwd = [r for r in runs if r["part"] == "table1" and r["method"] == "forward" and not r["tracking"]["inside_band"]]
        n_fwd = sum(1 for r in runs if r["part"] == "table1" and r["method"] == "forward")
        family = [label for label, t in SCAN_FORWARD if t["kd"] == 0.0 and abs(t["kp"] / t["ki"] - 80.0) < 1e-6]
        monotone = all(np.all(np.diff([fuel("forward", label, r) for label in family]) > 0) for r in RADII)
        flip_gaps = [abs(g) for p in flips for g in p["gap_l_per_100km"].values()]
        s.append(f"{len(out_fwd)} of {n_fwd} forward scan runs leave the band (the paper's gains by "
                 f"{rec('forward', f1, 0.3)['tracking']['max_excess_kmh']:.2f} / {rec('forward', f1, 0.45)['tracking']['max_excess_kmh']:.2f} km/h "
                 f"at 0.3 / 0.45 m); along the family Kp = 2e-5 ... 3.2e-4 with Ki = Kp/80 s fuel "
                 + ("rises monotonically with the gain at both radii, so no pair in it can flip" if monotone else
                    "is not monotonic in the gain")
                 + (f", and the flips are between tunings of different kind (Ki or Kd changed) with gaps of "
                    f"{min(flip_gaps):.3f}-{max(flip_gaps):.3f} L/100 km" if flips else "")
                 + "; the paper's forward reversal rests on gaps of 0.015 and 0.022 L/100 km (0.2-0.3 %) between tunings "
                 "it does not list in the text we have (Table III), run with its own PID, brake and gear logic and its "
                 "own (unpublished) parameters: a ranking that close is fragile, and ours are further apart.")
    if p2:
        inv = {k.split(":")[0]: p2[k]["heavy_minus_light"] for k in p2 if k.endswith("inverse")}
        fw = {k.split(":")[0]: p2[k]["heavy_minus_light"] for k in p2 if k.endswith("forward")}
        osc = {(m, c): find(runs, part="mass_engine", model=m, method="forward", case=c)["oscillation"]["accel_sign_changes_per_km"]
               for m in ("FP", "SP") for c in MASS_ENGINE}
        s.append(f"Heavy (2.3 L, 1700 kg) vs light (1.6 L, 1100 kg) with the driver kept: the inverse speeds are identical "
                 f"wherever both runs are on the smoothed cycle and differ only in the short blends back onto it after gear "
                 f"changes, clutch lock-ups and brake-to-traction switches (at most {max(d['max_abs_dv_outside_saturation_mps'] for d in inv.values()):.1e} m/s, "
                 f"{max(d['inverse_on_smoothed_cycle']['time_either_off_smoothed_cycle_s'] for d in inv.values()):.0f} s "
                 f"of the cycle), none saturates, while the forward speeds differ by up to "
                 f"{fw['FP']['max_abs_dv_kmh']:.2f} km/h (RMS {fw['FP']['rms_dv_kmh']:.2f}) and the light FP car's "
                 f"acceleration changes sign {osc[('FP', 'light')]:.1f} times per km against {osc[('FP', 'heavy')]:.1f} heavy "
                 f"and {osc[('SP', 'light')]:.1f} for the light stiff car: the driveline shuffle the PID excites, the "
                 f"paper's oscillations in the light case.")
    return s


def markdown(runs, p1, p2, quick, wall, plot) -> str:
    lines = ["## Consistency for parameter exploration (paper Sec. V-C)", "",
             f"`.venv/bin/python bench/consistency.py{' --quick' if quick else ''}` ({wall:.0f} s on this machine); "
             "every number is in `bench/results/consistency.json`.", "",
             "### Wheel radius 0.3 m vs 0.45 m (Table I analogue)", ""]
    lines += md_core(runs, p1)
    if not quick:
        lines += ["", "All tunings of the scan (SP, NEDC; RMS error of v against the raw cycle on its own clock; "
                  "band excess 0 = inside the band):", ""]
        lines += md_scan(runs, p1)
        lines += ["", "Every pair of tunings within a method: does the ranking by fuel flip between the radii? "
                  "(gaps first − second at 0.3 / 0.45 m in L/100 km)", ""]
        lines += md_pairs(p1)
        lines += ["", "Numerical noise: the same case with the solver tightened (or the grid refined):", ""]
        lines += md_noise(p1)
    if p2:
        lines += ["", "### Engine 2.3 → 1.6 L and mass 1700 → 1100 kg with the driver kept", "",
                  "Forward: PID with the paper's gains; inverse: a = 5 s; NEDC. The closed-throttle area is 5e-6 m2 "
                  "(default 6e-6 m2) in all four parameter sets: with 6e-6 m2 the 1.6 L FP engine cannot hold idle "
                  "(it needs 5.99e-6 m2) and the parameter check rejects the set; mass and displacement are the only "
                  "differences between the cases.", ""]
        lines += md_mass_engine(runs, p2)
        if plot:
            lines += ["", f"![FP heavy vs light]({os.path.relpath(ROOT / plot, ROOT / 'docs')})"]
    lines += ["", "### Findings", ""] + [" ".join(findings(runs, p1, p2))]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the 2 x 2 x 2 core table")
    ap.add_argument("--json", default=str(ROOT / "bench/results/consistency.json"))
    ap.add_argument("--md", default=str(ROOT / "bench/results/consistency.md"))
    ap.add_argument("--plot", default=str(ROOT / "docs/figures/consistency_mass_engine.png"))
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)

    started = time.perf_counter()
    cycle = load_cycle(CYCLE)
    runs: list = []
    p1, _ = part1(cycle, args.quick, runs)
    p2, plot = {}, None
    if not args.quick:
        p2, results = part2(cycle, runs)
        if not args.no_plot:
            plot = plot_mass_engine(results, cycle, Path(args.plot))
    wall = time.perf_counter() - started
    doc = {"benchmark": "consistency", "paper": "Froberg & Nielsen 2008, Sec. V-C, Table I", "cycle": CYCLE,
           "quick": args.quick, "machine": machine(), "total_wall_s": wall,
           "settings": {"radii_m": RADII, "core_forward": dict(CORE_FORWARD), "core_inverse": dict(CORE_INVERSE),
                        "scan_forward": dict(SCAN_FORWARD), "scan_inverse": dict(SCAN_INVERSE),
                        "mass_engine_cases": MASS_ENGINE, "mass_engine_common": MASS_ENGINE_COMMON,
                        "saturation_margin_s": SATURATION_MARGIN, "accel_deadband_mps2": ACCEL_DEADBAND},
           "part1_wheel_radius": p1, "part2_mass_engine": p2, "plot": plot, "runs": runs}
    for path, text in ((args.json, json.dumps(doc, indent=1)), (args.md, markdown(runs, p1, p2, args.quick, wall, plot))):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + ("\n" if path == args.json else ""))
        print(f"wrote {path}")
    print(f"total {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
