"""Tolerance-band check: does a speed trace follow the drive cycle within its band?

The band of a cycle v_c with speed tolerance dv and time tolerance dt is, at time t,

    lower(t) = max(0, min_{|tau - t| <= dt} v_c(tau) - dv)
    upper(t) =        max_{|tau - t| <= dt} v_c(tau) + dv

with v_c as :meth:`invdyn.cycles.Cycle.speed_at` extends it (at rest before the start, last
value held after the end). v_c is piecewise linear, so the extremes over a window are
attained at the window's ends or at breakpoints inside it: the band is exact, not sampled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cycles import KMH, Cycle

EXCESS_EPS = 1e-9
"""Excess below which a sample counts as inside (floating-point round-off only). [m/s]"""


@dataclass(frozen=True)
class BandViolation:
    """One interval where the trace leaves the band.

    Parameters
    ----------
    start
        Time of the first sample outside the band. [s]
    end
        Time of the last sample outside the band in this run. [s]
    max_excess
        Largest distance beyond the band in the interval. [m/s]
    """

    start: float
    end: float
    max_excess: float


@dataclass(frozen=True)
class TrackingReport:
    """Result of :func:`check_tracking`.

    Parameters
    ----------
    inside
        True if every sample is inside the band.
    violations
        The runs of consecutive samples outside the band, in time order.
    max_excess
        Largest distance beyond the band, 0 if inside. [m/s]
    """

    inside: bool
    violations: tuple[BandViolation, ...]
    max_excess: float

    def summary(self) -> str:
        """One human-readable line, speeds in km/h."""
        if self.inside:
            return "inside the tolerance band"
        worst = max(self.violations, key=lambda v: v.max_excess)
        total = sum(v.end - v.start for v in self.violations)
        n = len(self.violations)
        return (
            f"outside the tolerance band in {n} interval{'s' if n != 1 else ''} "
            f"({total:.1f} s in total); worst {worst.max_excess / KMH:.2f} km/h beyond it "
            f"at {worst.start:.1f}-{worst.end:.1f} s"
        )


def _sparse_tables(values: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Range-minimum and range-maximum sparse tables: level k covers 2**k entries."""
    mins, maxs = [values], [values]
    width = 1
    while 2 * width <= values.size:
        lo, hi = mins[-1], maxs[-1]
        mins.append(np.minimum(lo[:-width], lo[width:]))
        maxs.append(np.maximum(hi[:-width], hi[width:]))
        width *= 2
    return mins, maxs


def _range_extremes(values: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Min and max of values[lo:hi] for each pair; +inf/-inf where the range is empty.

    O(N log N) to build, O(1) per query, vectorised over the queries.
    """
    mins, maxs = _sparse_tables(values)
    count = hi - lo
    nonempty = count > 0
    rmin = np.full(lo.shape, np.inf)
    rmax = np.full(lo.shape, -np.inf)
    if np.any(nonempty):
        a, c = lo[nonempty], count[nonempty]
        level = np.floor(np.log2(c)).astype(np.intp)
        # guard against log2 round-off at exact powers of two
        level -= (1 << level) > c
        level += (1 << (level + 1)) <= c
        b = a + c - (1 << level)
        qmin = np.empty(a.shape)
        qmax = np.empty(a.shape)
        for k in np.unique(level):
            sel = level == k
            qmin[sel] = np.minimum(mins[k][a[sel]], mins[k][b[sel]])
            qmax[sel] = np.maximum(maxs[k][a[sel]], maxs[k][b[sel]])
        rmin[nonempty] = qmin
        rmax[nonempty] = qmax
    return rmin, rmax


def tolerance_band(cycle: Cycle, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper edge of the cycle's tolerance band.

    Parameters
    ----------
    cycle
        The drive cycle, with its `speed_tolerance` [m/s] and `time_tolerance` [s].
    t
        Times, any order. [s]

    Returns
    -------
    lower, upper : numpy.ndarray
        Band edges at `t`, lower floored at 0. [m/s]
    """
    t = np.asarray(t, dtype=np.float64)
    dt = cycle.time_tolerance
    left, right = t - dt, t + dt
    # window ends
    v_left, v_right = cycle.speed_at(left), cycle.speed_at(right)
    vmin = np.minimum(v_left, v_right)
    vmax = np.maximum(v_left, v_right)
    # breakpoints inside the window
    lo = np.searchsorted(cycle.time, left.ravel(), side="left")
    hi = np.searchsorted(cycle.time, right.ravel(), side="right")
    bmin, bmax = _range_extremes(cycle.speed, lo, hi)
    vmin = np.minimum(vmin, bmin.reshape(t.shape))
    vmax = np.maximum(vmax, bmax.reshape(t.shape))
    lower = np.maximum(vmin - cycle.speed_tolerance, 0.0)
    upper = vmax + cycle.speed_tolerance
    return lower, upper


def check_tracking(cycle: Cycle, t: np.ndarray, v: np.ndarray) -> TrackingReport:
    """Check a speed trace against the cycle's tolerance band.

    The check is made at the given samples; a violation interval runs from its first to
    its last sample outside the band.

    Parameters
    ----------
    cycle
        The drive cycle.
    t
        Sample times, 1-D, strictly increasing. [s]
    v
        Vehicle speed at `t`. [m/s]

    Returns
    -------
    TrackingReport
        Whether the trace stays inside, and where and by how much it does not.
    """
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if t.ndim != 1 or t.shape != v.shape:
        raise ValueError("t and v must be 1-D arrays of equal length")
    if t.size and np.any(np.diff(t) <= 0.0):
        raise ValueError("t must be strictly increasing")
    if not np.all(np.isfinite(v)):
        raise ValueError("v must be finite")
    lower, upper = tolerance_band(cycle, t)
    return band_report(t, v, lower, upper)


def band_report(t: np.ndarray, v: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> TrackingReport:
    """The verdict of :func:`check_tracking` from band edges already computed at `t`.

    For a caller that holds the band on its grid (:func:`tolerance_band` of the cycle at `t`);
    `t`, `v`, `lower` and `upper` are 1-D float arrays of equal length and are not checked
    again. [s, m/s]
    """
    excess = np.maximum(np.maximum(lower - v, v - upper), 0.0)
    outside = excess > EXCESS_EPS
    if not np.any(outside):
        return TrackingReport(inside=True, violations=(), max_excess=0.0)
    flags = np.concatenate(([False], outside, [False])).astype(np.int8)
    edges = np.diff(flags)
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)  # one past the last outside sample
    # reduceat spans from each start to the next one; the samples between a run's stop and
    # the next start are inside (excess <= EXCESS_EPS), so they cannot raise a run's peak
    peaks = np.maximum.reduceat(excess, starts)
    violations = tuple(
        BandViolation(start=float(t[a]), end=float(t[b - 1]), max_excess=float(p))
        for a, b, p in zip(starts, stops, peaks)
    )
    return TrackingReport(inside=False, violations=violations, max_excess=float(excess.max()))
