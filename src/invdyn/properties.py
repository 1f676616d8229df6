"""Can a run be trusted? One property checker for every power-train run, whatever its cycle.

:func:`check_run` takes an inverse result and verifies what any trustworthy run has, on any
cycle a user brings; the tests (generated and corpus cycles), the benchmarks and ``invdyn
check`` use it. Each property failed is a :class:`Finding` with the time it happens:

* ``inputs``: physical inputs at every grid point and in every step mean (the values a host
  holds over the step): throttle area within [closed, ``throttle_area_max``] (closed is
  ``throttle_area_min`` with the clutch locked, the idle area where it slips or is open: the
  result's ``stats["closed_area"]``, else by gear), brake force >= 0, gear within
  0..``n_gears``, and never the brake applied while the throttle is open beyond closed (a step
  whose two ends lie in different phases carries the means of both: allowed there only);
* ``engine``: the engine speed at or above idle (a clutch that slips to keep the engine from
  stalling: at or above its slip speed, FP's ``clutch_slip_speed_ratio`` times idle, where FP
  measures it: on the wheel side, i v / r, while the clutch is locked);
* ``chatter``: no gear sequence A -> B -> A within :data:`CHATTER_WINDOW`, no clutch that slips
  and locks again (or locks and slips again) within :data:`CLUTCH_CHATTER_WINDOW`, and no more
  clutch lock-ups than engagements from neutral and slips of a locked clutch;
* ``departure``: every departure of the speed from the smoothed reference beyond
  :data:`DEPARTURE` lies in a reported saturation interval or the recovery after it (the
  rejoin, and any rejoin that restarts the blend before the previous one ended), or in a
  reported rejoin (the blend back onto the reference after a gear change, a clutch lock-up
  or a brake release, ``stats["rejoins"]``), and no rejoin leaves it by more than
  :data:`REJOIN_DEPARTURE`;
* ``round_trip``: the step means and the gear replayed open loop into the forward model give
  back the inverse's speed within :data:`ROUND_TRIP` (a model without a forward stepper here
  skips this one and says so);
* ``rest``: a cycle that ends at rest ends at rest in the reference and in the result.

The figures (worst round trip, worst departure outside saturation, band excess, saturation
time, gear changes) come with the findings, for tables and benchmarks.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import fp, sp
from .cycles import KMH, Cycle
from .forward_pid import forward_stepper
from .inverse import MAX_REJOIN_DEPARTURE
from .registry import entry_for
from .results import SimulationResult

#: [s] a gear that comes back within this time after leaving is chatter (one that comes back
#: after exactly this time, to round-off of the grid's times, is not)
CHATTER_WINDOW = 2.0
_WITHIN = CHATTER_WINDOW - 1e-9
#: [s] a clutch that slips and locks again (or locks and slips again) within this time chatters:
#: faster than FP's slowest driveline oscillation (shuffle in first gear, 2.0 Hz), so no driver's
#: doing; a longer slip is the driver holding the clutch while the engine would lug below idle
CLUTCH_CHATTER_WINDOW = 0.5
#: [m/s] largest speed departure from the reference outside saturations and rejoins (what is
#: left there is the inverse's discretisation: measured below 0.03 km/h on the corpus)
DEPARTURE = 0.2 * KMH
#: [m/s] largest departure inside a rejoin: the blend starts from the achieved state and
#: returns within the rejoin time; it must not leave the cycles' tolerance band by itself
REJOIN_DEPARTURE = MAX_REJOIN_DEPARTURE     # the inverse refuses rejoins beyond it
#: [m/s] the open-loop replay of the step means must give back the inverse's speed this closely
ROUND_TRIP = 0.5 * KMH
#: [m/s] a speed at rest
AT_REST = 1e-6
#: relative slack on the throttle bounds: the inverse meets them to round-off
_SLACK = 1e-9


@dataclass(frozen=True)
class Finding:
    """One property a run fails, where it fails first."""

    property: str
    message: str
    t: float | None = None

    def __str__(self) -> str:
        where = f" at t = {self.t:.1f} s" if self.t is not None else ""
        return f"{self.property}: {self.message}{where}"


@dataclass
class RunCheck:
    """The verdict on one run: its findings (empty: trustworthy) and its figures.

    figures: ``round_trip_kmh`` (worst |v_forward - v_inverse|), ``departure_kmh`` (worst
    |v - v_ref| outside saturations and rejoins), ``rejoin_departure_kmh`` (worst inside a
    rejoin), ``band_excess_kmh`` (worst distance beyond the
    cycle's tolerance band), ``saturation_s`` (time at wide-open throttle), ``gear_changes``,
    ``lockups`` (FP).
    """

    model: str
    cycle: str
    findings: list[Finding] = field(default_factory=list)
    figures: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.findings

    def summary(self) -> str:
        f = self.figures
        head = (f"{self.model} on {self.cycle}: {'trustworthy' if self.ok else f'{len(self.findings)} finding(s)'}; "
                f"round trip {f.get('round_trip_kmh', float('nan')):.3f} km/h, departure {f.get('departure_kmh', 0.0):.3f} "
                f"km/h (in rejoins {f.get('rejoin_departure_kmh', 0.0):.2f}), band excess {f.get('band_excess_kmh', 0.0):.2f} km/h, "
                f"saturated {f.get('saturation_s', 0.0):.1f} s, {f.get('gear_changes', 0)} gear changes")
        return "\n".join([head, *(f"  {x}" for x in self.findings), *(f"  note: {n}" for n in self.notes)])


def replay_forward(result: SimulationResult, params) -> np.ndarray:
    """The forward model driven open loop by the inverse's step means and gear, on its grid:
    the speed at every grid point. [m/s]"""
    stepper = forward_stepper(params)
    t, v = result.t, np.zeros(len(result.t))
    grade = result.road_grade_hold if result.road_grade_hold is not None else np.zeros(len(t))
    for k in range(len(t) - 1):
        stepper.step(t[k], t[k + 1] - t[k], result.A_eff_hold[k], result.brake_force_hold[k], int(result.gear[k]),
                     grade[k])
        v[k + 1] = stepper.x[0]
    return v


def _first(mask, t):
    idx = np.flatnonzero(mask)
    return (len(idx), float(t[idx[0]])) if len(idx) else (0, None)


def _check_inputs(r: SimulationResult, P, out: list):
    t, gear = r.t, np.asarray(r.gear)
    # the lowest engine speed a model runs: idle, or the slip speed of a clutch that slips there
    floor = P.idle_speed * getattr(P, "clutch_slip_speed_ratio", 1.0)
    omega = np.asarray(r.omega_e, dtype=float)
    if isinstance(P, fp.FPParams):
        # FP's clutch slips where the wheel-side speed i v / r falls to the slip speed
        # (fp.slip_margin); locked, the engine swings about it with the driveshaft; slipping or
        # open the engine is held at idle exactly
        omega = np.where(omega == P.idle_speed, omega, sp.total_ratio(gear, P) * np.asarray(r.v) / P.wheel_radius)
    n, at = _first(omega < floor * (1.0 - 1e-6), t)
    if n:
        out.append(Finding("engine", f"engine speed (FP: on the wheel side, clutch locked) below {floor:.1f} rad/s "
                                     f"at {n} grid points (down to {float(np.min(omega)):.1f} rad/s)", at))
    idle_area = (fp.idle_state(P) if isinstance(P, fp.FPParams) else sp.idle_state(P))[2]
    n, at = _first((gear < 0) | (gear > P.n_gears), t)
    if n:
        out.append(Finding("inputs", f"gear outside 0..{P.n_gears} at {n} grid points", at))
    closed = np.asarray(r.stats["closed_area"]) if "closed_area" in r.stats else np.where(gear == 0, idle_area, P.throttle_area_min)
    lo, hi = closed * (1.0 - _SLACK), P.throttle_area_max * (1.0 + _SLACK)
    for name, A, F, low in (("grid point", r.A_eff, r.brake_force, lo),
                            ("step mean", r.A_eff_hold, r.brake_force_hold, np.minimum(lo[:-1], lo[1:]))):
        A, F = np.asarray(A)[: len(low)], np.asarray(F)[: len(low)]
        n, at = _first(~np.isfinite(A) | (A < low) | (A > hi), t)
        if n:
            worst = float(np.nanmin(A[A < low] / low[A < low])) if np.any(A < low) else None
            out.append(Finding("inputs", f"throttle area outside [closed, throttle_area_max] at {n} {name}s"
                               + (f" (down to {worst:.3g} x closed)" if worst is not None else ""), at))
        n, at = _first(~np.isfinite(F) | (F < 0.0), t)
        if n:
            out.append(Finding("inputs", f"negative brake force at {n} {name}s (down to {float(np.nanmin(F)):.1f} N)", at))
    # the brake with the throttle open beyond closed
    braking, open_ = r.brake_force > 0.0, r.A_eff > closed * (1.0 + 1e-6)
    n, at = _first(braking & open_, t)
    if n:
        out.append(Finding("inputs", f"brake applied with the throttle open at {n} grid points", at))
    switch = (braking[:-1] != braking[1:]) | (open_[:-1] != open_[1:])
    switch[np.asarray(r.stats.get("switch_steps", []), dtype=int)] = True     # a switch inside the step
    mixed = (r.brake_force_hold[:-1] > 0.0) & (r.A_eff_hold[:-1] > np.maximum(closed[:-1], closed[1:]) * (1.0 + 1e-6))
    n, at = _first(mixed & ~switch, t)
    if n:
        out.append(Finding("inputs", f"brake applied with the throttle open in {n} step means of steps without "
                                     f"a phase switch", at))


def _check_chatter(r: SimulationResult, out: list):
    t, gear = r.t, np.asarray(r.gear)
    changes = np.flatnonzero(np.diff(gear) != 0) + 1
    figures = {"gear_changes": len(changes)}
    for a, b in zip(changes[:-1], changes[1:]):
        if gear[b] == gear[a - 1] and t[b] - t[a] < _WITHIN:
            n = sum(1 for x, y in zip(changes[:-1], changes[1:])
                    if gear[y] == gear[x - 1] and t[y] - t[x] < _WITHIN)
            out.append(Finding("chatter", f"gear {gear[a - 1]} -> {gear[a]} -> {gear[b]} within {t[b] - t[a]:.1f} s "
                                          f"({n} such returns in the run)", float(t[a])))
            break
    lockups = r.stats.get("lockup_times")
    if lockups is not None:
        slips = r.stats.get("slip_times", [])
        # a run that starts in gear (a cycle that prescribes first gear at rest) engaged at its start
        engagements = int(np.sum((gear[:-1] == 0) & (gear[1:] > 0))) + int(len(gear) > 0 and gear[0] > 0)
        figures["lockups"], figures["slips"] = len(lockups), len(slips)
        if len(lockups) > engagements + len(slips):
            out.append(Finding("chatter", f"{len(lockups)} clutch lock-ups for {engagements} engagements from neutral "
                                          f"and {len(slips)} slips", float(lockups[engagements + len(slips)])))
        switches = sorted([(float(x), "locked") for x in lockups] + [(float(x), "slipping") for x in slips])
        for (t0, a), (t1, b) in zip(switches[:-1], switches[1:]):
            if a != b and t1 - t0 < CLUTCH_CHATTER_WINDOW:
                out.append(Finding("chatter", f"clutch {b} -> {a} -> {b} within {t1 - t0:.1f} s", t0))
                break
    return figures


def _check_departure(r: SimulationResult, rejoin_time: float, out: list):
    t, dev = r.t, np.abs(r.v - r.v_ref)
    tol = 1e-9
    rejoins = sorted(r.stats.get("rejoins", []))
    saturated = np.zeros(len(t), dtype=bool)
    for s in r.saturations:
        # the recovery: the rejoin after the saturation, and every rejoin that restarts the
        # blend before the previous one has ended
        end = s.end + (t[1] - t[0]) + rejoin_time
        for t0, t1 in rejoins:
            if s.start - tol <= t0 <= end + tol:
                end = max(end, t1)
        saturated |= (t >= s.start - tol) & (t <= end + tol)
    rejoining = np.zeros(len(t), dtype=bool)
    for t0, t1 in rejoins:
        rejoining |= (t >= t0 - tol) & (t <= t1 + tol)
    outside = np.where(saturated | rejoining, 0.0, dev)
    inside = np.where(rejoining & ~saturated, dev, 0.0)
    worst, worst_rejoin = (float(np.max(outside)), float(np.max(inside))) if len(t) else (0.0, 0.0)
    n, at = _first(outside > DEPARTURE, t)
    if n:
        out.append(Finding("departure", f"speed {worst / KMH:.2f} km/h off the reference at {n} grid points "
                                        f"outside any reported saturation or rejoin (bound {DEPARTURE / KMH:.2f} km/h)", at))
    n, at = _first(inside > REJOIN_DEPARTURE, t)
    if n:
        out.append(Finding("departure", f"a rejoin leaves the reference by {worst_rejoin / KMH:.2f} km/h "
                                        f"(bound {REJOIN_DEPARTURE / KMH:.1f} km/h)", at))
    saturation_time = sum(s.end - s.start + (t[1] - t[0]) for s in r.saturations)
    return {"departure_kmh": worst / KMH, "rejoin_departure_kmh": worst_rejoin / KMH,
            "saturation_s": float(saturation_time)}


def check_run(result: SimulationResult, cycle: Cycle, params, *, replay: bool = True) -> RunCheck:
    """The properties of one inverse run (see the module docstring).

    Parameters
    ----------
    result : the inverse result (``simulate_inverse`` or the compiled path).
    cycle : the cycle as given (its end decides whether the run must end at rest).
    params : the power-train parameters the run used.
    replay : also replay the step means open loop into the forward model (the slow part).
    """
    model = result.stats.get("model", "?")
    check = RunCheck(model=model, cycle=cycle.name)
    _check_inputs(result, params, check.findings)
    check.figures.update(_check_chatter(result, check.findings))
    rejoin = result.stats.get("rejoin_time", 2.0)
    check.figures.update(_check_departure(result, rejoin, check.findings))
    tracking = result.stats.get("tracking")
    check.figures["band_excess_kmh"] = (tracking.max_excess / KMH) if tracking is not None else 0.0
    if cycle.speed[-1] == 0.0:
        if result.v_ref[-1] > AT_REST or result.v[-1] > AT_REST:
            check.findings.append(Finding("rest", f"the run ends at {result.v[-1] / KMH:.2f} km/h (reference "
                                                  f"{result.v_ref[-1] / KMH:.2f} km/h), not at rest", float(result.t[-1])))
    else:
        check.notes.append(f"the cycle ends moving at {cycle.speed[-1] / KMH:.1f} km/h")
    if replay and entry_for(params).forward_stepper is not None:
        try:
            v_fwd = replay_forward(result, params)
        except ValueError as exc:          # an input the forward model (and FMU) rejects
            check.findings.append(Finding("round_trip", f"the forward model rejects the step means: {exc}"))
            return check
        gap = np.abs(v_fwd - result.v)
        check.figures["round_trip_kmh"] = float(np.max(gap)) / KMH
        n, at = _first(gap > ROUND_TRIP, result.t)
        if n:
            check.findings.append(Finding("round_trip", f"the open-loop replay of the step means leaves the inverse "
                                                        f"speed by up to {check.figures['round_trip_kmh']:.2f} km/h "
                                                        f"(bound {ROUND_TRIP / KMH:.1f} km/h)", at))
    elif replay:
        check.notes.append(f"no forward stepper for model {model}: round trip not checked")
    return check
