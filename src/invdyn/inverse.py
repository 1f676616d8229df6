"""Inverse dynamic simulation of a power train over a drive cycle.

The implicit driver turns the cycle into a smooth desired speed v_d. The power train is
hybrid; in each phase one mode of the model definition is inverted, with the code that
``python -m invdyn.codegen`` generated from it (:mod:`invdyn.inversion`), and the whole
state is carried across every switch:

* THROTTLE: the throttle is the input that keeps v = y (SP ``traction``: relative degree 2,
  no zero dynamics; FP ``traction``: relative degree 3, the zero dynamics of the driveshaft are
  stepped along the grid; FP ``launch``: clutch slipping with the engine at idle).
* BRAKE: required throttle below the closed throttle. The throttle is held closed (the idle
  area in neutral), the brake force is the input, the other states are the zero dynamics. It
  ends when the brake force reaches zero, where the states are those the throttle mode needs,
  so nothing jumps.
* SATURATED: required throttle above wide open. The throttle is clamped, the model runs
  forward with the achieved speed (its compiled forward step, the forward FMU's), and the run
  is reported.
* CLOSED: the same at the other end. Right after a brake release the throttle would have to
  close beyond closed (the manifold pressure, drawn down by the closed throttle, rises even
  there, or the engine brakes harder than the cycle asks), and the brake would have to push:
  neither input can follow. The throttle stays closed with the brake off, the model runs
  forward and the interval is reported as a saturation; at every grid point the throttle,
  then the brake, are tried again. (Without this the inverse switched between brake and
  throttle every few hundredths of a second, restarting a blend each time, and drifted off the
  reference.)

Gear changes happen on the grid (a sampled gear selector, shared with the forward driver).
Where a gear change, a clutch lock-up or a saturation leaves the vehicle off the reference
(its output derivatives xi differ from those of y), the reference becomes v_d plus a blend
e(t) = p(t - t0) S((t - t0) / T), p the Taylor polynomial of the mismatch, S the driver's
smooth step: it starts at the achieved state and returns onto v_d after the rejoin time T
with all derivatives continuous; the inversion then follows that blend.

The algorithm is written once, compiled, in :mod:`invdyn.engine` (how each phase is stepped
and where it ends); ``python -m invdyn.codegen`` instantiates it per model in
``generated/<model>_engine.py``. This module prepares what it runs on (the grid, the smoothed
cycle and road grade with their derivatives, the parameter rows) and assembles the
:class:`SimulationResult` of one run (:func:`simulate_inverse`) or the figures of a batch of
parameter sets, run in parallel (:func:`simulate_inverse_batch`, the sweeps' path).
"""
from __future__ import annotations

import importlib
import time as _time
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from . import sp
from .cycles import Cycle, rest_notes, with_rest_at_ends
from .driver import MAX_ORDER, ImplicitDriver, smooth_step_down, smoothed_grade
from .engine import CASE_FIGURES, CLOSED, COUNTS, MAX_EVENTS, OK, SATURATED, TRACE_ROWS
from .forward_kernel import param_vector
from .hybrid import rules_for
from .modeldef import CLUTCH_STATES
from .results import Interval, SimulationResult, fuel_per_100km
from .tracking import EXCESS_EPS, band_report, tolerance_band

#: columns of the smooth step's table (engine._smooth: cubic Hermite between them; error about
#: h^4 |S^(k+4)| / 384: at 4001 columns measured up to 1.6e-9 of the third derivative's range,
#: 256 times less at 16001; tests/test_engine.py)
SMOOTH_TABLE_POINTS = 16001
#: [m/s] the most a rejoin's blend from closed throttle may take the reference from the smoothed
#: cycle, unless it starts farther (the property checker's bound on a rejoin's departure,
#: invdyn.properties.REJOIN_DEPARTURE). Matching the closed throttle's y^(r) of a driveline that
#: shuffles (FP, first gear: a third derivative of the speed up to 70 m/s4) gave blends that
#: overshot the cycle by 5 km/h; such a rejoin is refused and the clamped phase goes on,
#: reported, to the next grid point
MAX_REJOIN_DEPARTURE = 2.0 / 3.6


