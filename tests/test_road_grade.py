"""Road grade (a cycle's ``grade`` [%] or ``altitude`` [m] column): the loader, the physics
against a known answer, the inverse and the forward model on the same smoothed grade, in
process and through the FMUs, and the hilly variants of the robustness corpus.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy import simulate_fmu

from invdyn import fp, sp
from invdyn.cli import forward_input_signal, main
from invdyn.cycles import KMH, Cycle, CycleError, read_cycle_csv, with_rest_at_ends
from invdyn.cyclegen import PROFILES, generate_cycle, with_hills, with_road_profile, with_shift_sequence
from invdyn.driver import smoothed_grade
from invdyn.forward_pid import simulate_forward_pid
from invdyn.inverse import simulate_inverse
from invdyn.properties import check_run, replay_forward

MODELS = {"SP": sp.SPParams(), "FP": fp.FPParams()}
STEP = 0.1      # [s] the FMUs' communication step, the inverse grid
A = 5.0         # [s] the implicit driver's default half-width
#: [m/s] the round trip's bound, the checker's (properties.ROUND_TRIP)
ROUND_TRIP = 0.5 / 3.6


def cruise(kmh=50.0, hold=200.0):
    """Rest, a 20 s ramp to ``kmh``, a hold of ``hold`` s, a 20 s ramp down, rest. [km/h], [s]"""
    t = np.array([0.0, 10.0, 30.0, 30.0 + hold, 50.0 + hold, 70.0 + hold])
    return Cycle("cruise", t, np.array([0.0, 0.0, kmh, kmh, 0.0, 0.0]) * KMH, "")


def on_grade(cycle, percent):
    return Cycle(cycle.name, cycle.time, cycle.speed, "", road_grade=np.full(len(cycle.time), math.atan(percent / 100)))


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- the loader
def test_grade_column_is_per_cent_and_becomes_an_angle(tmp_path):
    path = _write(tmp_path, "hill.csv", "time,speed,grade\n0,0,0\n10,30,2\n20,30,-4.5\n30,0,0\n")
    c = read_cycle_csv(path)
    np.testing.assert_allclose(c.road_grade, np.arctan([0.0, 0.02, -0.045, 0.0]), rtol=1e-15)
    # padded at both ends with the grade of the road the vehicle stands on
    padded = with_rest_at_ends(c, 5.0)
    assert padded.road_grade[0] == c.road_grade[0] and padded.road_grade[-1] == c.road_grade[-1]
    assert len(padded.road_grade) == len(padded.time)


def test_a_file_without_road_columns_is_level(tmp_path):
    assert read_cycle_csv(_write(tmp_path, "c.csv", "time,speed\n0,0\n10,20\n20,0\n")).road_grade is None


def test_altitude_gives_the_grade_of_a_least_squares_line_along_the_distance(tmp_path):
    """A constant 3 % climb logged at 1 Hz with uniform +-0.5 m of altitude noise (sd 0.29 m):
    sample-to-sample differences over the 8.3 m driven per second read up to +-12 %. The fit over
    ALTITUDE_WINDOW (100 m: 12 samples) has a slope error of sd 0.29 m / (8.3 m sqrt(12 * 143 /
    12)) = 0.29 %-points: every sample within 1.2 %-points (4 sd) of 3 %, their mean within 0.2."""
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 201.0)
    v = np.where((t > 10) & (t < 190), 30.0, 0.0)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / 3.6)])
    altitude = 200.0 + 0.03 * s + rng.uniform(-0.5, 0.5, t.size)
    rows = "\n".join(f"{a:g},{b:g},{h:.3f}" for a, b, h in zip(t, v, altitude))
    c = read_cycle_csv(_write(tmp_path, "logged.csv", "time,speed,altitude\n" + rows + "\n"))
    moving = (t > 30) & (t < 170)          # a full window of travel on both sides
    raw = np.diff(altitude) / np.maximum(np.diff(s), 1e-9)
    assert np.max(np.abs(raw[moving[1:]] - 0.03)) > 0.05          # what differencing would give
    np.testing.assert_allclose(np.tan(c.road_grade[moving]), 0.03, atol=0.012)
    assert abs(np.mean(np.tan(c.road_grade[moving])) - 0.03) < 0.002
    assert c.climb == pytest.approx(0.03 * s[-1], rel=0.05)


def test_sparse_altitude_samples_keep_the_climb_between_them(tmp_path):
    """Samples farther apart than half the window: the fit takes the neighbours, so a 10 m rise
    between samples 1 km apart is a 1 % grade, not level road."""
    text = "time,speed,altitude\n0,0,100\n10,36,100\n110,36,110\n210,36,120\n220,0,120\n230,0,120\n"
    c = read_cycle_csv(_write(tmp_path, "sparse.csv", text))
    assert c.road_grade[2] == pytest.approx(math.atan(0.01), rel=0.05)
    assert c.climb == pytest.approx(20.0, rel=0.15)


@pytest.mark.parametrize("header, rows, fragment", [
    ("time,speed,grade,altitude", "0,0,0,100\n10,0,0,100\n", "give the road as one column"),
    ("time,speed,grade", "0,0,0\n10,20,35\n20,0,0\n", r"c\.csv:3: grade 35 % is steeper than any road"),
    ("time,speed,grade", "0,0,0\n10,20,steep\n20,0,0\n", r"c\.csv:3: non-numeric grade value 'steep'"),
    ("time,speed,altitude", "0,0,100\n10,20,100\n20,20,160\n30,0,160\n", r"c\.csv:\d: the altitude climbs"),
])
def test_bad_road_columns_are_refused_with_file_and_line(tmp_path, header, rows, fragment):
    with pytest.raises(CycleError, match=fragment):
        read_cycle_csv(_write(tmp_path, "c.csv", header + "\n" + rows))


def test_cycles_command_reports_the_climb(tmp_path, capsys):
    path = _write(tmp_path, "hill.csv", "time,speed,grade\n0,0,0\n10,36,5\n110,36,5\n120,0,0\n130,0,0\n")
    assert main(["cycles", str(path), "--plot", str(tmp_path / "hill.png")]) == 0
    out = capsys.readouterr().out
    # 100 s at 10 m/s on 5 %, plus both 10 s ramps, where speed and grade are linear in time:
    # the integral of (10 m/s t / 10 s) (5 % t / 10 s) over 10 s, 5/3 m each (sin ~ tan: 0.1 %)
    climb = 10.0 * 100.0 * math.sin(math.atan(0.05)) + 2 * 5.0 / 3.0
    reported = float(out.split("climb ")[1].split(" m")[0])
    assert reported == pytest.approx(climb, abs=0.1)        # printed to 0.1 m
    assert "largest +5.00 %" in out and (tmp_path / "hill.png").stat().st_size > 10_000


# ----------------------------------------------------------------------------- physics
def test_the_grade_smoother_is_exact_on_plateaus_and_analytic():
    c = on_grade(cruise(), 2.0)
    g = smoothed_grade(c, A)
    w, w1, w2 = g.derivatives(np.array([100.0]), 2)
    assert w[0] == math.atan(0.02) and w1[0] == 0.0 and w2[0] == 0.0
    # a ramp of grade: the smoothed derivative is the ramp's slope away from its kinks
    ramp = Cycle("r", np.array([0.0, 100.0, 200.0]), np.zeros(3), "", road_grade=np.array([0.0, 0.0, 0.05]))
    w1 = smoothed_grade(ramp, A).derivatives(np.array([150.0]), 1)[1]
    assert w1[0] == pytest.approx(0.05 / 100.0, rel=1e-12)


@pytest.fixture(scope="module")
def cruise_fmu_runs(fmu_paths, tmp_path_factory):
    """The SP inverse FMU on a 50 km/h cruise, level and on a constant 2 % grade (cycle files)."""
    folder = tmp_path_factory.mktemp("grade")
    runs = {}
    for percent in (0.0, 2.0):
        c = cruise()
        rows = "\n".join(f"{t:g},{v / KMH:g},{percent:g}" for t, v in zip(c.time, c.speed))
        path = _write(folder, f"cruise{percent:g}.csv", "time,speed,grade\n" + rows + "\n")
        runs[percent] = simulate_fmu(str(fmu_paths["StiffPowertrainInverse"]), start_time=0.0,
                                     stop_time=float(c.time[-1]), step_size=STEP, output_interval=STEP,
                                     start_values={"cycle": str(path)},
                                     output=["v", "F_wheel", "road_grade", "road_grade_hold", "fuel_mass"])
    return runs


def test_a_steady_cruise_uphill_needs_the_grade_force_through_the_inverse_fmu(cruise_fmu_runs):
    """50 km/h on a constant 2 % grade against level road: F_wheel larger by
    m g (sin theta - c_r (1 - cos theta)), theta = atan(0.02): the weight's component along the
    road, less the rolling resistance the smaller normal force saves. The tolerance, 0.5 %, is
    the issue's; the model's road load is this formula, so it holds to round-off."""
    P = MODELS["SP"]
    theta = math.atan(0.02)
    expected = P.vehicle_mass * P.gravity * (math.sin(theta) - P.rolling_coefficient * (1.0 - math.cos(theta)))
    level, hill = cruise_fmu_runs[0.0], cruise_fmu_runs[2.0]
    k = np.flatnonzero((level["time"] > 60.0) & (level["time"] < 200.0))     # the cruise, off the ramps
    np.testing.assert_allclose(hill["v"][k], 50 * KMH, rtol=1e-9)
    np.testing.assert_allclose(hill["F_wheel"][k] - level["F_wheel"][k], expected, rtol=0.005)
    np.testing.assert_allclose(hill["road_grade"][k], theta, rtol=1e-12)     # the grade it used
    np.testing.assert_allclose(level["road_grade"], 0.0)


def test_a_route_up_and_back_down_costs_more_than_level_and_less_than_the_climb():
    """The same 50 km/h cruise on three roads: level; up 3 % for the first half of the distance
    and down 3 % for the second (back to the start's altitude); up 3 % and then level (the climb
    alone). The hill costs fuel: the engine lifts the car, at its marginal efficiency. It costs
    less than the climb alone suggests, because going down gives some of it back: on a 3 %
    descent the weight's pull (441 N) exceeds the road load at 50 km/h (238 N), so the engine
    runs at closed throttle on the idle floor of fuel instead of carrying the road load. It does
    not give all of it back: the excess is braked away (engine braking and the brake)."""
    c = cruise(hold=300.0)
    half = c.distance / 2.0
    runs = {}
    for name, grades in {"level": (0.0, 0.0), "up and down": (3.0, -3.0), "up": (3.0, 0.0)}.items():
        road = with_road_profile(c, [0.0, half - 1.0, half + 1.0, 2 * half], [grades[0], grades[0], grades[1], grades[1]])
        r = simulate_inverse(road, MODELS["SP"])
        assert check_run(r, road, MODELS["SP"]).ok
        runs[name] = r.fuel_mass[-1]
    assert runs["level"] < runs["up and down"] < runs["up"]
    # the climb alone costs its potential energy at the engine's marginal efficiency: fuel is
    # proportional to p_i (speed-density), torque affine in it, so the extra work per extra fuel
    # at a fixed engine speed is eta_i Q_LHV plus the pumping work saved, R T_i AFR / eta_v;
    # then through the driveline. 2 %: the ramps up to speed, on the grade too, and the rolling
    # resistance that cos(theta) saves (< 0.1 %)
    P = MODELS["SP"]
    lift = P.vehicle_mass * P.gravity * half * math.sin(math.atan(0.03))
    marginal = P.indicated_efficiency + P.gas_constant * P.intake_temperature * P.air_fuel_ratio / (
        P.volumetric_efficiency * P.fuel_heating_value)
    assert runs["up"] - runs["level"] == pytest.approx(
        lift / (marginal * P.driveline_efficiency * P.fuel_heating_value), rel=0.02)


@pytest.mark.parametrize("model", MODELS)
def test_inverse_and_open_loop_forward_agree_on_a_hilly_road(model):
    """A generated 600 s hilly route (grades to +-6 %): the inverse is trustworthy, every property
    of the checker, the round trip with the grade's step means among them."""
    P = MODELS[model]
    cycle = with_hills(generate_cycle(11, 600.0, profile="suburban"), 11)
    r = simulate_inverse(cycle, P)
    check = check_run(r, cycle, P)
    assert check.ok, check.summary()
    assert np.max(np.abs(r.road_grade)) > math.atan(0.03)
    assert cycle.climb > 20.0


