"""Diesel gas flow (DE): set-point tables, inverse simulation by stable inversion, forward replay.

One set-point table goes from CSV to inputs like this:

1. :func:`load_setpoints` reads a table of lambda and x_egr set-points (built-in by name, or any
   CSV by path): columns ``time`` [s], ``lambda`` [1], ``x_egr`` [1], linear between samples.
2. :func:`desired_outputs` smooths each column with the implicit driver of the drive cycles
   (:class:`invdyn.driver.SignalSmoother`, half-width ``a``) and gives the desired outputs and
   their exact first derivatives (the DE has vector relative degree (1, 1)); the smoothed
   set-point holds its first value before the table starts.
3. :func:`simulate_de_inverse` solves the unstable zero dynamics (p_i, p_e) by the
   Devasia-Chen-Paden iteration (:mod:`invdyn.stable_inversion`) over the whole table and
   computes the required EGR valve command and VGT area (eq. 56), and all four states.
4. :class:`DEForwardStepper` / :func:`simulate_de_forward` run the forward model from those inputs.

Set-point CSV format: ``#`` comment lines and blank lines anywhere, a header naming the columns
(case-insensitive, other columns ignored, UTF-8 BOM tolerated), then one row per sample; time
strictly increasing; lambda finite and > 0; x_egr finite in [0, 1). Every error names
``<file>:<line>``.
"""
from __future__ import annotations

import math
import os
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import de
from .cycles import CycleError, read_columns
from .driver import SignalSmoother
from .stable_inversion import ZeroDynamics, integrate_forward, sample_Y, solve_stable_inversion

SETPOINT_DIR = Path(__file__).resolve().parent / "setpoints"
"""Folder of the built-in set-point tables (shipped inside the package)."""

BUILTIN_SETPOINTS = {"DE_DEMO": "DE_DEMO.csv"}
"""Built-in set-point table name -> file in :data:`SETPOINT_DIR`."""

MODE = "gas_flow"


class SetpointError(CycleError):
    """A set-point table that cannot be read or used (``<file>:<line>: `` when a line is at fault)."""


@dataclass(frozen=True, eq=False)
class SetpointTable:
    """Set-points of lambda and x_egr, linear between samples.

    Parameters
    ----------
    name
        Built-in name or file stem.
    time
        Sample times, strictly increasing. [s]
    lambda_
        Normalised air-fuel ratio set-points. [1]
    x_egr
        EGR fraction set-points. [1]
    source
        Absolute path of the file read ("" when made in memory).
    """

    name: str
    time: np.ndarray
    lambda_: np.ndarray
    x_egr: np.ndarray
    source: str = ""

    def __post_init__(self):
        where = self.source or self.name
        arrays = [np.array(a, dtype=float) for a in (self.time, self.lambda_, self.x_egr)]
        if any(a.ndim != 1 or a.shape != arrays[0].shape for a in arrays) or arrays[0].size < 2:
            raise SetpointError(f"{where}: time, lambda and x_egr must be 1-D of equal length >= 2")
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise SetpointError(f"{where}: set-points must be finite")
        if np.any(np.diff(arrays[0]) <= 0.0):
            raise SetpointError(f"{where}: time must be strictly increasing")
        if np.any(arrays[1] <= 0.0) or np.any(arrays[2] < 0.0) or np.any(arrays[2] >= 1.0):
            raise SetpointError(f"{where}: need lambda > 0 and 0 <= x_egr < 1")
        for a in arrays:
            a.flags.writeable = False
        for name, a in zip(("time", "lambda_", "x_egr"), arrays):
            object.__setattr__(self, name, a)

    @property
    def duration(self) -> float:
        """Time from the first to the last sample. [s]"""
        return float(self.time[-1] - self.time[0])

    @property
    def ranges(self) -> dict:
        """max - min of each set-point column: the scale of the tracking errors. [1]"""
        return {"lambda": float(np.ptp(self.lambda_)), "x_egr": float(np.ptp(self.x_egr))}


