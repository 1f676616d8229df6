"""Design-space sweeps: many cases (parameter sets x cycles), one row of figures per case.

A *case* is a model (SP or FP), a cycle, a method (inverse or forward) and the values of the
swept parameters (any field of the model's parameter dataclass, plus the driver parameters
``a`` for the inverse method and ``kp, ki, kd, brake_gain`` for the forward PID driver);
everything not swept keeps its default. :func:`run_chunk` computes the rows of a list of cases
and is the unit of work everywhere: in this process (the default), or on a Dask distributed
cluster (``scheduler=``). Inverse cases go through the compiled hybrid inverse's batch
(:func:`invdyn.inverse.simulate_inverse_batch`) grouped by model, cycle, ``a`` and ``dt``;
forward cases run solo.

Rows are appended to the output CSV as chunks finish (flushed and fsynced), so an interrupted
sweep keeps what it finished; ``resume=True`` reads the file back and computes only the cases
whose ``case_id`` is missing. A case's id is a hash of what defines it (model, cycle, method,
swept values, dt), so it survives reordering and extending the grid.
"""
from __future__ import annotations

import csv
import hashlib
import importlib
import io
import itertools
import json
import math
import os
import time as _time
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path

import numpy as np

from .cycles import load_cycle, with_rest_at_ends
from .inverse import InverseGrid, set_threads, simulate_inverse, simulate_inverse_batch
from .registry import POWERTRAINS, REGISTRY
from .results import co2_per_km, fuel_per_100km
from .tracking import check_tracking

KMH = 1 / 3.6

#: the models a sweep runs, by name: the power trains of the registry (their parameter types)
MODELS = {name: REGISTRY[name].params for name in POWERTRAINS}
METHODS = ("inverse", "forward")
#: Driver parameters a case may set besides the model's: name -> (unit, description, default, methods)
DRIVER_PARAMS = {
    "a": ("s", "tracking time constant of the implicit driver (inverse method; also the rest lead-in)", 5.0,
          ("inverse", "forward")),
    "kp": ("m2/(m/s)", "PID proportional gain on the speed error (forward method)", 8e-5, ("forward",)),
    "ki": ("m2/m", "PID integral gain (forward method)", 1e-6, ("forward",)),
    "kd": ("m2/(m/s2)", "PID derivative gain (forward method)", 0.0, ("forward",)),
    "brake_gain": ("N/m2", "brake force per unit of negative throttle demand (forward method)", 2.0e7, ("forward",)),
}
RESULT_FIELDS = ("fuel_l_per_100km", "co2_g_per_km", "max_tracking_error_kmh", "band_excess_kmh",
                 "saturation_time_s", "engine", "status", "run_time_s")
TIMING_FIELDS = ("run_time_s",)


class SweepError(ValueError):
    """Bad sweep input (a one-line message for the command line)."""


# ----------------------------------------------------------------------------- parameters
def model_fields(model: str) -> dict:
    try:
        return {f.name: f for f in fields(MODELS[model])}
    except KeyError:
        raise SweepError(f"unknown model {model!r}; known: {', '.join(MODELS)}") from None


def parameter_table(model: str = "SP") -> list[tuple]:
    """(name, unit, default, min, max, description) of every settable parameter of ``model``."""
    rows = []
    for f in model_fields(model).values():
        m = f.metadata
        rows.append((f.name, m.get("unit", ""), f.default, m.get("min"), m.get("max"), m.get("description", "")))
    for name, (unit, doc, default, methods) in DRIVER_PARAMS.items():
        rows.append((name, unit, default, None, None, f"driver: {doc}"))
    return rows


def parse_value(model: str, name: str, text: str):
    """A parameter value from text: float, or a comma-separated tuple for tuple fields."""
    known = model_fields(model)
    if name not in known and name not in DRIVER_PARAMS:
        raise SweepError(f"unknown parameter {name!r} for model {model}; `invdyn params --model {model}` lists them")
    text = str(text).strip()
    try:
        if name in known and isinstance(known[name].default, tuple):
            return tuple(float(x) for x in text.replace(" ", ",").split(",") if x)
        return float(text)
    except ValueError:
        raise SweepError(f"parameter {name}: {text!r} is not a number") from None


