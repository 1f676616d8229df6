"""Drive cycles: the built-in library and the CSV loader.

A drive cycle is a speed trace v_c(t), linear between its samples. This module knows
nothing of vehicles or models: it reads, checks and describes cycles.

CSV format (the contract in DESIGN.md): ``#`` comment lines and blank lines anywhere; then
a header line naming the columns; then one data row per sample.

- ``time``: time [s], strictly increasing.
- ``speed``: speed [km/h], or ``speed_mps``: speed [m/s] (exactly one of the two); finite
  and non-negative.
- ``gear`` (optional): the gear prescribed from this sample to the next (0 = neutral, the
  clutch disengaged), a whole number >= 0; where it is given the inverse and the forward
  driver follow it instead of the speed-based selector (the power-train model checks it
  against its gearbox: :func:`invdyn.sp.check_prescribed_gears`).
- ``grade`` [%] or ``altitude`` [m] (optional, at most one of the two): the road's grade
  (rise over run x 100, positive uphill) at each sample, linear in time between samples like
  the speed; or the altitude, from which the grade along the distance driven is derived
  (:func:`grade_from_altitude`: the slope of a least-squares line through the altitude over
  :data:`ALTITUDE_WINDOW` of distance and at least the neighbouring samples, not a difference
  of neighbouring samples, so that a logger's altitude noise does not become grade). Grades
  steeper than :data:`MAX_GRADE` are refused.
- Column names are matched case-insensitively after stripping white space; other columns
  are ignored. A UTF-8 byte-order mark is tolerated.

Every error found in a file is a :class:`CycleError` whose message starts with
``"<file>:<line>: "``.

Built-in cycles (:data:`BUILTIN`) are addressed by name; they live in the top-level
``cycles/`` folder of the repository, installed as the package ``invdyn.cycle_data``.
"""

from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

KMH = 1.0 / 3.6
"""One km/h. [m/s]"""

MPH = 0.44704
"""One mile per hour (exact by definition). [m/s]"""

TOL_KMH2 = 2.0 * KMH
"""Speed tolerance of the NEDC and WLTC, also the default for user cycles: 2 km/h. [m/s]"""

TOL_MPH2 = 2.0 * MPH
"""Speed tolerance of the EPA cycles (UDDS, FTP-75, HWFET, US06): 2 mph. [m/s]"""

TIME_TOLERANCE = 1.0
"""Time tolerance of all built-in cycles. [s]"""

MAX_GRADE = 30.0
"""Steepest grade a cycle may give, up or down: steeper than any public road. [%]"""

ALTITUDE_WINDOW = 100.0
"""Distance over which an altitude column is fitted to give the grade at a sample (centred on
it): long enough to average out a GPS logger's metre of altitude noise (1 m over 100 m is 1 %),
short enough for a road's grade changes. [m]"""


class CycleError(ValueError):
    """A drive cycle that cannot be read or used.

    When a line of a file is at fault, the message starts with ``"<file>:<line>: "``; when
    the file as a whole is at fault, with ``"<file>: "``.
    """


