"""DE diesel gas flow: the model at the paper's point, set-point tables, and the stable inversion.

The zero dynamics (p_i, p_e) are unstable (one eigenvalue at about +15.8 1/s): integrated
forward in time they run away, solved by the Devasia-Chen-Paden iteration they converge, and
the fixed point is a trajectory of the model (the forward model driven by the inverse inputs
reproduces the set-points).
"""
from __future__ import annotations

import numpy as np
import pytest

from invdyn import de
from invdyn.de_simulation import (DEForwardStepper, SetpointError, SetpointTable, desired_outputs,
                                  load_setpoints, naive_forward_zero_dynamics, read_setpoint_csv,
                                  simulate_de_forward, simulate_de_inverse)
from invdyn.generated import de_inverse
from invdyn.stable_inversion import (StableInversionError, ZeroDynamics, classify, constant_Y,
                                     solve_stable_inversion)

P = de.DEParams()


@pytest.fixture(scope="module")
def demo():
    return load_setpoints("DE_DEMO")


@pytest.fixture(scope="module")
def inverse(demo):
    return simulate_de_inverse(demo, P)


def _zd():
    return ZeroDynamics(de.MODEL, de_inverse, "gas_flow", P)


# --------------------------------------------------------------------------- the model

def test_nominal_point_is_the_papers_stationary_point():
    x, u = de.nominal(P)
    for name, value in de.PAPER_POINT.items():
        # k_c and the turbine efficiency are stored to 6 digits: the exact stationary point
        # moves by about 1e-6 relative
        assert x[name] == pytest.approx(value, rel=1e-5)
    rates = de.rhs(x, u, P)
    assert abs(rates["p_i"]) < 1e-3 and abs(rates["p_e"]) < 1e-3 and abs(rates["omega_t"]) < 1e-6


def test_stored_calibration_is_the_computed_one():
    Q = de.calibrate_stationary(P)
    # the defaults carry 6 significant digits
    assert P.compressor_flow_coefficient == pytest.approx(Q.compressor_flow_coefficient, rel=1e-5)
    assert P.turbine_efficiency == pytest.approx(Q.turbine_efficiency, rel=1e-5)


def test_eigenvalues_at_the_papers_point():
    x, u = de.nominal(P)
    y = de.output(x, P)
    zd = _zd()
    c = classify(zd, constant_Y([y["lambda"], y["x_egr"]], (1, 1)))
    assert c.kind == "unstable"
    # the volumes were tuned to the paper's two printed digits: -6.8 and +15.8
    assert c.eigenvalues.real == pytest.approx([-6.8, 15.8], abs=0.05)
    assert np.all(c.eigenvalues.imag == 0.0)
    fwd = de.forward_eigenvalues(x, u, P)
    assert np.all(fwd.real < 0.0)                       # the forward model is stable
    assert fwd[-1].real == pytest.approx(-1.26, abs=0.01)   # turbo inertia tuned to the slowest
    assert np.any(np.abs(fwd.real + 1.0 / P.egr_time_constant) < 1e-6)   # the EGR actuator mode


def test_generated_mode_metadata():
    meta = de_inverse.MODES["gas_flow"]
    assert meta["relative_degree"] == (1, 1)
    assert meta["eta"] == ("p_i", "p_e")
    assert meta["free"] == ("u_egr", "A_vgt")
    assert meta["solved"] is None            # psi^-1 is numeric (x_egr is rational in A_egr)


def test_numeric_psi_inverse_matches_the_closed_form():
    zd = _zd()
    eta = np.array([[2.0e5, 2.1e5, 2.3e5], [2.3e5, 2.6e5, 2.9e5]])
    Y = [[np.array([1.6, 1.8, 2.0]), np.zeros(3)], [np.array([0.05, 0.08, 0.12]), np.zeros(3)]]
    x = zd.state(eta, Y)
    ref = de.psi_inverse_closed_form(eta, (Y[0][0], Y[1][0]), P)
    # Newton stops at a relative output residual of 1e-12
    assert x["omega_t"] == pytest.approx(ref["omega_t"], rel=1e-10)
    assert x["A_egr"] == pytest.approx(ref["A_egr"], rel=1e-10)


