"""Tests of the stiff power-train model (``invdyn.sp``): inverse against forward, equilibria,
the flow function, the clutch-slip engine speed, physical sanity and parameter validation.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import brentq

from invdyn import sp
from invdyn.generated import sp_inverse
from invdyn.sp import SPParams

import test_physics_oracles as oracles   # the textbook oracles (tests/ is on sys.path under pytest)

P = SPParams()
KMH = 1.0 / 3.6


def traction_inverse(v, dv, ddv, gear):
    """The engine's generated traction inverse (psi^-1 and eq. 14) at (v, v', v'')."""
    held = {"brake_force": 0.0, "drive_ratio": float(sp.total_ratio(gear, P))}
    Y = [[v, dv, ddv]]
    x = dict(zip(sp_inverse.MODES["traction"]["solved"], sp_inverse.traction_state({}, Y, held, P)))
    (area,) = sp_inverse.traction_inputs(x, Y, held, P)
    return {"p_i": x["p_i"], "A_eff": area, "omega_e": sp.engine_speed(v, gear, P)[0]}


def _gear_speed_range(gear: int, P: SPParams) -> tuple[float, float]:
    """Speeds at which the selector keeps ``gear``: from its downshift to its upshift speed. [m/s]"""
    lo = P.downshift_speeds[gear - 2] if gear > 1 else 2.0
    hi = P.upshift_speeds[gear - 1] if gear < P.n_gears else 130.0
    return lo * KMH, hi * KMH


def _random_traction_states(n_per_gear=40, seed=20080501):
    rng = np.random.default_rng(seed)
    states = []
    for gear in range(1, P.n_gears + 1):
        lo, hi = _gear_speed_range(gear, P)
        v = rng.uniform(lo, hi, n_per_gear)
        dv = rng.uniform(-1.0, 2.0, n_per_gear)
        ddv = rng.uniform(-1.0, 1.0, n_per_gear)
        states.append((gear, v, dv, ddv))
    return states


# ----------------------------------------------------------------------------- inverse vs forward
@pytest.mark.parametrize("gear, v, dv, ddv", _random_traction_states(), ids=[f"gear{g}" for g in range(1, 6)])
def test_inverse_reproduces_forward_acceleration(gear, v, dv, ddv):
    r = traction_inverse(v, dv, ddv, gear)
    # The forward model solves the same force balance: only round-off of the affine torque
    # (terms of ~1e3..1e4 N over m_eff ~ 1.6e3 kg) separates them, ~1e-15 m/s2 absolute.
    np.testing.assert_allclose(sp.acceleration(v, r["p_i"], gear, 0.0, P), dv, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("gear, v, dv, ddv", _random_traction_states(n_per_gear=10, seed=7),
                         ids=[f"gear{g}" for g in range(1, 6)])
def test_inverse_throttle_gives_the_pressure_rate_the_trajectory_needs(gear, v, dv, ddv):
    # Along v(t) = v + dv t + ddv t^2/2 the inverse gives p_i(t); the forward manifold rate at
    # the inverse's A_eff must equal dp_i/dt, here a central difference with h = 1e-4 s:
    # truncation h^2/6 d3p_i/dt3 (~1e5 Pa/s3 in first gear near the clutch-slip smooth max)
    # < 2e-4 Pa/s; round-off eps |p_i| / h ~ 1e-7 Pa/s. Tolerance 1e-6 relative + 1e-2 Pa/s.
    h = 1e-4
    r = traction_inverse(v, dv, ddv, gear)

    def inv(t):
        return traction_inverse(v + dv * t + 0.5 * ddv * t * t, dv + ddv * t, ddv, gear)

    fd_p = (inv(h)["p_i"] - inv(-h)["p_i"]) / (2 * h)
    rate = sp.manifold_pressure_rate(r["omega_e"], r["p_i"], r["A_eff"], P)
    np.testing.assert_allclose(rate, fd_p, rtol=1e-6, atol=1e-2)

    # and the forward acceleration along that pressure, linearised in time, has derivative
    # ddv (truncation < 1e-8 m/s3, as above)
    def acc(t):
        return sp.acceleration(v + dv * t + 0.5 * ddv * t * t, r["p_i"] + rate * t, gear, 0.0, P)

    fd_a = (acc(h) - acc(-h)) / (2 * h)
    np.testing.assert_allclose(fd_a, ddv, rtol=0.0, atol=1e-7)


# ----------------------------------------------------------------------------- idle and standstill
def test_idle_state_is_stationary():
    omega, p, area = sp.idle_state(P)
    assert omega >= P.idle_speed
    assert 0.0 < p < P.ambient_pressure
    assert P.throttle_area_min <= area <= P.throttle_area_max
    # zero net torque: c1 p_i ~ 25 N m, round-off ~1e-14 N m
    assert sp.engine_torque(omega, p, P) == pytest.approx(0.0, abs=1e-9)
    assert sp.manifold_pressure_rate(omega, p, area, P) == pytest.approx(0.0, abs=1e-9 * p)


@pytest.mark.parametrize("gear", [0, 1])
def test_standstill_at_idle_is_an_equilibrium(gear):
    _, p_idle, _ = sp.idle_state(P)
    # the net force is round-off of a zero torque (~1e-14 N m): at most ~1e-16 m/s2 of creep
    assert sp.acceleration(0.0, p_idle, gear, 0.0, P) == pytest.approx(0.0, abs=1e-12)
    assert sp.acceleration(0.0, p_idle, gear, P.brake_hold_force, P) == 0.0


def test_road_load_zero_at_rest():
    force, _ = sp.road_load(0.0, 0.0, P)
    assert force == 0.0


def test_brake_at_rest_never_rolls_backwards():
    _, p_idle, _ = sp.idle_state(P)
    # closed throttle in first: the engine brakes (negative traction) at rest
    p_closed = 0.3 * p_idle
    assert sp.traction_force(0.0, p_closed, 1, P) < 0.0
    assert sp.acceleration(0.0, p_closed, 1, P.brake_hold_force, P) == 0.0
    assert sp.acceleration(0.0, p_closed, 1, 0.0, P) == 0.0
    # uphill against the brake: the grade force is below the brake force, so the car stays put
    uphill = 0.1
    assert sp.acceleration(0.0, p_idle, 0, P.brake_hold_force, P, uphill) == 0.0
    assert sp.acceleration(0.0, p_idle, 0, 0.0, P, uphill) == 0.0
    # traction beyond the brake force moves the car forward: (F - F_b) / m_eff, positive
    p_high = 0.9 * P.ambient_pressure
    net = sp.traction_force(0.0, p_high, 1, P)
    assert net > 500.0
    brake = 0.5 * net
    expected = (net - brake) / sp.effective_mass(0.0, 1, P)[0]
    assert sp.acceleration(0.0, p_high, 1, brake, P) == pytest.approx(expected, rel=1e-12)
    # while moving, the brake decelerates
    assert sp.acceleration(5.0, p_idle, 0, P.brake_hold_force, P) < 0.0


# ----------------------------------------------------------------------------- throttle flow
def _crit(P):
    g = P.heat_capacity_ratio
    return (2.0 / (g + 1.0)) ** (g / (g - 1.0))


def test_psi_continuous_at_choke_and_linearisation_points():
    # |Psi'| < 5 near both points, so a step of 1e-11 changes Psi by < 5e-11: a jump of 1e-9
    # would be a discontinuity.
    for x in (_crit(P), P.psi_linear_ratio):
        below, above = sp.psi(x * (1 - 1e-11), P), sp.psi(x * (1 + 1e-11), P)
        assert abs(above - below) < 1e-9, x
    assert sp.psi(1.0, P) == 0.0


def test_psi_choked_value():
    # choked flow function: sqrt(g (2/(g+1))^((g+1)/(g-1))) (standard closed form, 0.6847 for 1.4)
    g = P.heat_capacity_ratio
    choked = np.sqrt(g * (2.0 / (g + 1.0)) ** ((g + 1.0) / (g - 1.0)))
    for ratio in (0.0, 0.1, 0.3, _crit(P)):
        assert sp.psi(ratio, P) == pytest.approx(choked, rel=1e-12)
    other = P.replace(heat_capacity_ratio=1.3)
    g = 1.3
    assert sp.psi(0.2, other) == pytest.approx(np.sqrt(g * (2.0 / (g + 1.0)) ** ((g + 1.0) / (g - 1.0))), rel=1e-12)


def test_psi_monotone_non_increasing():
    x = np.linspace(0.0, 1.05, 100001)
    values = sp.psi(x, P)
    # flat at the choke point to first order: round-off of sqrt of a difference, < 1e-15
    assert np.all(np.diff(values) <= 1e-15)
    assert values[-1] < 0.0      # reverse flow above ambient pressure


# ----------------------------------------------------------------------------- engine speed
@pytest.mark.parametrize("gear", range(0, P.n_gears + 1))
def test_engine_speed_never_below_idle(gear):
    v = np.concatenate([[0.0], np.geomspace(1e-6, 70.0, 2000)])
    omega, d1, _ = sp.engine_speed(v, gear, P)
    assert np.all(omega >= P.idle_speed)
    assert np.all(d1 >= 0.0)


@pytest.mark.parametrize("gear", range(1, P.n_gears + 1))
def test_engine_speed_follows_wheels_well_above_idle(gear):
    # smooth max 0.5 (x + m + sqrt((x-m)^2 + w^2)) exceeds x = wheel-side speed by at most
    # w^2 / (4 (x - m)) (exact bound from sqrt(d^2 + w^2) - d <= w^2 / (2 d)).
    ratio = sp.total_ratio(gear, P) / P.wheel_radius
    w, m = P.launch_slip_width, P.idle_speed
    for multiple in (3.0, 5.0, 8.0):
        x = multiple * m
        omega, _, _ = sp.engine_speed(x / ratio, gear, P)
        excess = omega - x
        assert 0.0 < excess <= w * w / (4.0 * (x - m)) * (1 + 1e-9)
    # relative 1e-3 from 5x idle on (2.4e-3 at 3x idle with the 20 rad/s default slip width)
    omega, _, _ = sp.engine_speed(5.0 * m / ratio, gear, P)
    assert omega == pytest.approx(5.0 * m, rel=1e-3)


# ----------------------------------------------------------------------------- physical sanity
def _wot_pressure(omega):
    """Steady manifold pressure at wide-open throttle. [Pa]"""
    f = lambda p: sp.manifold_pressure_rate(omega, p, P.throttle_area_max, P)
    return brentq(f, 1e3, P.ambient_pressure * (1 - 1e-9), xtol=1e-6)


def test_wot_torque_plausible_for_2l_engine():
    omega = 3000.0 * np.pi / 30.0
    p = _wot_pressure(omega)
    # Psi is regularised above psi_linear_ratio by a chord that lies below the concave isentropic
    # Psi, so the wide-open pressure lies between psi_linear_ratio p_a and the isentropic balance,
    # exactly at the balance with the chord (both solved in the test; brentq to 1e-10 relative)
    isentropic = oracles.equilibrium_pressure(P.throttle_area_max, omega, P)
    assert P.psi_linear_ratio * P.ambient_pressure <= p <= isentropic
    assert p == pytest.approx(oracles.equilibrium_pressure(P.throttle_area_max, omega, P, oracles.psi_regularised), rel=1e-9)
    torque = sp.engine_torque(omega, p, P)
    # the mean-value work balance at that pressure (round-off of ~300 N m terms: 1e-12)
    assert torque == pytest.approx(oracles.mean_value_torque(omega, p, P), rel=1e-12)
    # a 2.0 L NA petrol engine gives 150-200 N m at 3000 rpm (BMEP 9.4-12.6 bar); was 120-220
    assert 150.0 < torque < 200.0


def test_fuel_flow_at_50_kmh_plausible():
    # The textbook chain at steady 50 km/h in 3rd: road load -> engine torque F r / (i eta) ->
    # p_i from the mean-value torque -> speed-density fuel (oracles.steady_sp_point). The
    # generated inverse solves the same balance: round-off of an affine solve, 1e-10 relative.
    # (This was a 0.4-1.0 g/s plausibility window; the model gives 0.63 g/s, 6.1 L/100 km.)
    r = traction_inverse(50.0 * KMH, 0.0, 0.0, 3)
    steady = oracles.steady_sp_point(50.0 * KMH, 3, P)
    assert r["p_i"] == pytest.approx(steady["p_i"], rel=1e-10)
    fuel = sp.fuel_rate(r["omega_e"], r["p_i"], P)
    assert fuel == pytest.approx(oracles.fuel_flow(steady["omega"], steady["p_i"], P), rel=1e-10)
    assert fuel > P.idle_fuel_rate
    assert r["A_eff"] == pytest.approx(steady["A_eff"], rel=1e-9)
    assert P.throttle_area_min < r["A_eff"] < P.throttle_area_max


# ----------------------------------------------------------------------------- parameters
@pytest.mark.parametrize("name, value", [("vehicle_mass", -1.0), ("wheel_radius", 5.0),
                                         ("driveline_efficiency", 1.5), ("idle_speed", 10.0)])
def test_params_out_of_range_rejected(name, value):
    with pytest.raises(ValueError, match=name):
        SPParams(**{name: value})


@pytest.mark.parametrize("name", ["vehicle_mass", "air_density", "rolling_coefficient"])
def test_params_nan_rejected(name):
    with pytest.raises(ValueError, match=name):
        SPParams(**{name: float("nan")})


def test_params_nan_in_tuple_rejected():
    with pytest.raises(ValueError, match="gear_ratios"):
        SPParams(gear_ratios=(3.58, float("nan"), 1.35, 1.03, 0.81))


def test_params_wrong_shift_table_length_rejected():
    with pytest.raises(ValueError, match="upshift_speeds"):
        SPParams(upshift_speeds=(17.0, 34.0, 53.0))
    with pytest.raises(ValueError, match="downshift"):
        SPParams(downshift_speeds=(11.0, 40.0, 45.0, 62.0))   # 40 >= upshift 34 of 2->3


def test_params_replace_returns_new_validated_copy():
    heavy = P.replace(vehicle_mass=2000.0)
    assert heavy is not P and isinstance(heavy, SPParams)
    assert heavy.vehicle_mass == 2000.0 and P.vehicle_mass == 1500.0
    assert heavy.wheel_radius == P.wheel_radius
    with pytest.raises(ValueError, match="vehicle_mass"):
        P.replace(vehicle_mass=-1.0)
    assert P.vehicle_mass == 1500.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        P.vehicle_mass = 1.0


# ----------------------------------------------------------------------------- gear selector
def test_select_gear_upshift_downshift_with_hysteresis():
    up, down = P.upshift_speeds, P.downshift_speeds
    for n in range(1, P.n_gears):
        assert sp.select_gear(n, (up[n - 1] + 0.1) * KMH, False, False, P) == n + 1
        assert sp.select_gear(n + 1, (down[n - 1] - 0.1) * KMH, False, False, P) == n
        # between the downshift and the upshift speed both gears hold: no oscillation
        mid = 0.5 * (up[n - 1] + down[n - 1]) * KMH
        for start in (n, n + 1):
            gear = start
            for _ in range(10):
                gear = sp.select_gear(gear, mid, False, False, P)
                assert gear == start
    assert sp.select_gear(P.n_gears, 200.0 * KMH, False, False, P) == P.n_gears
    assert sp.select_gear(1, 1.0 * KMH, False, False, P) == 1


def test_select_gear_sequence_settles_without_oscillation():
    for kmh in np.arange(0.0, 140.0, 0.5):
        for start in range(1, P.n_gears + 1):
            gears = [start]
            for _ in range(8):
                gears.append(sp.select_gear(gears[-1], kmh * KMH, False, False, P))
            steps = np.diff(gears)
            assert np.all(steps >= 0) or np.all(steps <= 0), (kmh, gears)   # monotone, one way
            assert gears[-1] == gears[-2]


def test_the_gear_just_left_waits_for_the_hold_but_neutral_never_does():
    """sp.SHORTEST_GEAR_HOLD: 1 -> 2 is refused while 1 is the gear left less than 2 s ago (the
    checker's chatter window), allowed at 2 s; the declutch to neutral and engaging from it are
    never held back."""
    fast = (P.upshift_speeds[0] + 1.0) * KMH
    assert sp.blocked_gear(2, 1.9) == 2 and sp.blocked_gear(2, 2.0) == -1
    assert sp.select_gear(1, fast, False, True, P, blocked=sp.blocked_gear(2, 1.9)) == 1
    assert sp.select_gear(1, fast, False, True, P, blocked=sp.blocked_gear(2, 2.0)) == 2
    slow = 0.5 * P.declutch_speed * KMH
    assert sp.select_gear(1, slow, True, False, P, stopping=True, blocked=0) == 0
    assert sp.select_gear(0, fast, False, True, P, blocked=2) == 2


def test_neutral_only_when_braking_below_declutch_speed():
    slow = 0.5 * P.declutch_speed * KMH
    fast = (P.declutch_speed + 1.0) * KMH
    assert sp.select_gear(1, slow, True, False, P) == 0
    assert sp.select_gear(1, slow, False, False, P) == 1
    assert sp.select_gear(1, fast, True, False, P) == 1
    # braking to a stop below the 2 -> 1 downshift speed: neutral instead of first
    assert sp.select_gear(2, (P.downshift_speeds[0] - 0.5) * KMH, True, False, P) == 0
    # braking in a crawl the cycle drives on from (it wants drive): keeps a gear, shifts down
    assert sp.select_gear(2, slow, True, True, P) == 1
    assert sp.select_gear(1, slow, True, True, P) == 1


def test_from_neutral_engages_gear_for_speed_when_driving():
    # expected gears read off the default upshift table 17 / 34 / 53 / 73 km/h
    for kmh, gear in [(0.0, 1), (10.0, 1), (17.0, 1), (20.0, 2), (40.0, 3), (60.0, 4), (80.0, 5), (150.0, 5)]:
        assert sp.gear_for_speed(kmh * KMH, P) == gear, kmh
        assert sp.select_gear(0, kmh * KMH, False, True, P) == gear, kmh
        assert sp.select_gear(0, kmh * KMH, True, False, P) == 0
        assert sp.select_gear(0, kmh * KMH, False, False, P) == 0
