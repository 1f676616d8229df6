"""The FMUs on another machine's Python (issue 16): a C host (``tests/c_host/``, no Python in the
process) runs the stiff power train's inverse -> forward round trip on a *second* CPython
installation -- a virtual environment of Debian's ``/usr/bin/python3`` (another build, another
prefix, another libpython than the build's) with numpy, scipy, numba and llvmlite at the build
environment's versions -- found once through ``INVDYN_FMU_PYTHON`` alone and once as the first
``python3`` on ``PATH`` with no variable set. The FMUs are built with a recorded Python that is
removed afterwards, as on a machine where the build's Python does not exist.

Also: a Python without numba is refused with one message (each candidate, the reason, the
install command; no traceback, no crash), in a C host and in a Python host; and numba's compiled
code shipped for another CPU is compiled once into a cache that the next run loads.

The second environment is made once and kept in ``~/.cache/invdyn-tests/`` (``$INVDYN_TEST_CACHE``),
keyed by the interpreter and the package versions, so a machine pays the download once; the
tests skip, with the reason, where there is no second interpreter or the packages cannot be
installed (no network). ``$INVDYN_TEST_FOREIGN_PYTHON`` names another interpreter to use.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import time
import venv
from importlib.metadata import version as installed
from pathlib import Path

import numpy as np
import pytest

from _hosts import compile_host, forward_inputs, job_for, output_names, parse_rows, run_c_host

ROOT = Path(__file__).resolve().parents[1]
INVERSE, FORWARD = "StiffPowertrainInverse", "StiffPowertrainForward"
FOREIGN_PYTHON = Path(os.environ.get("INVDYN_TEST_FOREIGN_PYTHON", "/usr/bin/python3"))
ENV_CACHE = Path(os.environ.get("INVDYN_TEST_CACHE", Path.home() / ".cache" / "invdyn-tests"))
PACKAGES = ("numpy", "scipy", "numba", "llvmlite")
"""Installed into the second environment at the build environment's versions (llvmlite: numba's
compiler, which decides the compiled code), so both compute with the same libraries."""
STOP = 120.0
"""Simulated time of the round trip [s]: launch, gear changes and braking on NEDC."""
RTOL = 1e-12
"""Relative tolerance between the build environment and the second one. Both run the same
Python code on the same numpy, scipy, numba and llvmlite wheels, the same numba cache (same
numba, CPython minor and CPU) and the same libm; only the CPython build differs, and CPython's
float arithmetic is IEEE double either way: the numbers should be equal (measured here: equal to
the last bit), and anything above rounding would mean a different library was used."""


def _facts(python: Path) -> dict:
    code = ("import sys, sysconfig; print(sys.base_prefix); print('%d.%d' % sys.version_info[:2]); "
            "print(sysconfig.get_config_var('Py_ENABLE_SHARED'))")
    lines = subprocess.run([str(python), "-I", "-c", code], capture_output=True, text=True,
                           timeout=60, check=True).stdout.split()
    return {"base_prefix": lines[0], "version": lines[1], "shared": lines[2] == "1"}


@pytest.fixture(scope="module")
def foreign_python() -> Path:
    """The python of a virtual environment of a second CPython installation with PACKAGES at the
    build environment's versions (made once per machine and versions)."""
    if not FOREIGN_PYTHON.exists():
        pytest.skip(f"no second Python installation here ({FOREIGN_PYTHON} does not exist)")
    facts = _facts(FOREIGN_PYTHON)
    if os.path.realpath(facts["base_prefix"]) == os.path.realpath(sys.base_prefix):
        pytest.skip(f"{FOREIGN_PYTHON} is the build's own installation ({sys.base_prefix}), not a second one")
    if not facts["shared"]:
        pytest.skip(f"{FOREIGN_PYTHON} has no shared libpython: a C host cannot load it")
    pins = [f"{name}=={installed(name)}" for name in PACKAGES]
    key = f"py{facts['version']}-{facts['base_prefix'].strip('/').replace('/', '_')}-" + "-".join(
        pin.replace("==", "") for pin in pins)
    env_dir = ENV_CACHE / f"venv-{key}"
    python = env_dir / "bin" / "python"
    if not (env_dir / "complete").exists():
        shutil.rmtree(env_dir, ignore_errors=True)
        env_dir.parent.mkdir(parents=True, exist_ok=True)
        made = subprocess.run([str(FOREIGN_PYTHON), "-m", "venv", str(env_dir)], capture_output=True, text=True)
        if made.returncode != 0:
            pytest.skip(f"{FOREIGN_PYTHON} -m venv failed: {made.stderr.strip()[-500:]}")
        try:
            pip = subprocess.run([str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q", *pins],
                                 capture_output=True, text=True, timeout=900)
        except subprocess.TimeoutExpired as exc:
            pip = subprocess.CompletedProcess(exc.cmd, 1, "", f"no answer in {exc.timeout} s")
        if pip.returncode != 0:
            shutil.rmtree(env_dir, ignore_errors=True)
            pytest.skip(f"cannot install {' '.join(pins)} into a venv of {FOREIGN_PYTHON} (no network?): "
                        f"{pip.stderr.strip()[-500:]}")
        (env_dir / "complete").write_text(" ".join(pins) + "\n")
    return python


@pytest.fixture(scope="module")
def travelling_fmus(build_fmus, tmp_path_factory) -> dict[str, Path]:
    """The SP pair, built with a recorded Python (a venv of the build's interpreter that sees the
    build environment's packages) that is deleted after the build: on the target machine the
    recorded Python does not exist."""
    import invdyn

    stage = tmp_path_factory.mktemp("travelling")
    recorded = stage / "recorded"
    venv.EnvBuilder(with_pip=False, symlinks=True).create(recorded)
    site = Path(sysconfig.get_path("purelib", vars={"base": str(recorded)}))
    (site / "build_environment.pth").write_text(sysconfig.get_path("purelib") + "\n")
    fmus = {model: build_fmus.build_fmu(build_fmus.FMU_SRC / f"{model}.py", stage / "fmus",
                                        python=recorded / "bin" / "python",
                                        package_dir=Path(invdyn.__file__).resolve().parent)
            for model in (INVERSE, FORWARD)}
    shutil.rmtree(recorded)
    return fmus


@pytest.fixture(scope="module")
def host(build_fmus, tmp_path_factory) -> Path:
    return compile_host(tmp_path_factory.mktemp("c_host"), build_fmus.c_compiler())


def _round_trip(host, build_fmus, fmus, workdir: Path, env: dict) -> tuple[dict, str]:
    """Inverse then forward (fed with the inverse's outputs) in the C host under `env`:
    ``{model: rows}`` of run 1 (run 2 of the same process must equal it), and the FMI log."""
    inverse = job_for(fmus[INVERSE], STOP, 0.1)
    proc = run_c_host(host, [inverse], workdir, env=env)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-4000:])
    rows = parse_rows(proc.stdout)
    forward = job_for(fmus[FORWARD], STOP, 0.1, forward_inputs(build_fmus, INVERSE, FORWARD, inverse,
                                                               rows[(INVERSE, 1)]))
    proc_fwd = run_c_host(host, [forward], workdir, env=env)
    assert proc_fwd.returncode == 0, (proc_fwd.returncode, proc_fwd.stderr[-4000:])
    rows.update(parse_rows(proc_fwd.stdout))
    for model in (INVERSE, FORWARD):
        np.testing.assert_array_equal(rows[(model, 1)], rows[(model, 2)], err_msg=model)
    return {model: rows[(model, 1)] for model in (INVERSE, FORWARD)}, proc.stderr + proc_fwd.stderr