def test_required_inputs_at_a_stationary_point_are_the_stationary_inputs():
    x, u = de.nominal(P)
    y = de.output(x, P)
    zd = _zd()
    xs = {k: np.array([v]) for k, v in x.items()}
    got = zd.inputs(xs, constant_Y([y["lambda"], y["x_egr"]], (1, 1)))
    assert got["u_egr"][0] == pytest.approx(u["u_egr"], rel=1e-9)
    assert got["A_vgt"][0] == pytest.approx(u["A_vgt"], rel=1e-6)


def test_psi_is_c1_at_the_regularisation_ratio():
    lin, g = P.egr_psi_linear_ratio, P.exhaust_heat_capacity_ratio
    h = 1e-7
    below, at, above = (de.psi(lin + d, g, lin) for d in (-h, 0.0, h))
    assert above == pytest.approx(below, abs=1e-6)   # continuous: |Psi'| ~ 3 over 2h = 2e-7 gives 6e-7
    slope_lo = (at - de.psi(lin - 2 * h, g, lin)) / (2 * h)
    slope_hi = (de.psi(lin + 2 * h, g, lin) - at) / (2 * h)
    assert slope_hi == pytest.approx(slope_lo, rel=1e-3)   # and so is its slope
    assert de.psi(1.0, g, lin) == pytest.approx(0.0, abs=1e-15)


# --------------------------------------------------------------------------- set-point tables

def test_builtin_table_and_smoothing(demo):
    assert demo.duration == 20.0
    t = np.array([0.0, 1.0, 5.5, 19.9])
    Y = desired_outputs(demo, t, a=1.0)
    # constant stretches farther than a from any breakpoint are exact; the start holds its value
    assert Y[0][0][[0, 1, 2, 3]] == pytest.approx([1.745, 1.745, 1.9, 1.745], abs=1e-12)
    assert Y[1][0][[0, 2]] == pytest.approx([0.078, 0.078], abs=1e-12)
    assert np.all(Y[0][1][[0, 1, 2, 3]] == pytest.approx(0.0, abs=1e-12))


@pytest.mark.parametrize("text, message", [
    ("time,lambda\n0,1.7\n1,1.7\n", ":1: header needs exactly one column 'x_egr'"),
    ("# c\ntime,lambda,x_egr\n0,1.7,0.1\n0,1.8,0.1\n", ":4: time 0 s does not increase"),
    ("time,lambda,x_egr\n0,1.7,0.1\n1,1.7,1.0\n", ":3: x_egr must be in [0, 1)"),
    ("time,lambda,x_egr\n0,1.7,0.1\n1,abc,0.1\n", ":3: non-numeric lambda value"),
    ("time,lambda,x_egr\n0,1.7,0.1\n", ":2: a set-point table needs at least 2 data rows"),
])
def test_setpoint_csv_errors_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "sp.csv"
    path.write_text(text)
    with pytest.raises(SetpointError) as err:
        read_setpoint_csv(path)
    assert str(err.value).startswith(str(path.resolve()) + message.split(" ")[0])
    assert message.split(" ", 1)[1] in str(err.value)


def test_table_must_rest_at_its_ends():
    table = SetpointTable("short", [0.0, 0.5, 1.5, 5.0], [1.7, 1.7, 1.8, 1.8], [0.08, 0.08, 0.08, 0.08])
    with pytest.raises(ValueError, match="constant for at least a = 1 s at the start"):
        simulate_de_inverse(table, P, a=1.0)


# --------------------------------------------------------------------------- stable inversion

def test_naive_forward_integration_of_the_zero_dynamics_diverges(demo, inverse):
    """Integrated forward from rest (RK4 on the inversion's own 5 ms grid, so no step-size path
    is involved), the zero dynamics cannot pre-actuate for the first set-point change (the
    smoothed set-points move from t = 3 - a = 2 s): the deviation from the bounded solution
    starts at that missing pre-actuation and grows at the unstable eigenvalue (+15.8 1/s)."""
    t, eta, message = naive_forward_zero_dynamics(demo, P, bound=0.5)
    assert t[0] == pytest.approx(2.0)
    k0 = int(np.searchsorted(inverse.t, t[0] - 1e-9))
    bounded = np.vstack([inverse.states["p_i"], inverse.states["p_e"]])[:, k0:k0 + t.size]
    deviation = np.max(np.abs(eta - bounded) / bounded, axis=0)
    # the seed is physics, not round-off: the bounded solution has moved by 5e-5 at 2 s
    assert deviation[0] > 1e-6
    # linear regime (deviation below 1 %): log-linear growth at the unstable eigenvalue; 3 %
    # allows for the set-points (and so the linearisation) moving during the ramp
    linear = deviation < 1e-2
    assert np.count_nonzero(linear) > 20
    rate = np.polyfit(t[linear], np.log(deviation[linear]), 1)[0]
    assert rate == pytest.approx(inverse.zero_dynamics_eigenvalues.real.max(), rel=0.03)
    # and it runs away (off by 10 % or the model cannot be evaluated) within a second
    assert deviation[-1] > 0.1 and t[-1] < 3.0, message