def test_the_generated_throttle_has_the_grade_rate_by_the_chain_rule():
    """SP's traction inverse at a state with the grade changing: the throttle it gives, fed to
    the forward equations, yields the demanded v'' when the grade moves on at its rate
    (a central difference of dv/dt along the flow, step 1e-4 s: error ~1e-8 relative). Without
    the grade's rate the demand is missed by g theta' / (1 + inertias), 20 % of it here."""
    from invdyn.generated import sp_inverse
    P = MODELS["SP"]
    v, v1, v2, theta, theta1 = 15.0, 0.3, 0.2, 0.03, 0.004
    ratio = float(sp.total_ratio(3, P))
    held = {"brake_force": 0.0, "drive_ratio": ratio, "road_grade": theta, "road_grade_d1": theta1}
    x = dict(zip(sp_inverse.MODES["traction"]["solved"], sp_inverse.traction_state({}, [[v, v1]], held, P)))
    (area,) = sp_inverse.traction_inputs(x, [[v, v1, v2]], held, P)

    def rates(h):
        u = {"A_eff": area, "brake_force": 0.0, "drive_ratio": ratio, "road_grade": theta + theta1 * h}
        p_rate = sp.rhs(x, u, P)["p_i"]
        moved = {"v": v + v1 * h, "p_i": x["p_i"] + p_rate * h}
        return sp.rhs(moved, u, P)["v"]

    h = 1e-4
    assert rates(0.0) == pytest.approx(v1, rel=1e-9)
    assert (rates(h) - rates(-h)) / (2 * h) == pytest.approx(v2, rel=1e-6)