def read_setpoint_csv(path: str | os.PathLike, *, name: str | None = None) -> SetpointTable:
    """Read a set-point table (format in the module docstring).

    Raises
    ------
    SetpointError
        For any fault, with the file and line number when a line is at fault.
    """
    where, lines, data = read_columns(path, {"time": "s", "lambda": "1", "x_egr": "1"},
                                      what="a set-point table", error=SetpointError)
    for number, lam, x in zip(lines, data["lambda"], data["x_egr"]):
        if lam <= 0.0:
            raise SetpointError(f"{where}:{number}: lambda must be > 0, got {lam:g}")
        if not 0.0 <= x < 1.0:
            raise SetpointError(f"{where}:{number}: x_egr must be in [0, 1), got {x:g}")
    return SetpointTable(name or Path(where).stem, data["time"], data["lambda"], data["x_egr"], where)


def setpoint_names() -> list[str]:
    """Names of the built-in set-point tables."""
    return list(BUILTIN_SETPOINTS)


def load_setpoints(name_or_path, *, builtin_dir: str | os.PathLike | None = None) -> SetpointTable:
    """A built-in table by name (case-insensitive, wins over a file of that name) or any CSV by path."""
    if isinstance(name_or_path, str):
        for name, file in BUILTIN_SETPOINTS.items():
            if name_or_path.strip().lower() == name.lower():
                folder = Path(builtin_dir) if builtin_dir is not None else SETPOINT_DIR
                return read_setpoint_csv(folder / file, name=name)
    if not Path(name_or_path).is_file():
        raise SetpointError(f"{name_or_path}: no such set-point file (built-in tables: {', '.join(BUILTIN_SETPOINTS)})")
    return read_setpoint_csv(name_or_path)


def desired_outputs(table: SetpointTable, t, a: float) -> list:
    """Smoothed set-points and their first derivatives: ``[[lambda, lambda'], [x_egr, x_egr']]``
    on the times ``t`` (the ``Y`` of :mod:`invdyn.stable_inversion`). [1], [1/s]"""
    return [SignalSmoother(table.time, values, a).derivatives(t, 1) for values in (table.lambda_, table.x_egr)]


# --------------------------------------------------------------------------- inverse

@dataclass
class DEInverseResult:
    """Inverse simulation of the DE over a set-point table, on a uniform grid."""

    table: SetpointTable
    params: de.DEParams
    a: float                       # [s]
    t: np.ndarray                  # [s]
    reference: dict                # lambda_ref, x_egr_ref and their derivatives
    states: dict                   # p_i, p_e, omega_t, A_egr
    inputs: dict                   # u_egr, A_vgt
    zero_dynamics_eigenvalues: np.ndarray
    forward_eigenvalues: np.ndarray
    iterations: int
    increments: list
    residual: float
    defect: float
    seconds: float                 # whole inverse simulation, wall time [s]
    notes: list = field(default_factory=list)

    def outputs_at(self, t: float) -> dict:
        """Every output of the inverse FMU at time ``t`` (linear between grid points; held
        outside the grid)."""
        values = {"lambda_ref": self.reference["lambda"], "x_egr_ref": self.reference["x_egr"],
                  **self.inputs, **self.states}
        return {k: float(np.interp(t, self.t, v)) for k, v in values.items()}


def _grid(table: SetpointTable, dt: float) -> np.ndarray:
    n = max(int(math.ceil(table.duration / dt - 1e-9)), 2)
    return table.time[0] + np.arange(n + 1) * (table.duration / n)