def _runs_on(log: str) -> str:
    """The Python the export layer chose, from its debug message."""
    line = next(line for line in log.splitlines() if f"{INVERSE} runs on " in line)
    return line.split(" runs on ", 1)[1].rstrip(":")


@pytest.fixture(scope="module")
def reference(host, build_fmus, travelling_fmus, tmp_path_factory):
    """The round trip on the build environment's own Python."""
    rows, log = _round_trip(host, build_fmus, travelling_fmus, tmp_path_factory.mktemp("reference"),
                            {"INVDYN_FMU_PYTHON": sys.executable})
    assert _runs_on(log) == sys.executable
    speed = {m: rows[m][:, 1 + output_names(job_for(travelling_fmus[m], 1, 1)).index("v")] for m in rows}
    # the round trip closes: the forward model driven by the inverse's inputs has the inverse's
    # speed, within tests/test_roundtrip.py's SPEED_TOL (a quarter of the +-2 km/h band)
    assert np.abs(speed[FORWARD] - speed[INVERSE]).max() < 0.5 / 3.6
    assert speed[INVERSE].max() > 30 / 3.6  # it drove: ECE-15 reaches 32 km/h in the first 120 s
    return rows


def _same_numbers(rows, reference):
    worst = 0.0
    for model, ref in reference.items():
        assert rows[model].shape == ref.shape, model
        np.testing.assert_allclose(rows[model], ref, rtol=RTOL, atol=0, err_msg=model)
        worst = max(worst, float(np.max(np.abs(rows[model] - ref) / np.maximum(np.abs(ref), 1e-300))))
    return worst