def parse_settings(model: str, pairs) -> dict:
    """``name=value`` pairs (SI units as in the parameter dataclass; tuples comma separated)."""
    out = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not text.strip():
            raise SweepError(f"expected NAME=VALUE, got {pair!r}")
        out[name.strip()] = parse_value(model, name.strip(), text)
    return out


def build(model: str, values: dict):
    """(model parameters, driver settings) from swept values; validates (SweepError)."""
    known = model_fields(model)
    changes = {k: v for k, v in values.items() if k in known}
    driver = {k: float(values.get(k, DRIVER_PARAMS[k][2])) for k in DRIVER_PARAMS}
    try:
        params = MODELS[model](**changes)
    except (ValueError, TypeError) as exc:
        raise SweepError(str(exc)) from None
    if not (math.isfinite(driver["a"]) and driver["a"] > 0):
        raise SweepError(f"a must be a positive number of seconds, got {driver['a']}")
    return params, driver


def parse_grid_spec(model: str, spec: str) -> tuple[str, list]:
    """``name=v1,v2,...`` or ``name=start:stop:count`` (linspace); tuple fields: ``name=1,2;3,4``."""
    name, sep, text = spec.partition("=")
    name = name.strip()
    if not sep or not text.strip():
        raise SweepError(f"grid axis: expected NAME=VALUES, got {spec!r}")
    known = model_fields(model)
    is_tuple = name in known and isinstance(known[name].default, tuple)
    text = text.strip()
    if is_tuple:
        values = [parse_value(model, name, part) for part in text.split(";") if part.strip()]
    elif text.count(":") == 2:
        lo, hi, count = text.split(":")
        try:
            lo, hi, count = float(lo), float(hi), int(count)
        except ValueError:
            raise SweepError(f"grid axis {name}: {text!r} is not START:STOP:COUNT") from None
        if count < 1:
            raise SweepError(f"grid axis {name}: COUNT must be at least 1")
        parse_value(model, name, str(lo))
        values = [float(f"{x:.12g}") for x in np.linspace(lo, hi, count)]   # 3.9, not 3.9000000000000004
    else:
        values = [parse_value(model, name, part) for part in text.split(",") if part.strip()]
    if not values:
        raise SweepError(f"grid axis {name}: no values")
    if name in known and not is_tuple:     # a grid is known in full: refuse it before any case runs
        meta = known[name].metadata
        lo, hi = meta.get("min"), meta.get("max")
        bad = [x for x in values if (lo is not None and x < lo) or (hi is not None and x > hi)]
        if bad:
            raise SweepError(f"grid axis {name}: {bad[0]:g} {meta.get('unit', '')} is outside its range [{lo}, {hi}]")
    return name, values


# ----------------------------------------------------------------------------- cases
@dataclass(frozen=True)
class Case:
    """One simulation of a sweep."""

    index: int
    model: str
    cycle: str
    method: str
    values: tuple          # ((name, value), ...) in the sweep's column order
    dt: float = 0.1

    @property
    def case_id(self) -> str:
        key = json.dumps([self.model, self.cycle, self.method, [[k, v] for k, v in sorted(self.values)], self.dt])
        return hashlib.sha1(key.encode()).hexdigest()[:16]

    def settings(self) -> dict:
        return dict(self.values)


def grid_cases(model: str, cycles, method: str, axes: list[tuple[str, list]], dt: float = 0.1) -> list[Case]:
    """The cartesian product of the grid axes, for every cycle."""
    _check(model, method, cycles)
    names = [n for n, _ in axes]
    if len(set(names)) != len(names):
        raise SweepError("a parameter appears twice in the grid")
    cases = []
    for cycle in cycles:
        for combo in itertools.product(*[vals for _, vals in axes]):
            cases.append(Case(len(cases), model, cycle, method, tuple(zip(names, combo)), dt))
    return cases