@lru_cache(maxsize=None)
def smooth_table(order: int) -> np.ndarray:
    """S^(k)(x) of the driver's smooth step for k = 0 .. order + 1 at x = j / (points - 1)
    (read-only: shared by every run)."""
    x = np.linspace(0.0, 1.0, SMOOTH_TABLE_POINTS)
    table = np.ascontiguousarray([smooth_step_down(x, k) for k in range(order + 2)])
    table.flags.writeable = False
    return table


class InverseGrid:
    """What every case on one cycle shares: the grid, the smoothed cycle and road grade on it
    with their derivatives (rows 0 .. R + 2 for the engine's Hermite interpolation), the cycle's
    gears if it prescribes them, the tolerance band and the smooth step's table."""

    def __init__(self, cycle: Cycle, a: float, dt: float, order: int):
        if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
            raise ValueError(f"dt must be in (0, 1] s, got {dt}")
        self.cycle, self.a, self.dt = cycle, a, dt
        cyc = self.lead_cycle = with_rest_at_ends(cycle, a)
        n = int(np.floor(cyc.time[-1] / dt + 1e-9)) + 1
        self.t = np.arange(n) * dt
        rows = min(order + 2, MAX_ORDER)        # the driver's derivatives go to MAX_ORDER
        self.VD = np.ascontiguousarray(ImplicitDriver(cyc.time, cyc.speed, a).derivatives(self.t, rows))
        self.grade = smoothed_grade(cyc, a)
        # a level road is one column (the engine reads a constant grade without interpolating)
        self.G = (np.ascontiguousarray(self.grade.derivatives(self.t, rows)) if self.grade is not None
                  else np.zeros((rows + 1, 1)))
        self.road_grade = np.broadcast_to(self.G[0], self.t.shape)
        gears = cyc.gear_at(self.t)
        self.prescribed = np.zeros(0, dtype=np.int64) if gears is None else np.asarray(gears, dtype=np.int64)
        self.lower, self.upper = tolerance_band(cyc, self.t)
        self.ST = smooth_table(order)


def _checked(rules, rejoin_time, substeps) -> float:
    """The rejoin time [s] (default: the model's), after checking it and the sub-steps."""
    rejoin_time = rules.rejoin_time if rejoin_time is None else float(rejoin_time)
    if not (np.isfinite(rejoin_time) and rejoin_time > 0.0):
        raise ValueError(f"rejoin_time must be positive, got {rejoin_time}")
    if not (int(substeps) == substeps and substeps >= 2 and substeps % 2 == 0):
        raise ValueError(f"substeps must be an even integer >= 2, got {substeps}")
    return rejoin_time


def _grid_for(cycle, a, dt, gen, grid):
    if grid is None:
        return InverseGrid(cycle, a, dt, gen.R)
    if grid.cycle is not cycle or grid.a != a or grid.dt != dt or grid.ST.shape[0] < gen.R + 2:
        raise ValueError("grid was prepared for another cycle, a, dt or model")
    return grid


def _driver_wish(rules, grid, params):
    """Where the driver wants drive (from v_d, not a blend: a blend is the vehicle's way back
    onto v_d), and where he brakes to a stop; stopped, the brake holds the vehicle on any grade."""
    vd, vd1 = grid.VD[0], grid.VD[1]
    wants = rules.hybrid.wheel_force(vd, vd1, np.where(vd > sp.STOP_SPEED, grid.road_grade, 0.0), params) > 0.0
    return wants, sp.brakes_to_a_stop(wants, vd, grid.dt)


def _case_arrays(gen, rules, P):
    """The engine's arrays of one parameter set: the parameter rows of the inverse and forward
    modules, the total drive ratio and shift speeds [km/h] per gear, the idle point and the
    state at rest."""
    ratios = np.asarray(P.gear_ratios, dtype=float) * P.final_drive_ratio
    # one gear has no shift speeds; the compiled selector still takes an array
    ups = np.asarray(P.upshift_speeds, dtype=float) if P.n_gears > 1 else np.full(1, np.inf)
    downs = np.asarray(P.downshift_speeds, dtype=float) if P.n_gears > 1 else np.full(1, -np.inf)
    start = rules.initial_state()
    return (param_vector(P, gen.inv), param_vector(P, gen.fwd), ratios, ups, downs,
            np.array([rules.omega_idle, rules.p_idle, rules.A_idle]),
            np.array([start[name] for name in gen.inv.STATES], dtype=float))


