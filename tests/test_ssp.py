"""The FMUs in libcosim (OSP, through libcosimpy), a C++ host independent of fmpy: each FMU
on its own, and each inverse/forward pair as the SSP 1.0 system that build_fmus.py writes
(the inverse FMU's outputs wired to the forward FMU's inputs of the same name). libcosim runs
in a child process (``_libcosim_run.py``): it aborts its process when an FMU call fails in
one of its worker threads, which must fail a test, not end the test session."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy.ssp.ssd import read_ssd

from _hosts import fmpy_rows, job_for, output_names

SIM_TIME = 60.0
"""Simulated time in libcosim [s]: the first minute of the default experiment (launch,
gear changes, a stop on NEDC) in a few seconds..."""
MAX_STEPS = 600
"""... and at most this many steps, for an FMU with a finer default step."""

RUNNER = Path(__file__).resolve().parent / "_libcosim_run.py"


def _libcosim(fmus: dict, step: float, steps: int, ssp=None) -> dict[str, np.ndarray]:
    """Every output after each step, per instance, from libcosim in a child process."""
    spec = {"ssp": str(ssp) if ssp else None, "fmus": {k: str(v) for k, v in fmus.items()},
            "step": step, "steps": steps}
    proc = subprocess.run([sys.executable, str(RUNNER), json.dumps(spec)], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    return {name: np.array(rows, dtype=float) for name, rows in json.loads(proc.stdout).items()}


def _close(got: np.ndarray, ref: np.ndarray, what: str) -> float:
    """libcosim passes time as integer nanoseconds, so its communication points differ from
    fmpy's k*h in the last bits and the results by round-off, amplified by the integration:
    1e-9 relative, with a floor of 1e-9 of each output's largest magnitude for values that
    cross zero (measured here: below 1e-10 of the largest magnitude)."""
    assert got.shape == ref.shape, (what, got.shape, ref.shape)
    scale = np.max(np.abs(ref), axis=0)
    error = np.abs(got - ref)
    bad = error > 1e-9 * np.abs(ref) + 1e-9 * scale
    assert not bad.any(), f"{what}: {bad.sum()} values differ, worst {error.max():g}"
    return float(np.max(error / np.maximum(scale, 1e-300)))


@pytest.fixture(scope="module")
def ssp_paths(fmu_paths, build_fmus, tmp_path_factory):
    return build_fmus.build_ssp(fmu_paths, tmp_path_factory.mktemp("ssp"))


def test_each_fmu_runs_in_libcosim(fmu_paths, build_fmus):
    """Every FMU alone in libcosim (inputs at their start values) equals fmpy's run."""
    worst = 0.0
    for model, path in fmu_paths.items():
        step = build_fmus.SPECS[model].default_experiment[2]
        n = min(int(round(SIM_TIME / step)), MAX_STEPS)
        got = _libcosim({model: path}, step, n)[model]
        ref = fmpy_rows(job_for(path, n * step, step))[1:, 1:]
        assert np.abs(ref).max() > 0, f"{model}: every output is 0"
        worst = max(worst, _close(got, ref, model))
    print(f"libcosim vs fmpy, each FMU: max difference {worst:g} of the largest magnitude")


def test_every_pair_has_a_valid_system_description(fmu_paths, build_fmus, ssp_paths):
    pairs = build_fmus.fmu_pairs(fmu_paths)
    assert pairs and len(ssp_paths) == len(pairs)
    for inverse, forward in pairs:
        path = ssp_paths[inverse[: -len("Inverse")]]
        ssd = read_ssd(str(path), validate=True)  # against the SSP 1.0 schema
        wires = {(c.startElement, c.startConnector, c.endElement, c.endConnector)
                 for c in ssd.system.connections}
        assert wires == {(inverse, n, forward, n) for n in build_fmus.connections(inverse, forward)}
        with zipfile.ZipFile(path) as zf:
            assert {f"resources/{inverse}.fmu", f"resources/{forward}.fmu"} <= set(zf.namelist())


def test_ssp_runs_in_libcosim(fmu_paths, build_fmus, ssp_paths):
    """Each pair's SSP in libcosim: the forward FMU, fed by the inverse FMU's outputs from the
    previous communication point, equals the same wiring done by hand in fmpy."""
    worst = 0.0
    for inverse, forward in build_fmus.fmu_pairs(fmu_paths):
        step = build_fmus.SPECS[inverse].default_experiment[2]
        n = min(int(round(SIM_TIME / step)), MAX_STEPS)
        got = _libcosim({m: fmu_paths[m] for m in (inverse, forward)}, step, n,
                        ssp=ssp_paths[inverse[: -len("Inverse")]])

        inv_job = job_for(fmu_paths[inverse], n * step, step)
        inv_rows = fmpy_rows(inv_job)
        names = output_names(inv_job)
        inputs = {name: inv_rows[:-1, 1 + names.index(name)] for name in build_fmus.connections(inverse, forward)}
        fwd_rows = fmpy_rows(job_for(fmu_paths[forward], n * step, step, inputs))
        assert np.ptp(fwd_rows[:, 1:], axis=0).max() > 0, f"{forward}: no output changes"
        worst = max(worst, _close(got[inverse], inv_rows[1:, 1:], inverse),
                    _close(got[forward], fwd_rows[1:, 1:], f"{forward} in {inverse[:-7]}.ssp"))
    print(f"libcosim SSP vs fmpy wiring: max difference {worst:g} of the largest magnitude")
