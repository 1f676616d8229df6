"""Result containers shared by the simulations, the FMU slaves and the CLI."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


#: CO2 per kg of petrol burnt: carbon mass fraction 0.865 (EN 228 petrol, about CH1.86)
#: times 44.01/12.011 (complete combustion). [kg/kg]
CO2_PER_KG_FUEL = 3.17
#: CO2 outputs and the fuel output each is CO2_PER_KG_FUEL times
CO2_FROM_FUEL = {"co2_rate": "fuel_rate", "co2_mass": "fuel_mass"}


def with_co2(values: dict) -> dict:
    """``values`` (outputs at one instant, with fuel_rate [kg/s] and fuel_mass [kg]) plus
    co2_rate [kg/s] and co2_mass [kg]."""
    return {**values, **{co2: values[fuel] * CO2_PER_KG_FUEL for co2, fuel in CO2_FROM_FUEL.items()}}


@dataclass(frozen=True)
class Interval:
    """A time interval with the largest deviation inside it.

    Attributes
    ----------
    start, end : float
        Interval bounds. [s]
    max_deviation : float
        Largest absolute deviation inside the interval (meaning given by the owner). [m/s]
    """

    start: float
    end: float
    max_deviation: float


@dataclass
class SimulationResult:
    """Simulation of one cycle (inverse or forward), sampled on a uniform grid.

    All arrays share the grid ``t``. Names and units are the FMU output names.
    """

    t: np.ndarray              # [s]
    v_ref: np.ndarray          # reference: smoothed cycle (inverse) or raw cycle (forward) [m/s]
    v: np.ndarray              # achieved speed [m/s]
    A_eff: np.ndarray          # effective throttle area [m2]
    brake_force: np.ndarray    # [N], >= 0
    gear: np.ndarray           # int, 0 = neutral
    omega_e: np.ndarray        # [rad/s]
    p_i: np.ndarray            # [Pa]
    F_wheel: np.ndarray        # tractive force at the wheels [N]
    fuel_rate: np.ndarray      # floored at idle flow [kg/s]
    fuel_mass: np.ndarray      # cumulative [kg]
    distance: np.ndarray       # cumulative [m]
    theta_d: np.ndarray | None = None   # driveshaft twist, flexible power train only [rad]
    A_eff_hold: np.ndarray | None = None        # mean of A_eff over [t, t + dt] (inverse) [m2]
    brake_force_hold: np.ndarray | None = None  # mean of brake_force over [t, t + dt] (inverse) [N]
    road_grade: np.ndarray | None = None        # road grade angle the run used, positive uphill [rad]
    road_grade_hold: np.ndarray | None = None   # mean of road_grade over [t, t + dt] (inverse) [rad]
    saturations: list[Interval] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    @property
    def co2_rate(self) -> np.ndarray:
        """CO2 mass flow from the fuel flow. [kg/s]"""
        return self.fuel_rate * CO2_PER_KG_FUEL

    @property
    def co2_mass(self) -> np.ndarray:
        """CO2 emitted since the start. [kg]"""
        return self.fuel_mass * CO2_PER_KG_FUEL

    def fuel_l_per_100km(self, fuel_density: float) -> float:
        """Fuel consumption over the run. [L/100 km]"""
        return fuel_per_100km(self.fuel_mass[-1], self.distance[-1], fuel_density)


def co2_per_km(fuel_mass: float, distance: float) -> float:
    """CO2 emitted per distance from burnt fuel mass [kg] and distance [m]. [g/km]"""
    if distance <= 0.0:
        raise ValueError("distance travelled is zero: CO2 per distance undefined")
    return fuel_mass * CO2_PER_KG_FUEL * 1e3 / (distance / 1e3)


def fuel_per_100km(fuel_mass: float, distance: float, fuel_density: float) -> float:
    """Fuel consumption from burnt mass [kg], distance [m] and density [kg/L]. [L/100 km]"""
    if distance <= 0.0:
        raise ValueError("distance travelled is zero: fuel consumption per distance undefined")
    return fuel_mass / fuel_density / (distance / 1e5)


#: Outputs of an inverse simulation, in FMU order: (name, unit, description).
INVERSE_OUTPUTS = (
    ("v_ref", "m/s", "Smoothed drive cycle: the implicit driver's desired speed"),
    ("v", "m/s", "Speed achieved by the inverse solution (v_ref except during and after a saturation until it rejoins)"),
    ("A_eff", "m2", "Effective throttle area required to follow v"),
    ("brake_force", "N", "Brake force required to follow v (>= 0, opposing motion)"),
    ("A_eff_hold", "m2", "Mean effective throttle area over the next grid step [t, t + dt]: the input to hold "
                         "over that step (feed this to a forward model that holds its inputs)"),
    ("brake_force_hold", "N", "Mean brake force over the next grid step [t, t + dt]: the input to hold over that step"),
    ("road_grade", "rad", "Road grade angle the inverse used, positive uphill: the cycle's grade smoothed like its "
                          "speed (0 on level road)"),
    ("road_grade_hold", "rad", "Mean road grade over the next grid step [t, t + dt]: feed it to a forward model's "
                               "road_grade input, with the other step means"),
    ("gear", "1", "Engaged gear; 0 = neutral, clutch open"),
    ("omega_e", "rad/s", "Engine speed"),
    ("p_i", "Pa", "Intake manifold pressure"),
    ("F_wheel", "N", "Tractive force at the wheels, > 0 when propelling"),
    ("fuel_rate", "kg/s", "Fuel mass flow floored at the idle flow: the integrand of the fuel figure"),
    ("fuel_mass", "kg", "Fuel burnt since the start"),
    ("co2_rate", "kg/s", "CO2 mass flow from the fuel flow above (3.17 kg CO2 per kg petrol)"),
    ("co2_mass", "kg", "CO2 emitted since the start (3.17 kg CO2 per kg petrol)"),
    ("distance", "m", "Distance travelled since the start"),
)


#: Outputs of an inverse simulation of the flexible power train (FP).
FP_INVERSE_OUTPUTS = INVERSE_OUTPUTS + (("theta_d", "rad", "Driveshaft twist at the wheels (both shafts together)"),)


_STEP_OUTPUTS = {"A_eff_hold", "brake_force_hold", "road_grade_hold"}


def step_means(values, mids):
    """Mean of an input over each grid step [t_k, t_k + dt] by Simpson's rule from its values
    at both ends and at the midpoint (``mids[k]``; NaN where unknown: the trapezoid then):
    the value a host that holds its inputs over the step needs (a held instantaneous value
    lags by half a step). The last entry keeps its value."""
    values = np.asarray(values, dtype=float)
    out = values.copy()
    if len(values) > 1:
        mid = np.asarray(mids[: len(values) - 1], dtype=float)
        mid = np.where(np.isfinite(mid), mid, 0.5 * (values[:-1] + values[1:]))
        out[:-1] = (values[:-1] + 4.0 * mid + values[1:]) / 6.0
    return out


def grid_index(t_grid, t: float) -> int:
    """Index of the last grid point at or before ``t``, within the grid; a host's t may miss a
    grid point by round-off, so it snaps within 1e-9 of a step."""
    k = int(np.searchsorted(t_grid, t + 1e-9 * (t_grid[1] - t_grid[0]), side="right")) - 1
    return min(max(k, 0), len(t_grid) - 1)


class OutputTable:
    """The outputs ``outputs`` (rows name, unit, description) of ``result``, read off at any time:
    what an inverse FMU does at every communication point, so the columns are stacked once.

    Real outputs are linear between grid points; the step means (``*_hold``) and the gear hold
    over the step that starts at the last grid point at or before t (the gear changes only on the
    grid); CO2 outputs are the fuel outputs times :data:`CO2_PER_KG_FUEL`. Outside the grid the
    end values hold.
    """

    def __init__(self, result: SimulationResult, outputs=INVERSE_OUTPUTS):
        names = [name for name, _, _ in outputs]
        self.t = np.asarray(result.t, dtype=float)
        self._co2 = [(name, CO2_FROM_FUEL[name]) for name in names if name in CO2_FROM_FUEL]
        # the fuel outputs a CO2 output is computed from are read off even when not asked for
        wanted = names + [fuel for _, fuel in self._co2 if fuel not in names]
        self._linear = [n for n in wanted if n not in _STEP_OUTPUTS and n != "gear" and n not in CO2_FROM_FUEL]
        self._held = [n for n in names if n in _STEP_OUTPUTS]
        self._gear = "gear" in names

        def stack(columns):
            return (np.column_stack([np.asarray(getattr(result, n), dtype=float) for n in columns]) if columns
                    else np.zeros((len(self.t), 0)))
        self._lin, self._hold = stack(self._linear), stack(self._held)
        self._gears = np.asarray(result.gear, dtype=int) if self._gear else None
        self._order = names

    def at(self, t: float) -> dict:
        """Every output at time ``t`` [s], by name, in the order of ``outputs``."""
        grid = self.t
        k = grid_index(grid, t)
        # the weight of grid point k + 1, clamped so that the end values are held outside the grid
        w = min(max((t - grid[k]) / (grid[k + 1] - grid[k]), 0.0), 1.0) if k + 1 < len(grid) else 0.0
        row = self._lin[k] if w == 0.0 else self._lin[k] + w * (self._lin[k + 1] - self._lin[k])
        values = dict(zip(self._linear, row.tolist()))
        values.update(zip(self._held, self._hold[k].tolist()))
        if self._gear:
            values["gear"] = int(self._gears[k])
        for co2, fuel in self._co2:
            values[co2] = values[fuel] * CO2_PER_KG_FUEL
        return {name: values[name] for name in self._order}


def sample(result: SimulationResult, t: float, outputs=INVERSE_OUTPUTS) -> dict:
    """All outputs of ``result`` at time ``t`` [s] (:class:`OutputTable`; build one to read
    off many times)."""
    return OutputTable(result, outputs).at(t)
