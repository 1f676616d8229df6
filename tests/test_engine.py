"""The compiled hybrid inverse's own numerics (invdyn.engine, instantiated per model in
generated/<model>_engine.py) against independent answers, and its accuracy by halving.

Whole runs of the engine are checked elsewhere against physics (tests/test_physics_oracles.py)
and the forward replay (tests/test_roundtrip.py, the corpus in tests/test_robustness.py), its
batch against solo runs (tests/test_inverse_batch.py); here are the pieces a run's accuracy
rests on.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from invdyn import fp, sp
from invdyn.cycles import load_cycle
from invdyn.driver import ImplicitDriver, smooth_step_down
from invdyn.generated import fp_engine, sp_engine
from invdyn.inverse import smooth_table, simulate_inverse


def _phi_reference(k, z):
    """phi_k(z) = int_0^1 e^{(1 - s) z} s^{k-1} / (k-1)! ds, by quadrature (independent of the
    engine's series and closed forms)."""
    value, _ = quad(lambda s: math.exp((1.0 - s) * z) * s ** (k - 1) / math.factorial(k - 1), 0.0, 1.0,
                    epsabs=0.0, epsrel=2e-14)
    return value


@pytest.mark.parametrize("z", [-40.0, -3.0, -0.2, -0.0501, -0.0499, -1e-6, 0.0, 1e-6, 0.0499, 0.0501, 0.7])
def test_phi_functions_against_quadrature(z):
    # both sides of the switch between series and closed form (|z| = 0.05); the bound is
    # round-off of the closed forms' cancellations near 0.05 (about 1e-13 relative)
    got = fp_engine._phi123(z)
    for k in (1, 2, 3):
        assert got[k - 1] == pytest.approx(_phi_reference(k, z), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_phi12_times_against_the_eigendecomposition(n):
    """phi_1(A) w + phi_2(A) u through the augmented exponential against A = V diag(lambda) V^-1
    with the scalar phi functions, for A with eigenvalues from -60 to +1 (a brake sub-step of
    FP's driveshaft modes is about -10) in a badly scaled basis (entries from 1e-4 to 1e4, as
    the zero dynamics mix Pa and rad/s); 1e-11 relative (measured 2e-14: the degree-10 Taylor
    series after balancing and scaling to norm 1/2 is good to about 1e-11)."""
    rng = np.random.default_rng(n)
    M, T, E = (np.zeros((n + 2, n + 2)) for _ in range(3))
    for _ in range(20):
        Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
        lam = rng.uniform(-60.0, 1.0, n)
        D = np.diag(10.0 ** rng.uniform(-2.0, 2.0, n))
        Q = D @ Q                                     # A = Q diag(lam) Q^-1, Q no longer orthogonal
        Qi = np.linalg.inv(Q)
        A = Q @ np.diag(lam) @ Qi
        w, u = rng.standard_normal(n), rng.standard_normal(n)
        want = Q @ (np.array([_phi_reference(1, z) for z in lam]) * (Qi @ w)) + \
            Q @ (np.array([_phi_reference(2, z) for z in lam]) * (Qi @ u))
        got = np.zeros(n)
        fp_engine._phi12_times(np.ascontiguousarray(A), w, u, n, got, M, T, E)
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11 * np.max(np.abs(want)))


def test_signal_is_exact_for_quintics_between_grid_points():
    """Quintic Hermite from a value and two derivatives at both ends reproduces any polynomial
    of degree 5 and its derivatives (to round-off); a derivative without two more rows above it
    is cubic Hermite, exact to degree 3."""
    rng = np.random.default_rng(3)
    coeffs = rng.standard_normal(6)
    poly = np.polynomial.Polynomial(coeffs)
    dt = 0.1
    t = np.arange(12) * dt
    rows = np.array([poly.deriv(j)(t) if j else poly(t) for j in range(5)])
    out = np.zeros(5)
    for tt in rng.uniform(0.0, t[-1], 30):
        fp_engine._signal(tt, dt, rows, 2, out)          # orders 0..2: quintic
        for j in range(3):
            assert out[j] == pytest.approx(poly.deriv(j)(tt) if j else poly(tt), rel=1e-11, abs=1e-11)
    cubic = np.polynomial.Polynomial(coeffs[:4])
    rows = np.array([cubic.deriv(j)(t) if j else cubic(t) for j in range(4)])
    for tt in rng.uniform(0.0, t[-1], 30):
        fp_engine._signal(tt, dt, rows, 3, out)          # order 3 has one row above: cubic
        assert out[2] == pytest.approx(cubic.deriv(2)(tt), rel=1e-11, abs=1e-11)


def test_signal_between_grid_points_follows_the_smoothed_cycle():
    """On the smoothed NEDC the interpolant between grid points against the driver itself at
    dt = 0.1 s: within 1e-7 m/s (and per derivative, m/s^j); measured up to 5.2e-9 (the second
    derivative near a ramp's corner, where the error dt^6 |v^(j+6)| / 46080 is largest)."""
    cycle = load_cycle("NEDC")
    driver = ImplicitDriver(cycle.time, cycle.speed, 5.0)
    dt = 0.1
    t = np.arange(0.0, 400.0, dt)
    rows = np.array(driver.derivatives(t, 4))
    times = np.random.default_rng(5).uniform(0.0, t[-1], 200)
    want = driver.derivatives(times, 2)
    out = np.zeros(3)
    for i, tt in enumerate(times):
        fp_engine._signal(tt, dt, rows, 2, out)
        for j in range(3):
            assert abs(out[j] - want[j][i]) < 1e-7


def test_smooth_step_table_against_the_driver():
    """The blend's smooth step and its derivatives from the table against
    invdyn.driver.smooth_step_down: 1e-10 of each derivative's range (cubic Hermite on 16000
    intervals: measured up to 6e-12, the third derivative's)."""
    ST = smooth_table(3)
    x = np.random.default_rng(2).uniform(0.0, 1.0, 300)
    for order in range(4):
        want = smooth_step_down(x, order)
        got = np.array([fp_engine._smooth(xx, order, ST) for xx in x])
        scale = np.max(np.abs(smooth_step_down(np.linspace(0, 1, 2001), order)))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * scale)
    assert fp_engine._smooth(0.0, 0, ST) == 1.0 and fp_engine._smooth(1.0, 0, ST) == 0.0


