"""Synthetic drive cycles: seeded, reproducible, realistic, and hard on the hybrid logic.

Purpose: property-based robustness tests of the inverse simulation on any cycle a user can
bring. A cycle is a list of :class:`Manoeuvre` s; :func:`render` turns any such list into a
:class:`~invdyn.cycles.Cycle`; :func:`markov_manoeuvres` draws realistic lists from a Markov
chain of driving states; :func:`generate_cycle` does both from a seed.
:func:`with_logging_artefacts` and :func:`to_csv_text` make the raw file a GPS logger would
write (noise, dropouts, repeated timestamps) to test the loader. :func:`with_shift_sequence`
gives any cycle a prescribed gear sequence, :func:`with_hills` a seeded hilly road
(:func:`with_road_profile`: any grade profile along the distance).

The cycles stress the gear selector, clutch and brake/throttle switching: crawling at
2-10 km/h and re-accelerating without a stop, stops of 1-3 s, long idles, accelerations up
to 5 m/s^2 at low speed (beyond a 2 L, 1500 kg sedan: saturation), decelerations up to
4 m/s^2, motorway up to 150 km/h, a last stop shorter than the driver's kernel half-width
(5 s; shorter in about a quarter of the cycles) and moving off at t = 0 or after < 5 s.

Rendering (:func:`render`)
--------------------------
The vehicle starts at rest at t = 0. Each manoeuvre is a *ramp* from the current speed to
its target speed at the constant rate ``|accel|``, then a *hold* of the target for
``duration``. The speed is linear between samples taken every ``dt``; ramps and holds start
and end on samples, so the cycle is exactly the piecewise-linear trace of the list. Any
list renders; impossible values are clipped, never rejected:

- target speed: ``idle`` and ``stop`` -> 0; ``crawl`` -> clipped to [2, 10] km/h; others ->
  clipped to [0, 150] km/h; NaN -> the lower bound.
- rate: None or NaN -> the kind's default (:data:`DEFAULT_ACCEL`); else ``|accel|``
  clipped to [0.05, 5.5] m/s^2 speeding up, [0.05, 4] m/s^2 slowing down.
- ramp length: rounded *up* to whole samples, so the realised rate does not exceed the
  clipped one (but for a relative 1e-9 that keeps 3 (1 + eps) samples at 3).
- duration: NaN or negative -> 0; clipped to 3600 s; rounded to the nearest whole number
  of samples.
- ``end_at_rest`` (default): a moving end gets a ``stop`` at the default rate, no dwell.
- a list that renders to a single sample gets one sample of rest more.

The kinds differ only in these clipping rules and defaults (``idle`` and ``stop`` render
alike; ``launch`` is ``accelerate`` from rest); the kind names the intent, and the
generator draws each kind from its own distribution.

Markov generator (:func:`markov_manoeuvres`)
--------------------------------------------
The state is the kind of the last manoeuvre. The next kind is drawn with probability
proportional to the profile's weight among the successors allowed from the current kind
(P(next | current) = w[next] 1[next allowed] / sum of the allowed w):

- from rest (``idle``, ``stop``): ``launch``, ``crawl``;
- from ``crawl``: ``accelerate`` (re-accelerating without a stop), ``crawl``, ``stop``,
  ``idle``;
- from any other moving kind: ``accelerate``, ``cruise``, ``decelerate``, ``crawl``,
  ``stop``, ``idle``.

============  =========  =======  =================================  ==============
profile       cruise     cruise   weights of accelerate, cruise,     from rest:
              band km/h  hold s   decelerate, crawl, stop, idle      launch, crawl
============  =========  =======  =================================  ==============
urban         20-50      5-40     .20 .30 .15 .10 .15 .10            .85 .15
suburban      50-90      10-60    .20 .40 .20 .05 .10 .05            .90 .10
motorway      100-150    20-120   .25 .45 .20 .05 .03 .02            .95 .05
stop_and_go   10-30      2-15     .25 .10 .10 .30 .15 .10            .50 .50
============  =========  =======  =================================  ==============

``mixed`` is a sequence of legs of U(120, 480) s, each driven with one of the other
profiles, drawn with probabilities .35 urban, .30 suburban, .25 motorway, .10 stop_and_go.

Per kind, with u ~ U(0, 1) drawn afresh for each quantity, lo-hi the cruise band and v the
current speed [km/h]:

===========  ====================================  ===============  ===========
kind         target speed km/h                     rate m/s^2       hold s
===========  ====================================  ===============  ===========
launch       U(lo, hi)                             A(target)        U(0, 5)
accelerate   v + (hi - v)(0.3 + 0.7u);             A(target)        U(0, 5)
             U(lo, hi) if v > hi - 5
decelerate   max(10, v(0.3 + 0.6u))                D                U(0, 5)
cruise       clip(v(1 + 0.1(2u - 1)), lo, hi)      U(0.1, 0.5)      cruise hold
crawl        U(2, 10)                              A(target) or D   U(5, 30)
stop         0                                     D                U(1, 3)
idle         0                                     D                U(20, 120)
===========  ====================================  ===============  ===========

The rate of a crawl is A(target) when speeding up to it, D when slowing down to it.

- A(v) = 0.5 + (a_cap(v) - 0.5) u^1.5 with a_cap(v) = min(5, 250 / v) [m/s^2, v in km/h]:
  mean 2.3 m/s^2 at low speed, 15 % above 4 m/s^2; above 50 km/h the cap is a constant
  power, m a v = 1500 kg * 5 m/s^2 * 13.9 m/s = 104 kW, a 2 L engine's; below it, 5 m/s^2
  is beyond the tyre/first-gear traction of such a car, i.e. saturation.
- D = 0.5 + 3.5 u^2: mean 1.7 m/s^2, 15 % above 3 m/s^2 (4 m/s^2 is hard braking).
- Targets are rounded to 0.1 km/h, rates to 0.01 m/s^2. A target on the wrong side of v
  relabels an accelerate or decelerate (cruise if equal); holds are stored rounded to
  whole samples, as rendered.
- Start: rest of 0 s (p = .25), U(1, 4) s (p = .25) or U(5, 30) s. End: a stop at rate D
  with a dwell of U(0, 3) s (p = .35) or U(5, 30) s; the manoeuvre that would overrun the
  duration is cut short (its hold, or dropped and the previous hold extended), so the
  cycle lasts exactly the requested duration (rounded to samples).

Reproducibility: only ``rng.random()`` is drawn (exact for a given seed and numpy's PCG64),
in a fixed order; the arithmetic is IEEE +, -, *, /, sqrt and rounding (all correctly
rounded, so the same everywhere; no libm exp/log/pow), times are integer sample counts, and
no set, dict order or summation order is involved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .cycles import KMH, Cycle

KINDS = ("idle", "launch", "accelerate", "cruise", "decelerate", "crawl", "stop")
"""Manoeuvre kinds."""

PROFILES = ("urban", "suburban", "motorway", "mixed", "stop_and_go")
"""Driving profiles of :func:`markov_manoeuvres`."""

V_MAX_KMH = 150.0
"""Highest target speed. [km/h]"""

CRAWL_KMH = (2.0, 10.0)
"""Range of crawl speeds. [km/h]"""

ACCEL_MAX = 5.5
"""Highest rate of a ramp speeding up. [m/s^2]"""

DECEL_MAX = 4.0
"""Highest rate of a ramp slowing down. [m/s^2]"""

RATE_MIN = 0.05
"""Lowest rate of a ramp. [m/s^2]"""

DURATION_MAX = 3600.0
"""Longest hold of one manoeuvre. [s]"""

DEFAULT_ACCEL = {
    "idle": 1.5,
    "launch": 1.5,
    "accelerate": 1.0,
    "cruise": 0.3,
    "decelerate": 1.0,
    "crawl": 0.8,
    "stop": 1.5,
}
"""Kind -> ramp rate used when a manoeuvre gives none. [m/s^2]"""

_REST = ("idle", "stop")


@dataclass(frozen=True)
class Manoeuvre:
    """One piece of a drive cycle: a ramp to `target_speed`, then a hold.

    Values are not checked (:func:`render` clips them); the kind is.

    Parameters
    ----------
    kind
        One of :data:`KINDS`.
    duration
        Time the target speed is held after the ramp (the dwell of idle and stop). [s]
    target_speed
        Speed at the end of the manoeuvre (the crawl speed for crawl; ignored, 0, for idle
        and stop). [km/h]
    accel
        Rate of the ramp, its magnitude (deceleration too); None: :data:`DEFAULT_ACCEL`.
        [m/s^2]
    """

    kind: str
    duration: float
    target_speed: float = 0.0
    accel: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown manoeuvre kind {self.kind!r}; expected one of {KINDS}")


# --------------------------------------------------------------------------- render


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and 1e-3 <= dt <= 10.0):
        raise ValueError(f"sample interval dt must be within [0.001, 10] s, got {dt}")
    return dt


def _target(m: Manoeuvre) -> float:
    """Target speed of `m` after the clipping rules. [km/h]"""
    if m.kind in _REST:
        return 0.0
    lo, hi = CRAWL_KMH if m.kind == "crawl" else (0.0, V_MAX_KMH)
    v = float(m.target_speed)
    if math.isnan(v):
        return lo
    return min(max(v, lo), hi)


def _ramp_steps(m: Manoeuvre, v0: float, v1: float, dt: float) -> int:
    """Samples of the ramp from `v0` to `v1` [km/h] at the clipped rate of `m`."""
    if v1 == v0:
        return 0
    a = DEFAULT_ACCEL[m.kind] if m.accel is None or math.isnan(m.accel) else abs(float(m.accel))
    a = min(max(a, RATE_MIN), ACCEL_MAX if v1 > v0 else DECEL_MAX)
    x = abs(v1 - v0) * KMH / (a * dt)
    # rounded up; the 1e-9 keeps x = 3 * (1 + eps) at 3 samples
    return max(1, math.ceil(x - 1e-9))


def _hold_steps(m: Manoeuvre, dt: float) -> int:
    """Samples of the hold of `m` after the clipping rules."""
    d = float(m.duration)
    if math.isnan(d) or d <= 0.0:
        return 0
    return math.floor(min(d, DURATION_MAX) / dt + 0.5)


def _resolve(m: Manoeuvre, v0: float, dt: float) -> tuple[float, int, int]:
    """(target speed [km/h], ramp samples, hold samples) of `m` starting at `v0` [km/h]."""
    v1 = _target(m)
    return v1, _ramp_steps(m, v0, v1, dt), _hold_steps(m, dt)


def render(
    manoeuvres, *, dt: float = 1.0, name: str = "generated", end_at_rest: bool = True
) -> Cycle:
    """Render a list of manoeuvres as a drive cycle (rules in the module docstring).

    Parameters
    ----------
    manoeuvres
        Any iterable of :class:`Manoeuvre`, empty included.
    dt
        Sample interval, within [0.001, 10]. [s]
    name
        Name of the cycle.
    end_at_rest
        Append a stop if the last manoeuvre ends moving.

    Returns
    -------
    Cycle
        Times k dt from 0 (rounded to 1e-9 s), at least 2 samples, speed in [0, 150] km/h,
        rates within [-4, 5.5] m/s^2 between samples; `source` empty.

    Raises
    ------
    ValueError
        If `dt` is out of range.
    """
    dt = _check_dt(dt)
    items = list(manoeuvres)
    if end_at_rest:
        v = 0.0
        for m in items:
            v = _target(m)
        if v > 0.0:
            items.append(Manoeuvre("stop", 0.0))
    pieces = [np.zeros(1)]
    v0 = 0.0
    for m in items:
        v1, n_ramp, n_hold = _resolve(m, v0, dt)
        if n_ramp:
            f = np.arange(1, n_ramp + 1) / n_ramp
            pieces.append(v0 * (1.0 - f) + v1 * f)   # >= 0, exactly v1 at the end
        pieces.append(np.full(n_hold, v1))
        v0 = v1
    speed = np.concatenate(pieces)
    if speed.size < 2:
        speed = np.zeros(2)
    time = np.round(np.arange(speed.size) * dt, 9)
    return Cycle(name=name, time=time, speed=speed * KMH, source="")


# --------------------------------------------------------------------------- Markov chain


_MOVING = ("accelerate", "cruise", "decelerate", "crawl", "stop", "idle")
"""Successors of a moving manoeuvre, in the order of the weights in :data:`_PROFILES`."""


@dataclass(frozen=True)
class _Profile:
    band: tuple[float, float]           # cruise band [km/h]
    cruise_hold: tuple[float, float]    # [s]
    moving: tuple[float, ...]           # weights of the kinds in _MOVING
    from_rest: tuple[float, float]      # weights of launch, crawl


_PROFILES = {
    "urban": _Profile((20.0, 50.0), (5.0, 40.0), (.20, .30, .15, .10, .15, .10), (.85, .15)),
    "suburban": _Profile((50.0, 90.0), (10.0, 60.0), (.20, .40, .20, .05, .10, .05), (.90, .10)),
    "motorway": _Profile((100.0, 150.0), (20.0, 120.0), (.25, .45, .20, .05, .03, .02), (.95, .05)),
    "stop_and_go": _Profile((10.0, 30.0), (2.0, 15.0), (.25, .10, .10, .30, .15, .10), (.50, .50)),
}
"""Profile -> its parameters, as in the table of the module docstring."""

_MIXED_LEGS = (("urban", .35), ("suburban", .30), ("motorway", .25), ("stop_and_go", .10))
_MIXED_LEG_S = (120.0, 480.0)

_FROM_CRAWL = ("accelerate", "crawl", "stop", "idle")
"""Successors of a crawl (no cruise or decelerate at 2-10 km/h)."""


def _u(rng, lo: float, hi: float) -> float:
    return lo + (hi - lo) * rng.random()


def _choose(rng, options) -> str:
    """One name of `options` ((name, weight) pairs, in order), by weight."""
    total = 0.0
    for _, w in options:
        total += w
    x = rng.random() * total
    for name, w in options:
        x -= w
        if x < 0.0:
            return name
    return options[-1][0]


def _accel(rng, v_kmh: float) -> float:
    """A(v): acceleration towards `v_kmh`. [m/s^2]"""
    cap = min(5.0, 250.0 / max(v_kmh, 1e-9))
    u = rng.random()
    return round(0.5 + (max(cap, 0.5) - 0.5) * u * math.sqrt(u), 2)   # u^1.5, libm-free


def _decel(rng) -> float:
    """D: deceleration. [m/s^2]"""
    u = rng.random()
    return round(0.5 + 3.5 * u * u, 2)


def _next(rng, prev: str, v: float, profile: _Profile) -> Manoeuvre:
    """Draw the manoeuvre after one of kind `prev` that ended at `v` [km/h]."""
    if prev in _REST:
        options = list(zip(("launch", "crawl"), profile.from_rest))
    else:
        allowed = _FROM_CRAWL if prev == "crawl" else _MOVING
        options = [(k, w) for k, w in zip(_MOVING, profile.moving) if k in allowed]
    kind = _choose(rng, options)
    lo, hi = profile.band
    if kind in _REST:
        dwell = _u(rng, 1.0, 3.0) if kind == "stop" else _u(rng, 20.0, 120.0)
        return Manoeuvre(kind, dwell, 0.0, _decel(rng))
    if kind == "crawl":
        target = round(_u(rng, *CRAWL_KMH), 1)
        rate = _accel(rng, target) if target > v else _decel(rng)
        return Manoeuvre("crawl", _u(rng, 5.0, 30.0), target, rate)
    if kind == "cruise":
        target = round(min(max(v * (1.0 + 0.1 * (2.0 * rng.random() - 1.0)), lo), hi), 1)
        rate = round(_u(rng, 0.1, 0.5), 2)
        hold = _u(rng, *profile.cruise_hold)
    else:
        if kind == "launch":
            target = _u(rng, lo, hi)
        elif kind == "accelerate":
            target = v + (hi - v) * (0.3 + 0.7 * rng.random()) if v <= hi - 5.0 else _u(rng, lo, hi)
        else:
            target = max(10.0, v * (0.3 + 0.6 * rng.random()))
        target = round(target, 1)
        rate = _accel(rng, target) if target > v else _decel(rng)
        hold = _u(rng, 0.0, 5.0)
    if kind in ("accelerate", "decelerate"):
        kind = "accelerate" if target > v else ("decelerate" if target < v else "cruise")
    return Manoeuvre(kind, hold, target, rate)


def markov_manoeuvres(rng, duration: float, profile: str = "mixed", *, dt: float = 1.0):
    """Draw a realistic list of manoeuvres from the Markov chain of the module docstring.

    Parameters
    ----------
    rng
        A :class:`numpy.random.Generator`; only ``rng.random()`` is drawn.
    duration
        Duration of the rendered cycle, rounded to a whole number of samples (at least
        one). [s]
    profile
        One of :data:`PROFILES`.
    dt
        Sample interval the list is fitted to (holds and ramps are whole samples). [s]

    Returns
    -------
    list of Manoeuvre
        Starts and ends at rest; ``render(..., dt=dt)`` lasts exactly the rounded
        `duration`.

    Raises
    ------
    ValueError
        For an unknown profile, a bad `dt`, or a duration under one sample.
    """
    dt = _check_dt(dt)
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; expected one of {PROFILES}")
    duration = float(duration)
    n_total = math.floor(duration / dt + 0.5) if math.isfinite(duration) else 0
    if n_total < 1:
        raise ValueError(f"duration must be at least one sample ({dt} s), got {duration}")

    def steps(seconds: float) -> int:
        return math.floor(seconds / dt + 0.5)

    # the start and the closing stop are drawn first, so the chain can leave room for them
    x = rng.random()
    lead = 0.0 if x < 0.25 else (_u(rng, 1.0, 4.0) if x < 0.5 else _u(rng, 5.0, 30.0))
    x = rng.random()
    dwell = _u(rng, 0.0, 3.0) if x < 0.35 else _u(rng, 5.0, 30.0)
    n_dwell = min(steps(dwell), n_total)
    close = Manoeuvre("stop", round(n_dwell * dt, 9), 0.0, _decel(rng))

    def closing(v: float) -> int:
        return _ramp_steps(close, v, 0.0, dt) + n_dwell

    out = [Manoeuvre("idle", round(min(steps(lead), n_total - n_dwell) * dt, 9), 0.0)]
    n, v, prev = _hold_steps(out[0], dt), 0.0, "idle"
    if profile == "mixed":
        leg_end = 0
    else:
        leg_end = math.inf
        params = _PROFILES[profile]
    while True:
        if n >= leg_end:  # a new leg of the mixed profile
            params = _PROFILES[_choose(rng, _MIXED_LEGS)]
            leg_end = n + steps(_u(rng, *_MIXED_LEG_S))
        m = _next(rng, prev, v, params)
        v1, n_ramp, n_hold = _resolve(m, v, dt)
        room = n_total - n - n_ramp - closing(v1)
        if room < 0:
            break
        if room < n_hold:  # the last one: cut its hold to fit
            out.append(replace(m, duration=round(room * dt, 9)))
            n, v = n + n_ramp + room, v1
            break
        out.append(replace(m, duration=round(n_hold * dt, 9)))   # the hold as rendered
        n, v, prev = n + n_ramp + n_hold, v1, m.kind
    gap = n_total - n - closing(v)
    if gap > 0:  # the next manoeuvre did not fit: hold the last one longer
        out[-1] = replace(out[-1], duration=round((_hold_steps(out[-1], dt) + gap) * dt, 9))
    out.append(close)
    return out


def _num(x: float) -> str:
    """`x` as short exact text: 600 -> '600', 0.1 -> '0.1'."""
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def generate_cycle(seed: int, duration: float = 600.0, *, profile: str = "mixed",
                   dt: float = 1.0) -> Cycle:
    """A synthetic drive cycle, identical for identical arguments on any machine.

    Parameters
    ----------
    seed
        Seed of :func:`numpy.random.default_rng`, an integer >= 0.
    duration
        Duration, rounded to a whole number of samples. [s]
    profile
        One of :data:`PROFILES`.
    dt
        Sample interval (1.0: 1 Hz, 0.1: 10 Hz). [s]

    Returns
    -------
    Cycle
        Named after the arguments, e.g. ``gen-mixed-s42-600s-1Hz`` (``dt0.3s`` when 1/dt is
        not a whole number), starting and ending at rest.
    """
    seed = int(seed)
    dt = _check_dt(dt)
    manoeuvres = markov_manoeuvres(np.random.default_rng(seed), duration, profile, dt=dt)
    hz = 1.0 / dt
    rate = f"{round(hz)}Hz" if abs(hz - round(hz)) < 1e-9 else f"dt{_num(dt)}s"
    name = f"gen-{profile}-s{seed}-{_num(duration)}s-{rate}"
    return render(manoeuvres, dt=dt, name=name)


# --------------------------------------------------------------------------- logged data


def _gauss(rng, n: int) -> np.ndarray:
    """n approximately standard normal numbers: the sum of 12 uniforms minus 6 (Irwin-Hall),
    added in a fixed order so that the result does not depend on libm or SIMD."""
    u = rng.random((n, 12))
    z = np.zeros(n)
    for j in range(12):
        z = z + u[:, j]
    return z - 6.0


def with_logging_artefacts(
    cycle: Cycle,
    seed: int,
    *,
    gps_noise_kmh: float = 0.5,
    dropouts: int = 2,
    duplicates: int = 1,
    dropout_s: tuple[float, float] = (2.0, 10.0),
):
    """The raw samples a GPS logger would write while driving `cycle`.

    Parameters
    ----------
    cycle
        The cycle driven.
    seed
        Seed of :func:`numpy.random.default_rng` for the artefacts.
    gps_noise_kmh
        Standard deviation of the speed noise, added at rest too (so small negative speeds
        appear near 0). [km/h]
    dropouts
        Number of gaps: runs of samples missing, never the first or last sample.
    duplicates
        Number of samples written twice: the same time stamp, a fresh noise draw.
    dropout_s
        Range of the length of a gap, drawn uniformly. [s]

    Returns
    -------
    time, speed_kmh
        float64 arrays as logged: time [s] rounded to 1 ms, speed [km/h] to 0.01 km/h.
    """
    rng = np.random.default_rng(int(seed))
    time = np.asarray(cycle.time, dtype=np.float64)
    speed = np.asarray(cycle.speed, dtype=np.float64) / KMH + gps_noise_kmh * _gauss(rng, time.size)
    keep = np.ones(time.size, dtype=bool)
    for _ in range(int(dropouts)):
        if time.size <= 2:
            break
        start = time[int(rng.integers(1, time.size - 1))]
        length = _u(rng, *dropout_s)
        keep &= ~((time >= start) & (time < start + length))
    keep[0] = keep[-1] = True
    time, speed = time[keep], speed[keep]
    n_dup = int(duplicates)
    if n_dup > 0:
        rows = np.sort(rng.integers(0, time.size, size=n_dup))
        extra = speed[rows] + gps_noise_kmh * _gauss(rng, n_dup)
        time = np.insert(time, rows + 1, time[rows])
        speed = np.insert(speed, rows + 1, extra)
    return np.round(time, 3) + 0.0, np.round(speed, 2) + 0.0   # + 0.0: no "-0.0"


def to_csv_text(time, speed_kmh, *, comment: str | None = None) -> str:
    """Samples as cycle CSV text (format: :mod:`invdyn.cycles`), values written exactly.

    Parameters
    ----------
    time
        Sample times. [s]
    speed_kmh
        Speeds. [km/h]
    comment
        Text written first as ``#`` comment lines, one per line of the text; None: none.

    Returns
    -------
    str
        The comment lines, the header ``time,speed``, one row per sample; the row of
        sample i is on line (comment lines) + 2 + i.
    """
    lines = [f"# {c}" for c in comment.splitlines()] if comment is not None else []
    lines.append("time,speed")
    lines.extend(f"{float(t)!r},{float(v)!r}" for t, v in zip(time, speed_kmh))
    return "\n".join(lines) + "\n"


def with_shift_sequence(cycle: Cycle, upshift_kmh, downshift_kmh, *, stop_kmh: float = 10.0,
                        shortest_hold: float = 2.0, launch_lead: float = 5.0) -> Cycle:
    """`cycle` with a gear column (prescribed gears) as a shift table would give it, from its
    own speed: neutral at rest and in the last `stop_kmh` [km/h] of a stop (the regulation's
    clutch-disengaged phase); first gear from `launch_lead` [s] before each launch (the
    regulation's K1: in gear at rest, the clutch slips with the engine at idle, so the smoothed
    cycle, which moves off up to the driver's half-width before the cycle does, can be
    followed; a sample at rest is added where none is); up a gear where the speed over the
    next interval passes ``upshift_kmh[g - 1]``, down where it falls below
    ``downshift_kmh[g - 1]`` (one gear per sample), every gear held at least `shortest_hold`
    [s] except for the neutral at a stop. A variant of any cycle for the tests of prescribed
    gears (with the selector's shift speeds a plausible sequence).
    """
    up, down = np.asarray(upshift_kmh, dtype=float), np.asarray(downshift_kmh, dtype=float)
    time, v = cycle.time, cycle.speed / KMH
    launches = np.flatnonzero((v[:-1] == 0.0) & (v[1:] > 0.0))
    leads = [time[i] - launch_lead for i in launches]
    extra = [t for t, i in zip(leads, launches) if t > 0.0 and not np.any(np.isclose(time, t))
             and (i == 0 or np.all(v[np.searchsorted(time, t) - 1: i + 1] == 0.0))]
    if extra:           # at rest there: the speed trace does not change
        time = np.sort(np.concatenate([time, extra]))
        v = np.interp(time, cycle.time, cycle.speed / KMH)
        launches = np.flatnonzero((v[:-1] == 0.0) & (v[1:] > 0.0))
    n_gears = len(up) + 1
    gear = np.zeros(len(v), dtype=int)
    g, since = 0, -np.inf
    for i in range(len(v) - 1):
        t, top = time[i], max(v[i], v[i + 1])
        j = i + 1
        while j < len(v) - 1 and v[j + 1] < v[j]:
            j += 1
        stop_ahead = v[i + 1] < v[i] and v[i] <= stop_kmh and v[j] == 0.0     # slows down to rest
        # ... for longer than the launch lead (a shorter stop keeps the gear: no neutral for a moment)
        stop_ahead = stop_ahead and not any(time[j] <= time[k] < time[j] + launch_lead for k in launches)
        launching = any(time[k] - launch_lead - 1e-9 <= t <= time[k] and np.all(v[i:k + 1] == 0.0) for k in launches)
        held = t - since >= shortest_hold
        if launching:
            new = 1
        elif top == 0.0 or stop_ahead:
            new = 0
        elif g == 0:
            new = 1
        elif held and g < n_gears and top > up[g - 1]:
            new = g + 1
        elif held and g > 1 and top < down[g - 2]:
            new = g - 1
        else:
            new = g
        if new != g:
            g, since = new, t
        gear[i] = g
    grade = None if cycle.road_grade is None else np.interp(time, cycle.time, cycle.road_grade)
    return replace(cycle, name=f"{cycle.name}-shifts", time=time, speed=v * KMH, gear=gear, row_lines=None,
                   road_grade=grade)


# --------------------------------------------------------------------------- roads


def with_road_profile(cycle: Cycle, distance_m, grade_pct, *, name: str | None = None) -> Cycle:
    """`cycle` driven on a road whose grade [%] is given along its length: linear between the
    profile's breakpoints ``distance_m`` [m], held beyond its ends. A sample is added where the
    cycle's own speed trace reaches each breakpoint (found on a 0.1 s grid), so that the grade,
    linear in time between samples, follows the profile; the speed trace does not change. The
    road grade column a file of the route would have.
    """
    distance_m, grade_pct = np.asarray(distance_m, dtype=float), np.asarray(grade_pct, dtype=float)

    def distance(t):
        v = np.interp(t, cycle.time, cycle.speed)
        return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])

    fine = np.union1d(cycle.time, np.arange(cycle.time[0], cycle.time[-1], 0.1))
    s_fine = distance(fine)
    inside = distance_m[(distance_m > 0.0) & (distance_m < s_fine[-1])]
    moving = np.concatenate([[True], np.diff(s_fine) > 0.0])          # np.interp needs s increasing
    added = np.round(np.interp(inside, s_fine[moving], fine[moving]), 9)
    time = np.union1d(cycle.time, added)
    time = time[np.concatenate([[True], np.diff(time) > 1e-6])]         # no two samples closer than 1 us
    grade = np.arctan(np.interp(distance(time), distance_m, grade_pct) / 100.0)
    speed = np.interp(time, cycle.time, cycle.speed)
    gear = None if cycle.gear is None else cycle.gear_at(time)
    return replace(cycle, name=name or f"{cycle.name}-road", time=time, speed=speed, gear=gear, row_lines=None,
                   road_grade=grade)


def hilly_road(seed: int, length_m: float, *, max_grade: float = 6.0,
               hill_m: tuple[float, float] = (150.0, 1200.0)) -> tuple[np.ndarray, np.ndarray]:
    """A seeded road profile: breakpoints every `hill_m` [m] (drawn uniformly) with grades drawn
    uniformly in [-`max_grade`, `max_grade`] [%], linear in between; level at its start.

    Returns
    -------
    distance [m], grade [%]: the breakpoints, covering at least `length_m`.
    """
    rng = np.random.default_rng(int(seed))
    distance, grade = [0.0], [0.0]
    while distance[-1] < length_m:
        distance.append(distance[-1] + _u(rng, *hill_m))
        grade.append(_u(rng, -max_grade, max_grade))
    return np.array(distance), np.array(grade)


def with_hills(cycle: Cycle, seed: int, *, max_grade: float = 6.0) -> Cycle:
    """`cycle` on a seeded hilly road (:func:`hilly_road` as long as the cycle's distance), named
    ``<name>-hills-s<seed>``: the hilly variant of any cycle for the robustness tests."""
    distance, grade = hilly_road(seed, cycle.distance + 1.0, max_grade=max_grade)
    return with_road_profile(cycle, distance, grade, name=f"{cycle.name}-hills-s{int(seed)}")
