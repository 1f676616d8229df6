"""Mutation check: put plausible bugs into the source one at a time and see which the tests catch.

    .venv/bin/python tests/mutation.py            # every mutant (about 15 min on 2 cores)
    .venv/bin/python tests/mutation.py --list     # the list, nothing run
    .venv/bin/python tests/mutation.py --only idle-fuel-floor cos-grade
    .venv/bin/python tests/mutation.py --with-twin   # also the tests that compare two implementations

Each mutant replaces one exact piece of source text (it must occur exactly once), regenerates
the generated inverse modules where the model definition changed, runs the tests named for it
(``-x``: the first failure is enough) and puts everything back, also on Ctrl-C. A mutant is
*caught* when those tests fail. By default the tests that compare two paths through the same
implementation (``TWIN``) are left out: the physics has to be caught by tests against
independent answers. Exit status 1 when a mutant survives.

Grow the list: when a bug slips through to a user, add it here with the test that now catches it.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "invdyn"
GENERATED = PACKAGE / "generated"

#: Tests that compare two paths through the one hybrid inverse (a batch with solo runs, an FMU
#: with the in-process run): they catch a bug in one path, not a bug in the physics both run.
TWIN = ("tests/test_inverse_batch.py",
        "tests/test_fmus.py::test_inverse_fmu_matches_in_process_nedc",
        "tests/test_fmus.py::test_inverse_fmu_parameters_reach_the_model")


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str               # relative to the repository root
    old: str                # exact text, once in the file
    new: str
    tests: tuple            # pytest arguments: files or node ids
    why: str                # what a user would see
    regenerate: bool = False  # the model definition changed: rewrite src/invdyn/generated/


MUTANTS = (
    # --- the driver and the numerics
    Mutant("step-down-3rd-derivative", "src/invdyn/driver.py",
           "return -(2.0 ** order) * bump(u, order - 1)", "return -(2.0 * order) * bump(u, order - 1)",
           ("tests/test_numerics_oracles.py",),
           "FP's blends off by up to 4 % of A_eff's maximum"),
    Mutant("kernel-normalisation", "src/invdyn/driver.py",
           "return bump(np.asarray(s) / a, order) / (norm * a ** (order + 1))",
           "return bump(np.asarray(s) / a, order) / (norm * a ** order)",
           ("tests/test_numerics_oracles.py", "tests/test_driver.py"),
           "eq. (30) without its 1/C a: the smoothed cycle's derivatives scaled by a"),
    Mutant("step-means-weights", "src/invdyn/results.py",
           "out[:-1] = (values[:-1] + 4.0 * mid + values[1:]) / 6.0",
           "out[:-1] = (values[:-1] + 2.0 * mid + values[1:]) / 4.0",
           ("tests/test_numerics_oracles.py",),
           "the held inputs an FMU gives a forward model lose their second-order accuracy"),
    Mutant("cycle-repeated-times", "src/invdyn/cycles.py",
           "if np.any(np.diff(time) <= 0.0):", "if np.any(np.diff(time) < 0.0):",
           ("tests/test_numerics_oracles.py", "tests/test_cycles.py"),
           "a cycle with a repeated time (a speed jump) accepted"),
    Mutant("mph-factor", "src/invdyn/cycles.py", "MPH = 0.44704", "MPH = 0.447",
           ("tests/test_numerics_oracles.py", "tests/test_cycles.py", "tests/test_tracking.py"),
           "US cycles' tolerance band and mph files off by 1e-4"),
    Mutant("rejoin-time-ignored", "src/invdyn/inverse.py",
           "rejoin_time = rules.rejoin_time if rejoin_time is None else float(rejoin_time)",
           "rejoin_time = rules.rejoin_time",
           ("tests/test_numerics_oracles.py",),
           "a user's rejoin_time has no effect"),
    Mutant("brake-step-time-rate-dropped", "src/invdyn/engine.py",
           "f1[i] = hs * (f1[i] - f[i])     # hs^2 s_t", "f1[i] = 0.0     # hs^2 s_t",
           ("tests/test_engine.py::test_halving_the_brake_sub_steps_leaves_the_run",),
           "the brake phases' Rosenbrock step loses the rates' time derivative: first order, FP's fuel "
           "moves by 8e-6 when the sub-steps are halved", regenerate=True),
    Mutant("unstable-mode-integrated-forward", "src/invdyn/stable_inversion.py",
           "            if lj.real < 0:\n                z[j] = _forward_mode",
           "            if lj.real < 100.0:\n                z[j] = _forward_mode",
           ("tests/test_de.py",),
           "DE's unstable mode integrated forward in time: the Picard iteration diverges or is wrong"),
    Mutant("naive-ivp-backwards", "src/invdyn/stable_inversion.py",
           "eta[:, k + 1] = e + hk / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)",
           "eta[:, k + 1] = e - hk / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)",
           ("tests/test_de.py::test_naive_forward_integration_of_the_zero_dynamics_diverges",),
           "the naive IVP of the DE zero dynamics behaves as if they were stable: the demonstration lies"),
    Mutant("band-half-time-tolerance", "src/invdyn/tracking.py",
           "left, right = t - dt, t + dt", "left, right = t - 0.5 * dt, t + 0.5 * dt",
           ("tests/test_tracking.py",),
           "the tolerance band narrower than the regulation's +-1 s"),
    # --- the physics (SP; FP uses SP's engine and road load)
    Mutant("driveline-efficiency-direction", "src/invdyn/sp.py",
           "return engine_torque(omega, p_i, P, ops) * drive_ratio * P.driveline_efficiency / P.wheel_radius",
           "return engine_torque(omega, p_i, P, ops) * drive_ratio / P.driveline_efficiency / P.wheel_radius",
           ("tests/test_physics_oracles.py",),
           "traction losses become gains: fuel too low", regenerate=True),
    Mutant("cos-grade", "src/invdyn/sp.py",
           "rolling = P.rolling_coefficient * weight * ops.cos(road_grade)",
           "rolling = P.rolling_coefficient * weight",
           ("tests/test_physics_oracles.py",),
           "rolling resistance on a slope too high", regenerate=True),
    Mutant("idle-fuel-floor", "src/invdyn/sp.py",
           "return np.maximum(fuel_flow(omega_e, p_i, P), P.idle_fuel_rate)",
           "return fuel_flow(omega_e, p_i, P)",
           ("tests/test_physics_oracles.py",),
           "engine braking and idling cost less fuel than the engine burns"),
    Mutant("two-stroke-air-flow", "src/invdyn/sp.py",
           "omega_e * p_i / (4.0 * ops.pi * P.gas_constant * P.intake_temperature)",
           "omega_e * p_i / (2.0 * ops.pi * P.gas_constant * P.intake_temperature)",
           ("tests/test_physics_oracles.py",),
           "a four-stroke engine breathing like a two-stroke: twice the air and fuel", regenerate=True),
    Mutant("throttle-flow-temperature", "src/invdyn/sp.py",
           "/ ops.sqrt(P.gas_constant * P.ambient_temperature) * psi(",
           "/ ops.sqrt(P.gas_constant * P.intake_temperature) * psi(",
           ("tests/test_physics_oracles.py",),
           "throttle flow at the wrong upstream temperature", regenerate=True),
    Mutant("friction-linear", "src/invdyn/sp.py",
           "P.friction_mep_1 * omega_e + P.friction_mep_2 * omega_e**2",
           "P.friction_mep_1 * omega_e + P.friction_mep_2 * omega_e",
           ("tests/test_physics_oracles.py",),
           "friction mean effective pressure without its quadratic term", regenerate=True),
    Mutant("fp-shaft-efficiency", "src/invdyn/fp.py",
           "T_s / (i * P.driveline_efficiency)) / P.engine_inertia",
           "T_s * P.driveline_efficiency / i) / P.engine_inertia",
           ("tests/test_physics_oracles.py",),
           "FP's driveline losses become gains on the engine side", regenerate=True),
    Mutant("anti-windup-removed", "src/invdyn/forward_kernel.py",
           "if not ((demand >= driver[5] and err > 0.0) or neutral):",
           "if True:",
           ("tests/test_physics_oracles.py", "tests/test_forward_pid.py"),
           "the forward PID overshoots after every wide-open-throttle phase", regenerate=True),
    Mutant("fuel-per-100km", "src/invdyn/results.py",
           "return fuel_mass / fuel_density / (distance / 1e5)",
           "return fuel_mass / fuel_density / (distance / 1e3)",
           ("tests/test_physics_oracles.py", "tests/test_roundtrip.py"),
           "fuel consumption in L/km labelled L/100 km"),
    Mutant("co2-factor", "src/invdyn/results.py", "CO2_PER_KG_FUEL = 3.17", "CO2_PER_KG_FUEL = 3.0",
           ("tests/test_fmus.py::test_co2_outputs_are_the_fuel_outputs_times_3_17",),
           "CO2 figures 5 % low"),
    # --- FMUs
    Mutant("omega-e-unit", "src/invdyn/fmu_spec.py",
           'Var("omega_e", "output", "continuous", "Real", "rad/s", "Engine speed")',
           'Var("omega_e", "output", "continuous", "Real", "1", "Engine speed")',
           ("tests/test_fmu_units.py",),
           "an SSP or a co-simulation master converts engine speed wrongly"),
)


def _pytest(args, with_twin: bool) -> tuple[bool, str]:
    ignore = [] if with_twin else [f"--deselect={t}" if "::" in t else f"--ignore={t}" for t in TWIN]
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly",
           *ignore, *args]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    lines = [ln for ln in run.stdout.splitlines() if ln.strip()]
    return run.returncode != 0, (lines[-1] if lines else run.stderr.strip()[-200:])


def _regenerate():
    subprocess.run([sys.executable, "-m", "invdyn.codegen"], cwd=ROOT, check=True, capture_output=True)


def check(mutant: Mutant, with_twin: bool) -> tuple[bool, str, float]:
    path = ROOT / mutant.file
    original = path.read_text()
    if original.count(mutant.old) != 1:
        raise SystemExit(f"{mutant.name}: the text to mutate occurs {original.count(mutant.old)} times in "
                         f"{mutant.file} (must be once): update the list")
    generated = {p: p.read_text() for p in GENERATED.glob("*.py")} if mutant.regenerate else {}
    started = time.perf_counter()
    try:
        path.write_text(original.replace(mutant.old, mutant.new))
        if mutant.regenerate:
            _regenerate()
        caught, last = _pytest(mutant.tests, with_twin)
    finally:
        path.write_text(original)
        for p, text in generated.items():
            p.write_text(text)
    return caught, last, time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run these mutants only")
    parser.add_argument("--list", action="store_true", help="print the list and exit")
    parser.add_argument("--with-twin", action="store_true", help="also run the twin-comparison tests")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    unknown = set(args.only or ()) - {m.name for m in MUTANTS}
    if unknown:
        parser.error(f"unknown mutants: {', '.join(sorted(unknown))}")
    if args.list:
        for m in chosen:
            print(f"{m.name:32s} {m.file:30s} {m.why}")
        return 0
    survivors = []
    for m in chosen:
        caught, last, seconds = check(m, args.with_twin)
        print(f"{'caught  ' if caught else 'SURVIVED'} {m.name:32s} {seconds:6.1f} s  {last}", flush=True)
        if not caught:
            survivors.append(m.name)
    print(f"{len(chosen) - len(survivors)} of {len(chosen)} mutants caught"
          + (f"; survived: {', '.join(survivors)}" if survivors else ""))
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