def csv_cases(model: str, cycles, method: str, path, dt: float = 0.1) -> list[Case]:
    """Cases from a CSV file: one column per parameter; a ``cycle`` column (optional) picks the
    cycle per row, else every row runs on every cycle given."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise SweepError(f"cases file {path}: {exc.strerror}") from None
    reader = csv.DictReader(line for line in io.StringIO(text) if line.strip() and not line.startswith("#"))
    if not reader.fieldnames:
        raise SweepError(f"cases file {path}: no header line")
    names = [n.strip() for n in reader.fieldnames if n.strip() and n.strip() != "cycle"]
    cases = []
    for number, row in enumerate(reader, start=2):
        try:
            values = tuple((n, parse_value(model, n, row[n])) for n in names)
        except SweepError as exc:
            raise SweepError(f"cases file {path}, row {number}: {exc}") from None
        except (KeyError, AttributeError):
            raise SweepError(f"cases file {path}, row {number}: missing values") from None
        row_cycles = [row["cycle"].strip()] if row.get("cycle") else cycles
        if not row_cycles:
            raise SweepError(f"cases file {path}, row {number}: no cycle (give --cycle or a cycle column)")
        for cycle in row_cycles:
            cases.append(Case(len(cases), model, cycle, method, values, dt))
    if not cases:
        raise SweepError(f"cases file {path}: no cases")
    _check(model, method, {c.cycle for c in cases})
    return cases


def _check(model, method, cycles):
    model_fields(model)
    if method not in METHODS:
        raise SweepError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    for cycle in cycles:
        try:
            _cycle(cycle)          # a bad cycle is an error before anything runs
        except ValueError as exc:  # CycleError
            raise SweepError(str(exc)) from None


@lru_cache(maxsize=32)
def _cycle(name):
    return load_cycle(name)


@lru_cache(maxsize=16)
def _grid(model, cycle_name, a, dt):
    gen = importlib.import_module(REGISTRY[model].definition.engine)
    return InverseGrid(_cycle(cycle_name), a, dt, gen.R)


# ----------------------------------------------------------------------------- one case
def figures(result, cycle, params, a: float) -> dict:
    """The row figures of one solo simulation result."""
    cyc = with_rest_at_ends(cycle, a)
    dev = float(np.max(np.abs(result.v - cyc.speed_at(result.t))))
    tracking = result.stats.get("tracking") or check_tracking(cyc, result.t, result.v)
    dt = float(result.t[1] - result.t[0])
    if "modes" in result.stats:       # clamped: wide open, or closed with the brake off (as the batch's)
        sat = (result.stats["modes"].get("saturated", 0) + result.stats["modes"].get("closed", 0)) * dt
    else:
        sat = float(np.sum(result.A_eff >= params.throttle_area_max * (1 - 1e-9))) * dt
    fuel, dist = float(result.fuel_mass[-1]), float(result.distance[-1])
    return {"fuel_l_per_100km": fuel_per_100km(fuel, dist, params.fuel_density),
            "co2_g_per_km": co2_per_km(fuel, dist),
            "max_tracking_error_kmh": dev / KMH, "band_excess_kmh": tracking.max_excess / KMH,
            "saturation_time_s": sat}


def simulate_case(case: Case):
    """Solo simulation of one case: (result, params, driver settings)."""
    from .forward_pid import PIDDriver, simulate_forward_pid
    params, drv = build(case.model, case.settings())
    cycle = _cycle(case.cycle)
    if case.method == "inverse":
        result = simulate_inverse(cycle, params, a=drv["a"], dt=case.dt)
    else:
        pid = PIDDriver(kp=drv["kp"], ki=drv["ki"], kd=drv["kd"], brake_gain=drv["brake_gain"])
        result = simulate_forward_pid(cycle, params, pid, dt=case.dt, lead_in=drv["a"])
    return result, params, drv


def _row(case: Case, figs: dict, engine: str, status: str, run_time: float) -> dict:
    row = {"case_id": case.case_id, "case": case.index, "model": case.model, "cycle": case.cycle, "method": case.method}
    for name, value in case.values:
        row[name] = value
    nan = float("nan")
    row.update({k: figs.get(k, nan) for k in RESULT_FIELDS[:5]})
    row.update(engine=engine, status=status, run_time_s=run_time)
    return row


def _solo_row(case: Case) -> dict:
    started = _time.perf_counter()
    try:
        result, params, drv = simulate_case(case)
        figs = figures(result, _cycle(case.cycle), params, drv["a"])
        status = "ok"
    except (ValueError, RuntimeError, ZeroDivisionError) as exc:
        figs, status = {}, "error: " + str(exc).splitlines()[0]
    return _row(case, figs, "solo", status, _time.perf_counter() - started)


def run_chunk(cases: list, engine: str = "auto", threads: int | None = None) -> list[dict]:
    """Rows for ``cases``: inverse cases through the batch (``engine`` ``auto`` or ``batch``),
    forward cases (and every case with ``engine="solo"``) one solo simulation per case.

    Pure: the same cases give the same rows (timing aside) wherever and however chunked.
    ``threads`` limits the batch's threads (Dask workers: 1 each).
    """
    rows = {}
    batchable = [c for c in cases if _batchable(c, engine)]
    in_batch = {c.index for c in batchable}
    for c in cases:
        if c.index not in in_batch:
            rows[c.index] = _solo_row(c)
    groups = {}
    for c in batchable:
        groups.setdefault((c.model, c.cycle, float(c.settings().get("a", DRIVER_PARAMS["a"][2])), c.dt),
                          []).append(c)
    for (model, cycle_name, a, dt), group in groups.items():
        good, params = [], []
        for c in group:
            try:
                params.append(build(c.model, c.settings())[0])
                good.append(c)
            except SweepError as exc:
                rows[c.index] = _row(c, {}, "batch", "error: " + str(exc), 0.0)
        if not good:
            continue
        if threads is not None:
            set_threads(threads)
        res = simulate_inverse_batch(_cycle(cycle_name), params, a=a, dt=dt, grid=_grid(model, cycle_name, a, dt))
        for i, c in enumerate(good):
            fuel, dist = res.fuel_mass[i], res.distance[i]
            figs = {"fuel_l_per_100km": res.fuel_l_per_100km[i],
                    "co2_g_per_km": co2_per_km(fuel, dist) if dist > 0 else float("nan"),
                    "max_tracking_error_kmh": res.max_deviation[i] / KMH, "band_excess_kmh": res.band_excess[i] / KMH,
                    "saturation_time_s": res.saturation_time[i]}
            status = "ok" if res.errors[i] is None else "error: " + res.errors[i]
            rows[c.index] = _row(c, figs, "batch", status, float(res.case_time[i]))
    return [rows[c.index] for c in cases]


# ----------------------------------------------------------------------------- the output file
def columns(cases: list) -> list[str]:
    names = []
    for c in cases:
        for n, _ in c.values:
            if n not in names:
                names.append(n)
    return ["case_id", "case", "model", "cycle", "method", *names, *RESULT_FIELDS]


def _format(value) -> str:
    if isinstance(value, tuple):
        return " ".join(repr(float(v)) for v in value)
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def read_rows(path) -> tuple[list[str], list[dict]]:
    """Header and complete rows of a sweep CSV (a torn last line is ignored)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        return [], []
    rows = [dict(zip(header, r)) for r in reader if len(r) == len(header)]
    return header, rows


