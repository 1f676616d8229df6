"""The units of the built FMUs, pinned from physics, independently of the spec tables.

``test_fmus.test_description_matches_spec`` checks each built ``modelDescription.xml`` against
the spec that generated it, so a wrong unit in the spec (``omega_e`` in ``1`` instead of
``rad/s``) passes there. The tables below are written by hand from the physics of each
variable, not read from ``invdyn.fmu_spec`` or ``invdyn.de_spec``: this file imports nothing
of the package. A new Real variable fails :func:`test_every_real_variable_has_a_decided_unit`
until someone decides its unit here.

Spelling: the FMUs use SI unit strings with ``.`` for a product, ``/`` for a quotient, a
trailing digit for a power (``m2``, ``Pa.s2/rad2``), ``1`` for dimensionless, and count the
radian as a unit (``rad/s``, ``N.m/rad``), as Modelica's SI units do.
"""
from __future__ import annotations

from collections import defaultdict

import pytest
from fmpy import read_model_description

# --------------------------------------------------------------------------- the tables

PHYSICAL_UNITS: dict[str, str] = {
    # --- time
    "a": "s",                          # half-width of the driver's smoothing kernel
    "dt": "s",                         # internal time grid of an inverse FMU
    "egr_time_constant": "s",          # first-order EGR actuator
    # --- vehicle (SP, FP)
    "vehicle_mass": "kg",
    "wheel_radius": "m",
    "frontal_area": "m2",
    "air_density": "kg/m3",
    "rolling_speed_scale": "m/s",      # speed scale of the tanh sign of rolling resistance
    "road_grade": "rad",               # an angle (the CSV's grade column is in %, not this)
    "road_grade_hold": "rad",          # its mean over the step
    "gravity": "m/s2",
    "wheel_inertia": "kg.m2",
    "brake_hold_force": "N",
    "upshift_speed_1": "m/s", "upshift_speed_2": "m/s", "upshift_speed_3": "m/s", "upshift_speed_4": "m/s",
    "downshift_speed_1": "m/s", "downshift_speed_2": "m/s", "downshift_speed_3": "m/s",
    "downshift_speed_4": "m/s",
    "declutch_speed": "m/s",
    "launch_slip_width": "rad/s",      # width of a smooth max between two engine speeds
    # --- petrol engine (SP, FP)
    "engine_displacement": "m3",       # SP, FP and DE: displaced volume per cycle
    "engine_inertia": "kg.m2",
    "idle_speed": "rad/s",
    "max_engine_speed": "rad/s",
    "intake_manifold_volume": "m3",    # SP, FP and DE
    "intake_temperature": "K",         # SP, FP and DE
    "ambient_pressure": "Pa",          # SP, FP and DE
    "ambient_temperature": "K",        # SP, FP and DE
    "exhaust_pressure": "Pa",
    "gas_constant": "J/(kg.K)",        # specific gas constant R, SP, FP and DE
    "fuel_heating_value": "J/kg",      # lower heating value
    "friction_mep_0": "Pa",            # FMEP = c0 + c1 omega_e + c2 omega_e^2, omega_e in rad/s:
    "friction_mep_1": "Pa.s/rad",      # Pa / (rad/s)
    "friction_mep_2": "Pa.s2/rad2",    # Pa / (rad/s)^2
    "throttle_area_min": "m2",
    "throttle_area_max": "m2",
    "idle_fuel_rate": "kg/s",
    "fuel_density": "kg/m3",
    # --- driveshaft (FP)
    "driveshaft_stiffness": "N.m/rad",     # torque per twist angle
    "driveshaft_damping": "N.m.s/rad",     # torque per twist rate
    # --- drive-train inputs and outputs (SP, FP)
    "A_eff": "m2",                     # effective throttle area
    "A_eff_hold": "m2",
    "brake_force": "N",
    "brake_force_hold": "N",
    "v": "m/s",
    "v_ref": "m/s",
    "omega_e": "rad/s",
    "p_i": "Pa",                       # intake manifold pressure, SP, FP and DE
    "F_wheel": "N",
    "fuel_rate": "kg/s",
    "fuel_mass": "kg",
    "co2_rate": "kg/s",                # CO2 mass flow
    "co2_mass": "kg",                  # CO2 mass emitted since the start
    "distance": "m",
    "cycle_duration": "s",             # end of the simulated cycle
    "theta_d": "rad",                  # driveshaft twist angle
    # --- diesel gas flow (DE) parameters
    "engine_speed": "rad/s",
    "fuel_flow": "kg/s",
    "exhaust_manifold_volume": "m3",
    "exhaust_temperature": "K",
    "egr_area_max": "m2",
    "turbo_inertia": "kg.m2",
    "compressor_flow_coefficient": "kg/rad",   # W_c [kg/s] = k_c omega_t [rad/s]
    "vgt_area_max": "m2",
    # --- diesel gas flow (DE) inputs, states, required inputs
    "u_egr": "m2",                     # EGR valve area command: A_egr' = (u_egr - A_egr) / tau
    "A_vgt": "m2",                     # effective turbine area: W_t = A_vgt p_e sqrt(...) / sqrt(R T_e)
    "p_e": "Pa",
    "omega_t": "rad/s",
    "A_egr": "m2",
}
"""Variable name -> SI unit as it must appear in ``modelDescription.xml``, for every variable
with a physical dimension. One name means one quantity in every FMU."""

