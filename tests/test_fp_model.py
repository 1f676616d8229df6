"""Tests of the flexible power-train model (``invdyn.fp``) and its forward stepper
(``invdyn.fp_forward``): equilibria, the two clutch right-hand sides at lock-up, the stiff
limit FP -> SP, the relative degrees, the clutch rules, the lock-up event, the standstill
hold and parameter validation.
"""
from __future__ import annotations

import numpy as np
import pytest

from invdyn import forward, fp, fp_forward, sp
from invdyn.cycles import Cycle
from invdyn.fp import FPParams
from invdyn.forward_pid import simulate_forward_pid

P = FPParams()
KMH = 1.0 / 3.6
STATES = ("v", "omega_e", "theta_d", "p_i")


# ----------------------------------------------------------------------------- equilibria
def test_nominal_is_stationary():
    x, u = fp.nominal(P)
    assert x["v"] == pytest.approx(50 * KMH)
    assert u["drive_ratio"] == pytest.approx(float(sp.total_ratio(3, P)))
    r = fp.rhs_locked(x, u, P)
    # Every rate is a difference of terms built from the same floats: v' of forces ~ 300 N over
    # m_w ~ 1.5e3 kg (round-off ~1e-16 m/s2); omega_e' of torques ~ 20 N m over J_e = 0.15 kg m2
    # (~1e-13 rad/s2, measured 5e-11 from the affine split of T_e); p_i' of flows ~ 1e-2 kg/s
    # times 3.4e7 Pa s/kg (~1e-10 Pa/s).
    assert abs(r["v"]) < 1e-12
    assert abs(r["omega_e"]) < 1e-9
    assert r["theta_d"] == 0.0
    assert abs(r["p_i"]) < 1e-6
    assert x["theta_d"] * P.driveshaft_stiffness == pytest.approx(P.wheel_radius * float(sp.road_load(x["v"], 0.0, P)[0]))


def test_idle_in_neutral_is_stationary():
    omega, p, area = fp.idle_state(P)
    assert omega == P.idle_speed
    r = fp.rhs_slipping({"v": 0.0, "omega_e": omega, "theta_d": 0.0, "p_i": p},
                        {"A_eff": area, "brake_force": 0.0, "drive_ratio": 0.0}, P)
    assert r["v"] == 0.0 and r["omega_e"] == 0.0 and r["theta_d"] == 0.0
    assert abs(r["p_i"]) < 1e-6                      # same round-off as above
    assert abs(float(sp.engine_torque(omega, p, P))) < 1e-10


# ----------------------------------------------------------------------------- lock-up consistency
@pytest.mark.parametrize("gear", [1, 2, 3])
def test_locked_and_slipping_agree_at_lock_up(gear):
    """Where the clutch output speed equals idle, locking changes no rate and no shaft torque."""
    rng = np.random.default_rng(31 + gear)
    ratio = float(sp.total_ratio(gear, P))
    for _ in range(20):
        p = rng.uniform(2e4, 9e4)
        theta = rng.uniform(-0.05, 0.4)
        x = {"v": 0.0, "omega_e": P.idle_speed, "theta_d": theta, "p_i": p}
        rate = float(fp.twist_rate_slipping(x, ratio, P))
        x["v"] = P.wheel_radius * (P.idle_speed / ratio - rate)      # omega_c = idle
        if x["v"] <= 0.0:
            continue
        assert float(fp.clutch_output_speed(x, ratio, P)) == pytest.approx(P.idle_speed, rel=1e-12)
        u = {"A_eff": rng.uniform(1e-5, 3e-4), "brake_force": rng.uniform(0.0, 1e3), "drive_ratio": ratio}
        locked, slipping = fp.rhs_locked(x, u, P), fp.rhs_slipping(x, u, P)
        # identical up to round-off of T_s ~ 1e3 N m: ~1e-13 relative
        assert float(fp.shaft_torque(x, ratio, "locked", P)) == pytest.approx(
            float(fp.shaft_torque(x, ratio, "slipping", P)), rel=1e-9, abs=1e-9)
        for name in ("v", "theta_d", "p_i"):
            assert locked[name] == pytest.approx(slipping[name], rel=1e-9, abs=1e-9), name