class _Writer:
    """Appends rows to the CSV, flushed and fsynced per chunk."""

    def __init__(self, path: Path, header: list[str], resume: bool):
        self.path, self.header = path, header
        if resume and path.exists() and path.stat().st_size:
            raw = path.read_bytes()
            if not raw.endswith(b"\n"):                    # a row torn by the interruption
                with open(path, "r+b") as fh:
                    fh.truncate(raw.rfind(b"\n") + 1)
            self.fh = open(path, "a", newline="", encoding="utf-8")
        else:
            self.fh = open(path, "w", newline="", encoding="utf-8")
            self.fh.write(",".join(header) + "\n")
            self._sync()
        self.csv = csv.writer(self.fh, lineterminator="\n")

    def write(self, rows):
        for row in rows:
            self.csv.writerow([_format(row.get(name, "")) for name in self.header])
        self._sync()

    def _sync(self):
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        self.fh.close()


@dataclass
class SweepSummary:
    path: Path
    total: int
    skipped: int
    computed: int
    wall_time: float
    rows: list

    @property
    def cases_per_minute(self) -> float:
        return self.computed / self.wall_time * 60.0 if self.wall_time > 0 else float("nan")


def _batchable(case, engine) -> bool:
    """Whether the batch runs the case: an inverse case of a power train (unless ``engine`` is
    ``solo``)."""
    return engine != "solo" and case.model in MODELS and case.method == "inverse"


