"""Implicit driver model (Froberg & Nielsen 2008, eqs. 28-30).

The drive cycle v_c(t) is smoothed by convolution with the compact bump kernel
g(t) = exp(-a^2 / (a^2 - t^2)) for |t| < a, normalised by C = int g (eq. 30 as printed omits
the 1/C). The tracking time constant ``a`` [s] sets how alert the driver is.

The cycle is piecewise linear, so v_c'' is a sum of Diracs of weight ds_j (the slope change at
breakpoint tau_j) and the convolution has a closed form with compact-support kernels:

    v_d(t)     = v_c(t)  + sum_j ds_j [R(t - tau_j) - max(t - tau_j, 0)]
    v_d'(t)    = v_c'(t) + sum_j ds_j [K0(t - tau_j) - H(t - tau_j)]
    v_d^(r)(t) =           sum_j ds_j k^(r-2)(t - tau_j)            (r >= 2)

with k = g / C, K0 = int k (a smooth step), R = s K0 - int s k (a smoothed ramp). The sums run
only over breakpoints within a of t, so the cost is linear in the cycle length, and on a stretch
farther than a from any breakpoint v_d equals v_c exactly. Derivatives of order >= 2 use the
analytic kernel derivatives; K0 and R come from a cubic Hermite table of the kernel's integrals
built with the exact derivatives (error below 1e-12). No numerical differentiation anywhere.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numba
import numpy as np

MAX_ORDER = 4


def bump(u: np.ndarray, order: int = 0) -> np.ndarray:
    """Unnormalised bump phi(u) = exp(-1/(1-u^2)) on |u| < 1 and its derivatives in u.

    (1 - u^2) is kept factored: expanding it loses the sign near |u| = 1 and turns
    0 * inf into NaN.
    """
    if order not in (0, 1, 2, 3):
        raise ValueError(f"bump derivatives are implemented up to order 3, not {order}")
    return _bumps(u, order)[order]


@numba.njit(cache=True)
def _bump_terms(u, max_order):
    """(phi, phi', phi'', phi''') at one u, those above ``max_order`` (<= 3) left 0, sharing
    the exponential; all 0 outside |u| < 1."""
    if not abs(u) < 1.0:
        return 0.0, 0.0, 0.0, 0.0
    w = (1.0 - u) * (1.0 + u)
    phi = math.exp(-1.0 / w)
    w2 = w * w                                  # powers by products, as cheap as they come
    p = -2.0 * u / w2                           # phi' = phi p
    d2 = d3 = 0.0
    if max_order >= 2:
        dp = -2.0 * (w + 4.0 * u * u) / (w2 * w)
        d2 = phi * (p * p + dp)
        if max_order >= 3:
            ddp = -24.0 * u * (w + 2.0 * u * u) / (w2 * w2)
            d3 = phi * (p * p * p + 3.0 * p * dp + ddp)
    return phi, phi * p, d2, d3


@numba.njit(cache=True)
def _bumps_into(u, max_order, out):
    for i in range(u.shape[0]):
        b = _bump_terms(u[i], max_order)
        for r in range(max_order + 1):
            out[r, i] = b[r]


def _bumps(u: np.ndarray, max_order: int) -> list:
    """[phi, phi', ..., phi^(max_order)] at u (max_order <= 3)."""
    u = np.asarray(u, dtype=float)
    out = np.empty((max_order + 1, u.size))
    _bumps_into(np.ascontiguousarray(u).ravel(), max_order, out)
    return [row.reshape(u.shape) for row in out]


@lru_cache(maxsize=1)
def _integral_tables():
    """Normalisation I0 = int phi and the cubic Hermite tables (power-basis coefficients on 4000
    uniform intervals of [-1, 1]) of Phi0 = int phi / I0 and Phi1 = int u phi / I0."""
    nodes, weights = np.polynomial.legendre.leggauss(10)
    edges = np.linspace(-1.0, 1.0, 4001)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
    uq = mid[:, None] + half[:, None] * nodes[None, :]
    wq = half[:, None] * weights[None, :]
    phi = bump(uq)
    i0_panels = (phi * wq).sum(axis=1)
    i1_panels = (uq * phi * wq).sum(axis=1)
    norm = i0_panels.sum()
    phi0 = np.concatenate([[0.0], np.cumsum(i0_panels)]) / norm
    phi1 = np.concatenate([[0.0], np.cumsum(i1_panels)]) / norm
    phi0[-1] = 1.0          # exact: the smooth step ends at one
    phi1[-1] = 0.0          # exact: the kernel is even
    d_edges = bump(edges) / norm
    return norm, _hermite_coefficients(edges, phi0, d_edges), _hermite_coefficients(edges, phi1, edges * d_edges)


def _hermite_coefficients(x: np.ndarray, y: np.ndarray, dydx: np.ndarray) -> np.ndarray:
    """Power-basis coefficients (4, len(x) - 1), highest power first, of the cubic Hermite
    interpolant of (x, y, dy/dx): scipy's ``CubicHermiteSpline(x, y, dydx).c``, by the same
    operations (so bit for bit), without importing scipy.interpolate (0.4 s, which an FMU's
    first instantiation would pay)."""
    dx = np.diff(x)
    slope = np.diff(y) / dx
    t = (dydx[:-1] + dydx[1:] - 2 * slope) / dx
    return np.array([t / dx, (slope - dydx[:-1]) / dx - t, dydx[:-1], y[:-1]])


def kernel(s: np.ndarray, a: float, order: int = 0) -> np.ndarray:
    """Normalised kernel k(s) = g(s)/C and its derivatives in s, for the time constant ``a`` [s]."""
    norm = _integral_tables()[0]
    return bump(np.asarray(s) / a, order) / (norm * a ** (order + 1))


@lru_cache(maxsize=1)
def _table_arrays():
    """The power-basis coefficients of the Hermite tables, one row per power (highest first),
    Phi0's in rows 0-3 and Phi1's in rows 4-7, and their breakpoints."""
    _, phi0, phi1 = _integral_tables()
    return np.ascontiguousarray(np.vstack([phi0, phi1])), np.linspace(-1.0, 1.0, phi0.shape[1] + 1)


@numba.njit(cache=True)
def _table_point(u, C, x):
    """Phi0(u) and Phi1(u) at u in [-1, 1] from the tables (C, x) of :func:`_table_arrays`:
    what scipy's PPoly gives, bit for bit. The breakpoints are uniform, so u's interval is
    computed (and corrected by one where round-off puts it next door) instead of searched,
    and each cubic is evaluated in the power basis in the order PPoly uses
    (c3 + c2 h + c1 h^2 + c0 h^3)."""
    last = x.shape[0] - 2
    i = min(max(int((u + 1.0) * (0.5 * (last + 1))), 0), last)
    if x[i] > u:
        i -= 1
    if x[i + 1] <= u and i < last:
        i += 1
    h = u - x[i]
    h2 = h * h
    h3 = h2 * h
    return (C[3, i] + C[2, i] * h + C[1, i] * h2 + C[0, i] * h3,
            C[7, i] + C[6, i] * h + C[5, i] * h2 + C[4, i] * h3)


@numba.njit(cache=True)
def _tables_into(s, a, C, x, out):
    for i in range(s.shape[0]):
        u = min(max(s[i] / a, -1.0), 1.0)
        out[0, i] = u
        out[1, i], out[2, i] = _table_point(u, C, x)


def _tables_at(s: np.ndarray, a: float):
    """u = s/a clipped to [-1, 1], Phi0(u) and Phi1(u)."""
    s = np.asarray(s, dtype=float)
    out = np.empty((3, s.size))
    _tables_into(np.ascontiguousarray(s).ravel(), float(a), *_table_arrays(), out)
    return tuple(row.reshape(s.shape) for row in out)


@numba.njit(cache=True)
def _kernel_sums(t, lo, hi, tau, ds, a, max_order, C, x, den, out):
    """out[r, i] = sum over the breakpoints j in [lo_i, hi_i) of ds_j times the order-r term at
    s = t_i - tau_j: R(s) - max(s, 0) (r = 0), K0(s) - H(s) (r = 1), k^(r-2)(s) = phi^(r-2)(s/a)
    / den_r (r >= 2); the smooth step K0(s) = Phi0(u) and the smoothed ramp
    R(s) = int k(sigma) max(s - sigma, 0) dsigma = s K0(s) - int_{-inf}^{s} sigma k
    = a (u Phi0(u) - Phi1(u)), u = s / a clipped to [-1, 1]. In breakpoint order, as
    numpy's bincount of the same terms would add them."""
    for i in range(t.shape[0]):
        for j in range(lo[i], hi[i]):
            s = t[i] - tau[j]
            w = ds[j]
            u = min(max(s / a, -1.0), 1.0)
            phi0, phi1 = _table_point(u, C, x)
            out[0, i] += w * (a * (u * phi0 - phi1) - max(s, 0.0))
            if max_order >= 1:
                out[1, i] += w * (phi0 - (1.0 if s > 0.0 else 0.0))
            if max_order >= 2:
                b = _bump_terms(s / a, max_order - 2)
                for r in range(2, max_order + 1):
                    out[r, i] += w * (b[r - 2] / den[r])


def _search_sorted(tau: np.ndarray, x: np.ndarray, side: str) -> np.ndarray:
    """``np.searchsorted(tau, x, side)`` for a non-decreasing ``x`` (a time grid), by counting:
    each breakpoint is searched in ``x`` instead, and the counts are summed up. The same
    comparisons, so the same integers; cheaper when ``x`` is much longer than ``tau``."""
    first = np.searchsorted(x, tau, side="left" if side == "right" else "right")
    return np.cumsum(np.bincount(first, minlength=len(x) + 1)[:-1])


class ImplicitDriver:
    """Smoothed desired speed v_d and its derivatives for one piecewise-linear cycle.

    Parameters
    ----------
    time : array_like
        Breakpoint times of the cycle, strictly increasing. [s]
    speed : array_like
        Cycle speed at the breakpoints, linear in between; the cycle is at rest before its
        first breakpoint and holds its last value after the end. [m/s]
    a : float
        Tracking time constant: the half-width of the bump kernel. [s]
    """

    def __init__(self, time, speed, a: float = 5.0):
        time = np.asarray(time, dtype=float)
        speed = np.asarray(speed, dtype=float)
        if not (np.isfinite(a) and a > 0.0):
            raise ValueError(f"tracking time constant a must be a positive number of seconds, got {a}")
        if time.ndim != 1 or time.shape != speed.shape or len(time) < 2:
            raise ValueError("time and speed must be 1-D arrays of equal length >= 2")
        if np.any(np.diff(time) <= 0.0):
            raise ValueError("cycle time must be strictly increasing")
        self.a = float(a)
        self.time, self.speed = time, speed
        slopes = np.concatenate([[0.0], np.diff(speed) / np.diff(time), [0.0]])
        ds = np.diff(slopes)
        keep = np.abs(ds) > 1e-12 * max(1.0, np.abs(slopes).max())
        self._tau = time[keep]
        self._ds = ds[keep]
        self._slope_after = slopes[1:][keep]      # slope of v_c just after each kept breakpoint
        # (the cycle's own slopes: a running sum of the changes would leave round-off on plateaus)
        if speed[0] != 0.0:
            # a jump at the start is no ramp: the smoothed speed would not start at rest
            raise ValueError("the cycle must start at rest (speed 0 at its first sample)")

    def cycle_speed(self, t) -> np.ndarray:
        """Raw cycle v_c(t): linear between samples, 0 before the start, held after the end. [m/s]"""
        return np.interp(t, self.time, self.speed, left=0.0, right=self.speed[-1])

    def _cycle_slope(self, t, search=np.searchsorted) -> np.ndarray:
        if len(self._tau) == 0:                                   # a signal at rest throughout
            return np.zeros(np.shape(t))
        n_before = search(self._tau, t, side="left")            # breakpoints strictly before t
        return np.where(n_before > 0, self._slope_after[np.maximum(n_before - 1, 0)], 0.0)

    def derivatives(self, t, max_order: int = 2) -> list:
        """[v_d, v_d', ..., v_d^(max_order)] at the times ``t`` [s]; units m/s, m/s2, m/s3, ..."""
        if not 0 <= max_order <= MAX_ORDER:
            raise ValueError(f"max_order must be in 0..{MAX_ORDER}")
        t = np.ascontiguousarray(np.atleast_1d(np.asarray(t, dtype=float)))
        a, tau, ds = self.a, self._tau, self._ds
        # the breakpoints closer than a to each sample: compact support makes this linear in size
        search = _search_sorted if len(t) > 64 and bool(np.all(t[1:] >= t[:-1])) else np.searchsorted
        lo = search(tau, t - a, side="right").astype(np.int64)
        hi = search(tau, t + a, side="left").astype(np.int64)
        sums = np.zeros((max_order + 1, len(t)))
        # kernel(s, a, r - 2) = phi^(r-2)(s / a) / (C a^(r-1)), one exponential for all orders
        den = np.array([_integral_tables()[0] * a ** (r - 1) for r in range(max_order + 1)])
        _kernel_sums(t, lo, hi, tau, ds, a, max_order, *_table_arrays(), den, sums)
        out = [self.cycle_speed(t) + sums[0]]
        if max_order >= 1:
            out.append(self._cycle_slope(t, search) + sums[1])
        return out + list(sums[2:])

    def __call__(self, t, order: int = 0) -> np.ndarray:
        """v_d^(order)(t). [m/s^(order+1)]"""
        return self.derivatives(t, order)[order]


def smooth_step_down(x: np.ndarray, order: int = 0) -> np.ndarray:
    """S(x) = 1 - K0 on [0, 1]: a C-infinity step from 1 at x = 0 to 0 at x = 1 (and its derivatives).

    All its derivatives vanish at both ends; used to blend a disturbed trajectory back onto
    the smoothed cycle.
    """
    x = np.asarray(x, dtype=float)
    if order == 0:
        return 1.0 - _tables_at(np.atleast_1d(2.0 * x - 1.0), 1.0)[1].reshape(x.shape)
    u = np.clip(2.0 * x - 1.0, -1.0, 1.0)
    return -(2.0 ** order) * bump(u, order - 1) / _integral_tables()[0]


class SignalSmoother:
    """The implicit driver for any piecewise-linear signal, not only a cycle that starts at rest.

    The signal is smoothed as (value - first value), which is at rest before the start as the
    driver assumes, and the first value is added back: the smoothed signal holds its first
    value before the table starts and its last after the end. Used for set-point and
    desired-output tables, and the road grade (its time derivatives enter the required throttle,
    so they are analytic like v_d's).
    """

    def __init__(self, time, values, a: float):
        values = np.asarray(values, dtype=float)
        self.first = float(values[0])
        self._driver = ImplicitDriver(time, values - self.first, a)

    def derivatives(self, t, max_order: int = 1) -> list:
        """[y, y', ..., y^(max_order)] at the times ``t``."""
        out = self._driver.derivatives(t, max_order)
        out[0] = out[0] + self.first
        return out

    def step_means(self, t) -> np.ndarray:
        """The mean over every step of the grid ``t`` [s] (3-point Gauss-Legendre: for steps much
        shorter than the kernel far more accurate than the signal itself); the last entry is the
        value there. What a forward model that holds its inputs over a step is fed."""
        t = np.asarray(t, dtype=float)
        out = self.derivatives(t, 0)[0]
        if len(t) > 1:
            nodes = t[:-1, None] + np.diff(t)[:, None] * GAUSS3_NODES
            out[:-1] = self.derivatives(nodes.ravel(), 0)[0].reshape(nodes.shape) @ GAUSS3_WEIGHTS
        return out


#: 3-point Gauss-Legendre on [0, 1] (exact to degree 5): step means of smooth signals (here and
#: in the inverse's step means, invdyn.inverse)
GAUSS3_NODES = np.array([0.5 - np.sqrt(15.0) / 10.0, 0.5, 0.5 + np.sqrt(15.0) / 10.0])
GAUSS3_WEIGHTS = np.array([5.0, 8.0, 5.0]) / 18.0


def smoothed_grade(cycle, a: float = 5.0) -> SignalSmoother | None:
    """The road grade of ``cycle`` [rad] (its ``road_grade``) smoothed with the kernel of
    half-width ``a`` [s], or None for a cycle on level road."""
    return None if cycle.road_grade is None else SignalSmoother(cycle.time, cycle.road_grade, a)
