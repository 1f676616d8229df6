"""Road grade: the known answer on a steady climb, a route up and back down, hilly routes.

    .venv/bin/python bench/road_grade.py

1. A 50 km/h cruise on level road and on constant grades (2 %, 5 %): the inverse's wheel force
   against level road, and against m g (sin theta - c_r (1 - cos theta)), SP and FP.
2. The same 50 km/h cruise (300 s, 4.4 km) on three roads: level; up 3 % for the first half of
   the distance and down 3 % for the second (back to the start's altitude); up 3 % and then
   level (the climb alone): fuel through the inverse, SP and FP.
3. NEDC and WLTC on seeded hilly roads (cyclegen.with_hills, grades to +-6 %), against level:
   fuel, the climb, and the property checker's round trip.

Writes bench/results/road_grade.{json,md}; the tables go into docs/results.md
(``bench/make_results.py``).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from _bench_common import machine
from invdyn import fp, sp
from invdyn.cycles import KMH, Cycle, load_cycle
from invdyn.cyclegen import with_hills, with_road_profile
from invdyn.inverse import simulate_inverse
from invdyn.properties import check_run

RESULTS = Path(__file__).resolve().parent / "results"
MODELS = {"SP": sp.SPParams(), "FP": fp.FPParams()}


def cruise(kmh=50.0, hold=300.0):
    t = np.array([0.0, 10.0, 30.0, 30.0 + hold, 50.0 + hold, 70.0 + hold])
    return Cycle("cruise", t, np.array([0.0, 0.0, kmh, kmh, 0.0, 0.0]) * KMH, "")


def on_grade(cycle, percent):
    return Cycle(cycle.name, cycle.time, cycle.speed, "", road_grade=np.full(len(cycle.time), math.atan(percent / 100)))


def per_100km(result, P):
    return result.fuel_mass[-1] / P.fuel_density / (result.distance[-1] / 1e5)


def steady_climb():
    rows = []
    for model, P in MODELS.items():
        level = simulate_inverse(cruise(), P)
        k = np.flatnonzero((level.t > 60.0) & (level.t < 300.0))
        for percent in (2.0, 5.0):
            hill = simulate_inverse(on_grade(cruise(), percent), P)
            theta = math.atan(percent / 100)
            expected = P.vehicle_mass * P.gravity * (math.sin(theta) - P.rolling_coefficient * (1 - math.cos(theta)))
            extra = float(np.mean(hill.F_wheel[k] - level.F_wheel[k]))
            rows.append({"model": model, "grade_pct": percent, "F_level_N": float(np.mean(level.F_wheel[k])),
                         "F_extra_N": extra, "expected_N": expected, "relative_error": extra / expected - 1.0,
                         "fuel_level": per_100km(level, P), "fuel_hill": per_100km(hill, P)})
    return rows


def up_and_down():
    rows = []
    c = cruise()
    half = c.distance / 2.0
    roads = {"level": (0.0, 0.0), "up 3 %, down 3 %": (3.0, -3.0), "up 3 %, then level": (3.0, 0.0)}
    for model, P in MODELS.items():
        for name, (g1, g2) in roads.items():
            road = with_road_profile(c, [0.0, half - 1.0, half + 1.0, 2 * half], [g1, g1, g2, g2])
            r = simulate_inverse(road, P)
            check = check_run(r, road, P)
            rows.append({"model": model, "road": name, "fuel_g": float(r.fuel_mass[-1] * 1e3),
                         "fuel_l_per_100km": per_100km(r, P), "climb_m": road.climb,
                         "net_m": float(road.altitude()[-1]), "trustworthy": check.ok,
                         "round_trip_kmh": check.figures["round_trip_kmh"]})
    return rows


def hilly_routes(seeds=(1, 2, 3)):
    rows = []
    for name in ("NEDC", "WLTC3b"):
        base = load_cycle(name)
        for model, P in MODELS.items():
            level = simulate_inverse(base, P)
            for seed in seeds:
                road = with_hills(base, seed)
                r = simulate_inverse(road, P)
                check = check_run(r, road, P)
                rows.append({"cycle": name, "seed": seed, "model": model, "climb_m": road.climb,
                             "net_m": float(road.altitude()[-1]), "fuel_level": per_100km(level, P),
                             "fuel_hilly": per_100km(r, P), "round_trip_kmh": check.figures["round_trip_kmh"],
                             "saturation_s": check.figures.get("saturation_s", 0.0), "trustworthy": check.ok,
                             "summary": check.summary().splitlines()[0]})
                print(rows[-1]["summary"], flush=True)
    return rows


def main() -> int:
    data = {"machine": machine(), "steady": steady_climb(), "up_and_down": up_and_down(), "hilly": hilly_routes()}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "road_grade.json").write_text(json.dumps(data, indent=1))
    lines = ["| model | grade | F_wheel level N | extra N | m g (sin - c_r (1 - cos)) N | error | fuel level L/100 km | fuel on the grade |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in data["steady"]:
        lines.append(f"| {r['model']} | {r['grade_pct']:g} % | {r['F_level_N']:.1f} | {r['F_extra_N']:.2f} | "
                     f"{r['expected_N']:.2f} | {100 * r['relative_error']:+.1e} % | {r['fuel_level']:.3f} | {r['fuel_hill']:.3f} |")
    lines += ["", "| model | road | climb m | net m | fuel g | L/100 km | round trip km/h |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in data["up_and_down"]:
        lines.append(f"| {r['model']} | {r['road']} | {r['climb_m']:.1f} | {r['net_m']:+.1f} | {r['fuel_g']:.1f} | "
                     f"{r['fuel_l_per_100km']:.3f} | {r['round_trip_kmh']:.3f} |")
    lines += ["", "| cycle | road seed | model | climb m | net m | fuel level L/100 km | fuel hilly | change | round trip km/h | saturated s | checker |",
              "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in data["hilly"]:
        lines.append(f"| {r['cycle']} | {r['seed']} | {r['model']} | {r['climb_m']:.0f} | {r['net_m']:+.0f} | "
                     f"{r['fuel_level']:.3f} | {r['fuel_hilly']:.3f} | {100 * (r['fuel_hilly'] / r['fuel_level'] - 1):+.1f} % | "
                     f"{r['round_trip_kmh']:.3f} | {r['saturation_s']:.1f} | {'trustworthy' if r['trustworthy'] else 'findings'} |")
    (RESULTS / "road_grade.md").write_text("\n".join(lines) + "\n")
    print(RESULTS / "road_grade.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
