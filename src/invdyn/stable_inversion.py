"""Zero dynamics of a generated inverse, and their stable (non-causal) solution: eqs. (16)-(27).

The inversion engine (:mod:`invdyn.inversion`, written out by :mod:`invdyn.codegen`) gives, per
mode, the rates of the internal coordinates eta as a function of the state and the desired
output derivatives Y. This module turns that into trajectories, for any model:

* :class:`ZeroDynamics` evaluates s(eta, Y) = eta'(psi^-1(eta, Y), Y) (eq. 16) on a whole time
  grid at once, with psi^-1 from the generated ``<mode>_state`` where the engine found it
  explicit and otherwise by a vectorised Newton solve of xi(x) = Y on the generated
  ``<mode>_xi`` (one small system per grid point);
* :func:`classify` linearises the zero dynamics at a stationary point (eq. 55) and says which
  of the paper's three classes the mode is in: no zero dynamics, stable, unstable;
* :func:`integrate_forward` solves stable zero dynamics as an initial-value problem;
* :func:`solve_stable_inversion` is the Devasia-Chen-Paden Picard iteration (eqs. 24-27):
  s(eta, Y) = A eta + (s - A eta), the linear part split by a similarity transform into its
  stable and unstable modes, the stable ones integrated forward and the unstable ones backward
  in time over the whole known trajectory, with the nonlinear remainder of the previous iterate
  as their input. Each modal ODE is integrated exactly for a remainder linear between grid
  points (first-order-hold exponential integrator), so the linear part costs nothing in
  accuracy or stability whatever its eigenvalues.

No sympy here: only the generated numpy code.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from types import ModuleType
from typing import Mapping

import numpy as np
from scipy.signal import lfilter

from .modeldef import ModelDefinition


class StableInversionError(RuntimeError):
    """The zero dynamics could not be solved; the message says why."""


# --------------------------------------------------------------------------- the zero dynamics

class ZeroDynamics:
    """Numeric zero dynamics of one mode of a generated inverse module.

    Parameters
    ----------
    model
        The model definition (for state names and the nominal point).
    generated
        The module written by ``python -m invdyn.codegen`` for ``model``.
    mode
        Mode name.
    P
        Parameter object.
    held
        Held inputs and held states of the mode: name -> value (float or array on the grid).
    """

    def __init__(self, model: ModelDefinition, generated: ModuleType, mode: str, P, held: Mapping | None = None):
        self.model, self.gen, self.mode, self.P = model, generated, mode, P
        self.meta = generated.MODES[mode]
        self.held = dict(held or {})
        missing = set(self.meta["held_inputs"]) | set(self.meta["held_states"])
        missing -= set(self.held)
        if missing:
            raise ValueError(f"{model.name}/{mode}: held values missing for {sorted(missing)}")
        self.eta = tuple(self.meta["eta"])
        self.states = tuple(self.meta["states"])
        self.others = tuple(n for n in self.states if n not in self.eta)
        self.relative_degree = tuple(self.meta["relative_degree"])
        self._fn = lambda name: getattr(generated, f"{mode}_{name}", None)
        self._state_fn = self._fn("state")
        self._guess: dict | None = None
        self.newton_iterations = 0

    # ---------------------------------------------------------------- pieces
    def _held(self, n):
        return {k: (np.broadcast_to(v, (n,)) if np.ndim(v) else v) for k, v in self.held.items()}

    def xi(self, x: Mapping, Y) -> np.ndarray:
        """(y, ..., y^(r-1)) that the state ``x`` implies, stacked: (rho, N)."""
        n = _length(x)
        return np.array([np.broadcast_to(v, (n,)) for v in self._fn("xi")(x, Y, self._held(n), self.P)], dtype=float)

    def state(self, eta: np.ndarray, Y, guess: Mapping | None = None, tol: float = 1e-12, max_iter: int = 40) -> dict:
        """psi^-1: all states from eta (n_eta, N) and the desired outputs Y."""
        eta = np.atleast_2d(np.asarray(eta, dtype=float))
        n = eta.shape[1]
        x = {name: eta[i] for i, name in enumerate(self.eta)}
        if self._state_fn is not None:
            values = self._state_fn(x, Y, self._held(n), self.P)
            x.update({name: np.broadcast_to(v, (n,)).astype(float) for name, v in zip(self.meta["solved"], values)})
            return x
        return self._newton_state(x, Y, guess, tol, max_iter)

    def _newton_state(self, x, Y, guess, tol, max_iter):
        """psi^-1 by Newton on xi(x) = Y in the non-eta states, one small system per grid point."""
        n = _length(x)
        target = np.array([np.broadcast_to(Y[i][k], (n,)) for i, r in enumerate(self.relative_degree)
                           for k in range(r)], dtype=float)
        guess = guess if guess is not None else self._guess
        if guess is None or _length(guess) != n:
            x0, _ = self.model.nominal(self.P)
            guess = {name: np.full(n, float(x0[name])) for name in self.others}
        z = np.array([np.asarray(guess[name], dtype=float) * np.ones(n) for name in self.others])
        scale = np.maximum(np.abs(z), 1e-30)
        tscale = np.maximum(np.abs(target), 1e-3)
        m = len(self.others)
        for it in range(max_iter):
            xs = dict(x, **{name: z[j] for j, name in enumerate(self.others)})
            r = (self.xi(xs, Y) - target) / tscale
            err = np.max(np.abs(r)) if r.size else 0.0
            if not np.isfinite(err):
                raise StableInversionError(f"{self.model.name}/{self.mode}: psi^-1 (Newton on xi) hit NaN/inf: "
                                           "the state left the region where the model is defined")
            if err < tol:
                self.newton_iterations += it
                out = dict(xs)
                self._guess = {name: z[j].copy() for j, name in enumerate(self.others)}
                return out
            jac = np.empty((n, r.shape[0], m))
            for j in range(m):
                dz = 1e-7 * scale[j]
                zp = z.copy()
                zp[j] = zp[j] + dz
                xp = dict(x, **{name: zp[k] for k, name in enumerate(self.others)})
                jac[:, :, j] = ((self.xi(xp, Y) - target) / tscale - r).T / dz[:, None]
            try:
                step = np.linalg.solve(jac, -r.T[:, :, None])[:, :, 0].T
            except np.linalg.LinAlgError:
                raise StableInversionError(f"{self.model.name}/{self.mode}: psi^-1 (Newton on xi = Y): singular "
                                           "Jacobian of xi in the non-eta states: the outputs do not determine "
                                           "the state here") from None
            z = z + step
        raise StableInversionError(f"{self.model.name}/{self.mode}: psi^-1 (Newton on xi = Y) did not converge in "
                                   f"{max_iter} iterations (residual {err:.3g}): the desired outputs are not "
                                   "reachable from these eta")

    def rate(self, eta: np.ndarray, Y, x: Mapping | None = None) -> np.ndarray:
        """s(eta, Y): the rates of eta (n_eta, N) (eq. 16)."""
        x = self.state(eta, Y) if x is None else x
        n = _length(x)
        return np.array([np.broadcast_to(v, (n,)) for v in self._fn("eta_rate")(x, Y, self._held(n), self.P)], dtype=float)

    def inputs(self, x: Mapping, Y) -> dict:
        """u_d = beta^-1 (Y^(r) - alpha) (eq. 14): free input name -> array."""
        n = _length(x)
        values = self._fn("inputs")(x, Y, self._held(n), self.P)
        return {name: np.broadcast_to(v, (n,)).astype(float) for name, v in zip(self.meta["free"], values)}

    def beta_det(self, x: Mapping, Y) -> np.ndarray:
        n = _length(x)
        return np.broadcast_to(self._fn("beta_det")(x, Y, self._held(n), self.P)[0], (n,)).astype(float)

    def jacobian(self, eta: np.ndarray, Y, rel: float = 1e-6) -> np.ndarray:
        """ds/deta at one point (n_eta x n_eta): the generated Jacobian if there is one, else
        central differences (relative step ``rel``)."""
        eta = np.asarray(eta, dtype=float).reshape(-1, 1)
        k = len(self.eta)
        fn = self._fn("zd_jacobian")
        if fn is not None:
            x = self.state(eta, Y)
            return np.array([float(np.ravel(v)[0]) for v in fn(x, Y, self._held(1), self.P)]).reshape(k, k)
        out = np.zeros((k, k))
        for j in range(k):
            d = np.zeros((k, 1))
            d[j] = rel * max(abs(eta[j, 0]), 1e-12)
            out[:, j] = (self.rate(eta + d, Y)[:, 0] - self.rate(eta - d, Y)[:, 0]) / (2.0 * d[j, 0])
        return out

    def stationary_eta(self, Y, guess=None, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
        """eta with s(eta, Y) = 0 for constant desired outputs Y (one point), by Newton."""
        if guess is None:
            x0, _ = self.model.nominal(self.P)
            guess = [x0[name] for name in self.eta]
        eta = np.asarray(guess, dtype=float).reshape(-1, 1)
        scale = np.maximum(np.abs(eta), 1e-30)
        for _ in range(max_iter):
            s = self.rate(eta, Y)
            jac = self.jacobian(eta[:, 0], Y)
            step = np.linalg.solve(jac, -s)
            eta = eta + step
            if np.max(np.abs(step) / scale) < tol:
                return eta[:, 0]
        raise StableInversionError(f"{self.model.name}/{self.mode}: no stationary point of the zero dynamics "
                                   f"found for the outputs {[[float(np.ravel(v)[0]) for v in y] for y in Y]}")


def _length(x: Mapping) -> int:
    return max((np.size(v) for v in x.values()), default=1)


def constant_Y(values, relative_degree) -> list:
    """Y for constant outputs: [[y_i, 0, ..., 0], ...] with r_i + 1 entries each (1-point arrays)."""
    return [[np.array([float(v)])] + [np.zeros(1)] * r for v, r in zip(values, relative_degree)]


def sample_Y(Y, k) -> list:
    """Y at grid index k (1-point arrays)."""
    return [[np.atleast_1d(np.asarray(d)[k:k + 1] if np.ndim(d) else d) for d in y] for y in Y]


# --------------------------------------------------------------------------- classification

@dataclass
class Classification:
    """The paper's three classes (Sec. II-A), decided by the linearisation at a stationary point."""

    kind: str                      # "none", "stable" or "unstable"
    eta: np.ndarray                # stationary eta
    jacobian: np.ndarray           # A = ds/deta there (eq. 55)
    eigenvalues: np.ndarray        # sorted by real part [1/s]