def _chunks(cases, chunk_size, solo_chunk, engine="auto"):
    """Chunks that keep batchable groups together: batch cases in chunks of ``chunk_size``,
    solo cases in chunks of ``solo_chunk``."""
    batch = [c for c in cases if _batchable(c, engine)]
    solo = [c for c in cases if not _batchable(c, engine)]
    out = [batch[i:i + chunk_size] for i in range(0, len(batch), chunk_size)]
    out += [solo[i:i + solo_chunk] for i in range(0, len(solo), solo_chunk)]
    return out


def _local_rows(chunks, engine, workers):
    """Rows of each chunk in this machine: batch chunks in this process (the kernel uses every
    core), solo chunks on ``workers`` local processes when there are several of them."""
    solo = [c for c in chunks if c and not _batchable(c[0], engine)]
    batch = [c for c in chunks if c and _batchable(c[0], engine)]
    if workers <= 1 or len(solo) <= 1:
        for chunk in batch + solo:
            yield run_chunk(chunk, engine)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [pool.submit(run_chunk, chunk, engine) for chunk in solo]
        for chunk in batch:
            yield run_chunk(chunk, engine)
        for future in as_completed(futures):
            yield future.result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def run_sweep(cases: list, out, *, resume: bool = False, overwrite: bool = False, scheduler: str | None = None,
              workers: int = 2, chunk_size: int = 250, engine: str = "auto", progress: bool = True,
              on_chunk=None) -> SweepSummary:
    """Run ``cases`` and append one row per case to the CSV ``out``.

    Parameters
    ----------
    resume : continue a sweep in ``out``: cases whose id is already there are skipped.
    overwrite : replace an existing ``out`` (else an existing file is an error without ``resume``).
    scheduler : None: this machine without Dask (batch cases in this process, solo cases on
        ``workers`` local processes). ``"local"``: a Dask LocalCluster of ``workers`` processes
        started here. Else the address of a Dask scheduler (``tcp://host:8786``).
    workers : local processes (solo cases without Dask, or the LocalCluster).
    chunk_size : cases per unit of work (batch path); solo cases go one per unit.
    engine : ``auto`` (batch where possible), ``batch`` (same), ``solo`` (never batch).
    on_chunk : called with the number of rows written after each chunk (tests use it to
        interrupt a sweep).
    """
    out = Path(out)
    if engine not in ("auto", "batch", "solo"):
        raise SweepError(f"unknown engine {engine!r}; known: auto, batch, solo")
    if chunk_size < 1:
        raise SweepError("chunk size must be at least 1")
    header = columns(cases)
    done = set()
    if out.exists() and not overwrite:
        if not resume:
            raise SweepError(f"{out} exists: pass --resume to continue it or --overwrite to replace it")
        old_header, old_rows = read_rows(out)
        if old_header and old_header != header:
            raise SweepError(f"{out} was written by a different sweep (columns differ); use another --out")
        done = {r["case_id"] for r in old_rows}
    elif out.exists() and overwrite:
        resume = False
    todo = [c for c in cases if c.case_id not in done]
    started = _time.perf_counter()
    writer = _Writer(out, header, resume)
    bar = _progress(len(todo), progress)
    written = []
    try:
        chunks = _chunks(todo, chunk_size, 1, engine)
        source = (_local_rows(chunks, engine, workers) if scheduler is None
                  else _dask_rows(chunks, scheduler, workers, engine))
        for rows in source:
            writer.write(rows)
            written.extend(rows)
            bar.update(len(rows))
            if on_chunk:
                on_chunk(len(written))
    finally:
        writer.close()
        bar.close()
    return SweepSummary(out, len(cases), len(cases) - len(todo), len(written), _time.perf_counter() - started, written)