def test_round_trip_with_only_INVDYN_FMU_PYTHON(foreign_python, host, build_fmus, travelling_fmus,
                                                 reference, tmp_path):
    """One variable is enough: the FMU derives the second installation's libpython itself."""
    rows, log = _round_trip(host, build_fmus, travelling_fmus, tmp_path, {"INVDYN_FMU_PYTHON": str(foreign_python)})
    assert _runs_on(log) == str(foreign_python)
    print(f"INVDYN_FMU_PYTHON={foreign_python}: max relative difference from the build environment "
          f"{_same_numbers(rows, reference):g}")


def test_round_trip_with_python3_on_PATH(foreign_python, host, build_fmus, travelling_fmus, reference,
                                          tmp_path):
    """No variable at all, the recorded Python gone: the first python3 on PATH runs the FMUs."""
    rows, log = _round_trip(host, build_fmus, travelling_fmus, tmp_path, {"PATH": f"{foreign_python.parent}:/usr/bin:/bin"})
    assert _runs_on(log) == str(foreign_python.parent / "python3")
    assert "3. the Python recorded at build time" in log and "does not exist" in log  # it is gone
    print(f"python3 on PATH ({foreign_python.parent}): max relative difference from the build environment "
          f"{_same_numbers(rows, reference):g}")


@pytest.fixture(scope="module")
def python_without_numba(tmp_path_factory) -> Path:
    """A venv with numpy and scipy (the build environment's, linked in) and no numba, of the
    second installation where it is the build's CPython version, else of the build's own."""
    base = Path(sys.base_prefix) / "bin" / f"python{sys.version_info[0]}.{sys.version_info[1]}"
    if FOREIGN_PYTHON.exists() and _facts(FOREIGN_PYTHON)["version"] == "%d.%d" % sys.version_info[:2]:
        base = FOREIGN_PYTHON
    env_dir = tmp_path_factory.mktemp("no_numba") / "env"
    subprocess.run([str(base), "-m", "venv", "--without-pip", str(env_dir)], check=True)
    python = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())
    ours = Path(sysconfig.get_path("purelib"))
    for entry in ours.iterdir():
        if entry.name.split("-")[0].split(".")[0] in ("numpy", "scipy"):
            (site / entry.name).symlink_to(entry)
    return python


def test_missing_numba_is_one_clear_message(host, travelling_fmus, python_without_numba, tmp_path):
    """Every candidate is refused: fmi2Instantiate fails (NULL, the host's own error exit, no
    crash) with one fmi2Error message that lists each candidate and why, names numba and gives
    the command that installs it into the Python found; no traceback (debug logging off)."""
    job = job_for(travelling_fmus[INVERSE], 0.2, 0.1)
    env = {"INVDYN_FMU_PYTHON": str(python_without_numba), "FMI2_HOST_LOGGING": "0"}
    proc = run_c_host(host, [job], tmp_path, env=env, timeout=120)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])  # not a signal
    assert "fmi2Instantiate returned NULL" in proc.stderr
    errors = [m for m in proc.stderr.split("LOG [")[1:] if m.split()[1] == "3"]
    assert len(errors) == 1, proc.stderr
    message = errors[0]
    for fragment in ("no Python on this machine can run this FMU", "1. the host's own Python",
                     f"2. $INVDYN_FMU_PYTHON {python_without_numba}", "numba>=0.59 not installed",
                     f"install with: {python_without_numba} -m pip install 'numba>=0.59'",
                     "3. the Python recorded at build time", "does not exist",
                     "4. python3 on $PATH: PATH is not set"):
        assert fragment in message, (fragment, message)
    assert "'numpy>=" not in message and "'scipy>=" not in message  # those are there: not installed again
    assert "Traceback" not in proc.stderr
    print(message)