def test_a_sharp_grade_ramp_keeps_the_round_trip_at_level_road_accuracy():
    """50 km/h over a 30 m ramp from level to 8 %, later to -4 %: the open-loop replay gives the
    inverse's speed back within 0.1 km/h, the accuracy of level road (the corpus's worst round
    trip through the FMUs: SP 0.065, FP 0.088 km/h). The grade's time derivatives in the
    inverse are what keep it there: without them it was 0.23 (SP) and 0.24 km/h (FP)."""
    c = Cycle("ramp", np.array([0.0, 10.0, 30.0, 230.0, 250.0, 260.0]), np.array([0, 0, 50, 50, 0, 0]) * KMH, "")
    road = with_road_profile(c, [0, 800, 830, 1300, 1330, 5000], [0, 0, 8, 8, -4, -4])
    for model, P in MODELS.items():
        r = simulate_inverse(road, P)
        assert np.max(np.abs(replay_forward(r, P) - r.v)) < 0.1 * KMH, model


def test_a_hill_start_holds_the_vehicle_and_never_rolls_back():
    """Rest on a 8 % uphill, then a launch: at rest the brake holds (the vehicle neither rolls
    back nor has a negative speed anywhere), and the open-loop replay follows."""
    for model, P in MODELS.items():
        cycle = on_grade(cruise(30.0, 60.0), 8.0)
        r = simulate_inverse(cycle, P)
        assert r.v.min() >= 0.0, model
        at_rest = r.v_ref == 0.0
        assert np.all(r.brake_force[at_rest & (r.gear == 0)] >= P.vehicle_mass * P.gravity * math.sin(math.atan(0.08)))
        check = check_run(r, cycle, P)
        assert check.ok, check.summary()


