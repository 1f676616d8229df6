"""The compiled inverse modules (generated/<model>_inverse_compiled.py): every mode's functions
as scalar numba code, against the numpy module generated from the same analysis.

The two are printed from one symbolic analysis by two printers (numpy over arrays, scalar
Python for numba), with different argument conventions (dicts against arrays with generated
indices), so a wrong index, a misprinted function or a held value read from the wrong place
shows as a difference. Checked at the nominal point of every model and at perturbed points
(speeds, pressures, reference derivatives and a road grade with its rates), for every mode and
function; the bound is round-off: 1e-9 relative to the value's size (the printers order the
floating-point operations differently). The compiled code reads its parameter-only
subexpressions from derived parameters that ``derive`` computes: checked at the nominal
parameters and at a set with every parameter moved, so that a derived value built from the
wrong parameter shows.
"""
from __future__ import annotations

import importlib
from dataclasses import fields, replace

import numpy as np
import pytest

from invdyn.forward_kernel import param_vector
from invdyn.ops import NUMERIC
from invdyn.registry import REGISTRY

FUNCTIONS = ("state", "inputs", "eta_rate", "xi", "beta_det", "zd_jacobian")


def _points(model, rng, n=6):
    """(x, Y, held values) at the nominal point and perturbed around it."""
    P = model.params()
    x0, u0 = model.nominal(P)
    for j in range(n):
        scale = 0.0 if j == 0 else 0.05
        x = {k: float(v) * (1.0 + scale * rng.standard_normal()) for k, v in x0.items()}
        u = {k: float(v) * (1.0 + scale * rng.standard_normal()) for k, v in u0.items()}
        grade = 0.0 if j == 0 else 0.03 * rng.standard_normal()
        extra = {"road_grade": grade, "road_grade_d1": 0.01 * rng.standard_normal() if j else 0.0,
                 "road_grade_d2": 0.001 * rng.standard_normal() if j else 0.0}
        outputs = model.output(x, P, NUMERIC)
        # each output and its first four derivatives (FP's relative degree is 3)
        Y = [[float(outputs[s.name])] + [0.3 * rng.standard_normal() if j else 0.0 for _ in range(4)]
             for s in model.outputs]
        yield x, Y, {**u, **x, **extra}


def _moved(P, rng):
    """P with every scalar parameter moved by up to 2 %, kept inside the range its type checks."""
    moved = {}
    for f in fields(P):
        value = getattr(P, f.name)
        if isinstance(value, tuple):
            continue
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        moved[f.name] = float(np.clip(value * (1.0 + 0.02 * rng.uniform(-1.0, 1.0)),
                                      -np.inf if lo is None else lo, np.inf if hi is None else hi))
    return replace(P, **moved)


PARAMETER_SETS = ("nominal", "moved")