# ----------------------------------------------------------------------------- stiff limit
def _speed_gap_to_sp(k, c, T=3.0, h=0.1):
    """Largest |v_FP - v_SP| [m/s] over a throttle step from steady 50 km/h in 3rd gear."""
    Pk = FPParams(driveshaft_stiffness=k, driveshaft_damping=c, launch_slip_width=1.0)
    x, u = fp.nominal(Pk)
    xs, _ = sp.nominal(Pk)
    stiff = forward.SPForwardStepper(Pk)
    stiff.reset(v0=xs["v"], p0=xs["p_i"])
    flex = fp_forward.FPForwardStepper(Pk)
    flex.reset(v0=x["v"], p0=x["p_i"])
    flex.step(0.0, 0.0, u["A_eff"], 0.0, 3)            # engage 3rd at 50 km/h: locks at once
    assert flex.clutch == "locked"
    flex.x[1], flex.x[2] = x["omega_e"], x["theta_d"]  # start from FP's own steady state
    A = 2.0 * u["A_eff"]
    gap = 0.0
    for k_step in range(int(round(T / h))):
        stiff.step(k_step * h, h, A, 0.0, 3)
        flex.step(k_step * h, h, A, 0.0, 3)
        gap = max(gap, abs(stiff.outputs()["v"] - flex.outputs()["v"]))
    assert flex.outputs()["v"] - x["v"] > 1.0            # the step really accelerates the car
    return gap


def test_very_stiff_shaft_follows_sp():
    """FP -> SP as k -> infinity (c grows with sqrt(k): same shuffle damping ratio).

    SP's engine speed is a smooth maximum of width ``launch_slip_width`` over idle, which puts it
    w^2 / (4 (omega - idle)) above FP's i v / r; with w = 1 rad/s that is 1.5e-3 rad/s and
    negligible. What remains is the compliance: the twist lags the torque change, an error in
    v proportional to 1/k. Measured over a throttle doubling (+1.25 m/s in 3 s): 4.9e-3 m/s at
    the sedan's k = 3600, 2.5e-4 at 10 k, 2.2e-5 at 100 k (1.3e-5 at 1000 k: solver tolerances
    and the smooth maximum). Tolerance 1e-4 m/s at 100 k, and the default shaft must be at least
    ten times further from SP (so the test fails if FP does not converge to SP).
    """
    gap_stiff = _speed_gap_to_sp(100 * P.driveshaft_stiffness, 10 * P.driveshaft_damping)
    gap_sedan = _speed_gap_to_sp(P.driveshaft_stiffness, P.driveshaft_damping)
    assert gap_stiff < 1e-4
    assert gap_sedan > 10 * gap_stiff


# ----------------------------------------------------------------------------- inversion structure
def test_relative_degrees_and_eta():
    """Traction (3, eta = omega_e chosen automatically) and launch (2, eta = theta_d) analysed
    live; braking and coast (1: the brake force enters v' directly) from the generated module,
    whose freshness the codegen test checks (analysing them takes seconds each)."""
    from invdyn import inversion
    from invdyn.generated import fp_inverse

    for mode, degree, eta in (("traction", (3,), ("omega_e",)), ("launch", (2,), ("theta_d",))):
        a = inversion.analyse(fp.MODEL, mode)
        assert a.relative_degree == degree, mode
        assert a.eta == eta, mode
    expected = {"traction": (3,), "braking": (1,), "launch": (2,), "coast": (1,)}
    for mode, degree in expected.items():
        assert fp_inverse.MODES[mode]["relative_degree"] == degree, mode
    assert fp_inverse.MODES["traction"]["eta"] == ("omega_e",)
    assert fp_inverse.MODES["launch"]["eta"] == ("theta_d",)
    # relative degree 1 of the brake modes: dv'/dF_b = -1/m_w in both clutch states
    x, u = fp.nominal(P)
    for rhs in (fp.rhs_locked, fp.rhs_slipping):
        d = rhs(x, {**u, "brake_force": 1.0}, P)["v"] - rhs(x, u, P)["v"]
        assert d == pytest.approx(-1.0 / sp.wheel_mass(P), rel=1e-6)