def simulate_inverse(cycle: Cycle, params=None, *, a: float = 5.0, dt: float = 0.1,
                     rejoin_time: float | None = None, substeps: int = 2,
                     grid: InverseGrid | None = None) -> SimulationResult:
    """Inverse dynamic simulation of a power train over ``cycle``, on its compiled hybrid
    inverse (:mod:`invdyn.engine`).

    Parameters
    ----------
    cycle : the drive cycle; its gears, if it prescribes them, replace the selector.
    params : power-train parameters; their type picks the model (``SPParams``: stiff,
        ``FPParams``: flexible driveshaft). Default: the stiff sedan.
    a : tracking time constant of the implicit driver. [s]
    dt : output grid step. [s]
    rejoin_time : the blends' duration (default: the model's). [s]
    substeps : exponential Rosenbrock sub-steps of the brake phases' zero dynamics per grid
        step (even). At 2, FP's fuel on NEDC and FTP-75 is within 4e-6 of 16 sub-steps'.
    grid : a prepared :class:`InverseGrid` of this cycle, a and dt.
    """
    started = _time.perf_counter()
    params = sp.SPParams() if params is None else params
    rules = rules_for(params)
    model = rules.model
    gen = importlib.import_module(model.engine)
    rejoin_time = _checked(rules, rejoin_time, substeps)
    grid = _grid_for(cycle, a, dt, gen, grid)
    sp.check_prescribed_gears(grid.lead_cycle, params)
    pp, pf, ratios, ups, downs, idle, x0 = _case_arrays(gen, rules, params)
    n = len(grid.t)
    wants, stopping = _driver_wish(rules, grid, params)
    trace = np.zeros((len(TRACE_ROWS), n))
    X = np.zeros((gen.N_STATES, n))
    integ = np.zeros((2, n))
    events = np.zeros((MAX_EVENTS, 2))
    counts = np.zeros(len(COUNTS), dtype=np.int64)
    flag = gen.run_case(
        pp, pf, ratios, ups, downs, int(params.n_gears), idle, x0, dt, grid.VD, grid.G, grid.ST, grid.prescribed,
        wants, stopping, rejoin_time, int(substeps), MAX_REJOIN_DEPARTURE, trace, X, integ, events, counts)[0]
    if flag != OK:
        raise RuntimeError(f"inverse simulation of {model.name} on {cycle.name} made no progress or reached a "
                           f"non-finite state")
    phase, gear = trace[0].astype(int), trace[1].astype(int)
    x = {name: X[i] for i, name in enumerate(gen.inv.STATES)}
    ratio = np.where(gear > 0, ratios[np.maximum(gear, 1) - 1], 0.0)
    t = grid.t
    v, A_eff, brake_force, accel, fuel_rate = x["v"], trace[3], trace[4], trace[5], trace[6]
    omega_e = np.asarray(rules.engine_speed(x, ratio), dtype=float)
    F_wheel = np.where(gear > 0, rules.hybrid.wheel_force(v, accel, grid.road_grade, params) + brake_force, 0.0)
    fuel_mass = np.concatenate([[0.0], np.cumsum(0.5 * (fuel_rate[1:] + fuel_rate[:-1]) * dt)])
    distance = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    hold = {name: np.concatenate([integ[j, :-1] / dt, values[-1:]]) for j, (name, values) in
            enumerate((("A_eff", A_eff), ("brake_force", brake_force)))}
    clamped = (phase == SATURATED) | (phase == CLOSED)
    saturations = saturation_intervals(t, np.abs(v - grid.VD[0]), clamped)
    notes = rest_notes(grid.lead_cycle, a)
    tracking = band_report(t, v, grid.lower, grid.upper)
    notes.append("tracking: " + tracking.summary())
    if saturations:
        worst = max(s.max_deviation for s in saturations)
        n_closed = int(np.sum(phase == CLOSED))
        notes.append(f"throttle saturated at wide open in {len(saturations)} interval(s), largest speed deviation "
                     f"{worst * 3.6:.2f} km/h" + (f" ({n_closed * dt:.1f} s of it at closed throttle with the brake "
                                                  f"off: neither could follow)" if n_closed else ""))
    ev = events[: int(counts[COUNTS.index("events")])]
    locked = trace[TRACE_ROWS.index("clutch")] == CLUTCH_STATES.index("locked")
    closed_area = np.where(locked, params.throttle_area_min, rules.A_idle)
    names = ("throttle", "brake", "saturated", "closed")
    stats = {"engine": "compiled", "model": model.name, "grid_points": n, "rejoin_time": rejoin_time,
             "solver": f"compiled hybrid inverse (invdyn.engine): exponential steps of the zero dynamics, "
                       f"{substeps} Rosenbrock sub-steps per grid step in brake phases, the compiled forward step "
                       f"in clamped phases",
             **{name: int(value) for name, value in zip(COUNTS, counts) if name != "events"},
             # steps of every kind, and rate evaluations (two per exponential step)
             "ode_steps": int(counts[1] + counts[2]), "ode_rhs_evaluations": int(2 * counts[1] + counts[5]),
             "lockup_times": [float(tt) for kind, tt in ev if kind == 1],
             "slip_times": [float(tt) for kind, tt in ev if kind == 2],
             "rejoins": [(float(tt), float(tt) + rejoin_time) for kind, tt in ev if kind == 3],
             "modes": {name: int(np.sum(phase == j)) for j, name in enumerate(names)},
             "switch_steps": np.flatnonzero(trace[TRACE_ROWS.index("parts"), :-1] > 1),
             "closed_area": closed_area, "tracking": tracking}
    result = SimulationResult(t=t.copy(), v_ref=grid.VD[0].copy(), v=v, A_eff=A_eff, brake_force=brake_force,
                              gear=gear, omega_e=omega_e, p_i=x["p_i"], F_wheel=F_wheel, fuel_rate=fuel_rate,
                              fuel_mass=fuel_mass, distance=distance, theta_d=x.get("theta_d"),
                              A_eff_hold=hold["A_eff"], brake_force_hold=hold["brake_force"],
                              road_grade=grid.road_grade.copy(),
                              road_grade_hold=grid.grade.step_means(t) if grid.grade is not None else np.zeros(n),
                              saturations=saturations, notes=notes, stats=stats)
    stats["wall_time"] = _time.perf_counter() - started
    return result


