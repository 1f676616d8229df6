"""The gear-change rule as compiled code (``HybridRules.compiled_rules``, ``change_gear_rule`` in
``generated/<model>_compiled.py``), through its dict wrappers ``fp.change_gear`` and
``sp._change_gear`` and called directly on arrays.

The physics is checked against independent answers, not against a second implementation: a
locked shift keeps the shaft torque T_s = k theta_d + c (omega_e / i - v / r) and its rate
dT_s/dt = k theta_d' + c (omega_e' / i - v' / r) (the rates from the generated ``rates_locked``
at the driver's real inputs, brake and grade included, before and after); neutral opens the
clutch with the engine at idle; a slipping clutch whose output speed
(:func:`invdyn.fp.clutch_output_speed`, the ops-written model function) is above idle locks with
omega_e = omega_c, the shaft torque unchanged; SP leaves the state as it is.
"""
from __future__ import annotations

import numpy as np
import pytest

from invdyn import fp, modeldef, sp
from invdyn.forward_kernel import param_vector
from invdyn.generated import fp_compiled, sp_compiled

P = fp.FPParams()
P_VEC = param_vector(P, fp_compiled)
RATIOS = tuple(float(sp.total_ratio(g, P)) for g in range(1, P.n_gears + 1))
K, C, R = P.driveshaft_stiffness, P.driveshaft_damping, P.wheel_radius


def _states(rng, n):
    """n random FP states: 0-40 m/s, engine from below idle to the rev limit, twists of a few
    hundred N m either way, manifold from closed throttle to near ambient."""
    for _ in range(n):
        yield {"v": rng.uniform(0.0, 40.0), "omega_e": rng.uniform(0.9 * P.idle_speed, P.max_engine_speed),
               "theta_d": rng.uniform(-0.3, 0.3), "p_i": rng.uniform(2e4, 1e5)}


def _vector(x):
    return np.array([x[n] for n in fp_compiled.STATES])


def _torque_and_rate(x, u):
    """(T_s [N m], dT_s/dt [N m/s], the size of their terms) with the clutch locked at the inputs u
    (compiled module order): T_s from the parameters, the rates from the generated rates_locked."""
    i = u[fp_compiled.U_drive_ratio]
    w = np.empty(fp_compiled.N_STATES + 1)
    fp_compiled.rates_locked(_vector(x), u, P_VEC, w)
    twist = x["omega_e"] / i - x["v"] / R
    twist_rate = w[fp_compiled.X_omega_e] / i - w[fp_compiled.X_v] / R
    return (K * x["theta_d"] + C * twist, K * twist + C * twist_rate,
            abs(K * x["theta_d"]) + abs(C * twist), abs(K * twist) + abs(C * twist_rate))


def test_the_clutch_states_are_one_enumeration_everywhere():
    """One tuple; the compiled modules' indices are its positions; FP's driveline states (whose
    indices the forward kernel steps) are in the same order."""
    assert fp.CLUTCH_STATES is modeldef.CLUTCH_STATES == ("open", "slipping", "locked")
    for gen in (fp_compiled, sp_compiled):
        assert [gen.CLUTCH_OPEN, gen.CLUTCH_SLIPPING, gen.CLUTCH_LOCKED] == \
            [modeldef.CLUTCH_STATES.index(c) for c in ("open", "slipping", "locked")]
    assert fp_compiled.DRIVELINE == modeldef.CLUTCH_STATES


