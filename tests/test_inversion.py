"""The inversion engine on its own: relative degree, inverse and zero dynamics of models with
known answers, the built-in models' degrees, and that the committed generated code is current."""
from __future__ import annotations

from dataclasses import dataclass

import pytest

from invdyn import codegen, de, fp, sp
from invdyn.inversion import InversionError, analyse
from invdyn.modeldef import Mode, ModelDefinition, Signal, param_field


@dataclass(frozen=True)
class ToyParams:
    mass: float = param_field(2.0, "kg", "Mass.", 0.1, 10.0)
    damping: float = param_field(0.7, "N.s/m", "Viscous damping.", 0.0, 10.0)
    stiffness: float = param_field(5.0, "N/m", "Spring stiffness.", 0.0, 100.0)
    rate: float = param_field(3.0, "1/s", "Decay rate of the internal state.", 0.1, 10.0)


def _spring(x, u, P, ops):
    """m x'' + c x' + k x = F: relative degree 2, inverse F = m y'' + c y' + k y."""
    return {"x": x["xd"], "xd": (u["F"] - P.damping * x["xd"] - P.stiffness * x["x"]) / P.mass}


def _internal(x, u, P, ops):
    """x1' = x2 + u, x2' = -rate x2 + x1, y = x1: relative degree 1, zero dynamics
    eta' = -rate eta + y (eigenvalue -rate), input u = y' - eta."""
    return {"x1": x["x2"] + u["u"], "x2": -P.rate * x["x2"] + x["x1"]}


def _model(name, rhs, states, inp, out):
    return ModelDefinition(name=name, params=ToyParams, states=tuple(Signal(s, "1", s) for s in states),
                           inputs=(Signal(inp, "1", inp),), outputs=(Signal("y", "1", "output"),),
                           rhs=rhs, output=lambda x, P, ops: {"y": x[out]},
                           modes=(Mode("only", free=(inp,)),), nominal=lambda P: ({}, {}), generated="unused")


SPRING = _model("spring", _spring, ("x", "xd"), "F", "x")
INTERNAL = _model("internal", _internal, ("x1", "x2"), "u", "x1")


def _numeric(expr, values):
    import sympy
    return float(expr.subs({sympy.Symbol(k, real=True): v for k, v in values.items()}))


def test_spring_inverse_is_the_analytic_one():
    a = analyse(SPRING, "only")
    assert a.relative_degree == (2,) and a.eta == ()
    P = ToyParams()
    y = {"y0_0": 0.3, "y0_1": -1.2, "y0_2": 4.0}
    values = {**y, "x": 0.3, "xd": -1.2, "mass": P.mass, "damping": P.damping, "stiffness": P.stiffness}
    expected = P.mass * 4.0 + P.damping * -1.2 + P.stiffness * 0.3
    assert _numeric(a.inputs["F"], values) == pytest.approx(expected, rel=1e-14)
    assert set(a.solved) == {"x", "xd"}


def test_internal_dynamics_found_with_their_eigenvalue():
    a = analyse(INTERNAL, "only")
    assert a.relative_degree == (1,) and a.eta == ("x2",)
    P = ToyParams()
    values = {"y0_0": 0.5, "y0_1": 2.0, "x1": 0.5, "x2": -0.25, "rate": P.rate}
    assert _numeric(a.inputs["u"], values) == pytest.approx(2.0 - -0.25, rel=1e-14)
    assert _numeric(a.zero_dynamics[0], values) == pytest.approx(-P.rate * -0.25 + 0.5, rel=1e-14)
    assert _numeric(a.zero_dynamics_jacobian[0, 0], values) == pytest.approx(-P.rate)


def test_an_input_that_never_reaches_the_output_is_reported():
    def rhs(x, u, P, ops):
        return {"x1": -x["x1"], "x2": u["u"]}
    model = _model("unreachable", rhs, ("x1", "x2"), "u", "x1")
    with pytest.raises(InversionError, match="no relative degree"):
        analyse(model, "only")


def test_a_model_not_affine_in_its_input_is_rejected():
    def rhs(x, u, P, ops):
        return {"x1": x["x2"], "x2": u["u"] ** 2}
    with pytest.raises(InversionError, match="not affine"):
        analyse(_model("square", rhs, ("x1", "x2"), "u", "x1"), "only")


def test_relative_degrees_of_the_power_trains():
    # the paper: SP has relative degree 2 (no zero dynamics), FP 3 (first-order zero dynamics)
    assert analyse(sp.MODEL, "traction").relative_degree == (2,)
    assert analyse(sp.MODEL, "traction").eta == ()
    traction = analyse(fp.MODEL, "traction")
    assert traction.relative_degree == (3,) and traction.eta == ("omega_e",)
    P = fp.FPParams()
    # omega_e as eta makes the zero dynamics linear: the driveshaft relaxing at -k/c
    jac = float(traction.zero_dynamics_jacobian[0, 0].subs(
        {s: getattr(P, s.name) for s in traction.zero_dynamics_jacobian[0, 0].free_symbols}))
    assert jac == pytest.approx(-P.driveshaft_stiffness / P.driveshaft_damping, rel=1e-12)


@pytest.mark.parametrize("model", [sp.MODEL, fp.MODEL, de.MODEL], ids=lambda m: m.name)
def test_committed_generated_code_is_current(model):
    # the FMUs and the runtime import these files; a model edit without
    # `python -m invdyn.codegen` would leave them stale
    assert codegen.generated_path(model).read_text() == codegen.generate_source(model)
    # the modes as scalar numba code (for the compiled engine), from the same analysis
    assert codegen.inverse_compiled_path(model).read_text() == codegen.generate_inverse_compiled_source(model)
    if model.driveline:     # and the compiled forward equations with the forward kernel
        assert codegen.compiled_path(model).read_text() == codegen.generate_compiled_source(model)
    if model.driveline and model.hybrid is not None:    # and the compiled hybrid inverse
        assert codegen.engine_path(model).read_text() == codegen.generate_engine_source(model)