@pytest.mark.parametrize("which", PARAMETER_SETS)
@pytest.mark.parametrize("name", list(REGISTRY))
def test_every_mode_compiled_equals_its_numpy_function(name, which):
    model = REGISTRY[name].definition
    numpy_gen = importlib.import_module(model.generated)
    compiled = importlib.import_module(model.inverse_compiled)
    P = model.params() if which == "nominal" else _moved(model.params(), np.random.default_rng(11))
    P_vec = param_vector(P, compiled)
    rng = np.random.default_rng(7)
    pairs = {}                  # (mode, function) -> [(compiled, numpy)] over the points
    for x, Y, values in _points(model, rng):
        x_vec = np.array([x[s] for s in compiled.STATES])
        Y_arr = np.array(Y, dtype=float)
        for mode in model.modes:
            meta = compiled.MODES[mode.name]
            h = np.array([values.get(n, 0.0) for n in compiled.HELD], dtype=float)
            held = {n: values.get(n, 0.0) for n in meta["held"]}
            for fn in FUNCTIONS:
                reference = getattr(numpy_gen, f"{mode.name}_{fn}", None)
                ours = getattr(compiled, f"{mode.name}_{fn}", None)
                assert (reference is None) == (ours is None), (name, mode.name, fn)
                if reference is None:
                    continue
                want = np.ravel(np.array(reference(x, Y, held, P), dtype=float))
                if fn == "beta_det":
                    got = np.array([ours(x_vec, Y_arr, h, P_vec)])
                else:
                    got = np.full(len(want), np.nan)
                    ours(x_vec, Y_arr, h, P_vec, got)
                pairs.setdefault((mode.name, fn), []).append((got, want))
            state = getattr(numpy_gen, f"{mode.name}_state", None)
            if state is not None:       # solve: psi^-1 and the inputs at once, from eta and Y
                eta = {n: x[n] for n in meta["eta"]}
                solved = dict(zip(meta["solved"], np.ravel(np.array(state(eta, Y, held, P), dtype=float))))
                want = np.concatenate([list(solved.values()), np.ravel(np.array(
                    getattr(numpy_gen, f"{mode.name}_inputs")({**x, **solved}, Y, held, P), dtype=float))])
                got = np.full(len(want), np.nan)
                getattr(compiled, f"{mode.name}_solve")(x_vec, Y_arr, h, P_vec, got)
                pairs.setdefault((mode.name, "solve"), []).append((got, want))
    for (mode, fn), values in pairs.items():
        # round-off relative to the function's size around the nominal point: at the nominal
        # point itself a rate is 0 by the cancellation of large terms (DE's gas flows)
        size = max(1.0, max(float(np.max(np.abs(w[np.isfinite(w)]), initial=0.0)) for _, w in values))
        for got, want in values:
            finite = np.isfinite(want)
            assert np.array_equal(finite, np.isfinite(got)), (name, mode, fn, want, got)
            np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9, atol=1e-9 * size,
                                       err_msg=f"{name}/{mode}_{fn}")
    assert len(pairs) >= 4 * len(model.modes)       # each mode: inputs, xi, beta_det and more


@pytest.mark.parametrize("which", PARAMETER_SETS)
@pytest.mark.parametrize("name", [n for n, e in REGISTRY.items() if e.definition.driveline])
def test_forward_fuel_and_wheel_force_compiled_equal_the_model(name, which):
    """The compiled forward module's fuel flow of every driveline state and its wheel force (the
    hybrid rules' ``wheel_force``, the driver's demand) against the model's own functions."""
    model = REGISTRY[name].definition
    compiled = importlib.import_module(model.compiled)
    P = model.params() if which == "nominal" else _moved(model.params(), np.random.default_rng(12))
    P_vec = param_vector(P, compiled)
    rng = np.random.default_rng(5)
    x0, u0 = model.nominal(P)
    for _ in range(20):
        x = {k: float(v) * (1.0 + 0.1 * rng.standard_normal()) for k, v in x0.items()}
        u = {k: float(v) * (1.0 + 0.1 * rng.standard_normal()) for k, v in u0.items()}
        u["road_grade"] = 0.05 * rng.standard_normal()
        x_vec = np.array([x[s] for s in compiled.STATES])
        u_vec = np.array([u.get(s, 0.0) for s in compiled.INPUTS])
        for i, d in enumerate(model.driveline):
            want = float(d.fuel_rate(x, u, P, NUMERIC))
            assert compiled.fuel_rate(i, x_vec, u_vec, P_vec) == pytest.approx(want, rel=1e-9, abs=1e-15), d.name
        v, accel = x["v"], 2.0 * rng.standard_normal()
        want = float(model.hybrid.wheel_force(v, accel, u["road_grade"], P, NUMERIC))
        assert compiled.wheel_force(v, accel, u["road_grade"], P_vec) == pytest.approx(want, rel=1e-9, abs=1e-9)


def test_the_compiled_modes_index_every_parameter_by_name():
    """The parameter indices are the dataclass's scalar fields in order, and the derived ones
    follow them: the compiled code never relies on a literal position."""
    for e in REGISTRY.values():
        for module in (e.definition.inverse_compiled, e.definition.compiled if e.definition.driveline else None):
            if module is None:
                continue
            compiled = importlib.import_module(module)
            scalars = tuple(f.name for f in fields(e.params) if not isinstance(f.default, tuple))
            assert compiled.PARAMS == scalars and compiled.N_PARAMS == len(scalars)
            assert all(getattr(compiled, f"P_{n}") == i for i, n in enumerate(scalars))
            assert [getattr(compiled, f"D_{k}") for k in range(compiled.N_DERIVED)] == \
                list(range(len(scalars), len(scalars) + compiled.N_DERIVED))
            assert np.all(np.isfinite(param_vector(e.params(), compiled))), module
