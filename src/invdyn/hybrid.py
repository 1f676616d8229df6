"""A power train's hybrid rules bound to a parameter set, for the hybrid inverse.

:class:`BoundRules` joins what the model module declares (:class:`invdyn.modeldef.HybridRules`:
which mode solves for which input in which clutch state, the rejoin time, the gear change and
clutch rules; its :class:`~invdyn.modeldef.DrivelineState` switches) with the code
``python -m invdyn.codegen`` generated for its modes (:class:`BoundMode`). :func:`rules_for`
finds the model by its parameter type in the registry.
"""
from __future__ import annotations

import importlib

from .modeldef import ModelDefinition
from .registry import REGISTRY


class BoundMode:
    """The generated inverse of one mode, bound to a parameter set."""

    def __init__(self, gen, name: str, P):
        meta = gen.MODES[name]
        self.name, self.P = name, P
        self.r = meta["relative_degree"][0]
        self.eta = meta["eta"]
        self.eta_affine = meta["eta_affine"]
        self.solved = meta["solved"]
        self.held_states = meta["held_states"]
        self._state = getattr(gen, f"{name}_state")
        self._inputs = getattr(gen, f"{name}_inputs")
        self._eta_rate = getattr(gen, f"{name}_eta_rate", None)
        self._xi = getattr(gen, f"{name}_xi")
        self._jac = getattr(gen, f"{name}_zd_jacobian", None)

    def state(self, eta: dict, Y, held) -> dict:
        """The whole state from eta and Y (psi^-1), held states included."""
        x = dict(zip(self.solved, self._state(eta, Y, held, self.P)))
        x.update(eta)
        for name in self.held_states:
            x[name] = held[name]
        return x

    def input(self, x, Y, held):
        return self._inputs(x, Y, held, self.P)[0]

    def eta_rate(self, x, Y, held):
        return self._eta_rate(x, Y, held, self.P)

    def xi(self, x, held) -> list:
        return [float(v) for v in self._xi(x, [[0.0] * (self.r + 1)], held, self.P)]

    def jacobian(self, x, Y, held):
        return self._jac(x, Y, held, self.P)


class BoundRules:
    """A power train's hybrid rules (:class:`invdyn.modeldef.HybridRules`, declared in its model
    module) bound to a parameter set, with its generated modes and its driveline states."""

    def __init__(self, model: ModelDefinition, P):
        self.model, self.P = model, P
        h = self.hybrid = model.hybrid
        gen = importlib.import_module(model.generated)
        self.modes = {name: BoundMode(gen, name, P) for name in gen.MODES}
        self.omega_idle, self.p_idle, self.A_idle = h.idle_state(P)
        self.driveline = {d.name: d for d in model.driveline}
        self.throttle_modes, self.brake_modes = h.throttle_modes, h.brake_modes
        self.rejoin_time, self.outputs = h.rejoin_time, h.outputs

    def initial_state(self) -> dict:
        return dict(self.hybrid.initial_state(self.P))

    def engine_speed(self, x, ratio):
        return self.hybrid.engine_speed(x, ratio, self.P)

    def held_states(self, clutch) -> dict:
        """The states the idle controller holds at idle in the clutch state ``clutch``."""
        return {name: self.omega_idle for name in self.hybrid.held_at_idle.get(clutch, ())}

    def driveline_state(self, clutch) -> str:
        """The model's driveline state (its compiled forward step's) for the clutch state
        ``clutch`` ("open" only in neutral, where the drive ratio is 0)."""
        return self.hybrid.driveline_of[clutch]

    def clutch_of(self, driveline_state) -> str:
        return self.hybrid.clutch_of[driveline_state]

    def change_gear(self, x, clutch, old_ratio, new_ratio):
        """State and clutch state after a gear change (total ratios, 0 = neutral)."""
        return self.hybrid.change_gear(x, clutch, old_ratio, new_ratio, self.P)

    def closed_area(self, clutch):
        """The closed throttle [m2]: ``throttle_area_min`` with the clutch locked; the idle area
        where it slips or is open, because the idle controller holds the engine at idle there
        (below it the engine would have to be driven through the clutch, which a slipping
        friction clutch cannot do while the engine turns faster than the gearbox)."""
        return self.P.throttle_area_min if clutch == "locked" else self.A_idle

    def switch_margin(self, x, held, clutch, brake_force=0.0):
        """Where the driveline state ``clutch`` switches by itself (where this rises through 0),
        the model's ``DrivelineState.switch_margin``; None if it never does."""
        d = self.driveline.get(clutch)
        if d is None or d.switch_margin is None:
            return None
        return d.switch_margin(x, {"A_eff": 0.0, "brake_force": brake_force, "drive_ratio": held["drive_ratio"],
                                   "road_grade": held.get("road_grade", 0.0)}, self.P)

    def switch(self, x, clutch):
        """The state and the clutch state after that switch."""
        d = self.driveline[clutch]
        return {key: float(val) for key, val in d.on_switch(x, self.P).items()}, d.switches_to


def rules_for(params):
    """The model whose parameter type ``params`` is, with its hybrid rules."""
    for e in REGISTRY.values():
        if type(params) is e.params and e.definition.hybrid is not None:
            return BoundRules(e.definition, params)
    raise TypeError(f"no power-train model takes parameters of type {type(params).__name__} "
                    f"(DE: invdyn.de_simulation; a model of your own: invdyn.generic)")
