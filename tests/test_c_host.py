"""Every FMU in a C host: ``tests/c_host/fmi2_host.c`` loads the binaries as third-party C
tools do (dlopen RTLD_NOW | RTLD_LOCAL, no Python in the process, an empty environment), and
its numbers are compared with fmpy's on the same FMU; then exit status, memory over repeated
instantiate/free, the FMI state machine and the Python-location settings of the export
layer (``fmi_export/``)."""
from __future__ import annotations

import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2Error
from fmpy.validation import validate_fmu

from _hosts import compile_host, fmpy_rows, job_for, output_names, parse_rows, run_c_host

COMPARE_TIME = 120.0
"""Simulated time of the host comparison [s]: two minutes of the default experiment cover
launch, gear changes and braking on NEDC, at a few seconds of test time..."""
MAX_STEPS = 1200
"""... and at most this many steps, for an FMU with a finer default step."""


@pytest.fixture(scope="module")
def host(build_fmus, tmp_path_factory) -> Path:
    return compile_host(tmp_path_factory.mktemp("c_host"), build_fmus.c_compiler())


@pytest.fixture(scope="module")
def comparison_jobs(fmu_paths, build_fmus):
    """A job per FMU over COMPARE_TIME at its default step; a forward FMU gets, step by step,
    the outputs of its inverse partner (fmpy run) that feed its inputs."""
    jobs, reference = {}, {}
    partner = {fwd: inv for inv, fwd in build_fmus.fmu_pairs(fmu_paths)}
    for model in sorted(fmu_paths, key=lambda m: m in partner):  # inverse ones first
        step = build_fmus.SPECS[model].default_experiment[2]
        stop = min(COMPARE_TIME, MAX_STEPS * step)
        inputs = None
        if model in partner:  # on its partner's grid, one input value per step
            inv = jobs[partner[model]]
            step, stop = inv.step, inv.stop
            names = output_names(inv)
            rows = reference[partner[model]]
            inputs = {name: rows[:-1, 1 + names.index(name)]
                      for name in build_fmus.connections(partner[model], model)}
        jobs[model] = job_for(fmu_paths[model], stop, step, inputs)
        reference[model] = fmpy_rows(jobs[model])
    return jobs, reference


def test_c_host_matches_fmpy(host, comparison_jobs, tmp_path):
    """Both runs in the C host equal fmpy's to 1e-9 relative: the same Python code and the
    same libraries compute them, only the host differs (measured here: identical)."""
    jobs, reference = comparison_jobs
    proc = run_c_host(host, list(jobs.values()), tmp_path)
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-1000:], proc.stderr[-3000:])
    rows = parse_rows(proc.stdout)
    worst = 0.0
    # outputs that are all zero, or that never move, would make this comparison vacuous
    assert any(np.ptp(ref[:, 1:], axis=0).max() > 0 for ref in reference.values())
    for model, ref in reference.items():
        assert np.abs(ref[:, 1:]).max() > 0, f"{model}: every output is 0"
        for run in (1, 2):
            got = rows[(model, run)]
            assert got.shape == ref.shape, (model, run)
            np.testing.assert_allclose(got, ref, rtol=1e-9, atol=0, err_msg=f"{model} run {run}")
            scale = np.maximum(np.abs(ref), np.finfo(float).tiny)
            worst = max(worst, float(np.max(np.abs(got - ref) / scale)))
    print(f"C host vs fmpy: max relative difference {worst:g} over {len(reference)} FMUs")


SHORT_CYCLE = "time,speed\n0,0\n8,0\n14,20\n20,20\n26,0\n34,0\n"
"""A 34 s drive cycle [s, km/h] (rest, launch, cruise, stop) for the many short runs below:
an inverse FMU solves its whole cycle at initialisation, which on NEDC would dominate them."""