def simulate_de_inverse(table: SetpointTable, params: de.DEParams | None = None, *, a: float = 1.0,
                        dt: float = 0.005, tol: float = 1e-10, max_iter: int = 200) -> DEInverseResult:
    """Required u_egr and A_vgt for the set-point table: stable inversion over the whole table.

    Parameters
    ----------
    table
        Set-points; they must be constant for at least ``a`` at both ends (the trajectory starts
        and ends at stationary points).
    params
        Model parameters (default :class:`invdyn.de.DEParams`).
    a
        Half-width of the implicit-driver kernel that smooths the set-points. [s]
    dt
        Uniform grid of the inversion; outputs are linear in between. [s]
    tol, max_iter
        Convergence of the Picard iteration (see :func:`solve_stable_inversion`).

    Raises
    ------
    ValueError
        If the table is not constant at its ends.
    invdyn.stable_inversion.StableInversionError
        If the iteration does not converge (with the reason).
    """
    start = _time.perf_counter()
    P = params or de.DEParams()
    where = table.source or table.name
    for end, k in (("start", slice(0, 2)), ("end", slice(-2, None))):
        tt, lam, x = table.time[k], table.lambda_[k], table.x_egr[k]
        if lam[0] != lam[1] or x[0] != x[1] or tt[1] - tt[0] < a:
            raise ValueError(f"{where}: the set-points must be constant for at least a = {a:g} s at the {end} "
                             "(stable inversion starts and ends at stationary points)")
    t = _grid(table, dt)
    Y = desired_outputs(table, t, a)
    zd = ZeroDynamics(de.MODEL, _generated(), MODE, P)
    res = solve_stable_inversion(zd, t, Y, tol=tol, max_iter=max_iter)
    x_star = {n: float(res.states[n][0]) for n in de.STATE_NAMES}
    u_star = {n: float(res.inputs[n][0]) for n in de.INPUT_NAMES}
    result = DEInverseResult(
        table=table, params=P, a=a, t=t,
        reference={"lambda": Y[0][0], "x_egr": Y[1][0], "dlambda": Y[0][1], "dx_egr": Y[1][1]},
        states=res.states, inputs=res.inputs,
        zero_dynamics_eigenvalues=res.classification.eigenvalues,
        forward_eigenvalues=de.forward_eigenvalues(x_star, u_star, P),
        iterations=res.iterations, increments=res.increments, residual=res.residual, defect=res.defect,
        seconds=0.0)
    result.notes = feasibility_notes(result)
    result.notes.insert(0, f"stable inversion: {res.iterations} Picard iterations, fixed-point residual "
                           f"{res.residual:.2g} (relative to |eta*|), discretisation defect {res.defect:.2g}; "
                           f"zero-dynamics eigenvalues {np.round(res.classification.eigenvalues.real, 2)} 1/s")
    result.seconds = _time.perf_counter() - start
    return result


def _generated():
    from .generated import de_inverse
    return de_inverse


def feasibility_notes(result: DEInverseResult) -> list[str]:
    """Where the required inputs or states leave what the hardware can do (the model itself goes on)."""
    P, t = result.params, result.t
    checks = [
        ("u_egr", result.inputs["u_egr"] < 0.0, "EGR valve command below 0 m2"),
        ("u_egr", result.inputs["u_egr"] > P.egr_area_max, f"EGR valve command above egr_area_max = {P.egr_area_max:g} m2"),
        ("A_vgt", result.inputs["A_vgt"] <= 0.0, "VGT area not positive"),
        ("A_vgt", result.inputs["A_vgt"] > P.vgt_area_max, f"VGT area above vgt_area_max = {P.vgt_area_max:g} m2"),
        ("p_e", result.states["p_i"] >= result.states["p_e"], "p_i >= p_e: reverse EGR flow"),
    ]
    notes = []
    for _, bad, what in checks:
        if np.any(bad):
            notes.append(f"INFEASIBLE: {what} for {np.count_nonzero(bad) * (t[1] - t[0]):.2f} s "
                         f"(first at t = {t[np.argmax(bad)]:.2f} s)")
    return notes


def naive_forward_zero_dynamics(table: SetpointTable, params: de.DEParams | None = None, *, a: float = 1.0,
                                dt: float = 0.005, bound: float = 0.5):
    """Integrate the DE zero dynamics forward in time as an initial-value problem (the method
    for stable zero dynamics), from the stationary point where the smoothed set-points first
    move (the table's first change less ``a``): a causal solution rests until then, and
    integrating the rest would only amplify round-off. Returns (t, eta, message): it stops
    where eta leaves ``bound`` (relative) or the model cannot be evaluated."""
    P = params or de.DEParams()
    t = _grid(table, dt)
    Y = desired_outputs(table, t, a)
    start = max(int(np.searchsorted(t, table.time[1] - a, side="right")) - 1, 0)
    t, Y = t[start:], [[np.asarray(d)[start:] for d in y] for y in Y]
    zd = ZeroDynamics(de.MODEL, _generated(), MODE, P)
    eta0 = zd.stationary_eta(sample_Y(Y, 0))
    return integrate_forward(zd, t, Y, eta0, bound=bound)