def test_stable_inversion_converges_with_a_small_residual(inverse):
    assert 5 < inverse.iterations < 60                      # tens of iterations, as the known ground says
    assert inverse.residual < 1e-10
    assert np.all(np.diff(np.log(inverse.increments[1:])) < 0)   # contracting throughout
    # trapezoid defect of the O(h^2) scheme at h = 5 ms, relative to max |eta'|
    assert inverse.defect < 1e-3
    assert inverse.zero_dynamics_eigenvalues.real == pytest.approx([-6.8, 15.8], abs=0.05)
    assert not [n for n in inverse.notes if n.startswith("INFEASIBLE")]


def test_fixed_point_is_a_trajectory_of_the_model(demo, inverse):
    """The forward model driven by the inverse inputs (linear between the 5 ms grid points)
    reproduces the set-points and the inverse states."""
    fwd = simulate_de_forward(inverse.t, inverse.inputs["u_egr"], inverse.inputs["A_vgt"], P)
    ranges = demo.ranges
    # 1e-4 of the set-point range: the grid's O(h^2) defect (measured ~6e-6 of the range)
    assert np.max(np.abs(fwd["lambda"] - inverse.reference["lambda"])) < 1e-4 * ranges["lambda"]
    assert np.max(np.abs(fwd["x_egr"] - inverse.reference["x_egr"])) < 1e-4 * ranges["x_egr"]
    for name in ("p_i", "p_e"):
        assert fwd[name] == pytest.approx(inverse.states[name], rel=1e-5)


def test_the_inverse_acts_before_the_set_point_changes(inverse):
    """Non-causal: the unstable part responds to the future, so the VGT moves before lambda does."""
    t, A = inverse.t, inverse.inputs["A_vgt"]
    first_change = 3.0 - inverse.a                 # the smoothed lambda starts to move here
    before = (t > first_change - 0.3) & (t < first_change)
    # exactly constant for a causal inverse; here it moves (by ~1e-4 relative: the smoothed
    # set-point starts flat, and the anticipation decays as exp(-15.8 1/s * lead))
    assert np.max(np.abs(A[before] - A[0])) > 1e-5 * A[0]
    assert np.all(inverse.reference["lambda"][before] == pytest.approx(1.745, abs=1e-12))


def test_one_picard_iteration_is_not_enough_and_says_so(demo):
    with pytest.raises(StableInversionError, match="did not converge in 1 iterations"):
        simulate_de_inverse(demo, P, max_iter=1)


def test_too_large_a_set_point_change_fails_loudly():
    table = SetpointTable("huge", [0.0, 2.0, 3.0, 8.0], [1.745, 1.745, 4.0, 4.0], [0.078, 0.078, 0.3, 0.3])
    with pytest.raises(StableInversionError, match="Picard iteration"):
        simulate_de_inverse(table, P, max_iter=100)


def test_forward_stepper_holds_the_stationary_state():
    _, u = de.nominal(P)
    stepper = DEForwardStepper(P)
    stepper.reset(u["u_egr"], u["A_vgt"])
    before = stepper.outputs()
    for k in range(100):
        stepper.step(0.01 * k, 0.01, u["u_egr"], u["A_vgt"])
    after = stepper.outputs()
    for name in ("p_i", "p_e", "omega_t", "lambda", "x_egr"):
        assert after[name] == pytest.approx(before[name], rel=1e-9)


# --------------------------------------------------------------------------- generic engine

