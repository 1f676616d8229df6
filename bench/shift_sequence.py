"""Fuel on NEDC with the regulation's gear-shift sequence against our speed-based selector.

    .venv/bin/python bench/shift_sequence.py

The built-in ``NEDC`` (gears from ``sp.select_gear``) and ``NEDC_gears`` (the same trace with
UNECE R83's shift sequence for a manual gearbox in its ``gear`` column), each through the
inverse (``simulate_inverse``) and the forward PID, SP and FP with their default parameters:
fuel over the cycle and over its urban (4 x ECE-15, the first 780 s) and extra-urban (EUDC)
parts, the mean engine speed while moving, the time in each gear. Writes
bench/results/shift_sequence.{json,md}; the table goes into docs/results.md
(``bench/make_results.py``).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from _bench_common import machine
from invdyn import fp, sp
from invdyn.cycles import load_cycle, with_rest_at_ends
from invdyn.forward_pid import simulate_forward_pid
from invdyn.inverse import simulate_inverse

RESULTS = Path(__file__).resolve().parent / "results"
URBAN = 780.0   # [s] the four ECE-15 parts; the EUDC follows
RUNS = {("SP", "inverse"): (sp.SPParams(), simulate_inverse), ("SP", "forward PID"): (sp.SPParams(), simulate_forward_pid),
        ("FP", "inverse"): (fp.FPParams(), simulate_inverse), ("FP", "forward PID"): (fp.FPParams(), simulate_forward_pid)}


def _figures(result, cycle, P, lead_in):
    k = int(round((URBAN + with_rest_at_ends(cycle, lead_in).idle_prepended) / (result.t[1] - result.t[0])))
    f, d = result.fuel_mass, result.distance

    def per_100km(fuel, dist):
        return fuel / P.fuel_density / (dist / 1e5)

    moving = result.v > 0.1 / 3.6
    return {"fuel_l_per_100km": per_100km(f[-1], d[-1]), "urban": per_100km(f[k], d[k]),
            "extra_urban": per_100km(f[-1] - f[k], d[-1] - d[k]),
            "engine_rpm_moving": float(np.mean(result.omega_e[moving]) * 30 / np.pi),
            "gear_time_s": [float(np.sum(result.gear == g) * (result.t[1] - result.t[0])) for g in range(P.n_gears + 1)]}


def main() -> int:
    rows = []
    for (model, method), (P, run) in RUNS.items():
        for name in ("NEDC", "NEDC_gears"):
            cycle = load_cycle(name)
            result = run(cycle, P)
            rows.append({"model": model, "method": method, "cycle": name, **_figures(result, cycle, P, 5.0)})
            print(model, method, name, f"{rows[-1]['fuel_l_per_100km']:.3f} L/100 km", flush=True)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "shift_sequence.json").write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    lines = ["# NEDC: the regulation's shift sequence against the selector", "",
             "| model | method | gears | fuel L/100 km | urban | extra-urban | engine rpm (moving) | time in gear 0/1/2/3/4/5 s |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        gears = "prescribed (R83)" if r["cycle"] == "NEDC_gears" else "selector"
        lines.append(f"| {r['model']} | {r['method']} | {gears} | {r['fuel_l_per_100km']:.3f} | {r['urban']:.3f} | "
                     f"{r['extra_urban']:.3f} | {r['engine_rpm_moving']:.0f} | "
                     + "/".join(f"{s:.0f}" for s in r["gear_time_s"]) + " |")
    lines.append("")
    for (model, method) in RUNS:
        sel, reg = (next(r for r in rows if (r["model"], r["method"], r["cycle"]) == (model, method, c))
                    for c in ("NEDC", "NEDC_gears"))
        lines.append(f"- {model} {method}: the shift sequence changes the fuel by "
                     f"{100 * (reg['fuel_l_per_100km'] / sel['fuel_l_per_100km'] - 1):+.1f} % "
                     f"(urban {100 * (reg['urban'] / sel['urban'] - 1):+.1f} %, "
                     f"extra-urban {100 * (reg['extra_urban'] / sel['extra_urban'] - 1):+.1f} %).")
    (RESULTS / "shift_sequence.md").write_text("\n".join(lines) + "\n")
    print(RESULTS / "shift_sequence.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