def saturation_intervals(t, deviation, clamped) -> list:
    """The saturation records: runs of consecutive clamped grid points, each with its largest
    |v - v_d| (``deviation``)."""
    idx = np.flatnonzero(clamped)
    if not len(idx):
        return []
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    return [Interval(float(t[r[0]]), float(t[r[-1]]), float(deviation[r].max())) for r in runs]


@dataclass
class BatchResult:
    """Per-case figures of :func:`simulate_inverse_batch` (arrays over the cases; NaN where a
    case has none, with its reason in ``errors``).

    Attributes
    ----------
    fuel_mass : fuel burnt over the cycle [kg]
    distance : distance travelled [m]
    fuel_l_per_100km : fuel consumption [L/100 km]
    max_deviation : largest |v - v_cycle| on the grid [m/s]
    band_excess : largest distance beyond the cycle's tolerance band, 0 inside [m/s]
    saturation_time : time with the throttle clamped (wide open, or closed with the brake off) [s]
    brake_points : grid points in brake phases
    errors : per case, None or the one-line reason it has no result
    wall_time : seconds for the whole batch [s]
    case_time : the batch's time shared out over its cases [s]
    """

    fuel_mass: np.ndarray
    distance: np.ndarray
    fuel_l_per_100km: np.ndarray
    max_deviation: np.ndarray
    band_excess: np.ndarray
    saturation_time: np.ndarray
    brake_points: np.ndarray
    errors: list
    wall_time: float
    case_time: np.ndarray


