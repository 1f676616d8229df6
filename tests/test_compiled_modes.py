"""The compiled inverse modules (generated/<model>_inverse_compiled.py): every mode's functions
as scalar numba code, against the numpy module generated from the same analysis.

The two are printed from one symbolic analysis by two printers (numpy over arrays, scalar
Python for numba), with different argument conventions (dicts against arrays with generated
indices), so a wrong index, a misprinted function or a held value read from the wrong place
shows as a difference. Checked at the nominal point of every model and at perturbed points
(speeds, pressures, reference derivatives and a road grade with its rates), for every mode and
function; the bound is round-off: 1e-9 relative to the value's size (the printers order the
floating-point operations differently).
"""
from __future__ import annotations

import importlib
from dataclasses import fields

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


@pytest.mark.parametrize("name", list(REGISTRY))
def test_every_mode_compiled_equals_its_numpy_function(name):
    model = REGISTRY[name].definition
    numpy_gen = importlib.import_module(model.generated)
    compiled = importlib.import_module(model.inverse_compiled)
    P = model.params()
    P_vec = param_vector(P, compiled.PARAMS)
    rng = np.random.default_rng(7)
    checked = 0
    for x, Y, values in _points(model, rng):
        x_vec = np.array([x[s] for s in compiled.STATES])
        Y_arr = np.array(Y, dtype=float)
        for mode in model.modes:
            meta = compiled.MODES[mode.name]
            h = np.array([values.get(n, 0.0) for n in meta["held"]], dtype=float)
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
                finite = np.isfinite(want)
                assert np.array_equal(finite, np.isfinite(got)), (name, mode.name, fn, want, got)
                np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9,
                                           atol=1e-9 * max(1.0, float(np.max(np.abs(want[finite]), initial=0.0))),
                                           err_msg=f"{name}/{mode.name}_{fn}")
                checked += 1
    assert checked >= 6 * sum(4 for _ in model.modes)       # each mode: inputs, xi, beta_det and more


def test_the_compiled_modes_index_every_parameter_by_name():
    """The parameter indices are the dataclass's scalar fields in order: the compiled code never
    relies on a literal position."""
    for e in REGISTRY.values():
        compiled = importlib.import_module(e.definition.inverse_compiled)
        scalars = tuple(f.name for f in fields(e.params) if not isinstance(f.default, tuple))
        assert compiled.PARAMS == scalars
        assert all(getattr(compiled, f"P_{n}") == i for i, n in enumerate(scalars))
