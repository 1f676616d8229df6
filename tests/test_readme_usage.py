"""Every command line of the README's Usage section runs, through the installed console script.

The lines are read from README.md, so the README cannot drift from the program. Lines that are
slow on purpose (the forward PID, the forward FMU replay) run on a 60 s cycle instead of the one
they name; everything else runs as written, in a scratch folder with the FMUs under dist/fmus.
"""
from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INVDYN = Path(sys.executable).with_name("invdyn")
#: words that make a line slow on purpose: such a line runs on SHORT_CYCLE
SLOW = ("--method forward", "compare", "--round-trip")
SHORT_CYCLE = "time,speed\n0,0\n8,0\n20,30\n40,30\n52,0\n60,0\n"
OUTPUT_OPTIONS = ("--out", "--csv", "--plot")


def usage_lines() -> list[str]:
    """The ``invdyn ...`` lines of the first code block under ``## Usage``."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Usage\n", 1)[1]
    block = section.split("```sh\n", 1)[1].split("```", 1)[0]
    return [line.strip() for line in block.splitlines() if line.strip().startswith("invdyn ")]


def test_usage_section_has_every_command():
    commands = {shlex.split(line, comments=True)[1] for line in usage_lines()}
    assert commands >= {"cycles", "params", "fmu-run", "simulate", "compare", "sweep"}
    assert any("--model DE" in line for line in usage_lines())


@pytest.fixture(scope="module")
def workdir(fmu_paths, tmp_path_factory):
    """A scratch folder like a user's: the FMUs in dist/fmus, my_cycle.csv and a short cycle."""
    work = tmp_path_factory.mktemp("usage")
    (work / "dist").mkdir()
    (work / "dist" / "fmus").symlink_to(next(iter(fmu_paths.values())).parent)
    (work / "my_cycle.csv").write_text(SHORT_CYCLE)
    (work / "short.csv").write_text(SHORT_CYCLE)
    return work


def _shortened(argv: list[str], line: str) -> list[str]:
    if not any(word in line for word in SLOW):
        return argv
    argv = list(argv)
    if "--cycle" in argv:
        argv[argv.index("--cycle") + 1] = "short.csv"
    else:
        argv += ["--cycle", "short.csv"]
    return argv


@pytest.mark.parametrize("line", usage_lines(), ids=lambda line: " ".join(shlex.split(line, comments=True)[1:]))
def test_usage_line_runs(line, workdir):
    argv = _shortened(shlex.split(line, comments=True), line)
    proc = subprocess.run([str(INVDYN), *argv[1:]], cwd=workdir, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (argv, proc.stdout[-2000:], proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr and "invdyn: error" not in proc.stderr, proc.stderr[-3000:]
    assert proc.stdout.strip(), "every command reports something"
    for option in OUTPUT_OPTIONS:
        if option in argv:
            written = workdir / argv[argv.index(option) + 1]
            assert written.stat().st_size > 500, written


def test_runtime_needs_are_stated_once_and_alike(build_fmus, fmu_paths):
    """What a target machine needs for the FMUs: one statement, from build_fmus.RUNTIME_PACKAGES,
    in the README, in every FMU's python_runtime.txt, and the same minimums as pyproject.toml."""
    import re
    import tomllib
    import zipfile

    needs = build_fmus.runtime_needs()
    readme = (ROOT / "README.md").read_text()
    assert readme.count(needs) == 1, needs
    # none of the earlier, differing statements of them is left
    for stale in ("numpy, scipy and numba", "numpy and scipy", "with numpy only"):
        assert stale not in readme, stale
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    minimums = dict(re.match(r"([a-z]+)>=([\d.]+)$", d).groups() for d in pyproject if ">=" in d)
    assert {name: minimums[name] for name in build_fmus.RUNTIME_PACKAGES} == build_fmus.RUNTIME_PACKAGES
    for path in fmu_paths.values():
        with zipfile.ZipFile(path) as fmu:
            assert needs in fmu.read("resources/python_runtime.txt").decode(), path.name


def test_the_fmu_table_is_generated_from_the_specs(tmp_path):
    """The README's FMU table is registry.readme_fmu_table() of today's specs (every FMU, every
    input and output with its unit): `python -m invdyn.registry --readme README.md` rewrites it."""
    from invdyn import registry
    text = (ROOT / "README.md").read_text()
    block = text.split(registry.README_BEGIN, 1)[1].split(registry.README_END, 1)[0]
    assert block.strip() == registry.readme_fmu_table()
    assert all(f"`{name}`" in block for name in registry.SPECS)
    copy = tmp_path / "README.md"
    copy.write_text(text.replace("`v_ref` [m/s]", "`v_ref`", 1))
    assert registry.write_readme_table(str(copy)) and copy.read_text() == text