@dataclass(frozen=True, eq=False)
class Cycle:
    """A drive cycle: speed linear between samples.

    The arrays are stored as read-only float64 copies; construction checks them.

    Parameters
    ----------
    name
        Built-in name (e.g. ``"NEDC"``) or the stem of the file read.
    time
        Sample times, strictly increasing. [s]
    speed
        Vehicle speed at the sample times, finite and non-negative. [m/s]
    source
        Absolute path of the file read (empty for a cycle made in memory).
    speed_tolerance
        Half-width of the cycle's speed tolerance band. [m/s]
    time_tolerance
        Half-width of the cycle's time tolerance band. [s]
    idle_prepended
        Rest added in front of the cycle by :func:`with_rest_at_ends`. [s]
    idle_appended
        Rest added after the cycle's end by :func:`with_rest_at_ends`. [s]
    first_row_line
        Line number of the first data row in `source` (0 if unknown), for error messages.
    gear
        The prescribed gear from each sample to the next (0 = neutral), or None where the
        gear selector chooses.
    row_lines
        Line number in `source` of each sample (None if unknown), for error messages.
    road_grade
        The road grade angle at each sample, linear in time between samples, positive uphill
        (from the file's ``grade`` or ``altitude`` column), or None: level road. [rad]
    """

    name: str
    time: np.ndarray
    speed: np.ndarray
    source: str
    speed_tolerance: float = TOL_KMH2
    time_tolerance: float = TIME_TOLERANCE
    idle_prepended: float = 0.0
    idle_appended: float = 0.0
    first_row_line: int = field(default=0, repr=False)
    gear: np.ndarray | None = field(default=None, repr=False)
    row_lines: np.ndarray | None = field(default=None, repr=False)
    road_grade: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        time = np.array(self.time, dtype=np.float64)
        speed = np.array(self.speed, dtype=np.float64)
        where = self.source or self.name
        if time.ndim != 1 or time.shape != speed.shape:
            raise CycleError(f"{where}: time and speed must be 1-D arrays of equal length")
        if time.size < 2:
            raise CycleError(f"{where}: a cycle needs at least 2 samples, got {time.size}")
        if not (np.all(np.isfinite(time)) and np.all(np.isfinite(speed))):
            raise CycleError(f"{where}: time and speed must be finite")
        if np.any(np.diff(time) <= 0.0):
            raise CycleError(f"{where}: time must be strictly increasing")
        if np.any(speed < 0.0):
            raise CycleError(f"{where}: speed must be non-negative")
        if not (self.speed_tolerance > 0.0 and self.time_tolerance >= 0.0):
            raise CycleError(f"{where}: tolerances must be positive")
        for name in ("gear", "row_lines"):
            column = getattr(self, name)
            if column is None:
                continue
            column = np.array(column)
            if column.shape != time.shape or not np.all(np.isfinite(column)) or np.any(column < 0) \
                    or np.any(column != np.round(column)):
                raise CycleError(f"{where}: {name} must be whole numbers >= 0, one per sample")
            column = column.astype(np.int64)
            column.flags.writeable = False
            object.__setattr__(self, name, column)
        if self.road_grade is not None:
            grade = np.array(self.road_grade, dtype=np.float64)
            limit = math.atan(MAX_GRADE / 100.0)
            if grade.shape != time.shape or not np.all(np.isfinite(grade)) or np.any(np.abs(grade) > limit * (1 + 1e-12)):
                raise CycleError(f"{where}: road_grade must be finite angles within +-{limit:.4f} rad "
                                 f"({MAX_GRADE:g} %), one per sample")
            grade.flags.writeable = False
            object.__setattr__(self, "road_grade", grade)
        time.flags.writeable = False
        speed.flags.writeable = False
        object.__setattr__(self, "time", time)
        object.__setattr__(self, "speed", speed)

    @property
    def duration(self) -> float:
        """Time from the first to the last sample. [s]"""
        return float(self.time[-1] - self.time[0])

    @property
    def distance(self) -> float:
        """Distance driven: the exact integral of the piecewise-linear speed. [m]"""
        return float(np.sum(0.5 * (self.speed[1:] + self.speed[:-1]) * np.diff(self.time)))

    @property
    def max_speed(self) -> float:
        """Highest speed of the cycle. [m/s]"""
        return float(np.max(self.speed))

    def speed_at(self, t) -> np.ndarray:
        """Cycle speed at arbitrary times.

        Parameters
        ----------
        t
            Times, scalar or array. [s]

        Returns
        -------
        numpy.ndarray
            Speed, linear between samples, 0 before the first sample and the last value
            held after the last one. [m/s]
        """
        t = np.asarray(t, dtype=np.float64)
        return np.interp(t, self.time, self.speed, left=0.0, right=float(self.speed[-1]))

    def gear_at(self, t) -> np.ndarray | None:
        """The prescribed gear at times `t` [s]: each sample's from its time to the next
        sample's (to round-off of the times), neutral before the first; None without one."""
        if self.gear is None:
            return None
        t = np.asarray(t, dtype=np.float64)
        j = np.searchsorted(self.time, t + 1e-9 * max(1.0, abs(float(self.time[-1]))), side="right") - 1
        return np.where(j >= 0, self.gear[np.clip(j, 0, len(self.gear) - 1)], 0)

    def altitude(self) -> np.ndarray:
        """Altitude gained at each sample along the speed trace over the road grade (0 on level
        road): the integral of v sin(theta), both linear between samples, by Simpson's rule
        (exact for the product of two linear functions, to sin theta ~ theta). [m]"""
        if self.road_grade is None:
            return np.zeros(len(self.time))
        return altitude_gained(self.time, self.speed, self.road_grade)

    @property
    def climb(self) -> float:
        """Total ascent: the altitude gained on every uphill stretch, summed. [m]"""
        return float(np.sum(np.maximum(np.diff(self.altitude()), 0.0)))

    def line_of(self, index: int) -> str:
        """``"<file>:<line>"`` of sample `index` (the file or the name where unknown)."""
        where = self.source or self.name
        if self.source and self.row_lines is not None:
            return f"{where}:{int(self.row_lines[index])}"
        return f"{where} (sample {index + 1})"


