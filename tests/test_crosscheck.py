"""The FMI Cross-Check export of build_fmus.py, checked by fmpy's own validator of vendor
repositories (``fmpy.cross_check.validate_vendor_repo``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fmpy.cross_check.validate_vendor_repo import read_csv, validate_repo
from fmpy.util import read_ref_opt_file


@pytest.fixture(scope="module")
def cross_check_repo(fmu_paths, build_fmus, tmp_path_factory) -> tuple[Path, dict]:
    repo = tmp_path_factory.mktemp("xc")
    return repo, build_fmus.export_cross_check(fmu_paths, repo)


def test_validator_finds_no_problem(cross_check_repo, fmu_paths):
    repo, folders = cross_check_repo
    fmu_count, _, problems = validate_repo(str(repo))
    assert problems == []
    assert fmu_count == len(fmu_paths) == len(folders)
    print(f"cross-check validator: {fmu_count} FMUs, {len(problems)} problems")


def test_layout_and_contents(cross_check_repo, fmu_paths, build_fmus):
    repo, folders = cross_check_repo
    version = build_fmus.tool_version()
    for model, folder in folders.items():
        assert folder == repo / "fmus" / "2.0" / "cs" / "linux64" / "invdyn" / version / model
        spec = build_fmus.SPECS[model]
        files = {p.name for p in folder.iterdir()}
        expected = {f"{model}.fmu", f"{model}_ref.csv", f"{model}_ref.opt", "ReadMe.txt"}
        assert files == expected | ({f"{model}_in.csv"} if spec.inputs else set()), files
        for path in folder.iterdir():  # the rules' limits
            assert path.stat().st_size <= (10e6 if path.suffix == ".fmu" else 1e6), path
        opt = read_ref_opt_file(str(folder / f"{model}_ref.opt"))
        start, stop, step = spec.default_experiment
        assert (opt["StartTime"], opt["StopTime"]) == (start, stop)
        ref = read_csv(str(folder / f"{model}_ref.csv"))
        assert list(ref.dtype.names) == ["time"] + [v.name for v in spec.outputs]
        assert ref["time"][0] == start and ref["time"][-1] == pytest.approx(stop, abs=1e-9)
        assert np.allclose(np.diff(ref["time"]), opt["StepSize"])
        assert all(np.all(np.isfinite(ref[n])) for n in ref.dtype.names)


def test_forward_inputs_come_from_the_inverse_reference(cross_check_repo, fmu_paths, build_fmus):
    repo, folders = cross_check_repo
    for inverse, forward in build_fmus.fmu_pairs(fmu_paths):
        ref = read_csv(str(folders[inverse] / f"{inverse}_ref.csv"))
        inputs = read_csv(str(folders[forward] / f"{forward}_in.csv"))
        for name in build_fmus.connections(inverse, forward):
            resampled = np.interp(inputs["time"], ref["time"], ref[name])
            if build_fmus.SPECS[forward][name].type == "Real":
                assert np.allclose(inputs[name], resampled, rtol=1e-12, atol=0), name
            else:  # held between samples
                assert set(np.unique(inputs[name])) <= set(np.unique(ref[name])), name


def test_validator_reports_an_oversized_file(cross_check_repo):
    """The validator is not blind: a CSV over 1 MB next to a model is a problem."""
    repo, folders = cross_check_repo
    folder = next(iter(folders.values()))
    big = folder / "too_big.csv"
    big.write_bytes(b"0" * 1_100_000)
    try:
        _, _, problems = validate_repo(str(repo))
    finally:
        big.unlink()
    assert any("too_big.csv is larger than 1 MB" in p for p in problems), problems