def test_a_locked_shift_keeps_the_shaft_torque_and_its_rate():
    """Every gear to every other at random states and random driver inputs (the rule takes its
    rates without brake and grade: they must cancel). Where the shift leaves the wheel side below
    the slip speed the clutch slips with the engine at idle instead."""
    rng = np.random.default_rng(11)
    locked = slipped = 0
    for x in _states(rng, 400):
        old, new = rng.choice(RATIOS, 2, replace=False)
        y, clutch = fp.change_gear(x, "locked", old, new, P)
        assert (y["v"], y["p_i"]) == (x["v"], x["p_i"])
        if new * x["v"] / R <= P.clutch_slip_speed_ratio * P.idle_speed:
            assert clutch == "slipping" and y["omega_e"] == P.idle_speed
            slipped += 1
            continue
        assert clutch == "locked"
        locked += 1
        u = np.array([rng.uniform(0.0, P.throttle_area_max), rng.uniform(0.0, 3000.0), old, rng.uniform(-0.1, 0.1)])
        T0, dT0, size0, dsize0 = _torque_and_rate(x, u)
        u[fp_compiled.U_drive_ratio] = new
        T1, dT1, size1, dsize1 = _torque_and_rate(y, u)
        # round-off of sums of terms this size: the Newton solve converges quadratically and stops
        # at a step below 1e-12 of omega_e (measured 7e-15 of the terms' size for both)
        assert abs(T1 - T0) <= 1e-11 * max(size0, size1)
        assert abs(dT1 - dT0) <= 1e-11 * max(dsize0, dsize1)
    assert locked > 100 and slipped > 10


def test_a_locked_upshift_ends_near_the_synchronous_speed():
    """Cruising in 2nd (theta_d' = 0, the shaft carrying the road load), shifted to 3rd: the
    engine lands within 10 % of omega_e i'/i, the clutch's slip while it closes."""
    v = 30 / 3.6
    x = {"v": v, "omega_e": RATIOS[1] * v / R, "theta_d": R * float(sp.road_load(v, 0.0, P)[0]) / K, "p_i": 5e4}
    y, clutch = fp.change_gear(x, "locked", RATIOS[1], RATIOS[2], P)
    assert clutch == "locked"
    # a quarter of the synchronous speed's change, far more than the shaft's unwinding moves it
    assert y["omega_e"] == pytest.approx(x["omega_e"] * RATIOS[2] / RATIOS[1], rel=0.1)


@pytest.mark.parametrize("clutch", modeldef.CLUTCH_STATES)
def test_neutral_opens_the_clutch_with_the_engine_at_idle(clutch):
    rng = np.random.default_rng(12)
    for x in _states(rng, 50):
        y, new = fp.change_gear(x, clutch, float(rng.choice(RATIOS)), 0.0, P)
        assert new == "open"
        assert y == {**x, "omega_e": P.idle_speed}      # exact: a reset, nothing computed


def test_a_slipping_clutch_above_idle_locks_at_its_output_speed():
    """Slipping, same or new gear: where omega_c = i (theta_d' + v / r) of the slipping clutch is
    at or above idle and the wheel side above the slip speed it locks with omega_e = omega_c (so
    T_s and theta_d' go on); else it slips on with the engine at idle."""
    rng = np.random.default_rng(13)
    seen = {"locked": 0, "slipping": 0}
    for x in _states(rng, 400):
        old, new = float(rng.choice(RATIOS)), float(rng.choice(RATIOS))
        y, clutch = fp.change_gear(x, "slipping", old, new, P)
        at_idle = {**x, "omega_e": P.idle_speed}
        omega_c = float(fp.clutch_output_speed(at_idle, new, P))
        wheel_side = new * x["v"] / R
        seen[clutch] += 1
        if omega_c >= P.idle_speed and wheel_side > P.clutch_slip_speed_ratio * P.idle_speed:
            assert clutch == "locked"
            # one rates evaluation on each side, terms of a few hundred rad/s: round-off
            assert y["omega_e"] == pytest.approx(omega_c, rel=1e-13)
            T_slipping = new * P.driveline_efficiency * float(sp.engine_torque(P.idle_speed, x["p_i"], P))
            T_locked = K * y["theta_d"] + C * (y["omega_e"] / new - y["v"] / R)
            # T_s = k theta_d + c theta_d' with theta_d' = (T_s - k theta_d) / c: round-off of the
            # terms k theta_d (up to 1e3 N m)
            assert T_locked == pytest.approx(T_slipping, abs=1e-11 * (abs(K * x["theta_d"]) + abs(T_slipping)))
            assert {n: y[n] for n in ("v", "theta_d", "p_i")} == {n: x[n] for n in ("v", "theta_d", "p_i")}
        else:
            assert clutch == "slipping" and y == at_idle
    assert min(seen.values()) > 20        # both branches taken