def test_forward_pid_climbs_the_same_road():
    """The forward PID on the 50 km/h cruise, level and on 2 %: late in the cruise, where its
    integral has settled (it still lags by up to 1 km/h: its gains are the paper's, tuned for
    level road), the wheel force it gives exceeds the level run's by the grade force of the
    steady-climb test within 2 % (its speeds differ by < 1 km/h between the runs: < 2 N of drag
    and a few N of m a against 294 N)."""
    P = MODELS["SP"]
    level, hill = (simulate_forward_pid(c, P) for c in (cruise(), on_grade(cruise(), 2.0)))
    k = np.flatnonzero((hill.t > 150.0) & (hill.t < 220.0))
    assert np.max(np.abs(hill.v[k] - 50 * KMH)) < 1.0 * KMH
    np.testing.assert_allclose(hill.road_grade[k], math.atan(0.02), rtol=1e-12)
    theta = math.atan(0.02)
    expected = P.vehicle_mass * P.gravity * (math.sin(theta) - P.rolling_coefficient * (1.0 - math.cos(theta)))
    assert np.mean(hill.F_wheel[k] - level.F_wheel[k]) == pytest.approx(expected, rel=0.02)


# ----------------------------------------------------------------------------- FMUs
@pytest.mark.parametrize("pair", [("StiffPowertrainInverse", "StiffPowertrainForward"),
                                  ("FlexiblePowertrainInverse", "FlexiblePowertrainForward")])