# --------------------------------------------------------------------------- forward

def _rates(x: np.ndarray, u_egr: float, A_vgt: float, P: de.DEParams) -> np.ndarray:
    r = de.rhs(dict(zip(de.STATE_NAMES, x)), {"u_egr": u_egr, "A_vgt": A_vgt}, P)
    return np.array([r[n] for n in de.STATE_NAMES], dtype=float)


class DEForwardStepper:
    """The DE stepped forward with inputs held over each step (classical RK4, sub-steps of at
    most ``max_substep``; the forward model's fastest eigenvalue is about -24 1/s, so 5 ms
    sub-steps are far inside RK4's stability region and accurate to ~1e-7 per step)."""

    def __init__(self, params: de.DEParams | None = None, max_substep: float = 5e-3):
        self.P = params or de.DEParams()
        self.max_substep = float(max_substep)
        self.x = None

    def reset(self, u_egr: float, A_vgt: float) -> None:
        """Start in the stationary state of the inputs (u_egr [m2], A_vgt [m2])."""
        x = de.stationary_state({"u_egr": float(u_egr), "A_vgt": float(A_vgt)}, self.P)
        self.x = np.array([x[n] for n in de.STATE_NAMES])

    def reset_to_outputs(self, lam: float, x_egr: float) -> None:
        """Start in the stationary state where the outputs are ``lam`` and ``x_egr`` [1]."""
        x, _ = de.stationary_for_outputs(float(lam), float(x_egr), self.P)
        self.x = np.array([x[n] for n in de.STATE_NAMES])

    def step(self, t: float, h: float, u_egr: float, A_vgt: float) -> None:
        """Advance by ``h`` [s] with the inputs held."""
        if h <= 0.0:
            return
        n = max(1, int(math.ceil(h / self.max_substep - 1e-12)))
        dh = h / n
        x, P = self.x, self.P
        for _ in range(n):
            k1 = _rates(x, u_egr, A_vgt, P)
            k2 = _rates(x + 0.5 * dh * k1, u_egr, A_vgt, P)
            k3 = _rates(x + 0.5 * dh * k2, u_egr, A_vgt, P)
            k4 = _rates(x + dh * k3, u_egr, A_vgt, P)
            x = x + dh / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"DE forward model left its domain at t = {t + h:g} s "
                             f"(p_e must stay above ambient, omega_t above 0): state {x}")
        self.x = x

    def outputs(self) -> dict:
        """States and outputs now."""
        x = dict(zip(de.STATE_NAMES, (float(v) for v in self.x)))
        y = de.output(x, self.P)
        return {**x, "lambda": float(y["lambda"]), "x_egr": float(y["x_egr"])}


def simulate_de_forward(t, u_egr, A_vgt, params: de.DEParams | None = None, *, rtol: float = 1e-9):
    """Forward simulation with inputs linear between the samples ``t`` (solve_ivp, LSODA),
    from the stationary state of the first inputs. Returns a dict of arrays on ``t`` and
    ``stats`` (solver, RHS evaluations, steps)."""
    from scipy.integrate import solve_ivp

    P = params or de.DEParams()
    t = np.asarray(t, dtype=float)
    x0 = de.stationary_state({"u_egr": float(u_egr[0]), "A_vgt": float(A_vgt[0])}, P)
    x0 = np.array([x0[n] for n in de.STATE_NAMES])

    def f(tt, x):
        return _rates(x, np.interp(tt, t, u_egr), np.interp(tt, t, A_vgt), P)

    sol = solve_ivp(f, (t[0], t[-1]), x0, method="LSODA", t_eval=t, rtol=rtol, atol=1e-10 * np.abs(x0),
                    max_step=0.05, dense_output=True)
    if not sol.success:
        raise RuntimeError(f"DE forward simulation failed: {sol.message}")
    x = dict(zip(de.STATE_NAMES, sol.y))
    y = de.output(x, P)
    stats = {"solver": "LSODA", "ode_rhs_evaluations": int(sol.nfev), "ode_steps": len(sol.sol.ts) - 1}
    return {"t": t, **x, "lambda": np.asarray(y["lambda"]), "x_egr": np.asarray(y["x_egr"]), "stats": stats}
