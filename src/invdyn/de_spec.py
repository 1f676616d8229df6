"""Variable tables of the two diesel gas-flow (DE) FMUs and the conversion to :class:`DEParams`.

``DieselGasFlowInverse``: a lambda / x_egr set-point table in, the required EGR valve command
and VGT area and the four states out (stable inversion at initialisation).
``DieselGasFlowForward``: u_egr and A_vgt in, lambda, x_egr and the states out.

All ``DEParams`` units are SI already, so the FMU values are the field values. The catalogue
of every FMU is :data:`invdyn.registry.SPECS`.
"""
from __future__ import annotations

from dataclasses import fields
from typing import Mapping

from .de import DEParams
from .fmu_spec import FmuSpec, Var

DEMO_DURATION = 20.0
"""Length of the built-in DE_DEMO set-point table: the default experiment of both FMUs. [s]"""

STEP = 0.01
"""Default communication step of both FMUs. [s]"""

START_OUTPUTS = (1.745, 0.078)
"""lambda and x_egr of the forward FMU's default start state: the first set-points of DE_DEMO. [1]"""


def de_parameter_vars(params: DEParams | None = None) -> tuple[Var, ...]:
    """One fixed Real parameter per ``DEParams`` field, start from `params` (default values)."""
    params = DEParams() if params is None else params
    return tuple(
        Var(f.name, "parameter", "fixed", "Real", f.metadata["unit"], f.metadata["description"],
            start=float(getattr(params, f.name)), min=f.metadata.get("min"), max=f.metadata.get("max"), field=f.name)
        for f in fields(DEParams))


def de_params_from_values(spec: FmuSpec, values: Mapping[str, float]) -> DEParams:
    """The ``DEParams`` that the FMU parameter `values` describe (each checked against its range).

    Raises
    ------
    ValueError
        If a value is out of range.
    """
    kwargs = {}
    for var in spec.parameters:
        if var.field is None:
            continue
        value = float(values[var.name])
        var.check(value)
        kwargs[var.field] = value
    try:
        return DEParams(**kwargs)
    except ValueError as exc:
        raise ValueError(f"invalid diesel engine parameters: {exc}") from None


_STATES = (
    Var("p_i", "output", "continuous", "Real", "Pa", "Intake manifold pressure"),
    Var("p_e", "output", "continuous", "Real", "Pa", "Exhaust manifold pressure"),
    Var("omega_t", "output", "continuous", "Real", "rad/s", "Turbocharger speed"),
    Var("A_egr", "output", "continuous", "Real", "m2", "Effective EGR valve area (actuator state)"),
)

_NOMINAL = DEParams()
_U_EGR0, _A_VGT0 = 1.0e-4, 7.0837e-4   # the inputs that keep the paper's point stationary

DE_INVERSE = FmuSpec(
    model_identifier="DieselGasFlowInverse",
    description=(
        "Diesel engine gas flow with EGR and VGT (Froberg & Nielsen 2008, DE), inverse simulation: "
        "lambda and x_egr set-points smoothed by the implicit driver, unstable zero dynamics solved "
        "by the Devasia-Chen-Paden stable inversion, computed once at initialisation."
    ),
    variables=(
        Var("setpoints", "parameter", "fixed", "String", None,
            "Set-point table: built-in name (DE_DEMO) or path of a CSV file with columns time [s], "
            "lambda [1], x_egr [1]; a relative path is resolved against the host's working directory",
            start="DE_DEMO"),
        Var("a", "parameter", "fixed", "Real", "s",
            "Half-width of the implicit-driver kernel that smooths the set-points", start=1.0, min=0.05, max=10.0),
        Var("dt", "parameter", "fixed", "Real", "s",
            "Uniform grid of the stable inversion; outputs are linear between grid points",
            start=0.005, min=1e-4, max=0.1),
        *de_parameter_vars(),
        Var("u_egr", "output", "continuous", "Real", "m2", "Required EGR valve area command"),
        Var("A_vgt", "output", "continuous", "Real", "m2", "Required effective VGT area"),
        Var("lambda_ref", "output", "continuous", "Real", "1", "Desired normalised air-fuel ratio (smoothed set-point)"),
        Var("x_egr_ref", "output", "continuous", "Real", "1", "Desired EGR fraction (smoothed set-point)"),
        *_STATES,
    ),
    default_experiment=(0.0, DEMO_DURATION, STEP),
)
"""``DieselGasFlowInverse``: set-points in, required inputs and states out."""

DE_FORWARD = FmuSpec(
    model_identifier="DieselGasFlowForward",
    description=(
        "Diesel engine gas flow with EGR and VGT (Froberg & Nielsen 2008, DE), forward simulation: EGR "
        "valve command and VGT area in, lambda, x_egr and the states out; starts in the stationary state "
        "with the outputs lambda_start and x_egr_start."
    ),
    variables=(
        Var("u_egr", "input", "continuous", "Real", "m2", "EGR valve area command (first-order actuator input)",
            start=_U_EGR0, min=0.0),
        Var("A_vgt", "input", "continuous", "Real", "m2", "Effective area of the variable-geometry turbine",
            start=_A_VGT0, min=0.0),
        Var("lambda_start", "parameter", "fixed", "Real", "1",
            "The model starts in the stationary state with this lambda (default: DE_DEMO's first set-point)",
            start=START_OUTPUTS[0], min=0.5, max=5.0),
        Var("x_egr_start", "parameter", "fixed", "Real", "1",
            "The model starts in the stationary state with this x_egr (default: DE_DEMO's first set-point)",
            start=START_OUTPUTS[1], min=0.0, max=0.6),
        *de_parameter_vars(),
        Var("lambda", "output", "continuous", "Real", "1", "Normalised air-fuel ratio of the fresh charge"),
        Var("x_egr", "output", "continuous", "Real", "1", "EGR fraction of the cylinder charge"),
        *_STATES,
    ),
    default_experiment=(0.0, DEMO_DURATION, STEP),
)
"""``DieselGasFlowForward``: the DE stepped forward from its inputs."""

DE_SPECS: dict[str, FmuSpec] = {s.model_identifier: s for s in (DE_INVERSE, DE_FORWARD)}
"""Model identifier -> spec of the DE FMUs."""
