"""The power-train physics checked against answers computed here, from textbook equations and
the parameter values of the dataclasses, never from a second implementation in invdyn.

The oracles (section "textbook physics" below) are written out in this file:

* road load: F = 1/2 rho c_d A v^2 + c_r m g cos(theta) + m g sin(theta);
* driveline: the engine turns at i v / r (i = gearbox x final drive) and, in traction, must
  deliver the wheel's power plus the driveline's losses, T_e = F r / (i eta); in engine
  braking the power flows from the wheels to the engine and the losses help to brake,
  T_e = F r eta / i;
* engine: the mean-value work balance per four-stroke cycle (indicated work eta_i Q_LHV m_f,
  pumping (p_e - p_i) V_d, friction FMEP V_d over 4 pi rad), speed-density air flow
  eta_v V_d omega p_i / (4 pi R T_i), fuel at the air-fuel ratio;
* throttle: isentropic orifice flow A p_a / sqrt(R T_a) Psi(p_i / p_a), choked below the
  critical ratio.

Two regularisations are part of the model by design (DESIGN.md) and are restated where an
operating point reaches them: the engine speed is the smooth maximum of i v / r and idle
(clutch slip at launch), and Psi is a straight line to zero above ``psi_linear_ratio``.

Every tolerance states its reason. Forces of ~1e3 N computed in a different order by the model
and by the oracle differ by round-off, ~1e-13 N: "exact" below means a tolerance at least a
million times above round-off and far below every physical effect checked.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from invdyn import fp, sp
from invdyn.cycles import Cycle, load_cycle
from invdyn.forward_pid import PIDDriver, simulate_forward_pid
from invdyn.fp import FPParams
from invdyn.generated import fp_inverse, sp_inverse
from invdyn.inverse import simulate_inverse
from invdyn.sp import SPParams

P = SPParams()
PF = FPParams()
KMH = 1.0 / 3.6
# A grade at which cos matters: c_r m g (1 - cos theta) = 0.52 N at 8 %, 3e-4 m/s2 over m_eff,
# 1e5 times the 1e-9 m/s2 tolerance of the force balances below.
UPHILL = math.atan(0.08)
# Engine braking at constant speed needs a downhill grade whose force the closed-throttle engine
# can absorb (at 8 % downhill it cannot: the brake would be needed): 4 %.
DOWNHILL = -math.atan(0.04)
ACCEL_ATOL = 1e-9    # [m/s2] round-off of a force balance (~1e-16 m/s2) times 1e7
# Gears with two speeds each, inside the speed range the gear selector keeps the gear in.
GEAR_SPEEDS = [(1, 8.0), (1, 15.0), (2, 20.0), (2, 30.0), (3, 35.0), (3, 50.0),
               (4, 55.0), (4, 70.0), (5, 75.0), (5, 90.0)]


# ----------------------------------------------------------------------------- textbook physics
def road_load(v, P, grade=0.0):
    """Air drag, rolling resistance and grade force at speed v >= 0 on grade angle ``grade``. [N]

    The sign of the rolling resistance is the model's smooth tanh(v / rolling_speed_scale)
    (DESIGN.md: it makes standstill an equilibrium); above 2 m/s it is 1.0 in floating point,
    so at every constant speed used here this is the textbook c_r m g cos(theta).
    """
    v = np.asarray(v, dtype=float)
    weight = P.vehicle_mass * P.gravity
    return (0.5 * P.air_density * P.drag_coefficient * P.frontal_area * v**2
            + P.rolling_coefficient * weight * math.cos(grade) * np.tanh(v / P.rolling_speed_scale)
            + weight * math.sin(grade))


def drive_ratio(gear, P):
    """Gearbox times final drive; 0 in neutral. [1]"""
    return np.concatenate([[0.0], P.gear_ratios])[np.asarray(gear)] * P.final_drive_ratio


def engine_torque_for(wheel_force, ratio, P):
    """Engine torque that holds ``wheel_force`` at the wheels through the driveline. [N m]

    Traction (F > 0): the engine delivers the wheel's power and the losses, T = F r / (i eta).
    Engine braking (F < 0): the wheels drive the engine, which receives eta times the wheel's
    power, T = F r eta / i (the losses add to the braking).
    """
    F = np.asarray(wheel_force, dtype=float)
    eta = P.driveline_efficiency
    return np.where(F > 0.0, F / eta, F * eta) * P.wheel_radius / ratio


def sp_engine_speed(v, ratio, P):
    """SP's engine speed: the smooth maximum of i v / r and idle (clutch slip at launch, DESIGN.md),
    0.5 (x + m + sqrt((x - m)^2 + w^2)), and its derivative in v. [rad/s], [rad/m]"""
    x = ratio * np.asarray(v, dtype=float) / P.wheel_radius
    d = x - P.idle_speed
    root = np.sqrt(d * d + P.launch_slip_width**2)
    return 0.5 * (x + P.idle_speed + root), 0.5 * (1.0 + d / root) * ratio / P.wheel_radius


def _per_cycle(P):
    """Displacement per radian of crankshaft for a four-stroke engine, V_d / (4 pi). [m3/rad]"""
    return P.engine_displacement / (4.0 * math.pi)


def cylinder_air_flow(omega, p_i, P):
    """Speed-density air flow of a four-stroke engine, eta_v V_d omega p_i / (4 pi R T_i). [kg/s]"""
    return P.volumetric_efficiency * _per_cycle(P) * omega * p_i / (P.gas_constant * P.intake_temperature)


def fuel_flow(omega, p_i, P):
    """Fuel flow at the air-fuel ratio. [kg/s]"""
    return cylinder_air_flow(omega, p_i, P) / P.air_fuel_ratio


def mean_value_torque(omega, p_i, P):
    """Brake torque from the work balance of one four-stroke cycle over 4 pi rad. [N m]

    Indicated work eta_i Q_LHV m_f (m_f the fuel of one cycle), pumping work -(p_e - p_i) V_d,
    friction work -FMEP V_d with the Heywood-type FMEP = f0 + f1 omega + f2 omega^2.
    """
    fuel_per_cycle = fuel_flow(omega, p_i, P) * 4.0 * math.pi / np.asarray(omega, dtype=float)
    fmep = P.friction_mep_0 + P.friction_mep_1 * omega + P.friction_mep_2 * omega**2
    work = (P.indicated_efficiency * P.fuel_heating_value * fuel_per_cycle
            - (P.exhaust_pressure - p_i) * P.engine_displacement - fmep * P.engine_displacement)
    return work / (4.0 * math.pi)


def _torque_per_pressure(P):
    """d(brake torque)/d(p_i) of the work balance: indicated work of the air's fuel plus the
    intake side of the pumping loop, per 4 pi rad. [N m/Pa]"""
    return _per_cycle(P) * (1.0 + P.indicated_efficiency * P.fuel_heating_value * P.volumetric_efficiency
                            / (P.gas_constant * P.intake_temperature * P.air_fuel_ratio))


def pressure_for_torque(omega, torque, P):
    """Intake pressure at which the engine gives ``torque`` at ``omega`` (the balance is affine in p_i). [Pa]"""
    fmep = P.friction_mep_0 + P.friction_mep_1 * omega + P.friction_mep_2 * omega**2
    return (torque + _per_cycle(P) * (P.exhaust_pressure + fmep)) / _torque_per_pressure(P)


def psi_isentropic(ratio, P):
    """Isentropic orifice flow function: sqrt(2g/(g-1) (Pi^(2/g) - Pi^((g+1)/g))), choked below
    Pi* = (2/(g+1))^(g/(g-1)) at sqrt(g (2/(g+1))^((g+1)/(g-1))). [1]"""
    g = P.heat_capacity_ratio
    critical = (2.0 / (g + 1.0)) ** (g / (g - 1.0))
    pr = np.maximum(np.asarray(ratio, dtype=float), critical)
    return np.sqrt(2.0 * g / (g - 1.0) * (pr ** (2.0 / g) - pr ** ((g + 1.0) / g)))


def throttle_flow(area, p_i, P, psi=psi_isentropic):
    """Compressible flow through the throttle from ambient conditions upstream. [kg/s]"""
    return area * P.ambient_pressure / math.sqrt(P.gas_constant * P.ambient_temperature) * psi(p_i / P.ambient_pressure, P)


def throttle_area_for(omega, p_i, P):
    """Throttle area that keeps p_i stationary at omega: throttle flow = cylinder air flow. [m2]"""
    return cylinder_air_flow(omega, p_i, P) / throttle_flow(1.0, p_i, P)


def equilibrium_pressure(area, omega, P, psi=psi_isentropic):
    """Manifold pressure at which throttle flow and speed-density flow balance. [Pa]"""
    return brentq(lambda p: throttle_flow(area, p, P, psi) - cylinder_air_flow(omega, p, P),
                  1.0, P.ambient_pressure, xtol=1e-10, rtol=4 * np.finfo(float).eps)


def psi_regularised(ratio, P):
    """Psi with the model's regularisation (DESIGN.md): above psi_linear_ratio the straight line
    from Psi(psi_linear_ratio) to 0 at Pi = 1, which removes Psi' -> -inf."""
    lin = P.psi_linear_ratio
    ratio = np.asarray(ratio, dtype=float)
    return np.where(ratio > lin, psi_isentropic(lin, P) * (1.0 - ratio) / (1.0 - lin), psi_isentropic(ratio, P))