def test_traction_zero_dynamics_eigenvalue_is_minus_k_over_c():
    from invdyn.generated import fp_inverse

    x, u = fp.nominal(P)
    Y = [[x["v"], 0.0, 0.0, 0.0]]
    held = {"brake_force": 0.0, "drive_ratio": u["drive_ratio"]}
    state = fp_inverse.traction_state({"omega_e": x["omega_e"]}, Y, held, P)
    np.testing.assert_allclose(state, [x["v"], x["theta_d"], x["p_i"]], rtol=1e-9)
    assert fp_inverse.traction_inputs(x, Y, held, P)[0] == pytest.approx(u["A_eff"], rel=1e-9)
    jac = fp_inverse.traction_zd_jacobian(x, Y, held, P)[0]
    assert jac == pytest.approx(-P.driveshaft_stiffness / P.driveshaft_damping, rel=1e-9)


@pytest.mark.parametrize("mode", ["traction", "launch"])
def test_generated_inverse_inverts_the_forward_rhs(mode):
    """u_d from the generated module, given the y^(r) that the forward rhs produces with input A,
    gives A back. y^(r) = d/dt of the generated xi_(r-1) along the forward rhs, by a central
    difference with h = 1e-6 s: truncation ~h^2 (relative 1e-12), round-off eps |xi| / h ~ 1e-9
    of y^(r) ~ 10..100 m/s^(r); measured relative error of A < 1e-10. Tolerance 1e-7."""
    from invdyn.generated import fp_inverse

    rng = np.random.default_rng(2008)
    rhs = fp.rhs_locked if mode == "traction" else fp.rhs_slipping
    r = fp_inverse.MODES[mode]["relative_degree"][0]
    xi, inputs = getattr(fp_inverse, f"{mode}_xi"), getattr(fp_inverse, f"{mode}_inputs")
    for _ in range(10):
        ratio = float(sp.total_ratio(int(rng.integers(1, 4)), P))
        x = {"v": rng.uniform(3.0, 20.0), "theta_d": rng.uniform(-0.02, 0.2), "p_i": rng.uniform(2e4, 8e4)}
        if mode == "traction":
            x["omega_e"] = ratio * x["v"] / P.wheel_radius * (1.0 + rng.uniform(-0.02, 0.02))
            held = {"brake_force": 0.0, "drive_ratio": ratio}
        else:
            x["omega_e"] = P.idle_speed
            held = {"brake_force": 0.0, "drive_ratio": ratio, "omega_e": P.idle_speed}
        A = rng.uniform(1e-5, 2e-4)
        f = rhs(x, {"A_eff": A, "brake_force": 0.0, "drive_ratio": ratio}, P)
        h = 1e-6
        ahead = {k: x[k] + h * float(f[k]) for k in x}
        behind = {k: x[k] - h * float(f[k]) for k in x}
        y_r = (xi(ahead, None, held, P)[-1] - xi(behind, None, held, P)[-1]) / (2 * h)
        assert xi(x, None, held, P)[1] == pytest.approx(float(f["v"]), rel=1e-12)
        assert inputs(x, [[0.0] * r + [y_r]], held, P)[0] == pytest.approx(A, rel=1e-7)


