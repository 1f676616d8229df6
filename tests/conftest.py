"""Shared fixtures: the FMUs, built once per test session."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_build_fmus():
    """The top-level ``build_fmus.py`` as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("build_fmus", ROOT / "build_fmus.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pytest_terminal_summary(terminalreporter, config):
    """Name the random order's seed (pytest-randomly, in the test extra) even under ``-q``, so a
    failure that only one order shows can be run again in that order."""
    if config.pluginmanager.hasplugin("randomly"):
        seed = config.getoption("randomly_seed")
        terminalreporter.write_line(f"tests ran in random order: repeat it with -p randomly --randomly-seed={seed}")


@pytest.fixture(scope="session")
def build_fmus():
    """The ``build_fmus`` module."""
    return _load_build_fmus()


@pytest.fixture(scope="session")
def fmu_paths(build_fmus, tmp_path_factory) -> dict[str, Path]:
    """Model identifier -> path of every FMU in ``fmu_src/``, built into a temporary folder.

    The FMUs carry the ``invdyn`` package that the tests import, so FMU and in-process
    results come from the same code.
    """
    import invdyn

    out = tmp_path_factory.mktemp("fmus")
    return build_fmus.build_all(out, package_dir=Path(invdyn.__file__).resolve().parent)
