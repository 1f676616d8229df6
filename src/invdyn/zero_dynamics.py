"""The zero dynamics of a brake mode integrated along the walker's grid, vectorised in time.

The hybrid inverse (:mod:`invdyn.inverse`) inverts a power train's brake mode with the brake
force as the input; the states it does not fix are the zero dynamics eta' = s(t, eta), which
:class:`GridZeroDynamics` integrates on the grid by exact exponential steps of the linearised
dynamics, iterated to convergence (its docstring), and locates the release (where the brake
force reaches zero) on their dense output. :class:`GridHermite` is the reference between grid
points; :func:`phi_functions` and :func:`linear_recurrence` serve the throttle mode's exact
exponential steps too.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq


class GridHermite:
    """y(t) and y'(t) between the points of a uniform grid, from y, y', y'' on the grid."""

    def __init__(self, t0, dt, y, y1, y2):
        self.t0, self.dt = t0, dt
        self.y, self.y1, self.y2 = (np.asarray(arr, dtype=float) for arr in (y, y1, y2))
        self.last = len(self.y) - 2

    def __call__(self, tt):
        if self.last < 0:
            return float(self.y[0]), float(self.y1[0])
        dt = self.dt
        j = min(max(int((tt - self.t0) / dt), 0), self.last)
        s = (tt - self.t0) / dt - j
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        y, y1, y2 = self.y, self.y1, self.y2
        value = h00 * y[j] + h10 * dt * y1[j] + h01 * y[j + 1] + h11 * dt * y1[j + 1]
        rate = h00 * y1[j] + h10 * dt * y2[j] + h01 * y1[j + 1] + h11 * dt * y2[j + 1]
        return float(value), float(rate)

    def many(self, tt):
        """The same at an array of times: (y, y') arrays."""
        tt = np.asarray(tt, dtype=float)
        if self.last < 0:
            return np.full(tt.shape, float(self.y[0])), np.full(tt.shape, float(self.y1[0]))
        dt = self.dt
        j = np.clip(((tt - self.t0) / dt).astype(int), 0, self.last)
        s = (tt - self.t0) / dt - j
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        y, y1, y2 = self.y, self.y1, self.y2
        value = h00 * y[j] + h10 * dt * y1[j] + h01 * y[j + 1] + h11 * dt * y1[j + 1]
        rate = h00 * y1[j] + h10 * dt * y2[j] + h01 * y1[j + 1] + h11 * dt * y2[j + 1]
        return value, rate


def phi_functions(z):
    """phi_1, phi_2, phi_3 of the exponential integrator, stable for small |z| (there the
    series phi_k(z) = sum_j z^j / (j + k)!, to z^7: truncation error below 1e-15)."""
    z = np.asarray(z, dtype=float)
    small = np.abs(z) < 0.05
    zs = np.where(small, 1.0, z)
    em1 = np.expm1(zs)
    p = [em1 / zs, (em1 - zs) / zs**2, (em1 - zs - zs**2 / 2) / zs**3]
    if np.any(small):
        zz = z[small]
        for k in (1, 2, 3):
            acc = np.full(zz.shape, 1.0 / math.factorial(k + 7))
            for j in range(6, -1, -1):
                acc = acc * zz + 1.0 / math.factorial(k + j)
            p[k - 1] = np.where(small, 0.0, p[k - 1])
            p[k - 1][small] = acc
    return tuple(p)


def _scalar_step(a, s, n0, n1, n2):
    """exp(a s) and the forced response at s of eta' = a eta + n0 + n1 t + n2 t^2 / 2
    from eta = 0 (arrays over steps): the scalar case of the augmented matrix exponential."""
    p1, p2, p3 = phi_functions(a * s)
    return np.exp(a * s), s * p1 * n0 + s**2 * p2 * n1 + s**3 * p3 * n2


def _expm_stack(M):
    """exp(M) for a stack of small square matrices (..., m, m): scaling and squaring with the
    degree-12 Taylor polynomial, vectorised over the stack (one scaling for all; relative
    truncation error about 2e-14 once the scaled 1-norm is at most 1/2). The polynomial is
    evaluated as B0 + X^4 (B1 + X^4 B2), B_i of degree 3 in X (Paterson-Stockmeyer: five
    matrix products instead of twelve)."""
    norm = float(np.max(np.sum(np.abs(M), axis=-2))) if M.size else 0.0
    s = int(np.ceil(np.log2(norm / 0.5))) if norm > 0.5 else 0
    X = M / 2.0**s
    eye = np.eye(M.shape[-1])
    X2 = X @ X
    X3 = X2 @ X
    X4 = X2 @ X2
    c = [1.0 / math.factorial(j) for j in range(13)]

    def block(i):           # sum_{j<4} c[4i + j] X^j
        return c[4 * i] * eye + c[4 * i + 1] * X + c[4 * i + 2] * X2 + c[4 * i + 3] * X3

    P = block(0) + X4 @ (block(1) + X4 @ (block(2) + c[12] * X4))
    for _ in range(s):
        P = P @ P
    return P


def linear_recurrence(E, g, w0):
    """w_1 .. w_M of w_{j+1} = E_j w_j + g_j from w_0 (E: (M, d, d), g: (M, d)), by a
    parallel prefix: log2 M batched compositions of the affine maps instead of M steps."""
    E, g = E.copy(), g.copy()           # row j: the map w_{j+1-span} -> w_{j+1}
    scalar = E.shape[1:] == (1, 1)
    span = 1
    while span < len(E):
        if scalar:                      # the same with products of numbers
            g[span:] = E[span:, 0] * g[:-span] + g[span:]
            E[span:] = E[span:] * E[:-span]
        else:
            g[span:] = np.einsum("kij,kj->ki", E[span:], g[:-span]) + g[span:]
            E[span:] = E[span:] @ E[:-span]
        span *= 2
    return (E[:, 0] * w0 if scalar else np.einsum("kij,j->ki", E, w0)) + g


class NoConvergence(RuntimeError):
    """The grid iteration of a brake phase's zero dynamics did not converge."""


class GridZeroDynamics:
    """The zero dynamics eta' = s(t, eta) of a brake mode on the grid, vectorised in time.

    The steps are the grid intervals cut into equal steps no longer than ``step`` (the first
    interval runs from the phase start to the next grid point), each step with its midpoint
    as a third node.
    On a step, eta' = A eta + N(t) with A the generated Jacobian ds/deta
    (``<mode>_zd_jacobian``) at the midpoint and N = s - A eta replaced by the quadratic
    through its values at the three nodes; that linear ODE is solved exactly (the matrix
    exponential of the system augmented with N's Taylor coefficients; phi functions for a
    scalar eta): stable for any stiffness and exact for the linear part, the shuffle
    oscillation included, so the error is set by N''' alone (N is smooth: A takes up the
    fast linear part). The states at all nodes of a window of steps are found together by
    a Newton-like iteration: s and A evaluated at all nodes in one vectorised call each,
    then a sweep of the linear recurrence (a parallel prefix). Windows start short (a
    release usually comes within seconds) and double. Between the nodes the state is the
    step's exact solution (dense output). A window that does not converge raises
    ``NoConvergence``.
    """

    #: iteration converged when no node state changes by more than this share of the
    #: solver tolerance atol + rtol |eta| (the discretisation error is below the tolerance)
    converged = 1e-2
    iterations = 20
    #: longest step [s]: with 0.025 (4 per interval of the 0.1 s grid), the error against
    #: LSODA at rtol 1e-11 is about that of LSODA at rtol 1e-8 on NEDC and FTP-75, SP and FP
    #: (bench/profile_walker.py --accuracy; with 0.05 up to 20 times that, with 0.1 up to
    #: some hundred times)
    step = 0.025
    windows = (128, 1024)        # steps in the first window, and at most (each doubles)

    def __init__(self, walker, mode, held, names, atol):
        self.w, self.mode, self.held, self.names = walker, mode, held, tuple(names)
        self.atol, self.rtol = np.asarray(atol, dtype=float), walker.rtol
        self.d = len(names)

    def _eval(self, Z, T, Y):
        """s at all nodes, rows; the state dicts for the generated code from Z (rows = nodes)."""
        held = self.w.held_at(self.held, T)
        x = self.mode.state(dict(zip(self.names, Z.T)), Y, held)
        n = len(T)
        S = np.empty((n, self.d))
        for i, r in enumerate(self.mode.eta_rate(x, Y, held)):
            S[:, i] = r                                 # broadcasts a constant rate
        return x, S

    def _window(self, X, z0):
        """States at the major nodes X (z0 at X[0]) and at the step midpoints; the scaled
        augmented step matrices (for the dense output)."""
        d, M, D = self.d, len(X) - 1, self.scale
        h = np.diff(X)
        T = np.concatenate([X, X[:-1] + 0.5 * h])            # major nodes, then midpoints
        Y = [list(self.w.ref(T, 1))]
        Ym = [[a[M + 1:] for a in Y[0]]]
        held_m = self.w.held_at(self.held, T[M + 1:])
        Z = np.tile(np.asarray(z0, dtype=float), (len(T), 1))
        aug = np.zeros((M, d + 3, d + 3))
        # in the time sigma = s / h across the step and the state eta / D: u = (sigma^2/2, sigma, 1)
        aug[:, d, d + 1] = aug[:, d + 1, d + 2] = 1.0            # u1' = u2, u2' = u3
        w0 = np.asarray(z0, dtype=float) / D
        previous = np.inf
        for sweep in range(1, self.iterations + 1):
            x, S = self._eval(Z, T, Y)
            xm = {key: (val[M + 1:] if np.ndim(val) else val) for key, val in x.items()}
            A = np.empty((M, d * d))
            for i, e in enumerate(self.mode.jacobian(xm, Ym, held_m)):
                A[:, i] = e                             # row by row; constants broadcast
            A = A.reshape(M, d, d)
            N0 = S[:M] - np.einsum("kij,kj->ki", A, Z[:M])
            N1 = S[1:M + 1] - np.einsum("kij,kj->ki", A, Z[1:M + 1])
            Nm = S[M + 1:] - np.einsum("kij,kj->ki", A, Z[M + 1:])
            hh = h[:, None]
            aug[:, :d, :d] = hh[:, :, None] * A * D[None, None, :] / D[None, :, None]
            aug[:, :d, d] = 4.0 * hh * (N0 - 2.0 * Nm + N1) / D       # h^3 N''
            aug[:, :d, d + 1] = hh * (-3.0 * N0 + 4.0 * Nm - N1) / D    # h^2 N'(0)
            aug[:, :d, d + 2] = hh * N0 / D
            # the maps over each step and over its first half: w -> E w + g
            if d == 1:                                                  # in closed form
                coeffs = aug[:, 0, 0], aug[:, 0, 3], aug[:, 0, 2], aug[:, 0, 1]
                Eh, gh = _scalar_step(coeffs[0], 0.5, *coeffs[1:])
                Ef, gf = _scalar_step(coeffs[0], 1.0, *coeffs[1:])
                Eh, gh, Ef, gf = Eh[:, None, None], gh[:, None], Ef[:, None, None], gf[:, None]
            else:
                half = _expm_stack(0.5 * aug)
                full = half @ half
                Eh, gh, Ef, gf = half[:, :d, :d], half[:, :d, d + 2], full[:, :d, :d], full[:, :d, d + 2]
            W = np.concatenate([w0[None, :], linear_recurrence(Ef, gf, w0)])
            Wm = np.einsum("kij,kj->ki", Eh, W[:M]) + gh
            Znew = np.concatenate([W, Wm]) * D
            if not np.all(np.isfinite(Znew)):
                break
            change = float(np.max(np.abs(Znew - Z) / (self.atol + self.rtol * np.abs(Znew))))
            Z = Znew
            # the error left: this change, or (converging at the rate of the last two sweeps)
            # rate / (1 - rate) times it, as in Newton iterations of implicit Runge-Kutta solvers
            rate = change / previous if sweep > 1 and previous > 0.0 else 1.0
            previous = change
            if change <= self.converged or (rate < 0.5 and rate / (1.0 - rate) * change <= self.converged):
                self.w.stats["grid_solver_sweeps"] += sweep
                self.w.stats["grid_solver_windows"] += 1
                self.w.stats["grid_solver_steps"] += M
                # each sweep evaluates the rates at every node (and the Jacobian at the midpoints)
                self.w.stats["grid_solver_rhs_evaluations"] += sweep * len(T)
                return T, Z, aug.copy(), Y
        raise NoConvergence(f"zero dynamics on the grid from t = {X[0]:.2f} s")

    def solve(self, t_cur, z0, major, release=None):
        """From z0 at t_cur through the major nodes (t_cur first, then grid points); stops at
        the first downward zero of ``release(t, eta)`` (checked at every node with
        ``release.nodes(x, Y)``, then located by brentq on the dense output). Sets t_end,
        z_end, ended."""
        z0 = np.asarray(z0, dtype=float)
        self.scale = np.maximum(np.abs(z0), 1e3 * self.atol)
        self.X, self.Zmaj, self.Zmid, self.aug, self.h = [], [], [], [], []
        self.ended, self.t_end, self.z_end = False, float(major[-1]), z0
        first, size = 0, self.windows[0]
        while first < len(major) - 1:
            last = min(first + size, len(major) - 1)
            X = major[first:last + 1]
            M = len(X) - 1
            T, Z, aug, Y = self._window(X, z0)
            self.X.append(X[:-1]), self.Zmaj.append(Z[:M]), self.Zmid.append(Z[M + 1:])
            self.aug.append(aug), self.h.append(np.diff(X))
            z0 = Z[M]
            if release is not None:
                held = self.w.held_at(self.held, T)
                x = self.mode.state(dict(zip(self.names, Z.T)), Y, held)
                G = np.broadcast_to(np.asarray(release.nodes(x, Y, held), dtype=float), (len(T),))
                g = np.empty(2 * M + 1)                          # in time order: X0, mid0, X1, ...
                g[0::2], g[1::2] = G[:M + 1], G[M + 1:]
                down = np.flatnonzero((g[:-1] >= 0.0) & (g[1:] <= 0.0))
                if len(down):
                    q = np.empty(2 * M + 1)
                    q[0::2], q[1::2] = T[:M + 1], T[M + 1:]
                    i = down[0]
                    self._pack()
                    def f(tt):
                        return release(tt, self.states_at([tt])[:, 0])

                    # release() takes the reference from the grid's Hermite interpolant, g the
                    # exact one: within a whisker of zero their signs can differ at a node
                    fa, fb = (1.0, 0.0) if g[i + 1] == 0.0 else (f(q[i]), f(q[i + 1]))
                    if fa <= 0.0:
                        t_e = q[i]
                    elif fb >= 0.0:
                        t_e = q[i + 1]
                    else:
                        t_e = brentq(f, q[i], q[i + 1], xtol=4 * np.finfo(float).eps, rtol=4 * np.finfo(float).eps)
                    self.ended, self.t_end = True, float(t_e)
                    self.z_end = self.states_at([t_e])[:, 0]
                    return self
            first, size = last, min(2 * size, self.windows[1])
        self.X.append(major[-1:]), self.Zmaj.append(z0[None, :])
        self._pack()
        self.z_end = z0
        return self

    def _pack(self):
        self.Xa, self.Za = np.concatenate(self.X), np.concatenate(self.Zmaj)
        self.Zma = np.concatenate(self.Zmid) if self.Zmid else np.zeros((0, self.d))
        self.auga = np.concatenate(self.aug) if self.aug else np.zeros((0, self.d + 3, self.d + 3))
        self.ha = np.concatenate(self.h) if self.h else np.zeros(0)

    def states_at(self, times):
        """eta at ``times`` within the solved span, columns: node values where a time is a node
        (to 1e-9 of a step), the step's exact solution elsewhere."""
        times = np.asarray(times, dtype=float)
        d, tol, X, n_steps = self.d, 1e-9 * self.w.dt, self.Xa, len(self.auga)
        j = np.clip(np.searchsorted(X, times + tol, side="right") - 1, 0, len(X) - 1)
        s = times - X[j]
        h = np.where(j + 1 < len(X), X[np.minimum(j + 1, len(X) - 1)] - X[j], np.inf)
        at_node = (np.abs(s) <= tol) | (j >= n_steps)
        at_mid = ~at_node & (np.abs(s - 0.5 * h) <= tol)
        out = self.Za[j].T.copy()
        out[:, at_mid] = self.Zma[j[at_mid]].T
        c = np.flatnonzero(~at_node & ~at_mid)
        if c.size:                      # the exact solution from the step's start, all at once
            E = _expm_stack((s[c] / self.ha[j[c]])[:, None, None] * self.auga[j[c]])
            w = np.einsum("kij,kj->ki", E[:, :d, :d], self.Za[j[c]] / self.scale) + E[:, :d, d + 2]
            out[:, c] = (w * self.scale).T
        return out