def _dask_rows(chunks, scheduler, workers, engine):
    """Rows of each chunk as it finishes on a Dask cluster."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:   # pragma: no cover
        raise SweepError("--scheduler needs Dask: pip install 'invdyn[cluster]' (dask[distributed])") from None
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepError(f"cannot connect to the Dask scheduler at {scheduler}: {exc}") from None
    try:
        futures = [client.submit(run_chunk, chunk, engine, 1, pure=False) for chunk in chunks if chunk]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for f in futures:
                f.cancel()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _progress(total, enabled):
    class _Null:
        def update(self, n):
            pass

        def close(self):
            pass

    if not enabled or total == 0:
        return _Null()
    try:
        from tqdm import tqdm
    except ImportError:    # pragma: no cover
        return _Null()
    return tqdm(total=total, unit="case", desc="sweep", smoothing=0.1)


# ----------------------------------------------------------------------------- report
def _float(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def swept_names(header: list[str]) -> list[str]:
    fixed = {"case_id", "case", "model", "cycle", "method", *RESULT_FIELDS}
    return [h for h in header if h not in fixed]


def load_results(path):
    """(header, rows) of a finished sweep CSV, rows sorted by case number, figures as floats."""
    header, rows = read_rows(path)
    if not header:
        raise SweepError(f"{path}: empty sweep file")
    for r in rows:
        for k in ("fuel_l_per_100km", "co2_g_per_km", "max_tracking_error_kmh", "band_excess_kmh",
                  "saturation_time_s", "run_time_s"):
            r[k] = _float(r.get(k))
        r["case"] = int(r["case"])
    rows.sort(key=lambda r: r["case"])
    return header, rows


def ranking(rows, top: int = 10) -> list[dict]:
    """The ``top`` cases with the lowest fuel consumption per cycle and method."""
    out = []
    groups = {}
    for r in rows:
        if math.isfinite(r["fuel_l_per_100km"]):
            groups.setdefault((r["cycle"], r["method"]), []).append(r)
    for key in sorted(groups):
        ranked = sorted(groups[key], key=lambda r: r["fuel_l_per_100km"])[:top]
        for rank, r in enumerate(ranked, start=1):
            out.append(dict(r, rank=rank))
    return out


def consistency(rows, header, rank_by: str, across: str) -> list[dict]:
    """Ranking of the values of ``rank_by`` by fuel, for each value of ``across`` and each
    combination of the other swept parameters (and cycle, method).

    Returns one entry per (cycle, method, other values) with ``orders`` (across value ->
    rank_by values best first, and their fuel) and ``consistent`` (the same order for every
    value of ``across``): the paper's consistency point (Table I).
    """
    names = swept_names(header)
    for n in (rank_by, across):
        if n not in names:
            raise SweepError(f"{n!r} is not a swept parameter of this sweep (swept: {', '.join(names)})")
    others = [n for n in names if n not in (rank_by, across)]
    groups = {}
    for r in rows:
        if not math.isfinite(r["fuel_l_per_100km"]):
            continue
        key = (r["cycle"], r["method"], tuple(r[n] for n in others))
        groups.setdefault(key, {}).setdefault(r[across], []).append((r[rank_by], r["fuel_l_per_100km"]))
    out = []
    for (cycle, method, other), by_across in sorted(groups.items()):
        orders = {}
        for av, pairs in sorted(by_across.items(), key=lambda kv: _float(kv[0])):
            orders[av] = sorted(pairs, key=lambda p: p[1])
        sequences = {tuple(v for v, _ in pairs) for pairs in orders.values()}
        out.append({"cycle": cycle, "method": method, "others": dict(zip(others, other)), "orders": orders,
                    "consistent": len(sequences) == 1})
    return out


def format_consistency(entries, rank_by, across, limit: int = 4) -> str:
    """Text of :func:`consistency`: the groups where the ranking changes first, then examples."""
    n_ok = sum(e["consistent"] for e in entries)
    lines = [f"ranking of {rank_by} by fuel (best first) across {across}: "
             f"consistent in {n_ok} of {len(entries)} group(s) of the other parameters"]
    shown = [e for e in entries if not e["consistent"]][:limit]
    shown += [e for e in entries if e["consistent"]][: max(1, limit - len(shown)) if n_ok else 0]
    for e in shown:
        other = ", ".join(f"{k}={v}" for k, v in e["others"].items())
        lines.append(f"  {e['cycle']} {e['method']}" + (f" [{other}]" if other else "") +
                     f": {'consistent' if e['consistent'] else 'NOT consistent'}")
        for av, pairs in e["orders"].items():
            order = " < ".join(f"{rank_by}={v} ({f:.4f})" for v, f in pairs)
            lines.append(f"    {across}={av}: {order}")
    if len(entries) > len(shown):
        lines.append(f"  ({len(entries) - len(shown)} more group(s) not shown)")
    return "\n".join(lines)


def write_report(path_csv, png=None, ranking_csv=None, rank_by=None, across=None) -> str:
    """PNG of fuel vs each swept parameter, a ranking CSV, and the text of the report."""
    header, rows = load_results(path_csv)
    names = swept_names(header)
    good = [r for r in rows if math.isfinite(r["fuel_l_per_100km"])]
    lines = [f"{len(rows)} cases, {len(good)} with results, {len(rows) - len(good)} without"]
    if good:
        best = min(good, key=lambda r: r["fuel_l_per_100km"])
        worst = max(good, key=lambda r: r["fuel_l_per_100km"])
        desc = lambda r: ", ".join(f"{n}={r[n]}" for n in names) + f" on {r['cycle']} ({r['method']})"
        lines.append(f"best  {best['fuel_l_per_100km']:.3f} L/100 km: {desc(best)}")
        lines.append(f"worst {worst['fuel_l_per_100km']:.3f} L/100 km: {desc(worst)}")
        n_solo = sum(r["engine"] == "solo" for r in rows)
        lines.append(f"engine: {len(rows) - n_solo} batch, {n_solo} solo")
    if ranking_csv:
        ranked = ranking(rows)
        with open(ranking_csv, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            cols = ["rank", "cycle", "method", *names, "fuel_l_per_100km", "co2_g_per_km", "max_tracking_error_kmh", "case_id"]
            w.writerow(cols)
            for r in ranked:
                w.writerow([_format(r[c]) if not isinstance(r[c], float) else f"{r[c]:.6g}" for c in cols])
        lines.append(f"wrote {ranking_csv}")
    if rank_by and across:
        lines.append(format_consistency(consistency(rows, header, rank_by, across), rank_by, across))
    if png and good:
        _plot_report(png, good, names, rank_by, across)
        lines.append(f"wrote {png}")
    return "\n".join(lines)


def _plot_report(png, rows, names, rank_by=None, across=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numeric = [n for n in names if all(math.isfinite(_float(r[n])) for r in rows)]
    panels = list(numeric) + (["consistency"] if rank_by and across else [])
    if not panels:
        panels = ["case"]
    ncol = min(3, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.8 * nrow), squeeze=False)
    fuel = np.array([r["fuel_l_per_100km"] for r in rows])
    groups = sorted({(r["cycle"], r["method"]) for r in rows})
    for ax, name in zip(axes.flat, panels):
        if name == "consistency":
            # the ranking made visible: mean fuel of each rank_by value above the best one,
            # per value of across (lines that keep their order = a consistent ranking)
            for av in sorted({r[across] for r in rows}, key=_float):
                sel = [r for r in rows if r[across] == av]
                xs = sorted({_float(r[rank_by]) for r in sel})
                ys = np.array([np.mean([r["fuel_l_per_100km"] for r in sel if _float(r[rank_by]) == x]) for x in xs])
                ax.plot(xs, ys - ys.min(), "o-", label=f"{across}={av}")
            ax.set_xlabel(rank_by)
            ax.set_ylabel("mean fuel above the best [L/100 km]")
            ax.set_title(f"ranking of {rank_by} for each {across}", fontsize=10)
            ax.legend(fontsize=7)
            continue
        for g in groups:
            sel = [i for i, r in enumerate(rows) if (r["cycle"], r["method"]) == g]
            x = np.array([_float(rows[i][name]) if name != "case" else rows[i]["case"] for i in sel])
            ax.scatter(x, fuel[sel], s=8, alpha=0.35, label=f"{g[0]} {g[1]}")
            ux = np.unique(x)
            if name != "case" and len(ux) <= 50:
                ax.plot(ux, [fuel[sel][x == u].mean() for u in ux], "k-", lw=1)
        ax.set_xlabel(name)
        ax.set_ylabel("fuel [L/100 km]")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
        if len(groups) > 1:
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"sweep: fuel vs swept parameters ({len(rows)} cases; line: mean over the others)")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