def steady_sp_point(v, gear, P, grade=0.0):
    """Constant speed v in ``gear`` on grade angle ``grade``: wheel force, engine speed, torque,
    p_i and throttle area."""
    ratio = float(drive_ratio(gear, P))
    force = float(road_load(v, P, grade))
    omega = float(sp_engine_speed(v, ratio, P)[0])
    torque = float(engine_torque_for(force, ratio, P))
    p = float(pressure_for_torque(omega, torque, P))
    return {"ratio": ratio, "force": force, "omega": omega, "torque": torque, "p_i": p,
            "A_eff": float(throttle_area_for(omega, p, P))}


def drive_cycle_fuel_estimate(result, P):
    """Fuel mass [kg] of a run, from its speed and gear traces and the textbook chain.

    At each sample: acceleration by central differences of v, wheel force (m + J_w / r^2 +
    J_e eta (i/r) d omega/dv) a + road load, engine torque through the driveline (losses in the
    direction of the power flow), p_i from the mean-value torque, speed-density fuel floored at
    the idle flow. In neutral the idle controller holds zero net torque at SP's idle speed.
    Braking with the throttle closed: p_i at the closed throttle's flow balance. At rest in
    gear the brake holds an unknown force, so the engine's own state (p_i) is taken there.
    """
    t, v, gear = result.t, result.v, result.gear
    ratio = drive_ratio(gear, P)
    omega, domega = sp_engine_speed(v, ratio, P)
    mass = (P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2
            + P.engine_inertia * P.driveline_efficiency * ratio / P.wheel_radius * domega)
    force = mass * np.gradient(v, t) + road_load(v, P)
    torque = np.where(gear > 0, engine_torque_for(force, np.where(gear > 0, ratio, 1.0), P), 0.0)
    p = pressure_for_torque(omega, torque, P)
    # closed throttle: p_i / p_a ~ 0.02-0.1, far below the critical ratio: choked flow
    p_closed = throttle_flow(P.throttle_area_min, 0.0, P) / cylinder_air_flow(omega, 1.0, P)
    p = np.where((gear > 0) & (p < p_closed), p_closed, p)
    p = np.where((v <= 0.0) & (gear > 0), result.p_i, p)
    fuel = np.maximum(fuel_flow(omega, p, P), P.idle_fuel_rate)
    return float(np.sum(0.5 * (fuel[1:] + fuel[:-1]) * np.diff(t)))


