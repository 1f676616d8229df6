"""The registry: one entry per model, from which the tools derive what they offer.

An entry names the model's definition (its equations, parameters with units and hybrid rules,
all in the model's module), its two FMUs (specs and identifiers), its forward stepper, the table
of results its inverse reports and what drives it (a drive cycle or a set-point table). The
CLI's ``--model`` choices, the sweeps, ``build_fmus.py`` (the FMU catalogue and the kernels it
compiles into every FMU), the README's FMU table and the benchmarks read it; no other module
branches on a model's name.

``python -m invdyn.registry --readme README.md`` rewrites the README's FMU table.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from . import de, fp, sp
from .de_spec import DE_FORWARD, DE_INVERSE
from .fmu_spec import FORWARD, FP_FORWARD, FP_INVERSE, INVERSE, FmuSpec
from .forward import ForwardStepper, SPForwardStepper
from .fp_forward import FPForwardStepper
from .modeldef import ModelDefinition
from .results import FP_INVERSE_OUTPUTS, INVERSE_OUTPUTS

#: what drives a model's inverse: a drive cycle (a power train: the hybrid inverse, the forward
#: PID, sweeps) or a set-point table of its outputs (the non-causal stable inversion)
DRIVEN_BY = ("cycle", "setpoints")


@dataclass(frozen=True)
class ModelEntry:
    """One model's registry entry.

    Parameters
    ----------
    definition
        The model written once (:class:`~invdyn.modeldef.ModelDefinition`).
    inverse_fmu, forward_fmu
        The specs of its two FMUs (their ``model_identifier`` names the FMU file).
    driven_by
        One of :data:`DRIVEN_BY`.
    outputs
        Rows (name, unit, description) of the results its inverse reports: the inverse FMU's
        outputs and the CLI's ``--out`` columns.
    forward_stepper
        The :class:`~invdyn.forward.ForwardStepper` of a power train (the forward FMU, the
        open-loop replay, the forward PID); ``None`` where the forward model is integrated
        otherwise.
    precompile
        A statement that compiles the numba kernels its FMUs run (``build_fmus.py`` runs every
        entry's into the FMUs' numba cache); empty without any.
    """

    definition: ModelDefinition
    inverse_fmu: FmuSpec
    forward_fmu: FmuSpec
    driven_by: str
    outputs: tuple = ()
    forward_stepper: type[ForwardStepper] | None = None
    precompile: str = ""

    def __post_init__(self):
        if self.driven_by not in DRIVEN_BY:
            raise ValueError(f"{self.name}: driven_by must be one of {DRIVEN_BY}, got {self.driven_by!r}")
        if self.driven_by == "cycle" and (self.forward_stepper is None or self.definition.hybrid is None):
            raise ValueError(f"{self.name}: a cycle-driven power train needs a forward stepper and hybrid rules")

    @property
    def name(self) -> str:
        return self.definition.name

    @property
    def params(self) -> type:
        """The model's parameter dataclass."""
        return self.definition.params

    @property
    def fmus(self) -> tuple[FmuSpec, FmuSpec]:
        return self.inverse_fmu, self.forward_fmu


REGISTRY: dict[str, ModelEntry] = {e.name: e for e in (
    ModelEntry(sp.MODEL, INVERSE, FORWARD, "cycle", INVERSE_OUTPUTS, SPForwardStepper,
               precompile="from invdyn.cycles import load_cycle; from invdyn.inverse import simulate_inverse; "
                          "simulate_inverse(load_cycle('NEDC', builtin_dir='cycles')); "
                          "from invdyn.forward import SPForwardStepper; SPForwardStepper().step(0.0, 0.1, 1e-4, 0.0, 1)"),
    # one step in a driveline state compiles the whole kernel; these visit all three anyway
    ModelEntry(fp.MODEL, FP_INVERSE, FP_FORWARD, "cycle", FP_INVERSE_OUTPUTS, FPForwardStepper,
               precompile="from invdyn.fp_forward import FPForwardStepper; s = FPForwardStepper(); "
                          "[s.step(0.1 * k, 0.1, 3e-5, 0.0, g) for k, g in enumerate((0, 1, 1, 2))]; "
                          "from invdyn.cycles import load_cycle; from invdyn.fp import FPParams; "
                          "from invdyn.inverse import simulate_inverse; "
                          "simulate_inverse(load_cycle('NEDC', builtin_dir='cycles'), FPParams())"),
    ModelEntry(de.MODEL, DE_INVERSE, DE_FORWARD, "setpoints"),
)}
"""Model name -> entry."""

#: the power trains: the models a drive cycle drives
POWERTRAINS: tuple[str, ...] = tuple(name for name, e in REGISTRY.items() if e.driven_by == "cycle")

SPECS: dict[str, FmuSpec] = {spec.model_identifier: spec for e in REGISTRY.values() for spec in e.fmus}
"""Model identifier -> spec, of every FMU."""


def entry(name: str) -> ModelEntry:
    """The entry of the model called ``name``; a clear error naming the known ones otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(REGISTRY)}") from None


def entry_for(params) -> ModelEntry:
    """The entry of the model whose parameter set ``params`` is."""
    for e in REGISTRY.values():
        if type(params) is e.params:
            return e
    raise TypeError(f"no registered model takes parameters of type {type(params).__name__}; known: "
                    + ", ".join(e.params.__name__ for e in REGISTRY.values()))


# --------------------------------------------------------------------------- the README's table

README_BEGIN = "<!-- FMU table: generated by `python -m invdyn.registry --readme README.md`; do not edit -->"
README_END = "<!-- end of the FMU table -->"


def _listed(variables) -> str:
    def one(v):
        kind = f" [{v.unit}]" if v.unit not in (None, "1") else (f" ({v.type})" if v.type != "Real" else "")
        return f"`{v.name}`{kind}"
    return ", ".join(one(v) for v in variables) or "—"


def readme_fmu_table(specs: Mapping[str, FmuSpec] | None = None) -> str:
    """The README's table of the FMUs, from their specs: every input and output with its unit,
    the settings (parameters that are not the model's), the number of model parameters."""
    specs = SPECS if specs is None else specs
    rows = ["| FMU | inputs | settings | model parameters | outputs |", "|---|---|---|---|---|"]
    for name, spec in specs.items():
        settings = [v for v in spec.parameters if v.field is None]
        model = [v for v in spec.parameters if v.field is not None]
        rows.append(f"| `{name}` | {_listed(spec.inputs)} | {_listed(settings)} | {len(model)} | {_listed(spec.outputs)} |")
    return "\n".join(rows)


def write_readme_table(path: str) -> bool:
    """Put :func:`readme_fmu_table` between the markers in the file at `path`; True if it changed."""
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{path}: no FMU table markers ({README_BEGIN!r} ... {README_END!r})")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    new = f"{head}{README_BEGIN}\n{readme_fmu_table()}\n{README_END}{tail}"
    if new != text:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(new)
    return new != text


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["--readme"] and len(sys.argv) == 3:
        print(f"{sys.argv[2]}: {'updated' if write_readme_table(sys.argv[2]) else 'up to date'}")
    else:
        print(readme_fmu_table())