def test_engaging_from_neutral_above_idle_locks_with_the_shaft_torque_continuous():
    """Open in neutral -> gear with i v / r above idle: locked, T_s = 0 as in neutral (the twist
    rate of the open clutch goes on); below idle: slipping at idle."""
    rng = np.random.default_rng(14)
    seen = {"locked": 0, "slipping": 0}
    for x in _states(rng, 300):
        new = float(rng.choice(RATIOS))
        y, clutch = fp.change_gear(x, "open", 0.0, new, P)
        seen[clutch] += 1
        if new * x["v"] / R >= P.idle_speed:
            assert clutch == "locked"
            T_locked = K * y["theta_d"] + C * (y["omega_e"] / new - y["v"] / R)
            # 0 as a difference of k theta_d (up to 1e3 N m) and c theta_d': round-off
            assert T_locked == pytest.approx(0.0, abs=1e-11 * abs(K * x["theta_d"]) + 1e-12)
        elif new * x["v"] / R <= P.clutch_slip_speed_ratio * P.idle_speed:
            assert clutch == "slipping" and y["omega_e"] == P.idle_speed
    assert min(seen.values()) > 20        # both branches taken


def test_the_compiled_rule_on_arrays_equals_the_dict_api_and_may_write_in_place():
    """The compiled engine calls change_gear_rule(clutch index, x, ratio_old, ratio_new, P, out)."""
    rng = np.random.default_rng(15)
    for x in _states(rng, 100):
        clutch = modeldef.CLUTCH_STATES[rng.integers(3)]
        old = float(rng.choice(RATIOS)) if clutch == "locked" else float(rng.choice((0.0,) + RATIOS))
        new = float(rng.choice((0.0,) + RATIOS))
        want, want_clutch = fp.change_gear(x, clutch, old, new, P)
        z = _vector(x)
        index = fp_compiled.change_gear_rule(modeldef.CLUTCH_STATES.index(clutch), z, old, new, P_VEC, z)
        assert modeldef.CLUTCH_STATES[index] == want_clutch
        np.testing.assert_array_equal(z, _vector(want))     # the same code: bit for bit


def test_sp_leaves_the_state_as_it_is():
    SP = sp.SPParams()
    P_sp = param_vector(SP, sp_compiled)
    x = {"v": 12.5, "p_i": 4.2e4}
    for clutch in ("open", "locked"):
        for old in (0.0,) + RATIOS:
            for new in (0.0,) + RATIOS:
                y, state = sp._change_gear(x, clutch, old, new, SP)
                assert y == x and y is not x
                assert state == ("open" if new == 0.0 else "locked")
                out = np.full(2, np.nan)
                index = sp_compiled.change_gear_rule(modeldef.CLUTCH_STATES.index(clutch), np.array([12.5, 4.2e4]),
                                                     old, new, P_sp, out)
                assert modeldef.CLUTCH_STATES[index] == state and list(out) == [12.5, 4.2e4]


def test_bad_arguments_raise_before_the_compiled_code():
    x = {"v": 5.0, "omega_e": P.idle_speed, "theta_d": 0.0, "p_i": 3e4}
    with pytest.raises(ValueError, match="clutch state"):
        fp.change_gear(x, "half", 0.0, RATIOS[0], P)
    for old, new in ((0.0, -1.0), (np.nan, RATIOS[0]), (RATIOS[0], np.inf)):
        with pytest.raises(ValueError, match="drive ratios"):
            fp.change_gear(x, "slipping", old, new, P)
        with pytest.raises(ValueError, match="drive ratios"):
            sp._change_gear({"v": 5.0, "p_i": 3e4}, "locked", old, new, sp.SPParams())
    with pytest.raises(ValueError, match="locked in neutral"):
        fp.change_gear(x, "locked", 0.0, RATIOS[0], P)
    with pytest.raises(ValueError, match="clutch state"):
        sp._change_gear({"v": 5.0, "p_i": 3e4}, "half", 0.0, RATIOS[0], sp.SPParams())