def _short_jobs(fmu_paths, build_fmus, folder: Path):
    """Every FMU, two default steps (enough to import numpy and scipy and step each FMU); a
    drive cycle parameter (String ``cycle``) gets SHORT_CYCLE."""
    cycle = Path(folder) / "short_cycle.csv"
    cycle.write_text(SHORT_CYCLE)
    jobs = []
    for model, path in fmu_paths.items():
        step = build_fmus.SPECS[model].default_experiment[2]
        job = job_for(path, 2 * step, step)
        job.sets += [("string", v.valueReference, str(cycle)) for v in job.md.modelVariables
                     if v.name == "cycle" and v.type == "String" and v.causality == "parameter"]
        jobs.append(job)
    return jobs


RUNS = 30


def test_c_host_exits_cleanly_every_time(host, fmu_paths, build_fmus, tmp_path):
    """30 processes, each loading every FMU and running each once (instantiate, initialise,
    one step, terminate, free), all exit 0. pythonfmu's own library aborted at exit in 20 of
    20 runs once scipy was imported (DESIGN.md); 30 runs make a 1-in-10 failure show up with
    probability 96% (1 - 0.9^30); they run on all cores."""
    jobs = _short_jobs(fmu_paths, build_fmus, tmp_path)

    def one(k):
        workdir = tmp_path / f"run{k}"
        workdir.mkdir()
        return run_c_host(host, jobs, workdir, "1")

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        procs = list(pool.map(one, range(RUNS)))
    codes = [p.returncode for p in procs]
    assert codes.count(0) == RUNS, (codes, next(p.stderr[-3000:] for p in procs if p.returncode))
    assert all(p.stdout.rstrip().endswith("DONE") for p in procs)
    print(f"C host: {codes.count(0)} of {len(codes)} runs exited 0")


def _rss(stdout: str) -> dict[tuple[str, int], int]:
    out = {}
    for line in stdout.splitlines():
        if line.startswith("RSS "):
            _, model, cycle, kb = line.split()
            out[(model, int(cycle))] = int(kb)
    return out


CYCLES = 200
GROWTH_LIMIT_KB = 1024
"""Allowed resident-memory growth from cycle 20 to cycle 200 [kB]. A slave that is never
freed keeps its ~60 variables with their closures, ~30 kB (more with results): 180 leaked
slaves would add several MB. Measured here without a leak: below 50 kB."""