# ----------------------------------------------------------------------------- fixtures
def _staircase():
    """Rest, plateaus at 30, 50, 70 and 80 km/h (gears 2 to 5) joined by gentle ramps (0.28 m/s2,
    0.14 m/s2 in 5th: no saturation on 5 % uphill), then 35 s of braking to rest (0.63 m/s2, beyond
    engine braking)."""
    knots = [(0, 0), (5, 0), (35, 30), (55, 30), (75, 50), (95, 50), (115, 70), (135, 70),
             (155, 80), (180, 80), (215, 0), (230, 0)]
    t, v = zip(*knots)
    return Cycle("staircase", np.array(t, float), np.array(v, float) * KMH, "")


STAIRCASE = _staircase()
# 5 % uphill: the plateaus' gears hold it below wide-open throttle, also on the ramps; cos matters
# there by 0.2 N of ~1e3 N, 1e5 times the tolerances of the checks
GRADE_RUN = math.atan(0.05)
_RUNS = {}


def inverse_run(model: str, grade: float):
    """Inverse run of SP or FP on the staircase on a road of constant grade angle ``grade`` (the
    cycle's road grade), computed once per session."""
    key = (model, grade)
    if key not in _RUNS:
        params = SPParams() if model == "SP" else FPParams()
        cycle = replace(STAIRCASE, road_grade=np.full(len(STAIRCASE.time), grade)) if grade else STAIRCASE
        _RUNS[key] = (params, simulate_inverse(cycle, params))
    return _RUNS[key]


def plateau_samples(result, a=5.0, rejoin=2.0):
    """Indices on the staircase's plateaus where the smoothed speed equals the cycle exactly
    (farther than a from both ends) and a rejoin blend after a gear change on the ramp is over."""
    t, knots, speeds = result.t, STAIRCASE.time, STAIRCASE.speed
    keep = np.zeros(t.shape, dtype=bool)
    for j in range(len(knots) - 1):
        if speeds[j] == speeds[j + 1] > 0.0:
            keep |= (t > knots[j] + a + rejoin + 0.5) & (t < knots[j + 1] - a - 0.5)
    return np.flatnonzero(keep)


@pytest.fixture(scope="module")
def nedc_inverse():
    return simulate_inverse(load_cycle("NEDC"), P)


# ----------------------------------------------------------------------------- engine
@pytest.mark.parametrize("omega", [90.0, 200.0, 350.0, 550.0])
@pytest.mark.parametrize("p_i", [5e3, 3e4, 6e4, 9.5e4])
def test_engine_torque_is_the_mean_value_work_balance(omega, p_i):
    # terms of ~300 N m cancel to ~10-150 N m: round-off ~1e-13 N m; rtol 1e-12 + 1e-10 N m
    assert sp.engine_torque(omega, p_i, P) == pytest.approx(mean_value_torque(omega, p_i, P), rel=1e-12, abs=1e-10)


@pytest.mark.parametrize("omega", [90.0, 300.0, 550.0])
def test_fuel_flow_is_speed_density_at_the_air_fuel_ratio(omega):
    for p_i in (3e3, 4e4, 9e4):
        assert sp.fuel_flow(omega, p_i, P) == pytest.approx(fuel_flow(omega, p_i, P), rel=1e-13)
        assert sp.fuel_rate(omega, p_i, P) == pytest.approx(max(fuel_flow(omega, p_i, P), P.idle_fuel_rate), rel=1e-13)


