"""Inverse and forward simulation of any single-mode model definition (your own model).

The power trains have a compiled hybrid inverse (:mod:`invdyn.inverse`); a model of your own with one
mode needs only this: the desired outputs come from a table (time plus one column per
output), smoothed by the implicit driver, and the mode's generated inverse
(``python -m invdyn.codegen``) turns them into states and inputs. Zero dynamics, if any, must
be stable (they are integrated forward in time as an initial-value problem, from their
equilibrium at the start); unstable ones need :mod:`invdyn.stable_inversion`.
"""
from __future__ import annotations

import importlib

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

from .cycles import read_columns
from .driver import SignalSmoother
from .modeldef import ModelDefinition
from .ops import NUMERIC
from .results import step_means


def read_trajectory(path, model: ModelDefinition) -> dict:
    """A desired-output table of ``model``: columns ``time`` [s] and one per output, in the
    cycle file format (:func:`invdyn.cycles.read_columns`). Returns name -> array."""
    columns = {"time": "s", **{s.name: s.unit for s in model.outputs}}
    return read_columns(path, columns, what="a trajectory table", error=ValueError)[2]


class _Desired:
    """Smoothed desired outputs and their derivatives, one implicit driver per column."""

    def __init__(self, table, outputs, a):
        self.smoothers = [SignalSmoother(table["time"], table[name], a) for name in outputs]

    def __call__(self, t, orders):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return [s.derivatives(t, r) for s, r in zip(self.smoothers, orders)]


def simulate_inverse_table(model: ModelDefinition, params, table: dict, *, a: float = 1.0, dt: float = 0.01,
                           mode: str | None = None, rtol: float = 1e-9) -> dict:
    """States and inputs that make ``model`` follow the smoothed ``table``.

    Returns a dict of arrays on the grid ``time``: ``<y>_ref`` per output, every state, every
    free input, and ``<u>_hold``, the input's mean over each step (Simpson), the value a host
    that holds inputs needs.
    """
    m = model.mode(mode) if mode else model.modes[0]
    gen = importlib.import_module(model.generated)
    meta = gen.MODES[m.name]
    orders = meta["relative_degree"]
    eta_names = meta["eta"]
    x_nom, u_nom = model.nominal(params)
    held = {n: float(u_nom[n]) for n in meta["held_inputs"]}
    held.update({n: float(x_nom[n]) for n in meta["held_states"]})
    state_fn, inputs_fn = getattr(gen, f"{m.name}_state"), getattr(gen, f"{m.name}_inputs")
    desired = _Desired(table, model.output_names, a)
    n = int(np.floor((table["time"][-1] - table["time"][0]) / dt + 1e-9)) + 1
    t = table["time"][0] + np.arange(n) * dt
    tm = t[:-1] + 0.5 * dt

    def full_state(eta, Y):
        x = dict(zip(meta["solved"], state_fn(dict(zip(eta_names, eta)), Y, held, params)))
        x.update(dict(zip(eta_names, eta)))
        x.update({k: held[k] for k in meta["held_states"]})
        return x

    if eta_names:
        rate_fn = getattr(gen, f"{m.name}_eta_rate")

        def s(tt, eta):
            Y = desired([tt], orders)
            return np.ravel([np.ravel(r)[0] for r in rate_fn(full_state(eta, Y), Y, held, params)])

        eta0 = fsolve(lambda e: s(t[0], e), [x_nom[k] for k in eta_names], xtol=1e-12)
        jac = getattr(gen, f"{m.name}_zd_jacobian", None)
        if jac is not None:
            Y0 = desired([t[0]], orders)
            J = np.reshape([float(np.ravel(v)[0]) for v in jac(dict(zip(eta_names, eta0)), Y0, held, params)],
                           (len(eta_names),) * 2)
            if np.any(np.linalg.eigvals(J).real > 0):
                raise ValueError(f"{model.name}/{m.name}: unstable zero dynamics (eigenvalues "
                                 f"{np.linalg.eigvals(J)}): use invdyn.stable_inversion")
        sol = solve_ivp(s, (t[0], t[-1]), eta0, method="Radau", rtol=rtol, atol=1e-12, dense_output=True)
        if not sol.success:
            raise RuntimeError(f"{model.name}: zero dynamics integration failed: {sol.message}")
        eta_grid, eta_mid = sol.sol(t), sol.sol(tm)
    else:
        eta_grid = eta_mid = np.zeros((0,))

    Yg, Ym = desired(t, orders), desired(tm, orders)
    xg, xm = full_state(eta_grid, Yg), full_state(eta_mid, Ym)
    ug, um = inputs_fn(xg, Yg, held, params), inputs_fn(xm, Ym, held, params)
    out = {"time": t}
    for i, name in enumerate(model.output_names):
        out[f"{name}_ref"] = np.broadcast_to(Yg[i][0], t.shape).astype(float)
    for name in model.state_names:
        out[name] = np.broadcast_to(xg[name], t.shape).astype(float)
    for name, vg, vm in zip(m.free, ug, um):
        vg, vm = np.broadcast_to(vg, t.shape).astype(float), np.broadcast_to(vm, tm.shape).astype(float)
        out[name] = vg
        out[f"{name}_hold"] = step_means(vg, vm)
    return out


class ForwardStepper:
    """The model stepped forward with its inputs held over each step (LSODA)."""

    def __init__(self, model: ModelDefinition, params, mode: str | None = None, rtol: float = 1e-9):
        self.model, self.P, self.rtol = model, params, rtol
        self.mode = model.mode(mode) if mode else model.modes[0]
        self.rhs = model.rhs_of(self.mode)
        x_nom, self.u = model.nominal(params)
        self.u = {k: float(v) for k, v in self.u.items()}
        self.x = {k: float(x_nom[k]) for k in model.state_names}

    def reset(self, x0: dict):
        self.x = {k: float(x0[k]) for k in self.model.state_names}

    def step(self, t: float, h: float, inputs: dict):
        self.u.update({k: float(v) for k, v in inputs.items()})
        names = self.model.state_names

        def f(_, z):
            r = self.rhs(dict(zip(names, z)), self.u, self.P, NUMERIC)
            return [float(r[n]) for n in names]

        if h > 0:
            sol = solve_ivp(f, (t, t + h), [self.x[n] for n in names], method="LSODA", rtol=self.rtol, atol=1e-12)
            if not sol.success:
                raise RuntimeError(f"{self.model.name}: forward step at t = {t} s failed: {sol.message}")
            self.x = dict(zip(names, (float(v) for v in sol.y[:, -1])))

    def outputs(self) -> dict:
        y = self.model.output(self.x, self.P, NUMERIC)
        return {**self.x, **{k: float(v) for k, v in y.items()}}
