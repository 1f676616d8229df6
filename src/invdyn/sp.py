"""Stiff power train (SP), Froberg & Nielsen 2008 eqs. (41)-(43), as one physical definition.

States x = (v, p_i): vehicle speed and intake manifold pressure. Inputs: effective throttle
area A_eff, brake force F_b and the gear (0 = neutral, clutch open). Output y = v.
The engine is a mean-value model: throttle flow through A_eff with the compressible-flow
function Psi (choked below the critical ratio, regularised near p_i = p_a), isothermal intake
manifold, cylinder air flow through the volumetric efficiency, fuel at a fixed air-fuel ratio,
indicated torque from fuel energy, pumping and friction (Heywood-type FMEP polynomial).
The driveline is stiff; clutch slip at launch is a smooth maximum between the wheel-side engine
speed and idle, so the engine never runs below idle and standstill in gear is an equilibrium.

Every function takes numpy arrays or floats and the frozen parameter set ``SPParams``; the
ones that make up the equations also take an ``ops`` backend (:mod:`invdyn.ops`), so that
the inversion engine can evaluate the very same functions with sympy symbols. :data:`MODEL`
is the definition the engine inverts (``python -m invdyn.codegen`` writes its inverse);
forward simulation, inverse simulation and both FMUs use these functions and nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from .cycles import Cycle, CycleError
from .modeldef import DrivelineState, HybridRules, Mode, ModelDefinition, Signal
from .modeldef import change_gear as change_gear_compiled
from .ops import NUMERIC


def _p(default, unit, doc, lo=None, hi=None):
    """A parameter field with its unit, its one-line justification and its valid range."""
    return field(default=default, metadata={"unit": unit, "description": doc, "min": lo, "max": hi})


@dataclass(frozen=True)
class SPParams:
    """Parameters of the stiff power train: a typical 2.0 L petrol sedan with a 5-speed manual.

    Every field carries its SI unit, a one-line justification and its valid range in
    ``dataclasses.fields(SPParams)[i].metadata``. Change values with :meth:`replace`.
    """

    # --- vehicle and road load
    vehicle_mass: float = _p(1500.0, "kg", "Mid-size sedan kerb mass plus driver and test load (paper: 1700 kg).", 300.0, 5000.0)
    wheel_radius: float = _p(0.30, "m", "Dynamic rolling radius of a 205/55 R16 tyre (paper: 0.3 and 0.45 m).", 0.15, 0.8)
    drag_coefficient: float = _p(0.30, "1", "Aerodynamic drag coefficient c_d of a modern sedan.", 0.1, 1.5)
    frontal_area: float = _p(2.2, "m2", "Frontal area of a mid-size sedan.", 0.5, 10.0)
    air_density: float = _p(1.2, "kg/m3", "Air density at 20 degC, sea level.", 0.5, 1.5)
    rolling_coefficient: float = _p(0.011, "1", "Rolling resistance coefficient of passenger-car tyres on asphalt (0.008-0.013).", 0.0, 0.05)
    rolling_speed_scale: float = _p(0.1, "m/s", "Speed scale of the tanh sign of rolling resistance: makes standstill an equilibrium.", 1e-3, 1.0)
    gravity: float = _p(9.81, "m/s2", "Standard gravity.", 9.7, 9.9)
    wheel_inertia: float = _p(3.2, "kg.m2", "Four wheels with tyres and brake discs, 0.8 kg m2 each.", 0.0, 50.0)
    brake_hold_force: float = _p(2000.0, "N", "Brake force the driver holds at standstill.", 0.0, 1e5)
    # --- driveline
    gear_ratios: tuple = _p((3.58, 2.02, 1.35, 1.03, 0.81), "1", "5-speed manual gearbox ratios, 1st to 5th (typical compact/mid-size sedan).")
    final_drive_ratio: float = _p(3.94, "1", "Final drive ratio matching the gearbox above.", 1.0, 10.0)
    driveline_efficiency: float = _p(0.94, "1", "Gearbox and final drive mechanical efficiency (constant, both directions).", 0.5, 1.0)
    upshift_speeds: tuple = _p((17.0, 34.0, 53.0, 73.0), "km/h", "Upshift speed from gear n to n+1; 1->2 above 15 km/h so NEDC's 15 km/h cruise is in 1st.")
    downshift_speeds: tuple = _p((11.0, 27.0, 45.0, 62.0), "km/h", "Downshift speed from gear n+1 to n (hysteresis below the upshift speeds).")
    declutch_speed: float = _p(10.0, "km/h", "Below this speed a driver braking to a stop opens the clutch (neutral); one who drives on keeps his gear.", 0.0, 50.0)
    launch_slip_width: float = _p(20.0, "rad/s", "Width of the smooth maximum between wheel-side engine speed and idle (clutch slip at launch).", 1.0, 100.0)
    # --- engine
    engine_displacement: float = _p(2.0e-3, "m3", "2.0 L four-cylinder naturally aspirated petrol engine (paper: 2.3 and 1.6 L). Below 1.6 L lower throttle_area_min with it (about 3e-6 m2 per litre): the default closed throttle passes more air than a smaller engine idles on.", 0.5e-3, 8e-3)
    engine_inertia: float = _p(0.15, "kg.m2", "Crankshaft, flywheel and clutch of a 2 L engine.", 0.01, 2.0)
    idle_speed: float = _p(83.8, "rad/s", "Idle speed 800 rpm.", 40.0, 150.0)
    max_engine_speed: float = _p(680.0, "rad/s", "Highest engine speed, 6500 rpm (the rev limit): a prescribed gear (a cycle's gear column) that would turn the engine faster is refused.", 200.0, 1500.0)
    intake_manifold_volume: float = _p(2.5e-3, "m3", "Intake manifold and plenum, about 1.25 times the displacement.", 0.2e-3, 20e-3)
    intake_temperature: float = _p(300.0, "K", "Isothermal intake manifold temperature.", 230.0, 400.0)
    ambient_pressure: float = _p(101325.0, "Pa", "Standard atmosphere upstream of the throttle.", 5e4, 1.2e5)
    ambient_temperature: float = _p(298.0, "K", "Ambient air temperature upstream of the throttle (25 degC).", 230.0, 330.0)
    exhaust_pressure: float = _p(1.05e5, "Pa", "Exhaust manifold pressure for the pumping loss (ambient plus back pressure).", 5e4, 2e5)
    gas_constant: float = _p(287.0, "J/(kg.K)", "Specific gas constant of air.", 280.0, 295.0)
    heat_capacity_ratio: float = _p(1.4, "1", "Ratio of specific heats of air.", 1.2, 1.45)
    volumetric_efficiency: float = _p(0.88, "1", "Volumetric efficiency of a 4-valve NA engine, held constant.", 0.3, 1.2)
    air_fuel_ratio: float = _p(14.7, "1", "Stoichiometric air-fuel ratio of petrol (lambda = 1 operation).", 10.0, 20.0)
    fuel_heating_value: float = _p(44.0e6, "J/kg", "Lower heating value of petrol.", 3e7, 5e7)
    indicated_efficiency: float = _p(0.37, "1", "Gross indicated efficiency of a port-injected SI engine at lambda = 1.", 0.1, 0.6)
    friction_mep_0: float = _p(45e3, "Pa", "Friction mean effective pressure, constant part (modern 2 L SI engine).", 0.0, 3e5)
    friction_mep_1: float = _p(95.5, "Pa.s/rad", "FMEP linear in engine speed: 0.1 bar per 1000 rpm.", 0.0, 1e4)
    friction_mep_2: float = _p(0.365, "Pa.s2/rad2", "FMEP quadratic in engine speed: 0.04 bar per (1000 rpm)^2.", 0.0, 100.0)
    throttle_area_min: float = _p(6.0e-6, "m2", "Effective area of the closed throttle (leakage and idle bypass), sized for the 2.0 L engine: 79 % of the area that holds its idle; scale it with engine_displacement.", 1e-7, 1e-3)
    throttle_area_max: float = _p(8.0e-4, "m2", "Effective area of the wide-open throttle (about 32 mm effective diameter).", 1e-5, 1e-2)
    psi_linear_ratio: float = _p(0.9, "1", "Pressure ratio above which Psi is linearised to 0 at p_i = p_a (removes Psi' -> -inf).", 0.6, 0.999)
    idle_fuel_rate: float = _p(1.2e-4, "kg/s", "Idle fuel flow, floor of the fuel integrand (0.58 L/h, the model's own idle flow).", 0.0, 1e-2)
    fuel_density: float = _p(0.745, "kg/L", "Density of petrol for L/100 km.", 0.6, 0.9)

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata.get("min"), f.metadata.get("max")
            if isinstance(value, tuple):
                if not all(np.isfinite(x) and x > 0 for x in value):
                    raise ValueError(f"{f.name} must hold positive finite numbers, got {value}")
                continue
            if not np.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value}")
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ValueError(f"{f.name} = {value} {f.metadata['unit']} is outside [{lo}, {hi}]")
        n = len(self.gear_ratios)
        if len(self.upshift_speeds) != n - 1 or len(self.downshift_speeds) != n - 1:
            raise ValueError(f"upshift_speeds and downshift_speeds need {n - 1} entries for {n} gears")
        if any(d >= u for d, u in zip(self.downshift_speeds, self.upshift_speeds)):
            raise ValueError("each downshift speed must be below the upshift speed of the same gear pair")
        if list(self.upshift_speeds) != sorted(self.upshift_speeds):
            raise ValueError("upshift_speeds must increase with the gear")
        if self.throttle_area_min >= self.throttle_area_max:
            raise ValueError("throttle_area_min must be below throttle_area_max")

    def replace(self, **changes) -> "SPParams":
        """A copy with some values changed (validated again)."""
        return replace(self, **changes)

    @property
    def n_gears(self) -> int:
        return len(self.gear_ratios)


def scalar_parameters() -> list:
    """The dataclass fields that are plain floats (those an FMU exposes one by one)."""
    return [f for f in fields(SPParams) if not isinstance(f.default, tuple)]


# ----------------------------------------------------------------------------- engine
def psi(pressure_ratio, P: SPParams, ops=NUMERIC):
    """Compressible-flow function Psi(Pi) of the throttle, Pi = p_i / p_a. [1]

    Choked (constant) below the critical ratio; above ``psi_linear_ratio`` it is a straight
    line to zero at Pi = 1 (the exact Psi has an infinite slope there), and negative beyond
    (reverse flow) on the same line.
    """
    g = P.heat_capacity_ratio
    crit = (2.0 / (g + 1.0)) ** (g / (g - 1.0))
    pr = ops.clip(pressure_ratio, crit, P.psi_linear_ratio)
    subsonic = ops.sqrt(2.0 * g / (g - 1.0) * (pr ** (2.0 / g) - pr ** ((g + 1.0) / g)))
    lin = P.psi_linear_ratio
    psi_lin = ops.sqrt(2.0 * g / (g - 1.0) * (lin ** (2.0 / g) - lin ** ((g + 1.0) / g)))
    linear = psi_lin * (1.0 - pressure_ratio) / (1.0 - lin)
    return ops.where(pressure_ratio > lin, linear, subsonic)


def throttle_flow(A_eff, p_i, P: SPParams, ops=NUMERIC):
    """Air mass flow through the throttle. [kg/s]"""
    return A_eff * P.ambient_pressure / ops.sqrt(P.gas_constant * P.ambient_temperature) * psi(p_i / P.ambient_pressure, P, ops)


def cylinder_air_flow(omega_e, p_i, P: SPParams, ops=NUMERIC):
    """Air mass flow into the cylinders (four-stroke, speed-density). [kg/s]"""
    return P.volumetric_efficiency * P.engine_displacement * omega_e * p_i / (4.0 * ops.pi * P.gas_constant * P.intake_temperature)


def fuel_flow(omega_e, p_i, P: SPParams, ops=NUMERIC):
    """Fuel mass flow of the model at lambda = 1 (not floored). [kg/s]"""
    return cylinder_air_flow(omega_e, p_i, P, ops) / P.air_fuel_ratio


def fuel_rate(omega_e, p_i, P: SPParams, ops=NUMERIC):
    """Fuel integrand: max(model fuel flow, idle flow). [kg/s]"""
    flow = fuel_flow(omega_e, p_i, P, ops)
    return ops.where(flow > P.idle_fuel_rate, flow, P.idle_fuel_rate)


def manifold_pressure_rate(omega_e, p_i, A_eff, P: SPParams, ops=NUMERIC):
    """dp_i/dt of the isothermal intake manifold. [Pa/s]"""
    gain = P.gas_constant * P.intake_temperature / P.intake_manifold_volume
    return gain * (throttle_flow(A_eff, p_i, P, ops) - cylinder_air_flow(omega_e, p_i, P, ops))


def _torque_coefficients(omega_e, P: SPParams, ops=NUMERIC):
    """Engine torque is affine in p_i: T_e = c1 p_i + c0(omega_e). Returns (c1, c0, dc0/domega)."""
    per_cycle = P.engine_displacement / (4.0 * ops.pi)
    indicated = (P.indicated_efficiency * P.fuel_heating_value * P.volumetric_efficiency
                 / (P.gas_constant * P.intake_temperature * P.air_fuel_ratio))
    c1 = per_cycle * (indicated + 1.0)          # indicated work plus the intake side of pumping
    fmep = P.friction_mep_0 + P.friction_mep_1 * omega_e + P.friction_mep_2 * omega_e**2
    c0 = -per_cycle * (P.exhaust_pressure + fmep)
    dc0 = -per_cycle * (P.friction_mep_1 + 2.0 * P.friction_mep_2 * omega_e)
    return c1, c0, dc0


def engine_torque(omega_e, p_i, P: SPParams, ops=NUMERIC):
    """Net engine torque: indicated minus pumping minus friction. [N m]"""
    c1, c0, _ = _torque_coefficients(omega_e, P, ops)
    return c1 * p_i + c0


# ----------------------------------------------------------------------------- driveline
def total_ratio(gear, P: SPParams):
    """Gearbox times final drive ratio; 0 in neutral. [1]"""
    if isinstance(gear, (int, np.integer)) and 0 <= gear <= P.n_gears:     # one gear: no arrays
        return P.gear_ratios[gear - 1] * P.final_drive_ratio if gear > 0 else 0.0
    ratios = np.concatenate([[0.0], np.asarray(P.gear_ratios, dtype=float)]) * P.final_drive_ratio
    return ratios[np.asarray(gear, dtype=int)]


def _smooth_max(x, floor, width, ops=NUMERIC):
    """0.5 (x + m + sqrt((x - m)^2 + w^2)) and its first two derivatives in x."""
    d = x - floor
    root = ops.sqrt(d * d + width * width)
    return 0.5 * (x + floor + root), 0.5 * (1.0 + d / root), 0.5 * width * width / root**3


def engine_speed(v, gear, P: SPParams):
    """Engine speed and its first two derivatives with respect to v in ``gear`` (0 = neutral)."""
    return engine_speed_at(v, total_ratio(gear, P), P)


def engine_speed_at(v, drive_ratio, P: SPParams, ops=NUMERIC):
    """Engine speed and its first two derivatives with respect to v.

    In gear the engine turns with the wheels above idle and slips the clutch to stay at idle
    below it (a smooth maximum of width ``launch_slip_width``); in neutral it idles at the
    same smooth maximum taken at standstill, so engaging first gear at rest changes nothing.

    ``drive_ratio`` is gearbox times final drive (0 in neutral).

    Returns
    -------
    omega_e : engine speed [rad/s]; domega_dv [rad/m]; d2omega_dv2 [rad s/m2]
    """
    ratio = drive_ratio / P.wheel_radius
    omega, d1, d2 = _smooth_max(ratio * v, P.idle_speed, P.launch_slip_width, ops)
    return omega, d1 * ratio, d2 * ratio * ratio


def effective_mass(v, gear, P: SPParams):
    """Effective mass and its derivative in v in ``gear``, see :func:`effective_mass_at`."""
    return effective_mass_at(v, total_ratio(gear, P), P)


def effective_mass_at(v, drive_ratio, P: SPParams, ops=NUMERIC):
    """Vehicle mass plus the rotating inertias seen at the wheels, and its derivative in v.

    The engine inertia enters through d(omega_e)/dv, so it vanishes while the clutch slips.
    Returns (m_eff [kg], dm_eff/dv [kg s/m]).
    """
    ratio = drive_ratio / P.wheel_radius
    _, d1, d2 = engine_speed_at(v, drive_ratio, P, ops)
    coupling = P.engine_inertia * P.driveline_efficiency * ratio
    return wheel_mass(P) + coupling * d1, coupling * d2


#: the road grade limit [rad] the models accept (atan 0.3, a 30 % grade: steeper than any road
#: a car is driven on; a cycle's grade column is checked against it)
MAX_ROAD_GRADE = 0.2915


def road_load(v, road_grade, P: SPParams, ops=NUMERIC):
    """Air drag, rolling resistance (smooth sign) and grade force against motion on a road of
    grade angle ``road_grade`` [rad] (positive uphill), and its derivative in v.

    Returns (F_road [N], dF_road/dv [N s/m]).
    """
    drag = 0.5 * P.air_density * P.drag_coefficient * P.frontal_area
    weight = P.vehicle_mass * P.gravity
    th = ops.tanh(v / P.rolling_speed_scale)
    rolling = P.rolling_coefficient * weight * ops.cos(road_grade)
    force = drag * v * ops.abs(v) + rolling * th + weight * ops.sin(road_grade)
    dforce = 2.0 * drag * ops.abs(v) + rolling * (1.0 - th * th) / P.rolling_speed_scale
    return force, dforce


def wheel_mass(P: SPParams):
    """Vehicle mass plus the wheel inertia seen at the contact patch, m_w. [kg]"""
    return P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2


def wheel_force(v, accel, road_grade, P: SPParams, ops=NUMERIC):
    """The force at the wheels that gives the vehicle the acceleration ``accel`` [m/s2] at speed
    v on the grade [rad]: its mass with the wheels' inertia, plus the road load, the engine's
    inertia aside (so also the driver's demand: he wants drive where this is positive). [N]"""
    return wheel_mass(P) * accel + road_load(v, road_grade, P, ops)[0]


def traction_force(v, p_i, gear, P: SPParams):
    """Engine torque brought to the wheels (before the engine-inertia term) in ``gear``. [N]"""
    return traction_force_at(v, p_i, total_ratio(gear, P), P)


def traction_force_at(v, p_i, drive_ratio, P: SPParams, ops=NUMERIC):
    """Engine torque brought to the wheels at total ratio ``drive_ratio``. [N]"""
    omega, _, _ = engine_speed_at(v, drive_ratio, P, ops)
    return engine_torque(omega, p_i, P, ops) * drive_ratio * P.driveline_efficiency / P.wheel_radius


def acceleration(v, p_i, gear, brake_force, P: SPParams, road_grade=0.0):
    """dv/dt of the forward model for given state and inputs. [m/s2]

    The brake is dry friction: it opposes motion and at standstill holds the vehicle unless
    the other forces exceed it (the vehicle never rolls backwards).
    """
    road, _ = road_load(v, road_grade, P)
    net = traction_force(v, p_i, gear, P) - road
    m_eff, _ = effective_mass(v, gear, P)
    moving = (v > 0.0) | (net > brake_force)
    return np.where(moving, (net - brake_force) / m_eff, 0.0)


def idle_state(P: SPParams):
    """Idle operating point in neutral: (omega_idle [rad/s], p_i [Pa], A_eff [m2]).

    The idle controller holds zero net torque at idle speed; its throttle area is the one that
    keeps that manifold pressure stationary.
    """
    omega, _, _ = engine_speed(0.0, 0, P)
    c1, c0, _ = _torque_coefficients(omega, P)
    p = -c0 / c1
    area = cylinder_air_flow(omega, p, P) / throttle_flow(1.0, p, P)
    if area <= P.throttle_area_min:
        raise ValueError(f"throttle_area_min = {P.throttle_area_min:g} m2 lets more air through than the engine "
                         f"needs at idle ({area:g} m2 holds idle): choose a smaller closed-throttle area, e.g. "
                         f"throttle_area_min={0.79 * area:.2g} (79 % of it, as the default for 2.0 L)")
    return float(omega), float(p), float(area)


# ----------------------------------------------------------------------------- gear selector
def gear_for_speed(v: float, P: SPParams) -> int:
    """Lowest gear whose upshift speed lies above v (the gear engaged from neutral)."""
    return shift_rule(0, 3.6 * v, False, True, False, P.n_gears, P.upshift_speeds, P.downshift_speeds,
                      P.declutch_speed, -1)


def check_prescribed_gears(cycle: Cycle, P: SPParams) -> None:
    """A cycle's prescribed gears (its ``gear`` column, if any) against this gearbox: every gear
    within 0..``n_gears``, never neutral while the cycle accelerates, and no gear that would turn
    the engine faster than ``max_engine_speed`` at the cycle's speed over its interval. There is
    no lower limit: below idle the clutch slips, as a driver's does (the NEDC's own sequence
    holds 2nd gear down to 10 km/h, 730 rpm here).

    Raises
    ------
    CycleError
        Naming the file and line of the first sample at fault.
    """
    gear, v = cycle.gear, cycle.speed
    if gear is None:
        return
    beyond = np.flatnonzero(gear > P.n_gears)
    if beyond.size:
        i = beyond[0]
        raise CycleError(f"{cycle.line_of(i)}: gear {gear[i]} is beyond the gearbox's {P.n_gears} gears "
                         f"(gear_ratios); 0 is neutral")
    rising = np.flatnonzero((gear[:-1] == 0) & (v[1:] > v[:-1]))
    if rising.size:
        i = rising[0]
        raise CycleError(f"{cycle.line_of(i)}: neutral (gear 0) while the cycle accelerates from "
                         f"{3.6 * v[i]:g} to {3.6 * v[i + 1]:g} km/h (t = {cycle.time[i]:g} to {cycle.time[i + 1]:g} s)")
    omega = np.maximum(v[:-1], v[1:]) * total_ratio(gear[:-1], P) / P.wheel_radius
    over = np.flatnonzero(omega > P.max_engine_speed)
    if over.size:
        i = over[0]
        raise CycleError(f"{cycle.line_of(i)}: gear {gear[i]} at {3.6 * max(v[i], v[i + 1]):g} km/h turns the engine "
                         f"at {omega[i] * 30 / np.pi:.0f} rpm, above max_engine_speed "
                         f"({P.max_engine_speed * 30 / np.pi:.0f} rpm)")


#: [m/s] the smoothed speed at which a driver braking towards it has come to a stop
STOP_SPEED = 0.1 / 3.6
#: [s] a driver shifts to neutral only for a stop that lasts this long before he drives on, and
#: not this soon after engaging; for a shorter one he holds the clutch (FP's clutch slips with
#: the engine at idle, SP's launch slip), which at the idle throttle passes almost no torque
SHORTEST_NEUTRAL = 2.0
#: [s] a driver does not shift back into the gear he has just left before he has held the new one
#: this long (the property checker's chatter window: a hard launch out of a dip to 10 km/h went
#: 2 -> 1 at the dip and 1 -> 2 1.9 s later); the declutch to neutral is never held back
SHORTEST_GEAR_HOLD = 2.0


def select_gear(gear: int, v: float, braking: bool, wants_drive: bool, P: SPParams,
                stopping: bool | None = None, blocked: int = -1) -> int:
    """Speed-based gear selector, sampled on the simulation grid (both inverse and forward use it).

    Parameters
    ----------
    gear : current gear, 0 = neutral
    v : vehicle speed [m/s]
    braking : the driver is braking (closed throttle, brake pedal)
    wants_drive : the driver wants propulsion (the cycle asks for a positive force at the
        wheels): in neutral he engages
    stopping : the driver brakes to a stop: the cycle comes to rest before he wants drive again,
        and he does not for :data:`SHORTEST_NEUTRAL` (:func:`brakes_to_a_stop`, the inverse's
        look-ahead); default ``not wants_drive`` (a driver who does not look ahead)
    blocked : a gear (> 0) he may not shift into now: the one he left less than
        :data:`SHORTEST_GEAR_HOLD` ago (:func:`blocked_gear`); -1: none
    """
    return shift_rule(gear, 3.6 * v, braking, wants_drive, not wants_drive if stopping is None else stopping,
                      P.n_gears, P.upshift_speeds, P.downshift_speeds, P.declutch_speed, blocked)


def blocked_gear(left: int, since: float) -> int:
    """The gear :func:`select_gear` may not return to: ``left``, the gear before the current one,
    while the current one has been engaged for less than :data:`SHORTEST_GEAR_HOLD` (``since``
    [s]); -1 once it has been held that long."""
    return left if since < SHORTEST_GEAR_HOLD - 1e-9 else -1


def shift_rule(gear, kmh, braking, wants_drive, stopping, n_gears, upshift, downshift, declutch, blocked):
    """The rule of :func:`select_gear` on plain numbers, written once: Python calls it through
    :func:`select_gear`, the compiled hybrid inverse (:mod:`invdyn.engine`) compiles it with numba.
    ``kmh``: the speed [km/h]; ``upshift``, ``downshift``: the shift speeds [km/h] (a sequence);
    ``declutch`` [km/h]; ``blocked``: the gear hold's (:func:`blocked_gear`)."""
    if gear == 0:
        new = 0
        if wants_drive:                             # engage the gear for the speed
            new = 1
            while new < n_gears and kmh > upshift[new - 1]:
                new += 1
    # a driver braking to a stop opens the clutch below declutch_speed, and instead of shifting
    # down into first (the engine braking would jump, and he declutches right after: first,
    # neutral, then first again when he drives on); one who only checks his speed in a crawl
    # and drives on keeps his gear (in first, the clutch slips if the engine would stall)
    elif braking and stopping and (kmh < declutch or (gear == 2 and kmh < downshift[0])):
        new = 0
    elif gear < n_gears and kmh > upshift[gear - 1]:
        new = gear + 1
    elif gear > 1 and kmh < downshift[gear - 2]:
        new = gear - 1
    else:
        new = gear
    return gear if gear > 0 and new > 0 and new == blocked else new


def brakes_to_a_stop(wants_drive: np.ndarray, v_d: np.ndarray, dt: float) -> np.ndarray:
    """At every point of a grid of step ``dt`` [s]: whether the smoothed speed ``v_d`` [m/s]
    comes down to :data:`STOP_SPEED` before the driver wants drive again (``wants_drive``, same
    grid) and he does not for :data:`SHORTEST_NEUTRAL` from here: the ``stopping`` of
    :func:`select_gear`."""
    wants_drive, v_d = np.asarray(wants_drive, dtype=bool), np.asarray(v_d, dtype=float)
    k = np.arange(len(v_d))
    marks = np.flatnonzero(wants_drive | (v_d <= STOP_SPEED))     # the next decisive grid point
    nxt = np.searchsorted(marks, k)
    out = np.zeros(len(v_d), dtype=bool)
    ahead = nxt < len(marks)
    out[ahead] = ~wants_drive[marks[nxt[ahead]]]
    wanted = np.flatnonzero(wants_drive)                            # the next grid point he wants drive
    nxt_want = np.searchsorted(wanted, k)
    soon = nxt_want < len(wanted)
    out[soon] &= (wanted[nxt_want[soon]] - k[soon]) * dt >= SHORTEST_NEUTRAL - 1e-9
    return out


# ----------------------------------------------------------------------------- model definition
def rhs(x, u, P: SPParams, ops=NUMERIC):
    """dx/dt of SP while moving, affine in A_eff and brake_force. [m/s2, Pa/s]

    The forward simulation adds the standstill hold of the dry-friction brake
    (:func:`acceleration`); ``drive_ratio`` is gearbox times final drive, 0 in neutral.
    """
    v, p, ratio = x["v"], x["p_i"], u["drive_ratio"]
    omega, _, _ = engine_speed_at(v, ratio, P, ops)
    m_eff, _ = effective_mass_at(v, ratio, P, ops)
    road, _ = road_load(v, u.get("road_grade", 0.0), P, ops)
    dv = (traction_force_at(v, p, ratio, P, ops) - road - u["brake_force"]) / m_eff
    return {"v": dv, "p_i": manifold_pressure_rate(omega, p, u["A_eff"], P, ops)}


def output(x, P: SPParams, ops=NUMERIC):
    """y = v. [m/s]"""
    return {"v": x["v"]}


def nominal(P: SPParams):
    """Steady 50 km/h in third gear: the operating point for beta and the linearisation."""
    v, ratio = 50.0 / 3.6, float(total_ratio(3, P))
    omega = engine_speed_at(v, ratio, P)[0]
    c1, c0, _ = _torque_coefficients(omega, P)
    p = (road_load(v, 0.0, P)[0] * P.wheel_radius / (ratio * P.driveline_efficiency) - c0) / c1
    area = cylinder_air_flow(omega, p, P) / throttle_flow(1.0, p, P)
    return {"v": v, "p_i": float(p)}, {"A_eff": float(area), "brake_force": 0.0, "drive_ratio": ratio, "road_grade": 0.0}


def _fuel_rate_engaged(x, u, P: SPParams, ops=NUMERIC):
    """Fuel flow at the engine speed the wheels (or the idle floor) give. [kg/s]"""
    return fuel_rate(engine_speed_at(x["v"], u["drive_ratio"], P, ops)[0], x["p_i"], P, ops)


def drive_force_at_rest(x, u, P: SPParams, ops=NUMERIC):
    """Traction minus road load with the vehicle at rest: it moves off where this exceeds the
    brake force (dry friction). [N]"""
    return traction_force_at(0.0, x["p_i"], u["drive_ratio"], P, ops) - road_load(0.0, u.get("road_grade", 0.0), P, ops)[0]


def _initial_state(P: SPParams) -> dict:
    return {"v": 0.0, "p_i": idle_state(P)[1]}


def _engine_speed(x, drive_ratio, P: SPParams) -> float:
    return engine_speed_at(x["v"], drive_ratio, P)[0]


def _change_gear(x, clutch, ratio_old, ratio_new, P: SPParams):
    """No clutch state: the engine slips smoothly to idle below it, so a gear change leaves the
    state as it is; "open" stands for neutral. The wrapper for dicts of :func:`change_gear_rule`
    (compiled): (x as a new dict, "open" or "locked"); ValueError for an unknown clutch state or
    a ratio that is not finite and >= 0."""
    return change_gear_compiled(MODEL, x, clutch, ratio_old, ratio_new, P)


# Plain Python in the style of invdyn.forward_kernel.KERNEL (HybridRules.compiled_rules): codegen
# copies it verbatim into generated/sp_compiled.py, whose names (CLUTCH_*) it uses.
def change_gear_rule(clutch, x, ratio_old, ratio_new, P, out):
    """The gear change of :func:`_change_gear` on arrays: ``clutch`` an index of
    :data:`~invdyn.modeldef.CLUTCH_STATES`, ``x`` the state, ratios [1] (0 = neutral), ``P`` the
    compiled module's parameter array; ``out`` receives the state, unchanged. Returns the new
    clutch state's index: open in neutral, else locked."""
    out[:] = x
    return CLUTCH_OPEN if ratio_new == 0.0 else CLUTCH_LOCKED


#: the road grade as a model input: a known signal of time (the cycle's grade), never solved for
ROAD_GRADE = Signal("road_grade", "rad", "Road grade angle, positive uphill (the cycle's grade, smoothed)")

MODEL = ModelDefinition(
    name="SP",
    description="Stiff power train: vehicle speed and intake manifold pressure, eqs. (41)-(43).",
    params=SPParams,
    states=(Signal("v", "m/s", "Vehicle speed"), Signal("p_i", "Pa", "Intake manifold pressure")),
    inputs=(Signal("A_eff", "m2", "Effective throttle area"),
            Signal("brake_force", "N", "Brake force at the wheels (opposes motion)"),
            Signal("drive_ratio", "1", "Gearbox times final drive ratio, 0 in neutral"),
            ROAD_GRADE),
    outputs=(Signal("v", "m/s", "Vehicle speed"),),
    rhs=rhs, output=output, nominal=nominal, disturbances=("road_grade",),
    modes=(Mode("traction", free=("A_eff",), description="throttle tracks the speed, brake released"),
           Mode("braking", free=("brake_force",),
                description="brake tracks the speed, throttle held (closed in gear, idle area in neutral)")),
    generated="invdyn.generated.sp_inverse",
    # no clutch state: the engine slips smoothly to idle below it (engine_speed_at)
    driveline=(DrivelineState("engaged", rhs=rhs, fuel_rate=_fuel_rate_engaged, drive_force=drive_force_at_rest),),
    hybrid=HybridRules(
        throttle_modes={"locked": "traction"}, brake_modes={"locked": "braking", "open": "braking"},
        # SP's mismatch after a gear change or a saturation is one of speed and acceleration,
        # which a slow return keeps small
        rejoin_time=2.0,
        outputs=("v", "A_eff", "brake_force", "omega_e", "p_i", "F_wheel", "accel"),
        idle_state=idle_state, initial_state=_initial_state, engine_speed=_engine_speed, change_gear=_change_gear,
        wheel_force=wheel_force,
        driveline_of={"locked": "engaged", "open": "engaged"}, clutch_of={"engaged": "locked"},
        compiled_rules=(change_gear_rule,)),
)