def classify(zd: ZeroDynamics, Y0, guess=None, axis_tol: float = 1e-6) -> Classification:
    """Linearise the zero dynamics at the stationary point for the constant outputs ``Y0``.

    Raises
    ------
    StableInversionError
        If an eigenvalue lies on the imaginary axis (no stable inversion by splitting).
    """
    if not zd.eta:
        return Classification("none", np.zeros(0), np.zeros((0, 0)), np.zeros(0))
    eta = zd.stationary_eta(Y0, guess)
    A = zd.jacobian(eta, Y0)
    ev = np.linalg.eigvals(A)
    ev = ev[np.argsort(ev.real)]
    if np.any(np.abs(ev.real) <= axis_tol * max(1.0, np.max(np.abs(ev)))):
        raise StableInversionError(f"{zd.model.name}/{zd.mode}: zero-dynamics eigenvalue on the imaginary axis "
                                   f"({ev}): the linear part cannot be split into stable and unstable modes")
    return Classification("unstable" if np.any(ev.real > 0) else "stable", eta, A, ev)


# --------------------------------------------------------------------------- IVP (stable case)

def integrate_forward(zd: ZeroDynamics, t: np.ndarray, Y, eta0, *, bound: float | None = None):
    """Integrate eta' = s(eta, Y(t)) forward from eta0 as an initial-value problem (the
    paper's method for stable zero dynamics), Y linear between the grid points.

    Classical RK4 with the grid's own steps: every grid point is a step, so every change of
    the desired outputs is seen whatever the machine (an adaptive implicit solver may step
    over a set-point change, and its damping at large steps hides an unstable mode). RK4 is
    stable for |lambda| h < 2.78; a grid too coarse for the linearisation's fastest
    eigenvalue at eta0 is refused.

    Returns (t_reached, eta (n_eta, M), message): integration stops where the zero dynamics
    cannot be evaluated or where |eta - eta0| / |eta0| exceeds ``bound`` (divergence), and
    says so in ``message``.
    """
    t = np.asarray(t, dtype=float)
    eta0 = np.asarray(eta0, dtype=float)
    h = np.diff(t)
    fastest = np.max(np.abs(np.linalg.eigvals(zd.jacobian(eta0, sample_Y(Y, 0)))), initial=0.0)
    if fastest * np.max(h) > 2.5:
        raise ValueError(f"{zd.model.name}/{zd.mode}: grid step {np.max(h):g} s too coarse for explicit RK4 on "
                         f"zero dynamics with an eigenvalue of modulus {fastest:.3g} 1/s: use a step below "
                         f"{2.5 / fastest:.3g} s")
    scale = np.where(eta0 != 0.0, np.abs(eta0), 1.0)

    def s(e, Yk):
        return zd.rate(e.reshape(-1, 1), Yk)[:, 0]

    def midpoint(k):
        return [[0.5 * (a + b) for a, b in zip(ya, yb)] for ya, yb in zip(sample_Y(Y, k), sample_Y(Y, k + 1))]

    eta = np.empty((eta0.size, t.size))
    eta[:, 0] = eta0
    message = "reached the end"
    for k in range(t.size - 1):
        e, hk, Ymid = eta[:, k], h[k], midpoint(k)
        try:
            k1 = s(e, sample_Y(Y, k))
            k2 = s(e + 0.5 * hk * k1, Ymid)
            k3 = s(e + 0.5 * hk * k2, Ymid)
            k4 = s(e + hk * k3, sample_Y(Y, k + 1))
        except StableInversionError as err:
            message = f"the zero dynamics could not be evaluated at t = {t[k]:.3f} s: {err}"
            return t[:k + 1], eta[:, :k + 1], message
        eta[:, k + 1] = e + hk / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if not np.all(np.isfinite(eta[:, k + 1])):
            return t[:k + 1], eta[:, :k + 1], f"the zero dynamics left their domain at t = {t[k + 1]:.3f} s"
        if bound is not None and np.max(np.abs(eta[:, k + 1] - eta0) / scale) > bound:
            return (t[:k + 2], eta[:, :k + 2],
                    f"left the bound |d eta|/|eta| = {bound:g} at t = {t[k + 1]:.3f} s")
    return t, eta, message