# ----------------------------------------------------------------------------- clutch rules
def test_gear_change_rules():
    i1, i2, i3 = (float(sp.total_ratio(g, P)) for g in (1, 2, 3))
    # locked upshift without a jerk: v', v'' (T_s and its rate) continuous, the engine close to
    # the synchronous speed (within 10 %: the clutch's slip while it closes)
    x = {"v": 30 * KMH, "omega_e": 310.0, "theta_d": 0.05, "p_i": 5e4}
    y, clutch = fp.change_gear(x, "locked", i2, i3, P)
    assert clutch == "locked"
    assert y["omega_e"] == pytest.approx(310.0 * i3 / i2, rel=0.1)
    assert fp.shaft_torque(y, i3, "locked", P) == pytest.approx(fp.shaft_torque(x, i2, "locked", P), rel=1e-12)
    from invdyn.generated import fp_inverse

    u = {"brake_force": 0.0}
    before = fp_inverse.traction_xi(x, None, {**u, "drive_ratio": i2}, P)
    after = fp_inverse.traction_xi(y, None, {**u, "drive_ratio": i3}, P)
    np.testing.assert_allclose(after, before, rtol=1e-9, atol=1e-12)
    # to neutral: open, engine reset to idle
    y, clutch = fp.change_gear(x, "locked", i2, 0.0, P)
    assert clutch == "open" and y["omega_e"] == P.idle_speed
    # neutral -> gear above idle speed: lock at once, T_s continuous (0 in neutral)
    x = {"v": 20 * KMH, "omega_e": P.idle_speed, "theta_d": 0.01, "p_i": 3e4}
    y, clutch = fp.change_gear(x, "open", 0.0, i2, P)
    assert clutch == "locked"
    assert float(fp.shaft_torque(y, i2, "locked", P)) == pytest.approx(0.0, abs=1e-9)
    # neutral -> gear below idle speed: slip, engine at idle
    x = {"v": 2 * KMH, "omega_e": P.idle_speed, "theta_d": 0.0, "p_i": fp.idle_state(P)[1]}
    y, clutch = fp.change_gear(x, "open", 0.0, i1, P)
    assert clutch == "slipping" and y["omega_e"] == P.idle_speed
    with pytest.raises(ValueError, match="clutch state"):
        fp.change_gear(x, "half", 0.0, i1, P)
    with pytest.raises(ValueError, match="drive ratios"):
        fp.change_gear(x, "open", 0.0, -1.0, P)


# ----------------------------------------------------------------------------- stepper
def test_lock_up_event_fires_and_engine_speed_is_continuous():
    A_launch = 3e-5
    s = fp_forward.FPForwardStepper(P)
    s.step(0.0, 1.0, fp.idle_state(P)[2], 0.0, 0)
    s.step(1.0, 0.0, A_launch, 0.0, 1)
    assert s.clutch == "slipping"
    s.step(1.0, 2.0, A_launch, 0.0, 1)
    assert s.clutch == "locked" and len(s.lockup_times) == 1
    t_lock = s.lockup_times[0]
    assert 1.0 < t_lock < 3.0
    # Replay to just before and just after the event. omega_e is held at idle before and leaves
    # idle with a finite rate after: the jump over 2 delta is < delta * 200 rad/s2 (|omega_e'| at
    # a gentle launch is ~50 rad/s2); T_s (hence v') is continuous the same way (< 1 N m).
    delta = 1e-4
    before = fp_forward.FPForwardStepper(P)
    before.step(0.0, 1.0, fp.idle_state(P)[2], 0.0, 0)
    before.step(1.0, t_lock - delta - 1.0, A_launch, 0.0, 1)
    o1 = before.outputs()
    before.step(t_lock - delta, 2 * delta, A_launch, 0.0, 1)
    o2 = before.outputs()
    assert o1["clutch"] == "slipping" and o2["clutch"] == "locked"
    assert o1["omega_e"] == P.idle_speed
    assert abs(o2["omega_e"] - o1["omega_e"]) < 2 * delta * 200.0
    assert abs(o2["shaft_torque"] - o1["shaft_torque"]) < 1.0
    assert abs(o2["accel"] - o1["accel"]) < 1e-3