# ----------------------------------------------------------------------------- traction at constant speed
@pytest.mark.parametrize("grade", [0.0, UPHILL], ids=["level", "uphill8%"])
@pytest.mark.parametrize("gear, kmh", GEAR_SPEEDS)
def test_sp_constant_speed_traction_balance(grade, gear, kmh):
    """The engine torque the oracle says holds v on the grade gives zero acceleration forward."""
    params = P
    v = kmh * KMH
    s = steady_sp_point(v, gear, params, grade)
    assert 0.0 < s["p_i"] < params.ambient_pressure, "test point beyond wide-open throttle"
    assert s["torque"] > s["force"] * params.wheel_radius / s["ratio"]   # traction: the engine delivers more
    assert sp.engine_torque(s["omega"], s["p_i"], params) == pytest.approx(s["torque"], rel=1e-12)
    # the forward model, both entry points: dv/dt = 0 at the oracle's torque
    assert sp.acceleration(v, s["p_i"], gear, 0.0, params, grade) == pytest.approx(0.0, abs=ACCEL_ATOL)
    rates = sp.MODEL.rhs({"v": v, "p_i": s["p_i"]}, {"A_eff": s["A_eff"], "brake_force": 0.0,
                                                    "drive_ratio": s["ratio"], "road_grade": grade}, params)
    assert rates["v"] == pytest.approx(0.0, abs=ACCEL_ATOL)
    # the wheel force the engine torque produces is the road load (1e-12: round-off of ~1e3 N)
    assert sp.traction_force(v, s["p_i"], gear, params) == pytest.approx(s["force"], rel=1e-12)
    assert sp.road_load(v, grade, params)[0] == pytest.approx(s["force"], rel=1e-12)


@pytest.mark.parametrize("grade", [0.0, UPHILL], ids=["level", "uphill8%"])
@pytest.mark.parametrize("gear, kmh", GEAR_SPEEDS)
def test_sp_generated_inverse_at_constant_speed(grade, gear, kmh):
    """The generated traction inverse (what the inverse simulation runs) at y' = y'' = 0."""
    params = P
    v = kmh * KMH
    s = steady_sp_point(v, gear, params, grade)
    held = {"brake_force": 0.0, "drive_ratio": s["ratio"], "road_grade": grade, "road_grade_d1": 0.0}
    Y = [[v, 0.0, 0.0]]
    x = dict(zip(sp_inverse.MODES["traction"]["solved"], sp_inverse.traction_state({}, Y, held, params)))
    # p_i ~ 1e4..1e5 Pa from an affine torque balance: round-off ~1e-11 relative
    assert x["p_i"] == pytest.approx(s["p_i"], rel=1e-10)
    if s["p_i"] < params.psi_linear_ratio * params.ambient_pressure:   # isentropic Psi applies
        (area,) = sp_inverse.traction_inputs(x, Y, held, params)
        assert area == pytest.approx(s["A_eff"], rel=1e-9)   # Psi's powers: round-off ~1e-14


@pytest.mark.parametrize("grade", [0.0, UPHILL], ids=["level", "uphill8%"])
@pytest.mark.parametrize("gear, kmh", GEAR_SPEEDS)
def test_fp_constant_speed_is_an_equilibrium_of_the_locked_driveline(grade, gear, kmh):
    """FP, clutch locked, at constant speed: the engine turns at exactly i v / r, the shaft carries
    T_s = r F_road (twist T_s / k), the engine gives T_s / (i eta): every rate vanishes."""
    params = PF
    v = kmh * KMH
    ratio = float(drive_ratio(gear, params))
    omega = ratio * v / params.wheel_radius
    force = float(road_load(v, params, grade))
    torque = float(engine_torque_for(force, ratio, params))
    p = float(pressure_for_torque(omega, torque, params))
    assert 0.0 < p < params.ambient_pressure, "test point beyond wide-open throttle"
    area = float(throttle_area_for(omega, p, params))
    x = {"v": v, "omega_e": omega, "theta_d": params.wheel_radius * force / params.driveshaft_stiffness, "p_i": p}
    u = {"A_eff": area, "brake_force": 0.0, "drive_ratio": ratio, "road_grade": grade}
    rates = fp.rhs_locked(x, u, params)
    assert rates["v"] == pytest.approx(0.0, abs=ACCEL_ATOL)
    # engine: torques of ~1e2 N m over J_e = 0.15 kg m2, round-off ~1e-12 rad/s2
    assert rates["omega_e"] == pytest.approx(0.0, abs=1e-9)
    assert rates["theta_d"] == pytest.approx(0.0, abs=1e-12)   # omega / i - v / r, round-off
    gain = params.gas_constant * params.intake_temperature / params.intake_manifold_volume
    if p < params.psi_linear_ratio * params.ambient_pressure:
        # flows balance to round-off: 1e-9 of the air flow, in Pa/s
        assert abs(rates["p_i"]) < 1e-9 * gain * cylinder_air_flow(omega, p, params)
    # the generated traction inverse (eta = omega_e) returns the same state and throttle
    held = {"brake_force": 0.0, "drive_ratio": ratio, "road_grade": grade, "road_grade_d1": 0.0, "road_grade_d2": 0.0}
    Y = [[v, 0.0, 0.0, 0.0]]
    state = dict(zip(fp_inverse.MODES["traction"]["solved"], fp_inverse.traction_state({"omega_e": omega}, Y, held, params)))
    assert state["v"] == v
    assert state["theta_d"] == pytest.approx(x["theta_d"], rel=1e-10)
    assert state["p_i"] == pytest.approx(p, rel=1e-10)
    if p < params.psi_linear_ratio * params.ambient_pressure:
        assert fp_inverse.traction_inputs(x, Y, held, params)[0] == pytest.approx(area, rel=1e-9)