def test_python_host_without_numba_is_one_clear_message(travelling_fmus, tmp_path):
    """A Python host (fmpy) whose own Python lacks numba: fmi2Instantiate fails with the same kind
    of message (the host's Python, the package, the install command) and no traceback."""
    env_dir = tmp_path / "host"
    venv.EnvBuilder(with_pip=False, symlinks=True).create(env_dir)
    site = Path(sysconfig.get_path("purelib", vars={"base": str(env_dir)}))
    for entry in Path(sysconfig.get_path("purelib")).iterdir():  # the build environment but numba
        if not entry.name.startswith("numba"):
            (site / entry.name).symlink_to(entry)
    python = env_dir / "bin" / "python"
    script = (f"from fmpy import simulate_fmu\ntry:\n    simulate_fmu({str(travelling_fmus[INVERSE])!r}, "
              "stop_time=0.2, step_size=0.1)\nexcept Exception as exc:\n    print('FAILED', exc)\n")
    proc = subprocess.run([str(python), "-c", script], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0 and "FAILED Failed to instantiate" in proc.stdout, (proc.stdout, proc.stderr[-3000:])
    assert f"the host's own Python ({python}) cannot run {INVERSE}: numba>=0.59 not installed" in proc.stderr
    assert f"install with: {python} -m pip install 'numba>=0.59'" in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr


def test_compiled_code_for_another_cpu_is_cached_once(foreign_python, host, travelling_fmus, tmp_path):
    """numba's cache in the FMU is for the build machine's CPU: on another one (numba told so with
    NUMBA_CPU_NAME=generic) the first run says so once and compiles into
    $XDG_CACHE_HOME/invdyn/numba/<GUID>; the second run loads it and is much faster."""
    job = job_for(travelling_fmus[INVERSE], 0.2, 0.1)
    cache = tmp_path / "xdg_cache"
    env = {"INVDYN_FMU_PYTHON": str(foreign_python), "NUMBA_CPU_NAME": "generic",
           "XDG_CACHE_HOME": str(cache), "FMI2_HOST_LOGGING": "0"}
    seconds, logs = [], []
    for _ in range(2):
        start = time.perf_counter()
        proc = run_c_host(host, [job], tmp_path, "1", env=env, timeout=600)  # one run each
        seconds.append(time.perf_counter() - start)
        assert proc.returncode == 0, proc.stderr[-3000:]
        logs.append(proc.stderr)
    folder = cache / "invdyn" / "numba" / job.md.guid.strip("{}")
    assert logs[0].count("does not fit this machine") == 1 and "CPU generic here" in logs[0], logs[0]
    assert str(folder) in logs[0] and "compiles it once" in logs[0]
    assert "does not fit" not in logs[1], logs[1]  # said once; the debug message is off
    assert list(folder.glob("invdyn/**/__pycache__/*.nbi"))      # the engine, in invdyn/generated
    assert seconds[1] < seconds[0] / 2, seconds
    print(f"another CPU: first run {seconds[0]:.1f} s (compiles), second run {seconds[1]:.1f} s (loads)")


def test_runtime_statement_names_order_and_versions(build_fmus, travelling_fmus):
    """python_runtime.txt and the README say the same: the supported versions, the needs, and the
    discovery order as the export layer implements it (build_fmus.PYTHON_DISCOVERY)."""
    import zipfile

    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Running the FMUs in other FMI hosts", 1)[1].split("\n## ", 1)[0]
    flat = " ".join(section.split())
    with zipfile.ZipFile(travelling_fmus[INVERSE]) as fmu:
        note = " ".join(fmu.read("resources/python_runtime.txt").decode().split())
    for statement in (build_fmus.python_support(), build_fmus.runtime_needs(), *build_fmus.PYTHON_DISCOVERY):
        assert statement in flat, statement
        assert statement in note, statement
    positions = [flat.index(item) for item in build_fmus.PYTHON_DISCOVERY]
    assert positions == sorted(positions)