def test_no_memory_growth_over_instantiate_free_cycles(host, fmu_paths, build_fmus, tmp_path):
    """200 instantiate/setup/enter-initialisation/free cycles of every FMU, and 200 complete
    cycles (initialise, step, terminate) of the FMUs with inputs, whose initialisation is
    cheap (an inverse FMU solves its whole cycle at initialisation)."""
    jobs = _short_jobs(fmu_paths, build_fmus, tmp_path)
    proc = run_c_host(host, jobs, tmp_path, str(CYCLES), "noinit")
    assert proc.returncode == 0, proc.stderr[-3000:]
    with_inputs = [job for job in jobs if any(v.causality == "input" for v in job.md.modelVariables)]
    assert with_inputs, "no FMU with inputs"
    proc_full = run_c_host(host, with_inputs, tmp_path, str(CYCLES))
    assert proc_full.returncode == 0, proc_full.stderr[-3000:]
    report = []
    for what, stdout, checked in (("instantiate/free", proc.stdout, jobs),
                                  ("full", proc_full.stdout, with_inputs)):
        rss = _rss(stdout)
        for job in checked:
            growth = rss[(job.model, CYCLES)] - rss[(job.model, CYCLES // 10)]
            report.append(f"{job.model} {what}: {growth:+d} kB")
            assert growth < GROWTH_LIMIT_KB, report
    print("RSS growth, cycle 20 -> 200: " + "; ".join(report))


def test_stock_pythonfmu_binary_fails_in_the_c_host(host, fmu_paths, tmp_path):
    """The C host does detect a loader that cannot work there: with pythonfmu's own binary in
    place of ours it fails (undefined Py* symbols), so the checks above can fail."""
    import pythonfmu

    model = sorted(fmu_paths)[0]
    job = job_for(fmu_paths[model], 0.2, 0.1)
    broken = tmp_path / "broken"
    shutil.copytree(job.unzipdir, broken)
    stock = Path(pythonfmu.__file__).parent / "resources" / "binaries" / "linux64" / "libpythonfmu-export.so"
    shutil.copy2(stock, broken / "binaries" / "linux64" / f"{model}.so")
    job.unzipdir = broken
    proc = run_c_host(host, [job], tmp_path)
    assert proc.returncode != 0
    assert "undefined symbol" in proc.stderr, proc.stderr[-2000:]


def _run_with(host, fmu_paths, tmp_path, env):
    import subprocess

    model = sorted(fmu_paths)[0]
    job = job_for(fmu_paths[model], 0.2, 0.1)
    jobfile = tmp_path / "job.txt"
    jobfile.write_text("\n".join(job.lines()) + "\n")
    return subprocess.run([str(host), str(jobfile)], env=env, capture_output=True, text=True, timeout=120)


def _warnings(stderr: str) -> list[str]:
    return [m for m in stderr.split("LOG [")[1:] if m.split()[1] == "1"]


def test_wrong_INVDYN_FMU_PYTHON_is_skipped_with_a_warning(host, fmu_paths, tmp_path):
    """The variable is read, and a candidate that cannot work is checked before it is started:
    a Python that does not exist is skipped, with a warning that says why and what runs instead
    (the Python recorded at build time), even with debug logging off."""
    import sys

    proc = _run_with(host, fmu_paths, tmp_path, {"INVDYN_FMU_PYTHON": "/nonexistent/bin/python",
                                                  "FMI2_HOST_LOGGING": "0"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    warning = next(m for m in _warnings(proc.stderr) if "INVDYN_FMU_PYTHON cannot run" in m)
    assert "/nonexistent/bin/python: does not exist" in warning, warning
    assert f"using {sys.executable} instead" in warning, warning


def test_wrong_INVDYN_FMU_LIBPYTHON_is_a_clear_error(host, fmu_paths, tmp_path):
    """The expert override replaces the libpython found: a wrong one is an FMI error, not a crash."""
    proc = _run_with(host, fmu_paths, tmp_path, {"INVDYN_FMU_LIBPYTHON": "/nonexistent/libpython3.so"})
    assert proc.returncode == 2, (proc.returncode, proc.stderr)  # the host's own error exit
    assert "fmi2Instantiate returned NULL" in proc.stderr and "cannot load libpython" in proc.stderr, proc.stderr
    assert "INVDYN_FMU_LIBPYTHON" in proc.stderr


def test_environment_without_the_packages_is_skipped(host, fmu_paths, tmp_path):
    """INVDYN_FMU_PYTHON selects the environment, and each candidate is checked in a subprocess
    before one is started: an empty virtual environment of the same Python (no numpy) is skipped
    with the packages it lacks and the command that installs them; the next candidate runs."""
    import sys
    import venv

    venv.EnvBuilder(with_pip=False, symlinks=True).create(tmp_path / "empty")
    python = tmp_path / "empty" / "bin" / Path(sys.executable).name
    proc = _run_with(host, fmu_paths, tmp_path, {"INVDYN_FMU_PYTHON": str(python)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    warning = next(m for m in _warnings(proc.stderr) if "INVDYN_FMU_PYTHON cannot run" in m)
    assert "numpy>=1.24 not installed" in warning and "numba>=0.59 not installed" in warning, warning
    assert f"install with: {python} -m pip install 'numpy>=1.24' 'scipy>=1.10' 'numba>=0.59'" in warning
    assert "Traceback" not in proc.stderr


def test_c_host_gets_the_traceback_with_logging_off(host, fmu_paths, tmp_path):
    """In a C host a Python exception reaches the FMI logger as fmi2Error with its traceback
    even with debug logging off (only a Python host gets it on stderr instead)."""
    for model, path in fmu_paths.items():
        job = job_for(path, 0.2, 0.1)
        param = next(v for v in job.md.modelVariables if v.causality == "parameter"
                     and v.type == "Real" and v.max is not None)
        job.sets = [("real", param.valueReference, [float(param.max) + 10 * abs(float(param.max)) + 1])]
        jobfile = tmp_path / f"{model}.txt"
        jobfile.write_text("\n".join(job.lines()) + "\n")
        import subprocess

        proc = subprocess.run([str(host), str(jobfile)], env={"FMI2_HOST_LOGGING": "0"},
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "fmi2ExitInitializationMode returned 3" in proc.stderr, proc.stderr
        logged = [line for line in proc.stderr.split("LOG [")[1:] if line.split()[1] == "3"]
        assert any("Traceback (most recent call last)" in m and param.name in m for m in logged), proc.stderr


def test_export_layer_uses_only_the_stable_abi(build_fmus, tmp_path):
    """Every libpython symbol that fmi2_export.c resolves with RESOLVE(...) is declared by
    Python.h under Py_LIMITED_API = 3.10: one binary serves every CPython from 3.10 on (the two
    optional flags it looks up without RESOLVE are not in the stable ABI, and may be missing)."""
    import re
    import subprocess
    import sysconfig

    source = (Path(__file__).resolve().parents[1] / "fmi_export" / "fmi2_export.c").read_text()
    symbols = re.findall(r'RESOLVE\(\w+, "(\w+)"\)', source)
    assert "Py_InitializeEx" in symbols and "_Py_NoneStruct" in symbols and len(symbols) > 15
    include = Path(sysconfig.get_paths()["include"])
    if not (include / "Python.h").exists():
        pytest.skip(f"no Python headers in {include}")
    check = tmp_path / "limited.c"
    check.write_text("#include <Python.h>\nvoid *used[] = {\n"
                     + "".join(f"    (void *)&{name},\n" for name in symbols) + "};\n")
    cc = build_fmus.c_compiler().split()
    proc = subprocess.run([*cc, "-fsyntax-only", "-std=c99", "-Wno-deprecated-declarations",
                           "-DPy_LIMITED_API=0x030A0000", f"-I{include}", str(check)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    # and the check can fail: PyRun_String, used before, is not in the limited API
    check.write_text("#include <Python.h>\nvoid *used = (void *)&PyRun_String;\n")
    proc = subprocess.run([*cc, "-fsyntax-only", "-std=c99", "-DPy_LIMITED_API=0x030A0000",
                           f"-I{include}", str(check)], capture_output=True, text=True)
    assert proc.returncode != 0


# --------------------------------------------------------------------------- FMI compliance

def test_every_fmu_validates_and_declares_no_direct_feedthrough(fmu_paths):
    for model, path in fmu_paths.items():
        assert not validate_fmu(str(path)), model
        md = read_model_description(str(path))
        assert md.coSimulation.canHandleVariableCommunicationStepSize
        start, stop, step = (float(x) for x in (md.defaultExperiment.startTime,
                                                md.defaultExperiment.stopTime,
                                                md.defaultExperiment.stepSize))
        assert 0 < step <= stop - start, model
        assert all(u.dependencies == [] for u in md.outputs), model
        for v in md.modelVariables:  # the combinations FMI 2.0 allows (table in 2.2.7)
            assert (v.causality, v.variability, v.initial) in {
                ("parameter", "fixed", "exact"), ("parameter", "tunable", "exact"),
                ("input", "continuous", "exact"), ("input", "discrete", "exact"),
                ("output", "continuous", "calculated"), ("output", "discrete", "calculated"),
            }, (model, v.name, v.causality, v.variability, v.initial)


_LOGGERS = []
"""Every logger handed to fmpy's logger proxy, kept alive: the proxy keeps a global pointer to
the last one it wrapped, which a later fmpy instance with default callbacks would call."""


class _Logged:
    """An fmpy instance with debug logging on, collecting the FMI log."""

    def __init__(self, path, guid=None):
        from fmpy import extract

        self.md = read_model_description(str(path))
        self.messages = []
        self.fmu = FMU2Slave(guid=guid or self.md.guid, unzipDirectory=extract(str(path)),
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="x")
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}

    def instantiate(self):
        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
        from ctypes import byref

        from fmpy.logging import addLoggerProxy

        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = fmi2CallbackLoggerTYPE(
            lambda env, name, status, cat, msg: self.messages.append((status, msg.decode())))
        addLoggerProxy(byref(self.callbacks))
        _LOGGERS.append(self.callbacks)
        self.fmu.instantiate(callbacks=self.callbacks, loggingOn=True)
        return self

    def errors(self):
        return "\n".join(m for s, m in self.messages if s == fmi2Error)


def test_wrong_guid_is_refused(fmu_paths):
    model = sorted(fmu_paths)[0]
    inst = _Logged(fmu_paths[model], guid="{00000000-0000-0000-0000-000000000000}")
    with pytest.raises(Exception, match="Failed to instantiate"):
        inst.instantiate()
    assert "does not match" in inst.errors()


def _expect_error(call, inst, fragment):
    with pytest.raises(FMICallException) as info:
        call()
    assert info.value.status == fmi2Error
    assert fragment in inst.errors(), inst.messages


def test_calls_in_the_wrong_state_are_errors(fmu_paths):
    """Every FMU: each misuse is fmi2Error with a reason, and the instance survives."""
    for model, path in fmu_paths.items():
        inst = _Logged(path).instantiate()
        fmu = inst.fmu
        _expect_error(lambda: fmu.doStep(0.0, 0.1), inst, "not allowed in state 'instantiated'")
        _expect_error(lambda: fmu.exitInitializationMode(), inst, "not allowed")
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        _expect_error(lambda: fmu.enterInitializationMode(), inst, "not allowed in state 'initialization mode'")
        fmu.exitInitializationMode()
        output = next(v for v in inst.md.modelVariables if v.causality == "output" and v.type == "Real")
        _expect_error(lambda: fmu.setReal([output.valueReference], [1.0]), inst, "cannot be set")
        _expect_error(lambda: fmu.getReal([10 ** 6]), inst, "no variable has value reference")
        _expect_error(lambda: fmu.getFMUState(), inst, "canGetAndSetFMUstate is false")
        fmu.reset()  # back to a working instance
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fixed = next(v for v in inst.md.modelVariables if v.causality == "parameter"
                     and v.variability == "fixed" and v.type == "Real")
        _expect_error(lambda: fmu.setReal([fixed.valueReference], [1.0]), inst, "fixed")
        fmu.reset()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 0.1)
        fmu.terminate()
        _expect_error(lambda: fmu.doStep(0.1, 0.1), inst, "not allowed in state 'terminated'")
        fmu.fmi2FreeInstance(fmu.component)


def test_reset_reproduces_the_first_run(fmu_paths, build_fmus):
    for model, path in fmu_paths.items():
        inst = _Logged(path).instantiate()
        fmu, outputs = inst.fmu, [v.valueReference for v in inst.md.modelVariables
                                  if v.causality == "output" and v.type == "Real"]
        runs = []
        for _ in range(2):
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            for k in range(5):
                fmu.doStep(k * 0.1, 0.1)
            runs.append(fmu.getReal(outputs))
            fmu.reset()
        assert runs[0] == runs[1], model
        fmu.fmi2FreeInstance(fmu.component)


def test_python_exception_is_fmi2error_with_traceback(fmu_paths):
    """A failing slave: fmi2Error (not fmi2Fatal), the traceback in the FMI log, and the
    instance can be reset and run."""
    for model, path in fmu_paths.items():
        inst = _Logged(path).instantiate()
        fmu = inst.fmu
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        param = next(v for v in inst.md.modelVariables if v.causality == "parameter"
                     and v.type == "Real" and v.max is not None)
        fmu.setReal([param.valueReference], [float(param.max) + 10 * abs(float(param.max)) + 1])
        _expect_error(fmu.exitInitializationMode, inst, "Traceback (most recent call last)")
        assert param.name in inst.errors()
        fmu.reset()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 0.1)
        fmu.fmi2FreeInstance(fmu.component)


def test_instances_side_by_side(fmu_paths):
    """Two live instances of every FMU, stepped in turn, keep separate states: equal results,
    and unchanged by the other's steps (checked against a third instance run alone)."""
    for model, path in fmu_paths.items():
        pair = [_Logged(path).instantiate() for _ in range(2)]
        outputs = [v.valueReference for v in pair[0].md.modelVariables
                   if v.causality == "output" and v.type == "Real"]
        for inst in pair:
            inst.fmu.setupExperiment(startTime=0.0)
            inst.fmu.enterInitializationMode()
            inst.fmu.exitInitializationMode()
        for k in range(20):  # interleaved: each step of one between two of the other
            for inst in pair:
                inst.fmu.doStep(k * 0.1, 0.1)
        together = [inst.fmu.getReal(outputs) for inst in pair]
        for inst in pair:
            inst.fmu.fmi2FreeInstance(inst.fmu.component)
        alone = _Logged(path).instantiate()
        alone.fmu.setupExperiment(startTime=0.0)
        alone.fmu.enterInitializationMode()
        alone.fmu.exitInitializationMode()
        for k in range(20):
            alone.fmu.doStep(k * 0.1, 0.1)
        assert together[0] == together[1] == alone.fmu.getReal(outputs), model
        alone.fmu.fmi2FreeInstance(alone.fmu.component)


def test_python_children_exit_cleanly(fmu_paths, build_fmus, tmp_path):
    """fmpy processes that ran every FMU leave through normal interpreter finalisation with
    status 0. With pythonfmu's library most children of one script here aborted at exit
    (DESIGN.md), though children of this script exited 0 also with it (6 of 6, measured):
    a regression guard for the exit path in a Python host, not a reproduction."""
    import subprocess
    import sys

    jobs = _short_jobs(fmu_paths, build_fmus, tmp_path)
    script = "\n".join([
        "from fmpy import simulate_fmu",
        *(f"simulate_fmu({str(fmu_paths[job.model])!r}, stop_time={job.stop!r}, step_size={job.step!r}, "
          f"start_values={ {'cycle': values for kind, _, values in job.sets if kind == 'string'}!r})"
          for job in jobs),
        "print('DONE')",
    ])
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}

    def one(k):
        return subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=300)

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        procs = list(pool.map(one, range(6)))
    assert [p.returncode for p in procs] == [0] * 6, next(p.stderr[-2000:] for p in procs if p.returncode)
    assert all("DONE" in p.stdout for p in procs)


def test_a_fit_python_is_probed_once_until_its_packages_change(build_fmus, tmp_path):
    """The probe keeps a fit verdict (it imports numpy, scipy and numba to give it: about 0.6 s
    of every C host's start) and prints it again from the kept file; a change of a needed
    package's installed metadata (an upgrade, here its stamp) makes it probe again. An unfit
    verdict is never kept."""
    import importlib.metadata
    import subprocess
    import sys

    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))

    def probe():
        proc = subprocess.run([sys.executable, "-I", str(build_fmus.PYTHON_PROBE), *build_fmus._probe_arguments()],
                              env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    first = probe()
    assert first.splitlines()[-1] == "fit"
    kept = list((tmp_path / "cache" / "invdyn" / "probe").glob("*.txt"))
    assert len(kept) == 1 and kept[0].read_text() == first
    kept[0].write_text(first + "marker\n")             # what a second probe prints comes from there
    assert probe() == first + "marker\n"
    numpy_info = importlib.metadata.distribution("numpy")._path
    stamp = os.stat(numpy_info)
    try:
        os.utime(numpy_info, ns=(stamp.st_atime_ns, stamp.st_mtime_ns + 1_000_000_000))
        assert probe() == first                         # probed again, not the kept file
    finally:
        os.utime(numpy_info, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    before = sorted((tmp_path / "cache" / "invdyn" / "probe").glob("*.txt"))
    unfit = subprocess.run([sys.executable, "-I", str(build_fmus.PYTHON_PROBE), "3.10-3.13", "numpy>=999"],
                           env=env, capture_output=True, text=True, timeout=300).stdout
    assert "unfit" in unfit.splitlines() and "fit" not in unfit.splitlines()
    assert sorted((tmp_path / "cache" / "invdyn" / "probe").glob("*.txt")) == before      # not kept