# Engine braking: the physically right direction of the losses (T_e = F r eta / i) is not what the
# model does. sp.traction_force_at and fp.rhs_locked use F = T_e i eta / r for either sign, so a
# braking engine's torque reaches the wheels reduced by eta instead of enlarged by 1/eta: the
# driveline would hand the engine more power than it takes from the wheels. The wheels get
# 1 - eta^2 = 12 % less engine braking than they should. Strict: when the model is fixed these
# tests pass, which fails the run: then remove the mark.
ENGINE_BRAKING_BUG = pytest.mark.xfail(
    strict=True, raises=AssertionError,
    reason="the model applies the driveline efficiency in the traction direction also in engine braking "
           "(SPParams.driveline_efficiency: 'constant, both directions')")


ENGINE_BRAKING_POINTS = [(2, 30.0), (3, 50.0), (4, 70.0)]


def engine_braking_point(model, gear, kmh):
    """Constant speed on 4 % downhill, engine braking at part throttle, physically right:
    (params, state, inputs, wheel force, engine torque)."""
    params = P if model == "SP" else PF
    v = kmh * KMH
    ratio = float(drive_ratio(gear, params))
    force = float(road_load(v, params, DOWNHILL))
    omega = float(sp_engine_speed(v, ratio, params)[0]) if model == "SP" else ratio * v / params.wheel_radius
    torque = float(engine_torque_for(force, ratio, params))
    p = float(pressure_for_torque(omega, torque, params))
    x = {"v": v, "omega_e": omega, "theta_d": params.wheel_radius * force / params.driveshaft_stiffness
         if model == "FP" else 0.0, "p_i": p}
    u = {"A_eff": float(throttle_area_for(omega, p, params)), "brake_force": 0.0, "drive_ratio": ratio,
         "road_grade": DOWNHILL}
    return params, x, u, force, torque


@pytest.mark.parametrize("model", ["SP", "FP"])
@pytest.mark.parametrize("gear, kmh", ENGINE_BRAKING_POINTS)
def test_engine_braking_points_are_part_throttle(model, gear, kmh):
    """The points of the engine-braking tests below need neither the brake nor more than a closed
    throttle can give: the closed throttle's pressure < p_i < the pressure of zero torque."""
    params, x, u, force, torque = engine_braking_point(model, gear, kmh)
    assert force < 0.0 and torque < 0.0
    closed = equilibrium_pressure(params.throttle_area_min, x["omega_e"], params)
    assert closed < x["p_i"] < pressure_for_torque(x["omega_e"], 0.0, params)
    assert params.throttle_area_min < u["A_eff"]


@ENGINE_BRAKING_BUG
@pytest.mark.parametrize("gear, kmh", ENGINE_BRAKING_POINTS)
def test_sp_engine_braking_at_constant_speed_downhill(gear, kmh):
    params, x, u, _, _ = engine_braking_point("SP", gear, kmh)
    assert sp.acceleration(x["v"], x["p_i"], gear, 0.0, params, DOWNHILL) == pytest.approx(0.0, abs=ACCEL_ATOL)


