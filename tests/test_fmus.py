"""The FMUs through fmpy: valid descriptions that match the spec tables, the inverse FMU
agreeing with the in-process simulation, the forward FMU agreeing with its stepper, and
errors that reach the host's log without taking the host down.

Everything runs in this process (pythonfmu + fmpy work in one Python process); the two
tests that need a fresh process check its exit status.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2Error, fmi2Fatal
from fmpy.simulation import instantiate_fmu
from fmpy.validation import validate_fmu

from invdyn import fmu_spec
from invdyn.cycles import BUILTIN, load_cycle
from invdyn.fmu_spec import FORWARD, INVERSE, SI_UNITS, values_from_params
from invdyn.registry import SPECS
from invdyn.results import INVERSE_OUTPUTS, sample
from invdyn.sp import SPParams

INV = INVERSE.model_identifier
FWD = FORWARD.model_identifier

# FMU and in-process results come from the same arithmetic on the same grid (the FMU only reads
# the result off), so they agree to round-off. 1e-12 of each quantity's range leaves room for a
# host whose communication times t + h differ from the grid by an ulp; a real difference in
# the computation (other parameters, other cycle, other grid) is orders of magnitude larger.
RTOL_READ_OFF = 1e-12


# --------------------------------------------------------------------------- helpers

class Instance:
    """One FMU instance driven call by call through fmpy, its log messages collected.

    Debug logging is on: pythonfmu forwards no message at all, errors included, without it.
    """

    def __init__(self, path: Path, unzipdir: Path, name: str = "instance"):
        self.md = read_model_description(str(path))
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.messages: list[tuple[int, str, str]] = []
        self.fmu = instantiate_fmu(str(unzipdir), self.md, "CoSimulation", debug_logging=True,
                                   logger=self._log)

    def _log(self, env, instance, status, category, message):
        self.messages.append((status, (category or b"").decode(), message.decode()))

    def set(self, **values):
        for name, value in values.items():
            v = self.vars[name]
            setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
                      "String": self.fmu.setString}[v.type]
            setter([v.valueReference], [value])

    def get(self, *names) -> dict:
        out = {}
        for name in names:
            v = self.vars[name]
            getter = {"Real": self.fmu.getReal, "Integer": self.fmu.getInteger}[v.type]
            out[name] = getter([v.valueReference])[0]
        return out

    def initialize(self, start_time=0.0, **parameters):
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        self.set(**parameters)
        self.fmu.exitInitializationMode()

    def errors(self) -> list[str]:
        return [m for status, _, m in self.messages if status == fmi2Error]


@pytest.fixture
def unzipped(fmu_paths, tmp_path):
    """Model identifier -> a fresh extraction of that FMU."""
    return {model: Path(extract(str(path), unzipdir=str(tmp_path / model)))
            for model, path in fmu_paths.items()}


def _simulate_logged(path, **kwargs):
    """simulate_fmu with debug logging into a list: (result or exception, messages)."""
    messages = []

    def log(env, instance, status, category, message):
        messages.append((status, message.decode()))

    try:
        result = simulate_fmu(str(path), debug_logging=True, logger=log, **kwargs)
    except FMICallException as exc:
        return exc, messages
    return result, messages


@pytest.fixture(scope="module")
def nedc_reference():
    """The in-process inverse simulation of NEDC with the default parameters."""
    from invdyn.inverse import simulate_inverse

    return simulate_inverse(load_cycle("NEDC"), SPParams(), a=5.0, dt=0.1)


# --------------------------------------------------------------------------- the descriptions

@pytest.mark.parametrize("model", sorted(SPECS))
def test_fmu_validates(fmu_paths, model):
    assert not validate_fmu(str(fmu_paths[model]))


def test_every_fmu_in_fmu_src_is_built(fmu_paths, build_fmus):
    assert sorted(fmu_paths) == sorted(p.stem for p in build_fmus.discover())
    assert sorted(fmu_paths) == sorted(SPECS)
    for model, path in fmu_paths.items():
        assert path.name == f"{model}.fmu"


@pytest.mark.parametrize("model", sorted(SPECS))
def test_description_matches_spec(fmu_paths, model):
    spec = SPECS[model]
    md = read_model_description(str(fmu_paths[model]))
    assert md.coSimulation.modelIdentifier == model
    assert md.coSimulation.canHandleVariableCommunicationStepSize
    assert md.description == spec.description
    variables = md.modelVariables
    assert [v.name for v in variables] == [v.name for v in spec.variables]
    for v, s in zip(variables, spec.variables):
        assert v.description, v.name
        assert (v.causality, v.variability, v.type) == (s.causality, s.variability, s.type), v.name
        if v.type == "Real":
            assert v.unit and v.unit == s.unit, v.name
        assert (v.min is None) == (s.min is None) and (v.max is None) == (s.max is None), v.name
        if s.min is not None:
            assert float(v.min) == s.min, v.name
        if s.max is not None:
            assert float(v.max) == s.max, v.name
        if s.start is None:
            assert v.start is None and v.initial == "calculated", v.name
        elif v.type == "Real":
            assert float(v.start) == s.start, f"{v.name}: start does not round-trip"  # 17 digits
        else:
            assert type(s.start)(v.start) == s.start, v.name
    assert {u.name for u in md.unitDefinitions} == set(spec.units)
    for unit in md.unitDefinitions:
        base = unit.baseUnit
        exponents = {b: getattr(base, b) for b in fmu_spec.BASE_UNITS if getattr(base, b)}
        assert exponents == SI_UNITS[unit.name], unit.name
        assert (base.factor, base.offset) == (1.0, 0.0), unit.name
    assert [u.variable.name for u in md.outputs] == [v.name for v in spec.outputs]
    assert [u.variable.name for u in md.initialUnknowns] == [v.name for v in spec.outputs]
    ex = md.defaultExperiment
    assert tuple(float(x) for x in (ex.startTime, ex.stopTime, ex.stepSize)) == spec.default_experiment


def test_inverse_default_experiment_is_nedc():
    assert INVERSE.default_experiment == (0.0, 1180.0, 0.1)
    assert load_cycle("NEDC").duration == 1180.0


def test_parameters_cover_sp_params_and_round_trip():
    """Every SPParams field is a parameter of both FMUs; the defaults convert back exactly."""
    defaults = values_from_params(SPParams())
    for spec in (INVERSE, FORWARD):
        fed = {v.field for v in spec.parameters if v.field}
        assert fed == set(SPParams.__dataclass_fields__)
        starts = {v.name: v.start for v in spec.parameters}
        assert {k: starts[k] for k in defaults} == defaults
        assert fmu_spec.params_from_values(spec, starts) == SPParams()
    names = {v.name for v in INVERSE.parameters}
    assert {f"gear_ratio_{i}" for i in range(1, 6)} <= names
    assert {f"upshift_speed_{i}" for i in range(1, 5)} <= names
    assert {f"downshift_speed_{i}" for i in range(1, 5)} <= names
    assert INVERSE["upshift_speed_1"].unit == "m/s"
    assert INVERSE["upshift_speed_1"].start == pytest.approx(SPParams().upshift_speeds[0] / 3.6, rel=1e-15)
    assert INVERSE["fuel_density"].unit == "kg/m3"
    assert INVERSE["fuel_density"].start == pytest.approx(1000.0 * SPParams().fuel_density, rel=1e-15)


@pytest.mark.parametrize("model", sorted(SPECS))
def test_fmu_carries_package_slave_and_cycles(fmu_paths, model):
    import invdyn

    with zipfile.ZipFile(fmu_paths[model]) as zf:
        names = set(zf.namelist())
    package = Path(invdyn.__file__).parent
    for module in package.glob("*.py"):
        assert f"resources/invdyn/{module.name}" in names
    for file_name, _ in BUILTIN.values():
        assert f"resources/cycles/{file_name}" in names
    assert f"resources/{model}.py" in names
    assert "resources/_slave_support.py" in names
    assert f"binaries/linux64/{model}.so" in names


# --------------------------------------------------------------------------- the inverse FMU

def test_inverse_fmu_matches_in_process_nedc(fmu_paths, nedc_reference):
    """Default parameters, NEDC, 0.1 s steps: the FMU reproduces simulate_inverse."""
    ref = nedc_reference
    res = simulate_fmu(str(fmu_paths[INV]), stop_time=1180.0, step_size=0.1, output_interval=0.1)
    np.testing.assert_allclose(res["time"], ref.t, rtol=0, atol=1e-9)
    for name, _, _ in INVERSE_OUTPUTS:
        expected = np.asarray(getattr(ref, name))
        if name == "gear":
            np.testing.assert_array_equal(res[name], expected, err_msg=name)
        else:
            scale = max(float(np.max(np.abs(expected))), np.finfo(float).tiny)
            np.testing.assert_allclose(res[name], expected, rtol=0, atol=RTOL_READ_OFF * scale,
                                       err_msg=name)


def test_inverse_fmu_variable_steps_read_off_the_result(fmu_paths, unzipped, nedc_reference):
    """Steps that are not multiples of the grid (and change size) interpolate the result."""
    inst = Instance(fmu_paths[INV], unzipped[INV])
    names = [n for n, _, _ in INVERSE_OUTPUTS]
    inst.initialize()
    t = 0.0
    for h in [0.25, 0.05, 1.3, 0.37, 2.0, 0.01] * 20:
        inst.fmu.doStep(t, h)
        t += h
        got, want = inst.get(*names), sample(nedc_reference, t)
        for name in names:
            scale = max(float(np.max(np.abs(getattr(nedc_reference, name)))), 1.0)
            assert got[name] == pytest.approx(want[name], rel=0, abs=RTOL_READ_OFF * scale), (name, t)
    inst.fmu.terminate()
    inst.fmu.freeInstance()


@pytest.mark.parametrize("start_time", [0.0, 200.0])
def test_inverse_outputs_valid_after_initialisation(fmu_paths, unzipped, nedc_reference, start_time):
    inst = Instance(fmu_paths[INV], unzipped[INV])
    inst.initialize(start_time=start_time)
    names = [n for n, _, _ in INVERSE_OUTPUTS]
    got, want = inst.get(*names), sample(nedc_reference, start_time)
    assert got == pytest.approx(want, rel=1e-15, abs=0)
    inst.fmu.terminate()
    inst.fmu.freeInstance()


@pytest.mark.parametrize("solver", ["compiled", "walker"])
def test_inverse_fmu_parameters_reach_the_model(fmu_paths, solver):
    """Non-default a, dt, a km/h parameter, the cycle and each value of ``solver`` that setups
    set (both the one hybrid inverse now): the FMU runs what it was given."""
    from invdyn.inverse import simulate_inverse

    start_values = {"cycle": "HWFET", "a": 3.0, "dt": 0.2, "vehicle_mass": 1200.0,
                    "upshift_speed_1": 20.0 / 3.6, "solver": solver}
    res = simulate_fmu(str(fmu_paths[INV]), stop_time=300.0, step_size=0.2, output_interval=0.2,
                       start_values=start_values)
    params = SPParams().replace(vehicle_mass=1200.0, upshift_speeds=(20.0, 34.0, 53.0, 73.0))
    ref = simulate_inverse(load_cycle("HWFET"), params, a=3.0, dt=0.2)
    for name in ("v_ref", "A_eff", "fuel_mass", "distance"):
        expected = np.array([sample(ref, t)[name] for t in res["time"]])
        scale = float(np.max(np.abs(expected)))
        np.testing.assert_allclose(res[name], expected, rtol=0, atol=RTOL_READ_OFF * scale, err_msg=name)
    gears = np.array([sample(ref, t)["gear"] for t in res["time"]])
    np.testing.assert_array_equal(res["gear"], gears)


def test_relative_cycle_path_resolves_against_host_cwd(fmu_paths, tmp_path, monkeypatch):
    from invdyn.inverse import simulate_inverse

    (tmp_path / "mine.csv").write_text("# a short cycle\ntime,speed\n0,0\n10,0\n20,30\n40,30\n50,0\n60,0\n")
    monkeypatch.chdir(tmp_path)
    res = simulate_fmu(str(fmu_paths[INV]), stop_time=60.0, step_size=0.1,
                       start_values={"cycle": "mine.csv"})
    ref = simulate_inverse(load_cycle(tmp_path / "mine.csv"), SPParams())
    expected = np.array([sample(ref, t)["v_ref"] for t in res["time"]])
    np.testing.assert_allclose(res["v_ref"], expected, rtol=0, atol=RTOL_READ_OFF * 30 / 3.6)
    assert res["v_ref"].max() == pytest.approx(30 / 3.6, rel=1e-9)


# --------------------------------------------------------------------------- the forward FMU

def _input_schedule(k: int) -> tuple[float, float, int]:
    """(A_eff [m2], brake_force [N], gear) for step k of 0.1 s: idle, launch in 1st, 2nd, brake."""
    if k < 20:
        return 6.0e-6, 0.0, 0
    if k < 120:
        return 1.5e-4, 0.0, 1
    if k < 200:
        return 1.2e-4, 0.0, 2
    return 6.0e-6, 1500.0, 2


def test_forward_fmu_matches_stepper(fmu_paths, unzipped):
    from invdyn.forward import SPForwardStepper
    from invdyn.results import with_co2

    inst = Instance(fmu_paths[FWD], unzipped[FWD])
    names = [v.name for v in FORWARD.outputs]
    inst.initialize()
    stepper = SPForwardStepper(SPParams())
    stepper.reset()
    assert inst.get(*names) == pytest.approx(with_co2(stepper.outputs()), rel=1e-15, abs=0)
    h = 0.1
    for k in range(260):
        A, Fb, gear = _input_schedule(k)
        inst.set(A_eff=A, brake_force=Fb, gear=gear)
        inst.fmu.doStep(k * h, h)
        stepper.step(k * h, h, A, Fb, gear)
        want = with_co2(stepper.outputs())
        got = inst.get(*names)
        for name in names:
            assert got[name] == pytest.approx(want[name], rel=1e-12, abs=1e-300), (name, k)
    assert got["v"] > 1.0 and got["distance"] > 10.0 and got["fuel_mass"] > 0.0
    inst.fmu.terminate()
    inst.fmu.freeInstance()


def test_forward_fmu_rejects_out_of_range_input(fmu_paths, unzipped):
    inst = Instance(fmu_paths[FWD], unzipped[FWD])
    inst.initialize()
    inst.fmu.doStep(0.0, 0.1)
    inst.set(gear=7)
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(0.1, 0.1)
    assert info.value.status in (fmi2Error, fmi2Fatal)
    assert any("input gear = 7 is outside its range [0, 5]" in m for m in inst.errors()), inst.messages


# --------------------------------------------------------------------------- errors

# pythonfmu 0.7.0 returns fmi2Fatal for every Python exception (fmi2Error is not reachable from
# Python, see fmu_src/_slave_support.py); the reason is logged with status fmi2Error.
FAILED = (fmi2Error, fmi2Fatal)


def _assert_failed_in_initialisation(outcome, messages, *fragments):
    assert isinstance(outcome, FMICallException), f"simulation did not fail: {outcome!r}"
    assert outcome.function == "fmi2ExitInitializationMode"
    assert outcome.status in FAILED
    errors = [m for status, m in messages if status == fmi2Error]
    assert any(all(f in m for f in fragments) for m in errors), messages


def _still_works(path):
    res = simulate_fmu(str(path), stop_time=5.0, step_size=0.5)
    assert np.all(np.isfinite(res["v"]))


@pytest.mark.parametrize("content, line, reason", [
    ("time,speed\n0,0\n1,abc\n", 3, "non-numeric"),
    ("# header follows\ntime,speed\n0,0\n2,5\n1,7\n", 5, "time decreases"),
    ("time,velocity_mph\n0,0\n1,2\n", 1, "velocity_mph"),
])
def test_malformed_cycle_file_fails_initialisation(fmu_paths, tmp_path, content, line, reason):
    bad = tmp_path / "bad_cycle.csv"
    bad.write_text(content)
    outcome, messages = _simulate_logged(fmu_paths[INV], stop_time=10.0, start_values={"cycle": str(bad)})
    _assert_failed_in_initialisation(outcome, messages, f"{bad}:{line}", reason)
    _still_works(fmu_paths[INV])


@pytest.mark.parametrize("file_name", ["no_such_cycle.csv", "50%_of_%s%d.csv"])
def test_missing_cycle_file_fails_initialisation(fmu_paths, tmp_path, file_name):
    """The log message reaches the host verbatim, also with printf directives in it."""
    missing = tmp_path / file_name
    outcome, messages = _simulate_logged(fmu_paths[INV], stop_time=10.0, start_values={"cycle": str(missing)})
    _assert_failed_in_initialisation(outcome, messages, str(missing), "no such cycle file")
    _still_works(fmu_paths[INV])


@pytest.mark.parametrize("model", [INV, FWD])
@pytest.mark.parametrize("name, value, fragments", [
    ("vehicle_mass", 10.0, ("vehicle_mass = 10 kg", "[300, 5000] kg")),
    ("declutch_speed", 20.0, ("declutch_speed = 20 m/s", "outside its range")),
    ("upshift_speed_1", 1.0, ("invalid vehicle parameters", "downshift")),
    ("gear_ratio_3", -1.0, ("invalid vehicle parameters", "gear_ratios")),
])
def test_out_of_range_parameter_fails_initialisation(fmu_paths, model, name, value, fragments):
    outcome, messages = _simulate_logged(fmu_paths[model], stop_time=1.0, start_values={name: value})
    _assert_failed_in_initialisation(outcome, messages, *fragments)
    _still_works(fmu_paths[model])


def test_unknown_solver_fails_initialisation(fmu_paths):
    outcome, messages = _simulate_logged(fmu_paths[INV], stop_time=1.0, start_values={"solver": "rk4"})
    _assert_failed_in_initialisation(outcome, messages, "solver must be one of compiled, walker", "'rk4'")
    _still_works(fmu_paths[INV])


@pytest.mark.parametrize("name, value", [("a", 0.0), ("dt", 5.0)])
def test_out_of_range_inverse_setting_fails_initialisation(fmu_paths, name, value):
    outcome, messages = _simulate_logged(fmu_paths[INV], stop_time=1.0, start_values={name: value})
    _assert_failed_in_initialisation(outcome, messages, f"parameter {name} = {value:g} s", "outside its range")


def test_reason_goes_to_stderr_without_debug_logging(fmu_paths, tmp_path, capfd):
    """pythonfmu forwards nothing to the FMI logger unless debug logging is on."""
    missing = tmp_path / "absent.csv"
    with pytest.raises(FMICallException):
        simulate_fmu(str(fmu_paths[INV]), stop_time=1.0, start_values={"cycle": str(missing)})
    err = capfd.readouterr().err
    assert f"{missing}: no such cycle file" in err


# --------------------------------------------------------------------------- fresh processes

def test_fmu_spec_does_not_import_pythonfmu(tmp_path):
    import invdyn

    proc = subprocess.run(
        [sys.executable, "-I", "-c",
         f"import sys; sys.path.insert(0, {str(Path(invdyn.__file__).parents[1])!r}); "
         "import invdyn.registry; assert 'pythonfmu' not in sys.modules, 'pythonfmu imported'"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


# A child that has run a stock pythonfmu FMU can abort during interpreter finalisation
# ("corrupted double-linked list", SIGABRT; DESIGN.md, Known ground): a bug of pythonfmu's
# export library that no slave code can reach. The children below therefore leave with
# os._exit(0) after their last check, so their exit status reports what happened while the
# FMUs ran, not that finalisation bug.


def _run_child(script: str, cwd: Path, extra_env: dict | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(extra_env or {})
    script = textwrap.dedent(script) + "\nimport os, sys\nsys.stdout.flush()\nos._exit(0)\n"
    return subprocess.run([sys.executable, "-I", "-c", script], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_fmus_run_on_their_own_resources(fmu_paths, tmp_path):
    """Without the source tree on sys.path each FMU imports the invdyn copy it carries, also
    when an FMU run before it bound invdyn to a folder the host has deleted since."""
    proc = _run_child(f"""
        from fmpy import simulate_fmu
        for path in {[str(p) for p in fmu_paths.values()]!r}:
            res = simulate_fmu(path, stop_time=5.0, step_size=0.1)   # extracts, runs, deletes
            assert abs(res["time"][-1] - 5.0) < 1e-9
        import invdyn
        print("INVDYN", invdyn.__file__)
    """, cwd=tmp_path)
    assert proc.returncode == 0, (proc.returncode, proc.stdout, proc.stderr[-2000:])
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("INVDYN")]
    assert line and f"{os.sep}resources{os.sep}invdyn{os.sep}" in line[0], proc.stdout


def test_release_after_failed_initialisation_is_memory_safe(fmu_paths, tmp_path):
    """pythonfmu releases a failed instance twice; the slave compensates. Under Python's debug
    allocator the uncompensated double release crashes the child before it gets to the end
    (measured with the compensation removed: 10 of 10 runs); here it must get there."""
    (tmp_path / "short.csv").write_text("time,speed\n0,0\n10,0\n20,20\n30,0\n40,0\n")
    proc = _run_child(f"""
        import gc
        from fmpy import extract, read_model_description
        from fmpy.simulation import instantiate_fmu
        path = {str(fmu_paths[INV])!r}
        md = read_model_description(path)
        vr = {{v.name: v.valueReference for v in md.modelVariables}}
        unzipdir = extract(path)
        for k in range(40):
            fmu = instantiate_fmu(unzipdir, md, "CoSimulation", logger=lambda *a: None)
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.setString([vr["cycle"]], ["missing.csv" if k % 2 == 0 else "short.csv"])
            try:
                fmu.exitInitializationMode()
                fmu.doStep(0.0, 0.1)
                fmu.terminate()
            except Exception as exc:
                print("FAILED", exc)
            fmu.freeInstance()
            gc.collect()
            junk = [list(range(50)) for _ in range(20000)]
        print("DONE")
    """, cwd=tmp_path, extra_env={"PYTHONMALLOC": "debug"})
    assert proc.returncode == 0, (proc.returncode, proc.stdout, proc.stderr[-2000:])
    assert proc.stdout.count("FAILED") == 20 and "DONE" in proc.stdout


# --------------------------------------------------------------------------- cycle length, CO2

@pytest.mark.parametrize("model", [INV, "FlexiblePowertrainInverse"])
def test_inverse_fmu_says_how_long_the_cycle_runs(fmu_paths, unzipped, model, tmp_path):
    """cycle_duration after initialisation (a 60 s cycle that rests 8 s, so 5 s of the 5 s
    lead-in are there and no idle is prepended: exactly 60 s); an info message with it; a
    warning when the host's stop time ends the experiment first; one warning, not one per
    step, when the host steps past the end (the outputs then hold)."""
    cycle = tmp_path / "short.csv"
    cycle.write_text("time,speed\n0,0\n8,0\n20,30\n40,30\n52,0\n60,0\n")
    inst = Instance(fmu_paths[model], unzipped[model])
    inst.fmu.setupExperiment(startTime=0.0, stopTime=30.0)
    inst.fmu.enterInitializationMode()
    inst.set(cycle=str(cycle))
    inst.fmu.exitInitializationMode()
    assert inst.get("cycle_duration")["cycle_duration"] == pytest.approx(60.0, abs=1e-9)
    texts = [m for _, _, m in inst.messages]
    assert any("simulated from 0 to 60 s" in m for m in texts)
    warnings = [m for status, _, m in inst.messages if status == 1]
    assert len(warnings) == 1 and "stops at 30 s, before the end" in warnings[0]
    for k in range(70):
        inst.fmu.doStep(float(k), 1.0)
    past = [m for status, _, m in inst.messages if status == 1 and "past the end" in m]
    assert len(past) == 1 and "t = 61 s" in past[0]
    assert inst.get("v", "distance")["v"] == 0.0
    inst.fmu.terminate()
    inst.fmu.freeInstance()


@pytest.mark.parametrize("model", sorted(m for m in SPECS if "Powertrain" in m))
def test_co2_outputs_are_the_fuel_outputs_times_3_17(fmu_paths, model):
    """3.17 kg CO2 per kg petrol (carbon mass fraction 0.865, 44.01/12.011 kg CO2 per kg C),
    written here from its definition, not taken from the package."""
    factor = 0.865 * 44.01 / 12.011
    kwargs = {}
    if model.endswith("Forward"):
        t = np.arange(0.0, 20.01, 0.1)
        signal = np.zeros(len(t), dtype=[("time", float), ("A_eff", float), ("brake_force", float), ("gear", np.int32)])
        signal["time"], signal["A_eff"], signal["gear"] = t, np.where(t > 2.0, 5e-5, 6e-6), np.where(t > 2.0, 1, 0)
        kwargs["input"] = signal
    res = simulate_fmu(str(fmu_paths[model]), stop_time=20.0, step_size=0.1,
                       output=["fuel_rate", "fuel_mass", "co2_rate", "co2_mass"], **kwargs)
    assert res["fuel_mass"][-1] > 0.0
    # the factor is stated to 3 digits (3.17 against 3.1696...): 2e-4 relative
    np.testing.assert_allclose(res["co2_rate"], factor * res["fuel_rate"], rtol=2e-4)
    np.testing.assert_allclose(res["co2_mass"], factor * res["fuel_mass"], rtol=2e-4)


def _cache_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("__pycache__/*.nb[ic]"))}


def test_shipped_numba_cache_covers_every_kernel(fmu_paths, build_fmus, tmp_path):
    """The cache an FMU carries is complete for this machine: the statement that compiles every
    kernel (build_fmus.PRECOMPILE), run on the FMU's own package copy, only loads it. numba
    writes an index and a data file for whatever it compiles, so any kernel missing from the
    cache (or stale for the source shipped) changes the files."""
    with zipfile.ZipFile(fmu_paths["FlexiblePowertrainForward"]) as zf:
        zf.extractall(tmp_path)
    resources = tmp_path / "resources"
    before = _cache_files(resources)
    assert before
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_DISABLE_JIT")}
    proc = subprocess.run([sys.executable, "-c", build_fmus.PRECOMPILE], cwd=resources,
                          env=dict(env, PYTHONPATH=str(resources)), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _cache_files(resources) == before


def test_a_stale_numba_index_is_not_shipped(build_fmus, tmp_path):
    """A build starts from the cache in the package it copies (so a second build loads instead
    of compiling) but takes only the index files numba would accept for the current source:
    after an edit of the module the old index is left out."""
    package = tmp_path / "kernels"
    package.mkdir()
    module = package / "twice.py"
    module.write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2.0 * x\n")
    proc = subprocess.run([sys.executable, "-c", "import twice; twice.twice(1.0)"], cwd=package,
                          env=dict(os.environ, PYTHONPATH=str(package)), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    fresh = build_fmus._fresh_cache_files(package)
    assert {p.suffix for p in fresh} == {".nbi", ".nbc"}
    module.write_text(module.read_text().replace("2.0 * x", "3.0 * x"))
    assert build_fmus._fresh_cache_files(package) == []