# --------------------------------------------------------------------------- DCP iteration

@dataclass
class StableInversionResult:
    """A converged Devasia-Chen-Paden iteration on a uniform time grid."""

    t: np.ndarray                  # [s]
    eta: np.ndarray                # (n_eta, N)
    states: dict                   # all states on the grid
    inputs: dict                   # required inputs on the grid (eq. 14)
    classification: Classification
    iterations: int
    increments: list               # max relative change of eta per iteration
    residual: float                # fixed-point residual: last increment (relative to |eta*|)
    defect: float                  # max |d eta/dt - s| on the grid, relative to max |s| (O(h^2))
    seconds: float                 # wall time of the iteration
    notes: list = field(default_factory=list)


def _exp_coefficients(lam: complex, h: float):
    """E = e^(lam h), c0 = int_0^h e^(lam (h - s)) ds, c1 = int_0^h e^(lam (h - s)) s/h ds."""
    x = lam * h
    E = np.exp(x)
    if abs(x) < 1e-4:
        c0 = h * (1.0 + x / 2.0 + x * x / 6.0)
        c1 = h * (0.5 + x / 6.0 + x * x / 24.0)
    else:
        c0 = (E - 1.0) / lam
        c1 = h * (E - 1.0 - x) / (x * x)
    return E, c0, c1


