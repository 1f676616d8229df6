"""A model of your own: a mass on a spring and damper, pushed by a force.

m x'' + c x' + k x = F, output x. The engine finds relative degree 2 and the inverse
F = m x'' + c x' + k x; ``python -m invdyn.codegen`` writes it to ``_spring_inverse.py``:

    PYTHONPATH=examples/spring .venv/bin/python -m invdyn.codegen _spring_model:MODEL examples/spring/_spring_inverse.py

Files whose names start with ``_`` are shipped in every FMU built from this folder
(``python build_fmus.py --src examples/spring``), so the model and its generated inverse travel
with the FMUs.
"""
from dataclasses import dataclass

from invdyn.fmu_spec import model_specs
from invdyn.modeldef import Mode, ModelDefinition, Signal, param_field


@dataclass(frozen=True)
class SpringParams:
    mass: float = param_field(2.0, "kg", "Moving mass.", 0.01, 1e3)
    damping: float = param_field(0.8, "N.s/m", "Viscous damping coefficient.", 0.0, 1e4)
    stiffness: float = param_field(50.0, "N/m", "Spring stiffness.", 0.0, 1e6)


def rhs(x, u, P, ops):
    """dx/dt: velocity and Newton's second law. [m/s, m/s2]"""
    return {"x": x["xd"], "xd": (u["F"] - P.damping * x["xd"] - P.stiffness * x["x"]) / P.mass}


MODEL = ModelDefinition(
    name="spring", description="mass-spring-damper pushed by a force", params=SpringParams,
    states=(Signal("x", "m", "Position"), Signal("xd", "m/s", "Velocity")),
    inputs=(Signal("F", "N", "Force on the mass"),), outputs=(Signal("x", "m", "Position"),),
    rhs=rhs, output=lambda x, P, ops: {"x": x["x"]},
    modes=(Mode("push", free=("F",), description="the force moves the mass along x"),),
    nominal=lambda P: ({"x": 0.0, "xd": 0.0}, {"F": 0.0}),
    generated="_spring_inverse",
)

INVERSE_SPEC, FORWARD_SPEC = model_specs(MODEL, "SpringInverse", "SpringForward", "trajectory.csv", 10.0)