DIMENSIONLESS: frozenset[str] = frozenset({
    # vehicle and driveline
    "drag_coefficient", "rolling_coefficient", "final_drive_ratio", "driveline_efficiency",
    "gear_ratio_1", "gear_ratio_2", "gear_ratio_3", "gear_ratio_4", "gear_ratio_5",
    "clutch_slip_speed_ratio",         # an engine speed over idle speed
    # petrol engine: ratios and efficiencies
    "heat_capacity_ratio", "volumetric_efficiency", "air_fuel_ratio", "indicated_efficiency",
    "psi_linear_ratio",                # a pressure ratio p_i / p_a
    # diesel gas flow: ratios, efficiencies, an exponent
    "air_heat_capacity_ratio", "exhaust_heat_capacity_ratio", "stoichiometric_afr",
    "egr_psi_linear_ratio", "compressor_efficiency", "turbine_efficiency", "turbine_flow_exponent",
    # diesel gas flow outputs: normalised air-fuel ratio and EGR mass fraction
    "lambda", "x_egr", "lambda_ref", "x_egr_ref", "lambda_start", "x_egr_start",
})
"""Real variables without a physical dimension: they carry the unit ``1``."""

BASE_EXPONENTS: dict[str, dict[str, int]] = {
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
    "N": {"kg": 1, "m": 1, "s": -2},                         # kg m / s2
    "Pa": {"kg": 1, "m": -1, "s": -2},                       # N / m2
    "J/kg": {"m": 2, "s": -2},                               # (kg m2 / s2) / kg
    "J/(kg.K)": {"m": 2, "s": -2, "K": -1},
    "Pa.s/rad": {"kg": 1, "m": -1, "s": -1, "rad": -1},
    "Pa.s2/rad2": {"kg": 1, "m": -1, "rad": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
"""Unit -> exponents of the SI base units (worked out by hand), for the ``UnitDefinitions``."""

BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")   # FMI 2.0 BaseUnit attributes

PAIRS = {
    "StiffPowertrain": ("StiffPowertrainInverse", "StiffPowertrainForward"),
    "FlexiblePowertrain": ("FlexiblePowertrainInverse", "FlexiblePowertrainForward"),
    "DieselGasFlow": ("DieselGasFlowInverse", "DieselGasFlowForward"),
}
"""Model -> (inverse, forward) model identifiers of the shipped FMUs."""


# --------------------------------------------------------------------------- helpers

@pytest.fixture(scope="module")
def descriptions(fmu_paths):
    """Model identifier -> the built FMU's model description (read once per module)."""
    return {model: read_model_description(str(path)) for model, path in fmu_paths.items()}


def _expected_unit(name: str) -> str | None:
    if name in PHYSICAL_UNITS:
        return PHYSICAL_UNITS[name]
    if name in DIMENSIONLESS:
        return "1"
    return None


# --------------------------------------------------------------------------- the tests

def test_tables_are_disjoint_and_units_worked_out():
    assert not DIMENSIONLESS & PHYSICAL_UNITS.keys(), "a variable is either dimensioned or not"
    assert set(PHYSICAL_UNITS.values()) <= BASE_EXPONENTS.keys()


def test_every_shipped_fmu_is_built(descriptions):
    assert sorted(descriptions) == sorted(m for pair in PAIRS.values() for m in pair)


@pytest.mark.parametrize("model", sorted(m for pair in PAIRS.values() for m in pair))
def test_every_real_variable_has_a_decided_unit(descriptions, model):
    """Each Real variable of each FMU carries the unit decided above; a variable in neither
    table is an error (decide its unit here), as is a unit on an Integer or String."""
    wrong, undecided = [], []
    for v in descriptions[model].modelVariables:
        if v.type != "Real":
            assert v.unit is None, f"{model}.{v.name}: a {v.type} takes no unit"
            continue
        expected = _expected_unit(v.name)
        if expected is None:
            undecided.append(f"{v.name} [{v.unit}]")
        elif v.unit != expected:
            wrong.append(f"{v.name}: {v.unit!r}, expected {expected!r}")
    assert not wrong, f"{model}: wrong units: {wrong}"
    assert not undecided, (f"{model}: Real variables in neither PHYSICAL_UNITS nor DIMENSIONLESS of "
                           f"tests/test_fmu_units.py (decide their unit there): {undecided}")


@pytest.mark.parametrize("model", sorted(m for pair in PAIRS.values() for m in pair))
def test_unit_definitions_decompose_into_si_base_units(descriptions, model):
    """Every unit used is defined once, with the base-unit exponents worked out by hand."""
    md = descriptions[model]
    used = {v.unit for v in md.modelVariables if v.type == "Real"}
    defined = [u.name for u in md.unitDefinitions]
    assert len(defined) == len(set(defined)), f"{model}: a unit is defined twice"
    assert used <= set(defined), f"{model}: units used but not defined: {used - set(defined)}"
    for unit in md.unitDefinitions:
        assert unit.name in BASE_EXPONENTS, f"{model}: unit {unit.name!r} not worked out here"
        base = unit.baseUnit
        exponents = {b: getattr(base, b) for b in BASE_UNITS if getattr(base, b)}
        assert exponents == BASE_EXPONENTS[unit.name], (model, unit.name)
        assert (base.factor, base.offset) == (1.0, 0.0), (model, unit.name)   # SI: no scaling


def test_table_has_no_stale_entries(descriptions):
    """Every name in the tables is a variable of some FMU (a renamed variable shows here)."""
    names = {v.name for md in descriptions.values() for v in md.modelVariables if v.type == "Real"}
    stale = (PHYSICAL_UNITS.keys() | DIMENSIONLESS) - names
    assert not stale, f"in tests/test_fmu_units.py but in no FMU: {sorted(stale)}"


@pytest.mark.parametrize("model", sorted(PAIRS))
def test_inverse_and_forward_share_units(descriptions, model):
    """A variable of both FMUs of a model (parameters, the forward inputs that the inverse
    computes, the states both output) has one unit in both."""
    inverse, forward = (descriptions[m] for m in PAIRS[model])
    units_inv = {v.name: v.unit for v in inverse.modelVariables}
    units_fwd = {v.name: v.unit for v in forward.modelVariables}
    shared = units_inv.keys() & units_fwd.keys()
    # the pair is wired by name: the forward FMU's inputs are outputs of the inverse FMU
    assert {v.name for v in forward.modelVariables if v.causality == "input"} <= shared, model
    differ = {n: (units_inv[n], units_fwd[n]) for n in shared if units_inv[n] != units_fwd[n]}
    assert not differ, f"{model}: (inverse, forward) units differ: {differ}"


def test_same_name_same_unit_across_models(descriptions):
    """One name, one quantity: p_i, ambient_pressure, gas_constant, ... have one unit in
    every FMU of every model."""
    seen: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for model, md in descriptions.items():
        for v in md.modelVariables:
            seen[v.name][str(v.unit)].append(model)
    differ = {name: dict(units) for name, units in seen.items() if len(units) > 1}
    assert not differ, f"variables whose unit depends on the FMU: {differ}"