def test_fmu_round_trip_on_a_hilly_route_with_prescribed_gears(fmu_paths, tmp_path, pair):
    """A generated hilly route with a generated shift sequence, as a cycle file with a grade and
    a gear column, through both FMUs: the inverse FMU's gear is the prescribed one where the
    vehicle moves, and its step means (road grade included) fed open loop to the forward FMU
    give its speed back within the round-trip bound."""
    P = MODELS["SP"]
    cycle = with_shift_sequence(with_hills(generate_cycle(4, 300.0, profile="urban"), 4),
                                P.upshift_speeds, P.downshift_speeds)
    rows = "\n".join(f"{float(t)!r},{float(v) / KMH!r},{100 * math.tan(g)!r},{n}"
                     for t, v, g, n in zip(cycle.time, cycle.speed, cycle.road_grade, cycle.gear))
    path = _write(tmp_path, "hilly.csv", "time,speed,grade,gear\n" + rows + "\n")
    inverse_fmu, forward_fmu = (str(fmu_paths[name]) for name in pair)
    stop = with_rest_at_ends(cycle, A).time[-1]
    inv = simulate_fmu(inverse_fmu, start_time=0.0, stop_time=stop, step_size=STEP, output_interval=STEP,
                       start_values={"cycle": str(path)},
                       output=["v", "gear", "A_eff_hold", "brake_force_hold", "road_grade_hold", "road_grade"])
    assert np.max(np.abs(inv["road_grade"])) > math.atan(0.01)        # a hilly road: 1.9 % at most here
    moving = inv["v"] > 0.0
    prescribed = with_rest_at_ends(cycle, A).gear_at(inv["time"])
    np.testing.assert_array_equal(inv["gear"][moving], prescribed[moving])
    fwd = simulate_fmu(forward_fmu, start_time=0.0, stop_time=inv["time"][-1], step_size=STEP,
                       output_interval=STEP, input=forward_input_signal(inv), output=["v"])
    error = np.abs(fwd["v"] - inv["v"])
    assert error.max() < ROUND_TRIP, f"round trip {error.max() * 3.6:.3f} km/h at t = {inv['time'][error.argmax()]:.1f} s"


def test_the_forward_fmu_refuses_a_grade_in_per_cent(fmu_paths):
    """road_grade is an angle in rad; 5 (a per-cent value by mistake) is refused with fmi2Error."""
    from fmpy.fmi1 import FMICallException
    with pytest.raises(FMICallException):
        simulate_fmu(str(fmu_paths["StiffPowertrainForward"]), stop_time=1.0, step_size=STEP,
                     start_values={"road_grade": 5.0})


# ----------------------------------------------------------------------------- robustness
HILLY = 40
"""Hilly Markov cycles per power train (40 x 120 s, grades to +-6 %)."""


@pytest.mark.parametrize("model", MODELS)
def test_generated_hilly_cycles_are_trustworthy(model):
    """The robustness corpus's hilly variants: Markov cycles of every profile on a seeded road
    with grades to +-6 %; every property of the checker holds (the round trip on the same grade
    step means included)."""
    P, failed = MODELS[model], []
    for seed in range(HILLY):
        cycle = with_hills(generate_cycle(seed, 120.0, profile=PROFILES[seed % len(PROFILES)]), seed)
        r = simulate_inverse(cycle, P)
        check = check_run(r, cycle, P)
        if not check.ok:
            failed.append(check.summary())
        assert r.v.min() >= 0.0, cycle.name
    assert not failed, f"{len(failed)} of {HILLY} fail:\n" + "\n".join(failed)


def test_the_replay_holds_the_grade_of_each_step():
    """replay_forward feeds the step means of the grade: on a level-road run it makes no
    difference, on the cruise it is what keeps the round trip small (with the grade dropped, the
    replay would leave the inverse speed at once)."""
    cycle = on_grade(cruise(), 4.0)
    r = simulate_inverse(cycle, MODELS["SP"])
    assert np.max(np.abs(replay_forward(r, MODELS["SP"]) - r.v)) < ROUND_TRIP
    r.road_grade_hold = np.zeros(len(r.t))
    assert np.max(np.abs(replay_forward(r, MODELS["SP"]) - r.v)) > 10 * ROUND_TRIP


def test_a_sweep_over_a_graded_cycle_runs_each_case_in_the_batch(tmp_path):
    """A sweep whose cycle is a file with a grade column: the SP cases run in the batch (the
    hybrid inverse takes the grade), and heavier vehicles use more fuel on the climb, as on
    level road."""
    from invdyn import sweep
    path = _write(tmp_path, "climb.csv", "time,speed,grade\n0,0,0\n10,0,3\n30,50,3\n150,50,3\n170,0,3\n180,0,3\n")
    cases = sweep.grid_cases("SP", [str(path)], "inverse", [sweep.parse_grid_spec("SP", "vehicle_mass=1100,1700")])
    assert all(sweep._batchable(c, "auto") for c in cases)
    summary = sweep.run_sweep(cases, tmp_path / "out.csv", progress=False, workers=1)
    _, rows = sweep.read_rows(tmp_path / "out.csv")
    assert summary.computed == 2 and all(r["status"] == "ok" for r in rows)
    light, heavy = sorted(rows, key=lambda r: float(r["vehicle_mass"]))
    assert float(heavy["fuel_l_per_100km"]) > float(light["fuel_l_per_100km"])