def _forward_mode(lam: complex, h: float, w: np.ndarray, z0: complex) -> np.ndarray:
    """z' = lam z + w(t), w linear between grid points, integrated exactly forward from z0."""
    E, c0, c1 = _exp_coefficients(lam, h)
    # int_0^h e^(lam (h-s)) [w_k (1 - s/h) + w_{k+1} s/h] ds = w_k (c0 - c1) + w_{k+1} c1
    b = w[:-1] * (c0 - c1) + w[1:] * c1
    y = lfilter([1.0], [1.0, -E], b, zi=np.array([E * z0]))[0]
    return np.concatenate([[z0], y])


def _backward_mode(lam: complex, h: float, w: np.ndarray, zN: complex) -> np.ndarray:
    """z' = lam z + w(t) (Re lam > 0) integrated exactly backward in time from z(t_N) = zN."""
    # reverse time: tau = t_N - t, dz/dtau = -lam z - w
    zr = _forward_mode(-lam, h, -w[::-1], zN)
    return zr[::-1]


def solve_stable_inversion(zd: ZeroDynamics, t: np.ndarray, Y, *, eta_guess=None, tol: float = 1e-10,
                           max_iter: int = 200, divergence_factor: float = 1e3) -> StableInversionResult:
    """Devasia-Chen-Paden stable inversion of the zero dynamics over a known trajectory.

    Parameters
    ----------
    zd
        The zero dynamics of one mode.
    t
        Uniform time grid. [s]
    Y
        Desired outputs and their derivatives on the grid: ``Y[i][k]`` arrays of ``len(t)``.
        They must be constant (all derivatives zero) at both ends of the grid, so that the
        trajectory starts and ends at stationary points (eta(+-inf) bounded, eq. 18).
    eta_guess
        Start of the search for the stationary eta at ``t[0]`` (default: the model's nominal).
    tol
        Convergence: the largest change of eta in one iteration, relative to |eta*|.
    max_iter
        Iterations before giving up.
    divergence_factor
        Give up when an increment exceeds the first one by this factor.

    Raises
    ------
    StableInversionError
        If the iteration diverges, does not converge in ``max_iter``, or the model cannot be
        evaluated along an iterate; the message gives the reason and the increments so far.
    """
    start = _time.perf_counter()
    t = np.asarray(t, dtype=float)
    n = len(t)
    h = float(t[1] - t[0])
    if np.max(np.abs(np.diff(t) - h)) > 1e-9 * max(1.0, abs(t[-1])):
        raise ValueError("solve_stable_inversion needs a uniform time grid")
    where = f"{zd.model.name}/{zd.mode}"
    cls = classify(zd, sample_Y(Y, 0), eta_guess)
    if cls.kind == "none":
        raise ValueError(f"{where} has no zero dynamics: its inverse is static")
    eta_star, A = cls.eta, cls.jacobian
    scale = np.where(np.abs(eta_star) > 0.0, np.abs(eta_star), 1.0)   # relative where eta* != 0
    As = A * scale[None, :] / scale[:, None]                   # A in scaled coordinates zeta = (eta - eta*)/scale
    lam, V = np.linalg.eig(As)
    if np.linalg.cond(V) > 1e8:
        raise StableInversionError(f"{where}: the linearisation A is (nearly) defective (cond V = {np.linalg.cond(V):.2g}); "
                                   "the modal split of eq. (19) needs a diagonalisable A")
    Vinv = np.linalg.inv(V)

    zeta = np.zeros((len(eta_star), n))
    increments = []
    x = None
    for m in range(1, max_iter + 1):
        eta = eta_star[:, None] + scale[:, None] * zeta
        try:
            x = zd.state(eta, Y)
            s = zd.rate(eta, Y, x)
        except StableInversionError as exc:
            raise StableInversionError(f"{where}: Picard iteration {m} left the model's domain: {exc}; "
                                       f"increments so far {_fmt(increments)}") from None
        if not np.all(np.isfinite(s)):
            raise StableInversionError(f"{where}: Picard iteration {m}: the zero dynamics are not finite along the "
                                       f"iterate (infeasible state); increments so far {_fmt(increments)}")
        d = s / scale[:, None] - As @ zeta                      # the nonlinear remainder (eq. 24)
        w = Vinv @ d
        z = np.empty_like(w)
        for j, lj in enumerate(lam):
            if lj.real < 0:
                z[j] = _forward_mode(lj, h, w[j], -w[j, 0] / lj)     # stationary before t[0]
            else:
                z[j] = _backward_mode(lj, h, w[j], -w[j, -1] / lj)   # stationary after t[-1]
        new = np.real(V @ z)
        inc = float(np.max(np.abs(new - zeta)))
        increments.append(inc)
        zeta = new
        if not np.isfinite(inc):
            raise StableInversionError(f"{where}: Picard iteration {m} produced NaN/inf")
        if inc < tol:
            break
        if m >= 3 and inc > divergence_factor * increments[0]:
            raise StableInversionError(
                f"{where}: the Picard iteration diverges: increments grew from {increments[0]:.3g} to {inc:.3g} "
                f"in {m} iterations. The nonlinearity along this trajectory is too strong for the single "
                f"linearisation at eta* = {eta_star} (eigenvalues {cls.eigenvalues}); reduce the set-point changes "
                "or slow them down (larger a)")
    else:
        rate = increments[-1] / increments[-2] if len(increments) > 1 and increments[-2] > 0 else float("nan")
        raise StableInversionError(
            f"{where}: the Picard iteration did not converge in {max_iter} iterations: last increment "
            f"{increments[-1]:.3g} > tol {tol:g}, contraction per iteration {rate:.3f}"
            + (" (>= 1: not contracting)" if rate >= 1 else ""))
    eta = eta_star[:, None] + scale[:, None] * zeta
    x = zd.state(eta, Y)
    s = zd.rate(eta, Y, x)
    u = zd.inputs(x, Y)
    defect = float(np.max(np.abs(np.diff(eta, axis=1) / h - 0.5 * (s[:, 1:] + s[:, :-1])))
                   / max(np.max(np.abs(s)), 1e-300))
    return StableInversionResult(t=t, eta=eta, states={k: np.asarray(v, dtype=float) for k, v in x.items()},
                                 inputs=u, classification=cls, iterations=len(increments), increments=increments,
                                 residual=increments[-1], defect=defect, seconds=_time.perf_counter() - start)


def _fmt(increments):
    return "[" + ", ".join(f"{v:.2g}" for v in increments[-6:]) + "]"