def test_standstill_hold_and_release():
    s = fp_forward.FPForwardStepper(P)
    omega, p_idle, A_idle = fp.idle_state(P)
    # in 1st gear, slipping, light throttle against the held brake: stays put, never backwards
    for k in range(20):
        s.step(0.25 * k, 0.25, 2.0e-5, 2000.0, 1)
        o = s.outputs()
        assert o["v"] == 0.0 and o["accel"] == 0.0
    assert o["clutch"] == "slipping" and o["F_wheel"] > 0.0            # the engine does pull
    assert o["F_wheel"] < 2000.0
    # the brake released to a force below the drive force: moves off within the step
    s.step(5.0, 0.5, 2.0e-5, 0.5 * o["F_wheel"], 1)
    assert s.outputs()["v"] > 0.0
    # coasting in neutral with the brake: stops and stays stopped, v never negative
    s = fp_forward.FPForwardStepper(P)
    s.reset(v0=3.0)
    for k in range(20):
        s.step(0.5 * k, 0.5, A_idle, 3000.0, 0)
        assert s.outputs()["v"] >= 0.0
    assert s.outputs()["v"] == 0.0 and s.outputs()["clutch"] == "open"


def test_pid_simulation_short_cycle():
    t = np.array([0.0, 10.0, 25.0, 40.0, 55.0, 65.0])
    v = np.array([0.0, 0.0, 30.0, 30.0, 0.0, 0.0]) * KMH
    cycle = Cycle("ramp", t, v, source="")
    r = simulate_forward_pid(cycle, P)
    assert r.stats["lockups"] == 1
    # the paper's PID lags a 2 km/h/s ramp by about 2 km/h (SP: the same); 3 km/h bounds it
    assert np.max(np.abs(r.v - r.v_ref)) < 3.0 * KMH
    theta = r.theta_d
    assert theta.shape == r.t.shape and np.max(theta) > 0.0
    assert set(r.stats["clutch"]) <= set(fp.CLUTCH_STATES)
    assert np.all(r.v >= 0.0) and r.v[-1] < 0.05
    assert 0.0 < r.fuel_mass[-1] and r.distance[-1] == pytest.approx(cycle.distance, rel=0.05)


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("field, value", [("driveshaft_stiffness", -1.0), ("driveshaft_stiffness", np.nan),
                                          ("driveshaft_damping", 0.0), ("driveshaft_damping", 1e9),
                                          ("vehicle_mass", 10.0)])
def test_bad_parameters_raise(field, value):
    with pytest.raises(ValueError, match=field):
        FPParams(**{field: value})


def test_bad_inputs_raise():
    s = fp_forward.FPForwardStepper(P)
    with pytest.raises(ValueError, match="gear"):
        s.step(0.0, 0.1, 1e-5, 0.0, 7)
    with pytest.raises(ValueError, match="A_eff"):
        s.step(0.0, 0.1, -1e-5, 0.0, 1)
    with pytest.raises(ValueError, match="step size"):
        s.step(0.0, -0.1, 1e-5, 0.0, 1)
    with pytest.raises(ValueError, match="v0"):
        s.reset(v0=-1.0)
    with pytest.raises(ValueError, match="clutch state"):
        fp.shaft_torque({"v": 0.0, "omega_e": 0.0, "theta_d": 0.0, "p_i": 0.0}, 1.0, "slip", P)


def test_params_replace_keeps_type_and_validates():
    Q = P.replace(driveshaft_stiffness=5000.0)
    assert isinstance(Q, FPParams) and Q.driveshaft_stiffness == 5000.0
    with pytest.raises(ValueError, match="driveshaft_damping"):
        P.replace(driveshaft_damping=-5.0)


def test_inverse_brake_release_within_round_off_of_a_node():
    """FTP-75 with a = 8 s: a brake release whose force crosses zero within round-off of a
    node of the brake-phase grid solver, where the grid's Hermite reference and the exact one
    give the force opposite signs (the root search had no bracket and raised before)."""
    from invdyn.cycles import load_cycle
    from invdyn.inverse import simulate_inverse

    result = simulate_inverse(load_cycle("FTP75"), FPParams(), a=8.0)
    assert result.stats["modes"]["brake"] > 1000
    assert np.all(np.isfinite(result.brake_force)) and np.all(np.isfinite(result.A_eff))
    # the brake never pulls: within the release margin of 1e-3 N (inverse._RELEASE)
    assert result.brake_force.min() >= -1e-3