# --------------------------------------------------------------------------- built-ins

BUILTIN: dict[str, tuple[str, float]] = {
    "NEDC": ("NEDC.csv", TOL_KMH2),
    "NEDC_gears": ("NEDC_gears.csv", TOL_KMH2),
    "UDDS": ("UDDS.csv", TOL_MPH2),
    "FTP75": ("FTP75.csv", TOL_MPH2),
    "HWFET": ("HWFET.csv", TOL_MPH2),
    "US06": ("US06.csv", TOL_MPH2),
    "WLTC3b": ("WLTC3b.csv", TOL_KMH2),
}
"""Built-in cycle name -> (file name in the cycle data folder, speed tolerance [m/s])."""

_ALIASES = {"FTP-75": "FTP75", "WLTC": "WLTC3b"}
"""Other accepted names of built-in cycles -> the name in :data:`BUILTIN`."""

_LOOKUP = {name.lower(): name for name in BUILTIN} | {
    alias.lower(): name for alias, name in _ALIASES.items()
}


def builtin_names() -> list[str]:
    """Names of the built-in cycles, as in :data:`BUILTIN`."""
    return list(BUILTIN)


def _builtin_name(name_or_path) -> str | None:
    """The :data:`BUILTIN` name that `name_or_path` addresses, or None for a path."""
    if isinstance(name_or_path, str):
        return _LOOKUP.get(name_or_path.strip().lower())
    return None