def test_blend_derivatives_are_those_of_its_value():
    """The blend's derivatives (product rule over p(s) S(s / T)) against central differences of
    its value: 1e-5 relative (the differences' truncation at h = 1e-4 s)."""
    ST = smooth_table(3)
    T, t0 = 1.0, 2.0
    B = np.zeros(4 + 5)
    B[:4] = (1.0, t0, T, 3)
    B[4:7] = (0.4, -1.3, 2.2)

    def e(t, order):
        y = np.zeros(4)
        fp_engine._add_blend(t, B, ST, order, y)
        return y
    h = 1e-4
    for t in (2.05, 2.3, 2.71, 2.95):
        got = e(t, 3)
        values = [e(t + j * h, 0)[0] for j in (-2, -1, 0, 1, 2)]
        d1 = (values[3] - values[1]) / (2 * h)
        d2 = (values[3] - 2 * values[2] + values[1]) / h**2
        d3 = (values[4] - 2 * values[3] + 2 * values[1] - values[0]) / (2 * h**3)
        assert got[1] == pytest.approx(d1, rel=1e-5, abs=1e-6)
        assert got[2] == pytest.approx(d2, rel=1e-5, abs=1e-4)
        assert got[3] == pytest.approx(d3, rel=1e-3, abs=1e-1)     # third differences: 1e-3
    assert np.all(e(t0 - 0.01, 3) == 0.0) and np.all(e(t0 + T + 0.01, 3) == 0.0)


@pytest.mark.parametrize("params, cycle", [(sp.SPParams(), "FTP75"), (fp.FPParams(), "NEDC")],
                         ids=["SP-FTP75", "FP-NEDC"])
def test_halving_the_brake_sub_steps_leaves_the_run(params, cycle):
    """The brake phases' sub-steps from 2 (the default) to 4: fuel within 1e-6 relative and the
    speed within 0.01 km/h (measured: fuel 1.1e-7 for FP, 1.1e-8 for SP; speed 1.4e-4 km/h;
    without the rates' time derivative the step is first order and FP's fuel moved by 8.4e-6)."""
    c = load_cycle(cycle)
    coarse, fine = simulate_inverse(c, params, substeps=2), simulate_inverse(c, params, substeps=4)
    assert coarse.fuel_mass[-1] == pytest.approx(fine.fuel_mass[-1], rel=1e-6)
    assert np.max(np.abs(coarse.v - fine.v)) * 3.6 < 0.01
    assert np.array_equal(coarse.gear, fine.gear)


def test_the_engine_modules_bind_each_models_rules():
    """The generated tables of the hybrid rules: SP has no slipping clutch and no zero
    dynamics in traction; FP's launch holds the engine at idle where the clutch slips."""
    assert sp_engine.THROTTLE_MODE[sp_engine.SLIPPING] == -1
    assert sp_engine.inv.MODE_ETA[sp_engine.THROTTLE_MODE[sp_engine.LOCKED], 0] == -1
    launch = fp_engine.THROTTLE_MODE[fp_engine.SLIPPING]
    assert fp_engine.inv.MODE_NAMES[launch] == "launch"
    assert fp_engine.HELD_AT_IDLE[fp_engine.SLIPPING, fp_engine.inv.X_omega_e] == 1
    assert fp_engine.SWITCH_STATE[fp_engine.OPEN] == -1
