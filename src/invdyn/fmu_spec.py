"""Variable tables of the FMUs: one spec per FMU, one row per FMI variable.

The tables drive everything that knows an FMU's interface: the pythonfmu slaves in
``fmu_src/`` register exactly these variables, ``build_fmus.py`` writes units, ranges,
descriptions, start values, the ``ModelStructure`` and the ``DefaultExperiment`` of
``modelDescription.xml`` from them, and the tests check the built FMUs against them.

This module knows nothing of pythonfmu: it is plain data plus the conversion between FMU
values and :class:`invdyn.sp.SPParams`.

Units. Every Real carries an SI unit (``"1"`` where dimensionless) that
:data:`SI_UNITS` decomposes into SI base units for the ``UnitDefinitions``. Two
``SPParams`` units are not SI (:data:`NON_SI`): speeds in km/h (``upshift_speeds``,
``downshift_speeds``, ``declutch_speed``) and ``fuel_density`` in kg/L. The FMUs expose those
in m/s and kg/m3 and convert on the way in (:func:`params_from_values`); the conversion of
the default values round-trips exactly.

Tuple fields of ``SPParams`` are exposed as numbered scalars: ``gear_ratios`` ->
``gear_ratio_1`` .. ``gear_ratio_5``, ``upshift_speeds`` -> ``upshift_speed_1`` .. ``_4``,
``downshift_speeds`` -> ``downshift_speed_1`` .. ``_4``; their number is that of the default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Mapping

from .fp import FPParams
from .results import CO2_FROM_FUEL, FP_INVERSE_OUTPUTS, INVERSE_OUTPUTS
from .sp import MAX_ROAD_GRADE, SPParams

BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
"""The SI base units of an FMI 2.0 ``BaseUnit`` element, in schema order."""

SI_UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "s": {"s": 1},
    "m": {"m": 1},
    "kg": {"kg": 1},
    "K": {"K": 1},
    "rad": {"rad": 1},
    "m2": {"m": 2},
    "m3": {"m": 3},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "rad/s": {"rad": 1, "s": -1},
    "kg/s": {"kg": 1, "s": -1},
    "kg/rad": {"kg": 1, "rad": -1},
    "kg/m3": {"kg": 1, "m": -3},
    "kg.m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "Pa": {"kg": 1, "m": -1, "s": -2},
    "J/kg": {"m": 2, "s": -2},
    "J/(kg.K)": {"m": 2, "s": -2, "K": -1},
    "Pa.s/rad": {"kg": 1, "m": -1, "s": -1, "rad": -1},
    "Pa.s2/rad2": {"kg": 1, "m": -1, "rad": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
"""Unit name -> exponents of the SI base units (``factor`` 1, ``offset`` 0)."""

NON_SI: dict[str, tuple[str, float, float]] = {
    "km/h": ("m/s", 1.0, 3.6),
    "kg/L": ("kg/m3", 1000.0, 1.0),
}
"""``SPParams`` unit -> (FMU unit, num, den): FMU value = value * num / den, and back
value = FMU value * den / num (written so that 17 km/h -> 17/3.6 -> 17 km/h exactly)."""

CAUSALITIES = ("parameter", "input", "output")
VARIABILITIES = ("fixed", "tunable", "discrete", "continuous")
TYPES = ("Real", "Integer", "String")


@dataclass(frozen=True)
class Var:
    """One FMI variable of an FMU.

    Parameters
    ----------
    name
        FMI variable name (also the slave's attribute name).
    causality
        ``"parameter"``, ``"input"`` or ``"output"``.
    variability
        ``"fixed"``, ``"tunable"``, ``"discrete"`` or ``"continuous"``.
    type
        ``"Real"``, ``"Integer"`` or ``"String"``.
    unit
        SI unit, a key of :data:`SI_UNITS`; None for Integer and String.
    description
        One line for ``modelDescription.xml``.
    start
        Start value (parameters and inputs); None for outputs (``initial="calculated"``).
    min, max
        Valid range in the FMU unit, inclusive; None where unbounded.
    field
        ``SPParams`` field this parameter feeds, or None.
    index
        Index into the ``SPParams`` tuple field, or None for a scalar field.
    """

    name: str
    causality: str
    variability: str
    type: str
    unit: str | None
    description: str
    start: float | int | str | None = None
    min: float | None = None
    max: float | None = None
    field: str | None = None
    index: int | None = None

    def __post_init__(self):
        if self.causality not in CAUSALITIES:
            raise ValueError(f"{self.name}: causality {self.causality!r} not in {CAUSALITIES}")
        if self.variability not in VARIABILITIES:
            raise ValueError(f"{self.name}: variability {self.variability!r} not in {VARIABILITIES}")
        if self.type not in TYPES:
            raise ValueError(f"{self.name}: type {self.type!r} not in {TYPES}")
        if (self.type == "Real") != (self.unit is not None):
            raise ValueError(f"{self.name}: a Real needs a unit, other types take none")
        if self.unit is not None and self.unit not in SI_UNITS:
            raise ValueError(f"{self.name}: unit {self.unit!r} has no SI definition in SI_UNITS")
        if not self.description:
            raise ValueError(f"{self.name}: description missing")
        if (self.causality == "output") != (self.start is None):
            raise ValueError(f"{self.name}: parameters and inputs need a start value, outputs none")

    @property
    def initial(self) -> str | None:
        """FMI ``initial`` attribute: outputs are calculated, the rest take the default."""
        return "calculated" if self.causality == "output" else None

    def check(self, value) -> None:
        """Raise ValueError with the variable, value, unit and range if `value` is invalid."""
        if self.type == "String":
            if not isinstance(value, str) or not value.strip():
                raise ValueError(f"parameter {self.name} must be a non-empty string, got {value!r}")
            return
        unit = f" {self.unit}" if self.unit and self.unit != "1" else ""
        if not math.isfinite(value):
            raise ValueError(f"{self.causality} {self.name} = {value}{unit} is not finite")
        if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
            lo = "-inf" if self.min is None else f"{self.min:g}"
            hi = "inf" if self.max is None else f"{self.max:g}"
            raise ValueError(
                f"{self.causality} {self.name} = {value:g}{unit} is outside its range [{lo}, {hi}]{unit}"
            )


@dataclass(frozen=True)
class FmuSpec:
    """The interface of one FMU.

    Parameters
    ----------
    model_identifier
        FMI model identifier: the slave class name and the FMU file stem.
    description
        One line for ``modelDescription.xml``.
    variables
        All variables, in value-reference order.
    default_experiment
        ``startTime``, ``stopTime``, ``stepSize``. [s]
    """

    model_identifier: str
    description: str
    variables: tuple[Var, ...]
    default_experiment: tuple[float, float, float]

    def __post_init__(self):
        names = [v.name for v in self.variables]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.model_identifier}: duplicate variable names")

    def __getitem__(self, name: str) -> Var:
        for v in self.variables:
            if v.name == name:
                return v
        raise KeyError(f"{self.model_identifier} has no variable {name!r}")

    def of(self, causality: str) -> tuple[Var, ...]:
        """The variables of one causality, in order."""
        return tuple(v for v in self.variables if v.causality == causality)

    # cached: a slave reads its inputs and outputs at every step
    @cached_property
    def parameters(self) -> tuple[Var, ...]:
        return self.of("parameter")

    @cached_property
    def inputs(self) -> tuple[Var, ...]:
        return self.of("input")

    @cached_property
    def outputs(self) -> tuple[Var, ...]:
        return self.of("output")

    @property
    def units(self) -> list[str]:
        """The units used by the Real variables, sorted."""
        return sorted({v.unit for v in self.variables if v.unit is not None})


# --------------------------------------------------------------------------- SPParams

def _fmu_unit(unit: str) -> tuple[str, float, float]:
    """(FMU unit, num, den) of an ``SPParams`` unit: see :data:`NON_SI`."""
    return NON_SI.get(unit, (unit, 1.0, 1.0))


def _to_fmu(value: float, unit: str) -> float:
    _, num, den = _fmu_unit(unit)
    return value * num / den


def _from_fmu(value: float, unit: str) -> float:
    _, num, den = _fmu_unit(unit)
    return value * den / num


def _singular(name: str) -> str:
    return name[:-1] if name.endswith("s") else name


def sp_parameter_vars(params: SPParams | None = None, params_type: type = SPParams) -> tuple[Var, ...]:
    """FMU parameters for every field of ``params_type`` (``SPParams`` or a subclass such as
    ``FPParams``), starts from `params` (default values)."""
    params = params_type() if params is None else params
    out = []
    for f in fields(params_type):
        meta = f.metadata
        unit, num, den = _fmu_unit(meta["unit"])
        converted = ("" if (num, den) == (1.0, 1.0)
                     else f" In {unit} here; SPParams.{f.name} is in {meta['unit']}.")
        lo, hi = meta.get("min"), meta.get("max")
        lo = None if lo is None else _to_fmu(lo, meta["unit"])
        hi = None if hi is None else _to_fmu(hi, meta["unit"])
        value = getattr(params, f.name)
        if isinstance(value, tuple):
            for i, item in enumerate(value):
                out.append(Var(
                    name=f"{_singular(f.name)}_{i + 1}", causality="parameter", variability="fixed",
                    type="Real", unit=unit,
                    description=f"{meta['description']} Entry {i + 1} of {len(value)}.{converted}",
                    start=_to_fmu(float(item), meta["unit"]), min=lo, max=hi,
                    field=f.name, index=i,
                ))
        else:
            out.append(Var(
                name=f.name, causality="parameter", variability="fixed", type="Real", unit=unit,
                description=meta["description"] + converted,
                start=_to_fmu(float(value), meta["unit"]), min=lo, max=hi, field=f.name,
            ))
    return tuple(out)


def values_from_params(params: SPParams) -> dict[str, float]:
    """FMU parameter values (FMU units) of a parameter set: name -> value."""
    return {v.name: v.start for v in sp_parameter_vars(params, type(params))}


def params_from_values(spec: FmuSpec, values: Mapping[str, float], params_type: type = SPParams) -> SPParams:
    """The ``params_type`` instance that the FMU parameter `values` (FMU units) describe.

    Each value is checked against its FMU range first, so that the message names the FMU
    variable and unit; ``SPParams`` then checks what involves several fields.

    Raises
    ------
    ValueError
        If a value is out of range or the set is inconsistent.
    """
    kwargs: dict[str, object] = {}
    tuples: dict[str, dict[int, float]] = {}
    units = {f.name: f.metadata["unit"] for f in fields(params_type)}
    for var in spec.parameters:
        if var.field is None:
            continue
        value = float(values[var.name])
        var.check(value)
        value = _from_fmu(value, units[var.field])
        if var.index is None:
            kwargs[var.field] = value
        else:
            tuples.setdefault(var.field, {})[var.index] = value
    for name, items in tuples.items():
        kwargs[name] = tuple(items[i] for i in range(len(items)))
    try:
        return params_type(**kwargs)
    except ValueError as exc:
        raise ValueError(f"invalid vehicle parameters: {exc}") from None


# --------------------------------------------------------------------------- the FMUs

NEDC_DURATION = 1180.0
"""Duration of the NEDC, the default experiment of both FMUs. [s]"""

_INTEGER_OUTPUTS = {"gear"}


def _output_vars(table):
    """FMU outputs from rows (name, unit, description) of a results table (the gear an Integer)."""
    return tuple(Var(name, "output", "discrete" if name in _INTEGER_OUTPUTS else "continuous",
                     "Integer" if name in _INTEGER_OUTPUTS else "Real",
                     None if name in _INTEGER_OUTPUTS else unit, description)
                 for name, unit, description in table)


_CYCLE_DURATION = Var("cycle_duration", "output", "discrete", "Real", "s",
                      "End of the simulated cycle, known after initialisation: the cycle's duration plus "
                      "any idle added so that it rests for a at its start and end; past it the outputs hold")

INVERSE = FmuSpec(
    model_identifier="StiffPowertrainInverse",
    description=(
        "Stiff power train (Froberg & Nielsen 2008, SP) driven through a drive cycle by inverse "
        "simulation: implicit driver (smoothed cycle) and stable inversion, computed once at "
        "initialisation and read off at each communication point."
    ),
    variables=(
        Var("cycle", "parameter", "fixed", "String", None,
            "Drive cycle: built-in name (NEDC, NEDC_gears, UDDS, FTP75, HWFET, US06, WLTC3b) or path of a "
            "CSV file (time [s], speed [km/h] or speed_mps [m/s]; optional gear (prescribed, 0 = neutral) "
            "and grade [%] or altitude [m]); a relative path is resolved against the host's working "
            "directory", start="NEDC"),
        Var("a", "parameter", "fixed", "Real", "s",
            "Tracking time constant of the implicit driver: half-width of the smoothing kernel",
            start=5.0, min=0.1, max=60.0),
        Var("dt", "parameter", "fixed", "Real", "s",
            "Internal time grid of the inverse simulation; outputs are linear between grid points",
            start=0.1, min=1e-3, max=1.0),
        Var("solver", "parameter", "fixed", "String", None,
            "Inverse solver, kept for setups that set it: 'compiled' and 'walker' both run the compiled "
            "hybrid inverse every power train runs (milliseconds per cycle); any other value is an error",
            start="compiled"),
        *sp_parameter_vars(),
        *_output_vars(INVERSE_OUTPUTS),
        _CYCLE_DURATION,
    ),
    default_experiment=(0.0, NEDC_DURATION, 0.1),
)
"""``StiffPowertrainInverse``: cycle in, required inputs and the states out."""

FORWARD = FmuSpec(
    model_identifier="StiffPowertrainForward",
    description=(
        "Stiff power train (Froberg & Nielsen 2008, SP), forward dynamic simulation: throttle "
        "area, brake force, gear and road grade in, vehicle and engine states out; starts at rest, idling."
    ),
    variables=(
        Var("A_eff", "input", "continuous", "Real", "m2",
            "Effective throttle area (the model limits it to [throttle_area_min, throttle_area_max])",
            start=SPParams().throttle_area_min, min=0.0),
        Var("brake_force", "input", "continuous", "Real", "N",
            "Brake force at the wheels, >= 0, opposing motion", start=0.0, min=0.0),
        Var("gear", "input", "discrete", "Integer", None,
            "Engaged gear; 0 = neutral, clutch open", start=0, min=0, max=SPParams().n_gears),
        Var("road_grade", "input", "continuous", "Real", "rad",
            "Road grade angle, positive uphill (connect the inverse FMU's road_grade_hold, or road_grade); "
            "0: level road", start=0.0, min=-MAX_ROAD_GRADE, max=MAX_ROAD_GRADE),
        *sp_parameter_vars(),
        Var("v", "output", "continuous", "Real", "m/s", "Vehicle speed"),
        Var("omega_e", "output", "continuous", "Real", "rad/s", "Engine speed"),
        Var("p_i", "output", "continuous", "Real", "Pa", "Intake manifold pressure"),
        Var("fuel_rate", "output", "continuous", "Real", "kg/s",
            "Fuel mass flow floored at the idle flow: the integrand of the fuel figure"),
        Var("fuel_mass", "output", "continuous", "Real", "kg", "Fuel burnt since the start"),
        *_output_vars(row for row in INVERSE_OUTPUTS if row[0] in CO2_FROM_FUEL),
        Var("distance", "output", "continuous", "Real", "m", "Distance travelled since the start"),
        Var("F_wheel", "output", "continuous", "Real", "N",
            "Tractive force at the wheels, > 0 when propelling"),
    ),
    default_experiment=(0.0, NEDC_DURATION, 0.1),
)
"""``StiffPowertrainForward``: the same model stepped forward from its inputs."""

FP_INVERSE = FmuSpec(
    model_identifier="FlexiblePowertrainInverse",
    description=(
        "Flexible power train (Froberg & Nielsen 2008, FP: driveshaft spring and damper, relative "
        "degree 3, stable zero dynamics) driven through a drive cycle by inverse simulation; the "
        "smoothed cycle, the zero dynamics and the required inputs are computed at initialisation."
    ),
    variables=(*INVERSE.variables[:3], *sp_parameter_vars(params_type=FPParams),
               *_output_vars(FP_INVERSE_OUTPUTS), _CYCLE_DURATION),
    default_experiment=(0.0, NEDC_DURATION, 0.1),
)
"""``FlexiblePowertrainInverse``: cycle in, required inputs and the four states out."""

FP_FORWARD = FmuSpec(
    model_identifier="FlexiblePowertrainForward",
    description=(
        "Flexible power train (Froberg & Nielsen 2008, FP), forward dynamic simulation: throttle "
        "area, brake force, gear and road grade in, vehicle, engine and driveshaft states out; starts at rest "
        "in neutral, idling, the clutch slipping at launch and locking when the speeds meet."
    ),
    variables=(*FORWARD.inputs, *sp_parameter_vars(params_type=FPParams),
               *(v for v in FORWARD.variables if v.causality == "output"),
               Var("theta_d", "output", "continuous", "Real", "rad",
                   "Driveshaft twist at the wheels (both shafts together)")),
    default_experiment=(0.0, NEDC_DURATION, 0.1),
)
"""``FlexiblePowertrainForward``: the FP model stepped forward from its inputs."""


# --------------------------------------------------------------------------- a model of your own

def model_specs(model, inverse_id: str, forward_id: str, trajectory: str, duration: float,
                mode: str | None = None) -> tuple[FmuSpec, FmuSpec]:
    """Inverse and forward FMU specs of a single-mode :class:`~invdyn.modeldef.ModelDefinition`
    (see :mod:`invdyn.generic`): the inverse takes a desired-output table, the forward the
    mode's free inputs; every parameter of the model's dataclass is an FMU parameter."""
    m = model.mode(mode) if mode else model.modes[0]
    units = {s.name: s for s in (*model.states, *model.inputs, *model.outputs)}
    x_nom, u_nom = model.nominal(model.params())
    params = sp_parameter_vars(params_type=model.params)
    extra_outputs = [s for s in model.outputs if s.name not in model.state_names]
    inverse = FmuSpec(
        model_identifier=inverse_id,
        description=f"{model.name} ({model.description}) driven along a desired-output table by inversion",
        variables=(
            Var("trajectory", "parameter", "fixed", "String", None,
                "Desired outputs: CSV path with columns time [s] and " + ", ".join(model.output_names),
                start=trajectory),
            Var("a", "parameter", "fixed", "Real", "s", "Tracking time constant of the implicit driver",
                start=1.0, min=1e-3, max=60.0),
            Var("dt", "parameter", "fixed", "Real", "s", "Internal grid of the inverse simulation",
                start=0.01, min=1e-4, max=1.0),
            *params,
            *(Var(f"{s.name}_ref", "output", "continuous", "Real", s.unit, f"Smoothed desired {s.description}")
              for s in model.outputs),
            *(Var(s.name, "output", "continuous", "Real", s.unit, s.description) for s in model.states),
            *(Var(n, "output", "continuous", "Real", units[n].unit, f"Required {units[n].description}")
              for n in m.free),
            *(Var(f"{n}_hold", "output", "continuous", "Real", units[n].unit,
                  f"Mean of the required {units[n].description} over the next grid step: the input to hold")
              for n in m.free),
        ),
        default_experiment=(0.0, duration, 0.01),
    )
    forward = FmuSpec(
        model_identifier=forward_id,
        description=f"{model.name} ({model.description}) stepped forward from its inputs",
        variables=(
            *(Var(n, "input", "continuous", "Real", units[n].unit, units[n].description, start=float(u_nom[n]))
              for n in m.free),
            *params,
            *(Var(f"{s.name}_start", "parameter", "fixed", "Real", s.unit, f"Initial {s.description}",
                  start=float(x_nom[s.name])) for s in model.states),
            *(Var(s.name, "output", "continuous", "Real", s.unit, s.description)
              for s in (*model.states, *extra_outputs)),
        ),
        default_experiment=(0.0, duration, 0.01),
    )
    return inverse, forward