@ENGINE_BRAKING_BUG
@pytest.mark.parametrize("gear, kmh", ENGINE_BRAKING_POINTS)
def test_fp_engine_braking_at_constant_speed_downhill(gear, kmh):
    params, x, u, _, _ = engine_braking_point("FP", gear, kmh)
    rates = fp.rhs_locked(x, u, params)
    assert rates["v"] == pytest.approx(0.0, abs=ACCEL_ATOL)
    assert rates["omega_e"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("model", ["SP", "FP"])
@pytest.mark.parametrize("grade", [0.0, GRADE_RUN], ids=["level", "uphill5%"])
def test_inverse_simulation_holds_the_plateaus_with_the_oracle_torque(model, grade):
    """Whole inverse runs (the hybrid inverse, generated code, gear selector): on the plateaus the vehicle is
    at constant speed, so the wheel force is the road load and the engine gives its torque."""
    params, result = inverse_run(model, grade)
    # never at wide open (a moment at closed throttle with the brake off, where neither input
    # can follow on a transition, is allowed: it is reported and off the plateaus)
    assert result.stats["modes"]["saturated"] == 0
    k = plateau_samples(result)
    assert len(k) > 200
    # the smoothed cycle is exact there (compact kernel) and the inverse tracks it exactly
    np.testing.assert_allclose(result.v[k], STAIRCASE.speed_at(result.t[k]), rtol=0.0, atol=1e-9)
    force = road_load(result.v[k], params, grade)
    ratio = drive_ratio(result.gear[k], params)
    assert np.all(result.gear[k] > 0) and np.all(result.brake_force[k] == 0.0)
    # F_wheel = m a + road load + brake with a = 0 (1e-9: round-off of the acceleration in m a)
    np.testing.assert_allclose(result.F_wheel[k], force, rtol=1e-9, atol=1e-6)
    torque = engine_torque_for(force, ratio, params)
    omega = result.omega_e[k]
    expect_omega = (sp_engine_speed(result.v[k], ratio, params)[0] if model == "SP"
                    else ratio * result.v[k] / params.wheel_radius)   # FP locked: no slip
    # FP's omega_e is a zero-dynamics state integrated on the grid: >= 20 s after the last shift it
    # has relaxed onto i v / r (eigenvalue -k/c = -42 1/s: e^-800), so both are exact to round-off
    np.testing.assert_allclose(omega, expect_omega, rtol=1e-12)
    # torque ~1e2 N m from p_i ~ 3e4 Pa times ~2e-3 N m/Pa minus ~30 N m: round-off ~1e-14 relative
    np.testing.assert_allclose(mean_value_torque(omega, result.p_i[k], params), torque, rtol=1e-9)


# ----------------------------------------------------------------------------- manifold pressure
_MANIFOLD_POINTS = [(6.0e-6, 90.0), (6.0e-6, 400.0), (2.0e-5, 90.0), (2.0e-5, 400.0), (5.0e-5, 90.0),
                    (5.0e-5, 300.0), (1.0e-4, 200.0), (2.0e-4, 400.0), (4.0e-4, 600.0)]


@pytest.mark.parametrize("area, omega", _MANIFOLD_POINTS)
def test_manifold_pressure_settles_at_the_orifice_flow_balance(area, omega):
    """Integrate the model's dp_i/dt at constant throttle and speed to rest; compare with the
    pressure at which the isentropic throttle flow equals the speed-density flow."""
    expected = equilibrium_pressure(area, omega, P)
    ratio = expected / P.ambient_pressure
    assert ratio < P.psi_linear_ratio   # away from the regularised Psi (next test)
    # time constant: 4 pi V_m / (eta_v V_d omega) at most (the throttle flow only speeds the
    # relaxation up, dPsi/dp <= 0); 40 of them leave e^-40 of the initial offset
    tau = P.intake_manifold_volume / (P.volumetric_efficiency * _per_cycle(P) * omega)
    settled = []
    for p0 in (0.2 * expected, min(2.0 * expected, 0.99 * P.ambient_pressure)):
        sol = solve_ivp(lambda t, p: [sp.manifold_pressure_rate(omega, p[0], area, P)], (0.0, 40.0 * tau), [p0],
                        method="LSODA", rtol=1e-12, atol=1e-9)
        assert sol.success
        settled.append(sol.y[0, -1])
    # LSODA at rtol 1e-12 onto a stable equilibrium, and e^-40 of the start left: 1e-9 with margin
    np.testing.assert_allclose(settled, expected, rtol=1e-9)
    # and the rate is zero there: the flows balance to round-off (1e-12 of the flow, in Pa/s)
    gain = P.gas_constant * P.intake_temperature / P.intake_manifold_volume
    assert abs(sp.manifold_pressure_rate(omega, expected, area, P)) < 1e-12 * gain * cylinder_air_flow(omega, expected, P)


@pytest.mark.parametrize("omega", [90.0, 200.0, 400.0, 600.0])
def test_manifold_pressure_at_wide_open_throttle_is_that_of_the_regularised_psi(omega):
    """Near p_a the model's Psi is the straight chord below the concave isentropic Psi, so it lets
    less air through: the equilibrium lies between psi_linear_ratio p_a and the isentropic one,
    exactly where the chord's flow balances the speed-density flow."""
    area = P.throttle_area_max
    isentropic = equilibrium_pressure(area, omega, P)
    assert isentropic > P.psi_linear_ratio * P.ambient_pressure   # the point is in the regularised region
    model = brentq(lambda p: sp.manifold_pressure_rate(omega, p, area, P), 1.0, P.ambient_pressure, xtol=1e-10)
    assert P.psi_linear_ratio * P.ambient_pressure <= model <= isentropic
    assert model == pytest.approx(equilibrium_pressure(area, omega, P, psi_regularised), rel=1e-10)


# ----------------------------------------------------------------------------- fuel
def test_idle_fuel_floor_while_engine_braking_on_nedc(nedc_inverse):
    """Closed throttle in gear (engine braking): the engine's own fuel flow is below the idle flow
    and the fuel integrand is the idle flow; everywhere it is max(speed-density fuel, idle)."""
    r = nedc_inverse
    own = fuel_flow(r.omega_e, r.p_i, P)
    np.testing.assert_allclose(r.fuel_rate, np.maximum(own, P.idle_fuel_rate), rtol=1e-13)
    closed = (r.A_eff == P.throttle_area_min) & (r.gear > 0)
    floor = closed & (own < P.idle_fuel_rate)
    # NEDC brakes in gear for about 130 s; the closed throttle settles within ~0.1 s (manifold)
    assert floor.sum() * (r.t[1] - r.t[0]) > 60.0
    assert np.all(r.fuel_rate[floor] == P.idle_fuel_rate)
    # the closed throttle's own flow balance: choked flow at A_min is below the idle fuel flow
    omega = r.omega_e[floor]
    assert np.all(fuel_flow(omega, throttle_flow(P.throttle_area_min, 0.0, P) / cylinder_air_flow(omega, 1.0, P), P)
                  < P.idle_fuel_rate)
    # the fuel mass integrates the floored rate (trapezoid on the grid, as documented)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (r.fuel_rate[1:] + r.fuel_rate[:-1]) * np.diff(r.t))])
    np.testing.assert_allclose(r.fuel_mass, integral, rtol=1e-12, atol=1e-15)
    # the engine runs all the time (no stop-start): at least the idle flow all the time
    assert r.fuel_mass[-1] >= P.idle_fuel_rate * (r.t[-1] - r.t[0])
    # L/100 km: kg -> L by the density, per 100 km of distance driven
    assert r.fuel_l_per_100km(P.fuel_density) == pytest.approx(
        r.fuel_mass[-1] / P.fuel_density / (r.distance[-1] / 1e5), rel=1e-14)
    # and the distance is the integral of the speed (trapezoid)
    assert r.distance[-1] == pytest.approx(np.sum(0.5 * (r.v[1:] + r.v[:-1]) * np.diff(r.t)), rel=1e-12)


def test_idle_fuel_floor_while_braking_fp():
    """FP on the staircase's final 35 s braking, closed throttle in gear, and at rest in neutral."""
    params, r = inverse_run("FP", 0.0)
    own = fuel_flow(r.omega_e, r.p_i, params)
    np.testing.assert_allclose(r.fuel_rate, np.maximum(own, params.idle_fuel_rate), rtol=1e-13)
    braking = (r.t > 186.0) & (r.t < 209.0) & (r.gear > 0)
    assert np.all(r.brake_force[braking] > 0.0) and np.all(r.A_eff[braking] == params.throttle_area_min)
    # at a downshift the engine speeds up with p_i continuous, so its flow exceeds the idle flow
    # for the manifold's ~0.1 s; elsewhere the closed throttle keeps it below
    floor = braking & (own < params.idle_fuel_rate)
    assert floor.sum() > 0.9 * braking.sum()
    assert np.all(r.fuel_rate[floor] == params.idle_fuel_rate)
    assert r.fuel_mass[-1] >= params.idle_fuel_rate * (r.t[-1] - r.t[0])


# The estimate and a run differ by (measured on NEDC: the inverse 0.13 % below, the PID 0.01 %):
# * engine braking at part throttle: the estimate puts the losses in the physical direction,
#   the model in the traction direction (see ENGINE_BRAKING_BUG): ~0.1 %;
# * central-difference accelerations at the samples next to a gear change, where the
#   acceleration jumps with the effective mass: ~40 shifts x 2 samples x <= 6e-6 kg: ~0.08 %;
# * the manifold's emptying at every closed-throttle onset (~0.1 s above the floor): < 0.01 %.
# About 0.2 % together; 0.5 % leaves margin and is 10x below what a driveline-efficiency or
# engine-map error moves (the efficiency applied the wrong way: -5 %).
FUEL_ESTIMATE_RTOL = 5e-3


def test_nedc_fuel_matches_the_energy_balance_estimate(nedc_inverse):
    estimate = drive_cycle_fuel_estimate(nedc_inverse, P)
    assert nedc_inverse.fuel_mass[-1] == pytest.approx(estimate, rel=FUEL_ESTIMATE_RTOL)
    litres = estimate / P.fuel_density / (nedc_inverse.distance[-1] / 1e5)
    assert nedc_inverse.fuel_l_per_100km(P.fuel_density) == pytest.approx(litres, rel=FUEL_ESTIMATE_RTOL)


# ----------------------------------------------------------------------------- forward PID at saturation
def _wot_acceleration_bound(P):
    """Upper bound on the acceleration at wide-open throttle in any gear: p_i <= p_a, FMEP >= f0,
    no engine inertia, first gear. [m/s2]"""
    torque = _torque_per_pressure(P) * P.ambient_pressure - _per_cycle(P) * (P.exhaust_pressure + P.friction_mep_0)
    force = torque * float(drive_ratio(1, P)) * P.driveline_efficiency / P.wheel_radius
    return force / (P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2)


def _throttle_force_gain(area, omega, ratio, P):
    """dF_wheel/dA_eff at the quasi-static manifold balance (p_i follows the throttle within
    ~0.05 s). [N/m2]"""
    p = equilibrium_pressure(area, omega, P)
    h = 1e-6 * p
    dflow_dp = (throttle_flow(area, p + h, P) - throttle_flow(area, p - h, P)) / (2 * h)
    dp_dA = throttle_flow(1.0, p, P) / (cylinder_air_flow(omega, 1.0, P) - dflow_dp)
    return _torque_per_pressure(P) * dp_dA * ratio * P.driveline_efficiency / P.wheel_radius


def test_forward_pid_anti_windup_at_wide_open_throttle():
    """0 -> 120 km/h in 5 s, then cruise: the PID (paper gains) saturates at wide open, and its
    integrator must not wind up meanwhile, or the car overshoots the cruise speed afterwards."""
    driver = PIDDriver()
    kp, ki = driver.kp, driver.ki
    cruise = 120.0 * KMH
    cycle = Cycle("wot-ramp", np.array([0.0, 5.0, 10.0, 75.0]), np.array([0.0, 0.0, cruise, cruise]), "")
    assert cruise / 5.0 > 1.3 * _wot_acceleration_bound(P)   # the ramp cannot be followed
    r = simulate_forward_pid(cycle, P, driver)
    dt = r.t[1] - r.t[0]
    err = r.v_ref - r.v
    saturated = r.A_eff == P.throttle_area_max
    assert saturated.sum() * dt > 5.0
    k_sat = np.flatnonzero(saturated)
    k1, k2 = k_sat[0] - 1, k_sat[-1] + 1             # last unsaturated sample before, first after
    assert not saturated[k1] and not saturated[k2] and r.gear[k1] > 0 and k_sat[-1] - k_sat[0] + 1 == saturated.sum()
    # PI law with kd = 0: where the throttle is neither closed nor wide open, A_eff = kp e + ki I
    unsat = (r.A_eff > P.throttle_area_min) & ~saturated & (r.gear > 0)
    ki_integral = np.where(unsat, r.A_eff - kp * err, np.nan)

    # 1. anti-windup: the integrator only runs in the parts of the two boundary cells outside
    #    the saturation: ki * 2 dt * (largest error there). Wound up it grows by ki * int e dt over
    #    the saturation (~13 s at 10-20 m/s: ~2e-4 m2, more than the cruise throttle).
    boundary = max(err[k1], err[k1 + 1], err[k2 - 1], err[k2])
    assert ki_integral[k2] - ki_integral[k1] <= ki * 2.0 * dt * boundary

    # 2. overshoot: above the reference the demand is below ki I; if ki I stays below the cruise
    #    throttle A_c the engine gives less than the road load at v_ref, so v cannot rise above v_ref
    #    except through the manifold lag tau_m (p_i follows A_eff within ~0.05 s): a_max tau_m.
    ratio = float(drive_ratio(5, P))
    omega = float(sp_engine_speed(cruise, ratio, P)[0])
    steady = steady_sp_point(cruise, 5, P)
    assert steady["p_i"] < P.psi_linear_ratio * P.ambient_pressure   # isentropic Psi applies
    A_c = steady["A_eff"]
    after = r.t > r.t[k2]
    assert np.all(ki_integral[after & unsat] < A_c)
    tau_m = P.intake_manifold_volume / (P.volumetric_efficiency * _per_cycle(P) * omega)
    overshoot = np.max(-err[after])
    assert overshoot <= _wot_acceleration_bound(P) * tau_m

    # 3. recovery into the cycle's +-2 km/h band e_b. Quasi-statically the car settles at the error
    #    e_q = (A_c - ki I) / kp where the demand is the cruise throttle; from t_q on, when ki I has
    #    reached A_c - kp e_b, e_q <= e_b and it keeps falling at (ki / kp) e >= (ki / kp) e_b while
    #    the car is outside the band, and e - e_q decays with the closed-loop time constant
    #    tau = m_eff / (kp dF/dA) (dF/dA at the least sensitive point: the largest throttle after t_q,
    #    at the lowest engine speed). So e < e_b once (e(t_q) - e_b) exp(-s / tau) < (ki / kp) e_b s.
    #    No overshoot (2.) keeps it inside from then on.
    band = cycle.speed_tolerance
    k_q = np.flatnonzero(after & unsat & (ki_integral >= A_c - kp * band))[0]
    assert np.all(r.gear[k_q:] == 5)
    A_hi = np.max(r.A_eff[k_q:])
    omega_lo = float(sp_engine_speed(r.v[k_q], ratio, P)[0])
    m_eff = (P.vehicle_mass + P.wheel_inertia / P.wheel_radius**2
             + P.engine_inertia * P.driveline_efficiency * (ratio / P.wheel_radius) ** 2)
    tau = m_eff / (kp * _throttle_force_gain(A_hi, omega_lo, ratio, P))
    gap = err[k_q] - band
    s_max = brentq(lambda s: gap * math.exp(-s / tau) - ki / kp * band * s, 0.0, 10.0 * tau + gap * kp / (ki * band))
    t_recovered = r.t[np.flatnonzero(np.abs(err) > band)[-1]]
    assert r.t[k_q] + s_max < r.t[-1] - 5.0        # the cycle is long enough for the check to bite
    assert t_recovered <= r.t[k_q] + s_max