def simulate_inverse_batch(cycle: Cycle, params: list, *, a: float = 5.0, dt: float = 0.1,
                           rejoin_time: float | None = None, substeps: int = 2,
                           grid: InverseGrid | None = None) -> BatchResult:
    """The inverse of many parameter sets of one power train over ``cycle``, the cases in
    parallel on numba's threads (:func:`set_threads`): the figures of :func:`simulate_inverse`
    without its traces, from the same compiled hybrid inverse (``run_cases``).

    Parameters are those of :func:`simulate_inverse`; ``params`` is a list of one model's
    parameter sets (``rejoin_time`` default: the model's). A set that cannot run (an invalid
    idle point, gears the cycle's prescribed ones do not fit) gets its reason in ``errors``.
    """
    started = _time.perf_counter()
    n = len(params)
    kinds = {type(P) for P in params}
    if len(kinds) > 1:
        raise TypeError(f"a batch takes one model's parameters, got {', '.join(sorted(k.__name__ for k in kinds))}")
    nan = np.full(n, np.nan)
    result = BatchResult(nan.copy(), nan.copy(), nan.copy(), nan.copy(), nan.copy(), nan.copy(),
                         np.zeros(n, dtype=np.int64), [None] * n, 0.0, np.zeros(n))
    if not n:
        return result
    rules0 = rules_for(params[0])
    gen = importlib.import_module(rules0.model.engine)
    rejoin_time = _checked(rules0, rejoin_time, substeps)
    grid = _grid_for(cycle, a, dt, gen, grid)
    # per runnable case: _case_arrays' arrays, then _driver_wish's
    cases = {name: [] for name in ("pp", "pf", "ratios", "ups", "downs", "idle", "x0", "wants", "stopping")}
    good = []
    for i, P in enumerate(params):
        try:
            rules = rules_for(P)
            sp.check_prescribed_gears(grid.lead_cycle, P)
            for rows, value in zip(cases.values(), _case_arrays(gen, rules, P) + _driver_wish(rules, grid, P)):
                rows.append(value)
            good.append(i)
        except ValueError as exc:
            result.errors[i] = str(exc).splitlines()[0]
    if good:
        n_gears = np.array([len(r) for r in cases["ratios"]], dtype=np.int64)
        # the gear arrays padded to the most gears (ups/downs: no shift beyond the last gear)
        gears = [np.full((len(good), n_gears.max()), fill) for fill in (0.0, np.inf, -np.inf)]
        for table, name in zip(gears, ("ratios", "ups", "downs")):
            for j, values in enumerate(cases[name]):
                table[j, : len(values)] = values
        pp, pf, idle, x0, wants, stopping = (np.array(cases[name]) for name in
                                             ("pp", "pf", "idle", "x0", "wants", "stopping"))
        figures = np.zeros((len(good), len(CASE_FIGURES)))
        vc = grid.lead_cycle.speed_at(grid.t)
        gen.run_cases(pp, pf, *gears, n_gears, idle, x0, dt, grid.VD, grid.G, grid.ST, grid.prescribed, wants,
                      stopping, rejoin_time, int(substeps), MAX_REJOIN_DEPARTURE, vc, grid.lower, grid.upper, figures)
        col = {name: figures[:, j] for j, name in enumerate(CASE_FIGURES)}
        for j, i in enumerate(good):
            if col["flag"][j] != OK:
                result.errors[i] = "the inverse made no progress or reached a non-finite state"
                continue
            result.fuel_mass[i], result.distance[i] = col["fuel"][j], col["distance"][j]
            result.fuel_l_per_100km[i] = fuel_per_100km(col["fuel"][j], col["distance"][j], params[i].fuel_density)
            result.max_deviation[i] = col["cycle_deviation"][j]
            excess = col["band_excess"][j]
            result.band_excess[i] = excess if excess > EXCESS_EPS else 0.0
            result.saturation_time[i] = col["clamped_points"][j] * dt
            result.brake_points[i] = int(col["brake_points"][j])
    result.wall_time = _time.perf_counter() - started
    result.case_time[:] = result.wall_time / n
    return result


def set_threads(n: int | None):
    """Threads of :func:`simulate_inverse_batch` (numba's thread pool; None: all it has)."""
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None
                          else max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