def _default_builtin_dir() -> Path:
    """Folder of the built-in cycle files.

    The installed package ``invdyn.cycle_data``; in a source tree that is not installed,
    the repository's ``cycles/`` folder.
    """
    from importlib import resources

    try:
        return Path(str(resources.files("invdyn.cycle_data")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "cycles"


def load_cycle(
    name_or_path: str | os.PathLike, *, builtin_dir: str | os.PathLike | None = None
) -> Cycle:
    """Load a built-in cycle by name, or any cycle CSV by path.

    Parameters
    ----------
    name_or_path
        A built-in name (case-insensitive; see :func:`builtin_names`, also ``"FTP-75"`` and
        ``"WLTC"``), which wins over a file of the same name; anything else is a path, a
        relative one resolved against the current working directory.
    builtin_dir
        Folder holding the built-in files; default: the installed cycle data.

    Returns
    -------
    Cycle
        Built-ins carry their regulation's tolerance band; files get 2 km/h / 1 s.

    Raises
    ------
    CycleError
        If the file does not exist or is not a valid cycle CSV.
    """
    name = _builtin_name(name_or_path)
    if name is not None:
        file_name, speed_tolerance = BUILTIN[name]
        folder = Path(builtin_dir) if builtin_dir is not None else _default_builtin_dir()
        return read_cycle_csv(folder / file_name, name=name, speed_tolerance=speed_tolerance)
    path = Path(name_or_path)
    if not path.is_file():
        raise CycleError(
            f"{path}: no such cycle file (built-in cycles: {', '.join(builtin_names())})"
        )
    return read_cycle_csv(path)


# --------------------------------------------------------------------------- CSV reader

_TIME_COLUMN = "time"
_GEAR_COLUMN = "gear"
_ROAD_COLUMNS = ("grade", "altitude")
_SPEED_COLUMNS = {"speed": KMH, "speed_mps": 1.0}
"""Accepted speed column name -> factor to m/s."""

_ACCEPTED_SPEED = "'speed' [km/h] or 'speed_mps' [m/s]"
_TIMEISH = re.compile(r"^(time|t)\b|^(time|t)[_\s\[(]|^(secs?|seconds)$")
_SPEEDISH = re.compile(r"^(speed|velocity|vel|v)(\b|[_\s\[(])")


def _content_lines(text: str):
    """Yield (line number, line) of the lines that are neither blank nor comments."""
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield number, line


def _open_table(path, error: type):
    """(where, header line number, header, iterator over the data lines) of a CSV table in the
    cycle file format; `error` for an unreadable, non-UTF-8 or empty file."""
    where = str(Path(path).resolve())
    try:
        text = Path(where).read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise error(f"{where}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{where}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    lines = _content_lines(text)
    try:
        header_number, header = next(lines)
    except StopIteration:
        raise error(f"{where}:1: empty file: no header line and no data") from None
    return where, header_number, header, lines


def _split(line: str) -> list[str]:
    """Fields of one CSV line, white space stripped."""
    return [f.strip() for f in next(csv.reader([line]))]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_header(where: str, number: int, line: str) -> tuple:
    """Locate the time, speed and (optional) gear, grade or altitude columns in the header line.

    Returns
    -------
    tuple
        (time column index, speed column index, speed factor to m/s, number of columns,
        gear column index or None, (road column name, its index) or None)
    """
    names = [f.lower() for f in _split(line)]
    at = f"{where}:{number}: "
    if all(_is_number(n) for n in names if n):
        raise CycleError(
            f"{at}expected a header line with columns 'time' and {_ACCEPTED_SPEED}, "
            f"found data {line.strip()!r}"
        )
    if names.count(_TIME_COLUMN) > 1:
        raise CycleError(f"{at}column 'time' appears more than once")
    if _TIME_COLUMN not in names:
        other = [n for n in names if _TIMEISH.search(n)]
        if other:
            raise CycleError(
                f"{at}time column {other[0]!r} has another unit or form: "
                "expected a column named exactly 'time', in seconds"
            )
        raise CycleError(f"{at}missing 'time' column [s] in header {line.strip()!r}")
    speed_cols = [n for n in names if n in _SPEED_COLUMNS]
    if len(speed_cols) > 1:
        raise CycleError(
            f"{at}more than one speed column ({', '.join(speed_cols)}): give exactly one of "
            f"{_ACCEPTED_SPEED}"
        )
    if not speed_cols:
        other = [n for n in names if _SPEEDISH.search(n)]
        if other:
            raise CycleError(
                f"{at}speed column {other[0]!r} has another unit or form: expected "
                f"{_ACCEPTED_SPEED}"
            )
        raise CycleError(
            f"{at}missing speed column in header {line.strip()!r}: expected {_ACCEPTED_SPEED}"
        )
    speed_name = speed_cols[0]
    if names.count(_GEAR_COLUMN) > 1:
        raise CycleError(f"{at}column 'gear' appears more than once")
    i_gear = names.index(_GEAR_COLUMN) if _GEAR_COLUMN in names else None
    road = [n for n in _ROAD_COLUMNS if n in names]
    if len(road) > 1 or any(names.count(n) > 1 for n in road):
        raise CycleError(f"{at}give the road as one column, 'grade' [%] or 'altitude' [m], not {' and '.join(road)}")
    road_column = (road[0], names.index(road[0])) if road else None
    return (names.index(_TIME_COLUMN), names.index(speed_name), _SPEED_COLUMNS[speed_name], len(names), i_gear,
            road_column)


def _parse_value(at: str, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CycleError(f"{at}non-numeric {column} value {text!r}") from None
    if not math.isfinite(value):
        raise CycleError(f"{at}{column} value {text!r} is not finite")
    return value


def read_columns(path: str | os.PathLike, columns: dict, *, what: str, error: type = CycleError):
    """Read named numeric columns of a CSV table in the cycle file format (``#`` comments and
    blank lines anywhere, a header, UTF-8 BOM tolerated; column names case-insensitive, other
    columns ignored; values finite; the first column strictly increasing; at least two rows).

    Parameters
    ----------
    columns
        Column name -> unit, in order; the first is the time column.
    what
        What the table is, for messages ("a set-point table").
    error
        Exception type raised; every message starts with ``<file>:<line>: `` when a line is
        at fault.

    Returns
    -------
    (where, lines, data): the absolute path as text, the file line of each data row, and
    column name -> array.
    """
    where, header_number, header, lines = _open_table(path, error)
    names = [f.lower() for f in _split(header)]
    wanted = list(columns)
    for column in wanted:
        if names.count(column.lower()) != 1:
            listing = ", ".join(f"{c} [{u}]" for c, u in columns.items())
            raise error(f"{where}:{header_number}: header needs exactly one column {column!r} "
                        f"(columns {listing}); found {header.strip()!r}")
    idx = [names.index(c.lower()) for c in wanted]
    rows, numbers = [], []
    last = header_number
    for number, line in lines:
        at = f"{where}:{number}: "
        fields_ = _split(line)
        if len(fields_) != len(names):
            raise error(f"{at}wrong number of fields: {len(fields_)}, the header has {len(names)}")
        try:
            row = [_parse_value(at, c, fields_[i]) for c, i in zip(wanted, idx)]
        except CycleError as exc:
            raise error(str(exc)) from None
        if rows and row[0] <= rows[-1][0]:
            raise error(f"{at}{wanted[0]} {fields_[idx[0]]} s does not increase (line {last}: {rows[-1][0]:g} s)")
        rows.append(row)
        numbers.append(number)
        last = number
    if len(rows) < 2:
        raise error(f"{where}:{last}: {what} needs at least 2 data rows, found {len(rows)}")
    data = np.array(rows)
    return where, numbers, {c: data[:, j] for j, c in enumerate(wanted)}


def read_cycle_csv(
    path: str | os.PathLike,
    *,
    name: str | None = None,
    speed_tolerance: float = TOL_KMH2,
    time_tolerance: float = TIME_TOLERANCE,
) -> Cycle:
    """Read a drive cycle from a CSV file (format in the module docstring).

    Parameters
    ----------
    path
        The file; a relative path is resolved against the current working directory.
    name
        Name of the cycle; default: the file stem.
    speed_tolerance
        Half-width of the speed tolerance band. [m/s]
    time_tolerance
        Half-width of the time tolerance band. [s]

    Returns
    -------
    Cycle
        Speed converted to m/s; `source` is the absolute path.

    Raises
    ------
    CycleError
        For any fault, with the file and line number when a line is at fault.
    """
    where, header_number, header, lines = _open_table(path, CycleError)
    i_time, i_speed, factor, n_columns, i_gear, road_column = _parse_header(where, header_number, header)
    road: list[float] = []

    times: list[float] = []
    speeds: list[float] = []
    gears: list[int] = []
    numbers: list[int] = []
    first_row_line = 0
    previous_number = header_number
    for number, line in lines:
        at = f"{where}:{number}: "
        fields = _split(line)
        if len(fields) != n_columns:
            raise CycleError(
                f"{at}wrong number of fields: {len(fields)}, the header has {n_columns}"
            )
        t = _parse_value(at, "time", fields[i_time])
        v = _parse_value(at, "speed", fields[i_speed])
        if v < 0.0:
            raise CycleError(f"{at}negative speed {fields[i_speed]}")
        if times and t == times[-1]:
            raise CycleError(f"{at}duplicate time {fields[i_time]} s (also on line {previous_number})")
        if times and t < times[-1]:
            raise CycleError(
                f"{at}time decreases: {fields[i_time]} s after {times[-1]:g} s on line "
                f"{previous_number}"
            )
        if i_gear is not None:
            g = _parse_value(at, "gear", fields[i_gear])
            if g < 0.0 or g != round(g):
                raise CycleError(f"{at}gear {fields[i_gear]!r} is not a whole number >= 0 (0 = neutral)")
            gears.append(int(round(g)))
        if road_column is not None:
            column, i_road = road_column
            value = _parse_value(at, column, fields[i_road])
            if column == "grade" and abs(value) > MAX_GRADE:
                raise CycleError(f"{at}grade {fields[i_road]} % is steeper than any road (at most {MAX_GRADE:g} % "
                                 f"up or down; the column is in per cent, rise over run x 100)")
            road.append(value)
        if not times:
            first_row_line = number
        times.append(t)
        speeds.append(v * factor)
        numbers.append(number)
        previous_number = number
    if len(times) < 2:
        raise CycleError(
            f"{where}:{previous_number}: a cycle needs at least 2 data rows, found {len(times)}"
        )
    road_grade = None
    if road_column is not None and road_column[0] == "grade":
        road_grade = np.arctan(np.array(road) / 100.0)
    elif road_column is not None:
        road_grade = grade_from_altitude(np.array(times), np.array(speeds), np.array(road), where=where,
                                         lines=np.array(numbers))
    return Cycle(
        name=name if name is not None else Path(where).stem,
        time=np.array(times),
        speed=np.array(speeds),
        road_grade=road_grade,
        source=where,
        speed_tolerance=speed_tolerance,
        time_tolerance=time_tolerance,
        first_row_line=first_row_line,
        gear=np.array(gears) if i_gear is not None else None,
        row_lines=np.array(numbers),
    )


# --------------------------------------------------------------------------- rest at both ends


def rest_at_start(cycle: Cycle) -> float:
    """How long the cycle stays at rest from its first sample. [s]

    The vehicle is at rest up to the last zero sample before the first moving one (speed
    is linear between samples); a cycle that never moves is at rest for its whole duration.
    """
    moving = np.flatnonzero(cycle.speed > 0.0)
    if moving.size == 0:
        return cycle.duration
    if moving[0] == 0:
        return 0.0
    return float(cycle.time[moving[0] - 1] - cycle.time[0])


def rest_at_end(cycle: Cycle) -> float:
    """How long the cycle is at rest before its last sample (0 if it ends moving). [s]"""
    moving = np.flatnonzero(cycle.speed > 0.0)
    if moving.size == 0:
        return cycle.duration
    if moving[-1] == len(cycle.speed) - 1:
        return 0.0
    return float(cycle.time[-1] - cycle.time[moving[-1] + 1])


def with_rest_at_ends(cycle: Cycle, rest: float) -> Cycle:
    """Make sure the cycle is at rest for at least `rest` from its start and before its end.

    The implicit driver's smoothed speed is at rest at the start only if the cycle rests for
    at least the kernel half-width after its start (it is taken at rest before), and at the
    end only if it rests that long before its end: so that the simulated vehicle, like the
    smoothed speed, starts and ends at rest, idle is prepended and appended where needed.
    A cycle that ends moving (a recorded trip cut short) keeps its end: idle after it would
    put a jump into the speed.

    Parameters
    ----------
    cycle
        A cycle that starts at rest (first sample speed 0).
    rest
        Required rest at both ends. [s]

    Returns
    -------
    Cycle
        `cycle` itself if it already rests long enough at both ends; otherwise a copy with idle
        prepended (time shifted so that it starts at t = 0) and appended, `idle_prepended` and
        `idle_appended` increased by the idle added. [s]

    Raises
    ------
    CycleError
        If the first sample has speed > 0 (a cycle must start at rest; prepending idle
        would put a jump in the speed), or if `rest` is negative or not finite.
    """
    if not (math.isfinite(rest) and rest >= 0.0):
        raise CycleError(f"{cycle.name}: rest at the cycle's ends must be finite and >= 0, got {rest}")
    if cycle.speed[0] > 0.0:
        where = cycle.source or cycle.name
        line = f":{cycle.first_row_line}" if cycle.source and cycle.first_row_line else ""
        raise CycleError(
            f"{where}{line}: cycle must start at rest (speed 0), but its first sample has "
            f"speed {cycle.speed[0] / KMH:g} km/h at t = {cycle.time[0]:g} s"
        )
    lead = max(rest - rest_at_start(cycle), 0.0)
    tail = max(rest - rest_at_end(cycle), 0.0) if cycle.speed[-1] == 0.0 else 0.0
    if lead == 0.0 and tail == 0.0:
        return cycle
    time = cycle.time - cycle.time[0] + lead
    speed, gear, lines, grade = cycle.speed, cycle.gear, cycle.row_lines, cycle.road_grade
    # the idle added keeps the gear of the rest it extends (neutral, or first gear engaged before a
    # launch), the grade of the road it stands on, and the line number of the row next to it
    if lead > 0.0:
        time, speed = np.concatenate(([0.0], time)), np.concatenate(([0.0], speed))
        gear = None if gear is None else np.concatenate((gear[:1], gear))
        lines = None if lines is None else np.concatenate((lines[:1], lines))
        grade = None if grade is None else np.concatenate((grade[:1], grade))
    if tail > 0.0:
        time, speed = np.concatenate((time, [time[-1] + tail])), np.concatenate((speed, [0.0]))
        gear = None if gear is None else np.concatenate((gear, gear[-1:]))
        lines = None if lines is None else np.concatenate((lines, lines[-1:]))
        grade = None if grade is None else np.concatenate((grade, grade[-1:]))
    return Cycle(
        name=cycle.name,
        time=time,
        speed=speed,
        source=cycle.source,
        speed_tolerance=cycle.speed_tolerance,
        time_tolerance=cycle.time_tolerance,
        idle_prepended=cycle.idle_prepended + lead,
        idle_appended=cycle.idle_appended + tail,
        first_row_line=cycle.first_row_line,
        gear=gear,
        row_lines=lines,
        road_grade=grade,
    )


def altitude_gained(time, speed, road_grade) -> np.ndarray:
    """The altitude gained at each sample [m] from speed [m/s] and grade angle [rad] at the sample
    times [s], both linear between samples: the integral of v sin(theta) by Simpson's rule
    (exact for the product of two linear functions, to sin theta ~ theta)."""
    t, v, g = (np.asarray(a, dtype=float) for a in (time, speed, road_grade))
    rise = v * np.sin(g)
    mid = 0.5 * (v[1:] + v[:-1]) * np.sin(0.5 * (g[1:] + g[:-1]))
    steps = (rise[:-1] + 4.0 * mid + rise[1:]) * np.diff(t) / 6.0
    return np.concatenate([[0.0], np.cumsum(steps)])


def grade_from_altitude(time, speed, altitude, *, window: float = ALTITUDE_WINDOW, where: str = "",
                        lines=None) -> np.ndarray:
    """The road grade angle at each sample from an altitude trace, along the distance driven.

    The distance comes from the speed (trapezoidal, exact for a speed linear between samples);
    the grade at a sample is the slope of the least-squares line through all samples within
    ``window`` / 2 of its distance and at least its two neighbours (samples at rest share a
    distance and all count), so that noise in the altitude averages out instead of being
    differentiated. Where the window holds no spread of distance (the vehicle never moves) the
    grade is 0.

    Parameters
    ----------
    time, speed, altitude
        Samples [s], [m/s], [m].
    window
        Distance the fit spans, centred on each sample. [m]

    Raises
    ------
    CycleError
        Where the derived grade is steeper than :data:`MAX_GRADE` (naming the line).
    """
    time, speed, altitude = (np.asarray(a, dtype=float) for a in (time, speed, altitude))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(time))])
    # the samples within window / 2, and at least both neighbours (sparse samples, where the
    # window would hold a sample alone, still see the climb between them)
    k = np.arange(len(s))
    lo = np.minimum(np.searchsorted(s, s - 0.5 * window, side="left"), np.maximum(k - 1, 0))
    hi = np.maximum(np.searchsorted(s, s + 0.5 * window, side="right"), np.minimum(k + 2, len(s)))
    # sums over each window from cumulative sums, of values less their means (round-off)
    def window_sum(values):
        c = np.concatenate([[0.0], np.cumsum(values)])
        return c[hi] - c[lo]
    n = (hi - lo).astype(float)
    ds = s - s.mean()
    dh = altitude - altitude.mean()
    sum_s, sum_h = window_sum(ds), window_sum(dh)
    sxx = window_sum(ds * ds) - sum_s * sum_s / n
    sxy = window_sum(ds * dh) - sum_s * sum_h / n
    spread = sxx > 1e-9 * window * window * n
    slope = np.where(spread, sxy / np.where(spread, sxx, 1.0), 0.0)
    steep = np.flatnonzero(np.abs(slope) > MAX_GRADE / 100.0)
    if steep.size:
        i = steep[0]
        line = f":{int(lines[i])}" if lines is not None else ""
        raise CycleError(f"{where}{line}: the altitude climbs {100 * slope[i]:+.1f} % over {window:g} m of distance "
                         f"around here, steeper than any road (at most {MAX_GRADE:g} %): is the altitude in metres "
                         f"and the speed right?")
    return np.arctan(slope)


def rest_notes(cycle: Cycle, a: float) -> list[str]:
    """What :func:`with_rest_at_ends` added to `cycle` for the driver's half-width `a` [s], as
    sentences for a result's notes (empty if nothing)."""
    notes = []
    if cycle.idle_prepended > 0.0:
        notes.append(f"{cycle.idle_prepended:.1f} s of idle prepended so that the cycle is at rest for a = {a:g} s "
                     f"at its start")
    if cycle.idle_appended > 0.0:
        notes.append(f"{cycle.idle_appended:.1f} s of idle appended so that the cycle is at rest for a = {a:g} s "
                     f"before its end")
    return notes