def test_stable_inversion_is_generic_linear_nonminimum_phase_example():
    """A model other than DE, through the engine and the generated code: x1' = -x1 + u,
    x2' = 2 x2 + x1 (y = x1). The bounded solution is x2(t) = -int_t^inf e^(2(t-s)) y(s) ds."""
    from dataclasses import dataclass

    from invdyn import codegen
    from invdyn.modeldef import Mode, ModelDefinition, Signal, param_field

    @dataclass(frozen=True)
    class ToyParams:
        gain: float = param_field(2.0, "1/s", "Unstable pole of the zero dynamics.", 0.1, 10.0)

    toy = ModelDefinition(
        name="TOY", params=ToyParams,
        states=(Signal("x1", "1", "output state"), Signal("x2", "1", "internal state")),
        inputs=(Signal("u", "1", "input"),), outputs=(Signal("y", "1", "x1"),),
        rhs=lambda x, u, P, ops: {"x1": -x["x1"] + u["u"], "x2": P.gain * x["x2"] + x["x1"]},
        output=lambda x, P, ops: {"y": x["x1"]},
        modes=(Mode("m", free=("u",)),), nominal=lambda P: ({"x1": 0.0, "x2": 0.0}, {"u": 0.0}),
        generated="toy_inverse")
    namespace: dict = {}
    exec(compile(codegen.generate_source(toy), "toy_inverse", "exec"), namespace)
    module = type("Gen", (), namespace)
    zd = ZeroDynamics(toy, module, "m", ToyParams())
    t = np.linspace(0.0, 10.0, 2001)
    from invdyn.driver import ImplicitDriver
    y, dy = ImplicitDriver([0.0, 3.0, 4.0, 10.0], [0.0, 0.0, 1.0, 1.0], 1.0).derivatives(t, 1)
    res = solve_stable_inversion(zd, t, [[y, dy]], eta_guess=[0.0])
    assert res.classification.kind == "unstable"
    assert res.iterations <= 3                      # linear: exact after one pass
    # reference by quadrature of the bounded solution (y = 1 after t = 10)
    ref = np.array([-np.trapezoid(np.exp(2.0 * (tk - t[k:])) * y[k:], t[k:]) - np.exp(2.0 * (tk - 10.0)) / 2.0
                    for k, tk in enumerate(t)])
    # trapezoid quadrature of the reference and the first-order hold of the scheme: O(h^2)
    assert np.max(np.abs(res.eta[0] - ref)) < 1e-4


def test_a_constant_column_is_held_and_a_lambda_step_alone_inverts():
    table = SetpointTable("lambda only", [0.0, 2.0, 3.0, 8.0], [1.745, 1.745, 2.3, 2.3], [0.078] * 4)
    res = simulate_de_inverse(table, P)
    assert np.all(res.reference["x_egr"] == 0.078) and np.all(res.reference["dx_egr"] == 0.0)
    assert res.iterations < 60 and res.residual < 1e-10


def test_generated_code_agrees_with_the_model_definition():
    """The committed generated inverse against the numeric equations of de.py (regenerating it
    takes minutes, see the report on beta.det): with u = u_d(x, Y) the outputs move at the
    demanded rates, and eta' is the model's rate of p_i and p_e."""
    rng = np.random.default_rng(1)
    n = 5
    x = {"p_i": rng.uniform(1.8e5, 2.4e5, n), "p_e": rng.uniform(2.5e5, 3.0e5, n),
         "omega_t": rng.uniform(6000.0, 8000.0, n), "A_egr": rng.uniform(0.5e-4, 2e-4, n)}
    rates_y = [rng.uniform(-0.2, 0.2, n), rng.uniform(-0.02, 0.02, n)]
    y = de.output(x, P)
    Y = [[y["lambda"], rates_y[0]], [y["x_egr"], rates_y[1]]]
    u = dict(zip(("u_egr", "A_vgt"), de_inverse.gas_flow_inputs(x, Y, {}, P)))
    f = de.rhs(x, u, P)
    h = 1e-6
    ahead = de.output({k: x[k] + h * f[k] for k in x}, P)
    behind = de.output({k: x[k] - h * f[k] for k in x}, P)
    for i, name in enumerate(("lambda", "x_egr")):
        # central difference along the flow: O(h^2) ~ 1e-9 relative
        assert (ahead[name] - behind[name]) / (2 * h) == pytest.approx(rates_y[i], rel=1e-5, abs=1e-8)
    eta_rate = de_inverse.gas_flow_eta_rate(x, Y, {}, P)
    assert eta_rate[0] == pytest.approx(f["p_i"], rel=1e-10)
    assert eta_rate[1] == pytest.approx(f["p_e"], rel=1e-10)
    xi = de_inverse.gas_flow_xi(x, Y, {}, P)
    assert xi[0] == pytest.approx(y["lambda"], rel=1e-12) and xi[1] == pytest.approx(y["x_egr"], rel=1e-12)
