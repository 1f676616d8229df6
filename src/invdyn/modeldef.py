"""How a user writes a model once: an input-affine system with modes, parameters with units.

A :class:`ModelDefinition` is plain data plus two functions written against an ``ops``
backend (:mod:`invdyn.ops`)::

    rhs(x, u, P, ops)  -> {state name: rate}      dx/dt = f(x) + g(x) u, affine in the inputs
    output(x, P, ops)  -> {output name: value}     y = h(x)

``x`` and ``u`` map names to values (floats, arrays or sympy symbols), ``P`` is the
parameter object (a frozen dataclass instance, or :class:`SymbolicParams` when the engine
differentiates). The forward simulation evaluates these functions with numpy; the inversion
engine (:mod:`invdyn.inversion`) evaluates them with sympy, once, and writes numpy code for
the inverse of every :class:`Mode` (``python -m invdyn.codegen``), so nothing needs sympy at
run time.

A mode is one input/output pairing: which inputs are solved for (``free``, as many as there
are outputs), which states it freezes, and optionally its own right-hand side (a clutch that
slips changes the equations, not only the input). All other inputs are held: they enter the
inverse as constants that the caller passes (a gear ratio, a closed-throttle area).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields
from typing import Callable, Mapping

import numpy as np


@dataclass(frozen=True)
class Signal:
    """A named state, input or output with its SI unit and a description."""

    name: str
    unit: str
    description: str


@dataclass(frozen=True)
class Mode:
    """One input/output pairing of a model (traction, braking, clutch open, ...).

    Parameters
    ----------
    name
        Identifier, also used in the generated code.
    free
        Inputs that the inversion solves for, one per output.
    eta
        States to use as the internal coordinates eta of the normal form; ``None`` lets the
        engine choose a set for which the coordinate change has an explicit inverse.
    held_states
        States frozen in this mode (their rate is zero and they enter as constants), e.g. the
        engine speed held at idle while the clutch is open.
    rhs
        The mode's own right-hand side ``(x, u, P, ops) -> rates``; ``None`` uses the model's.
    description
        One line for reports and docs.
    """

    name: str
    free: tuple[str, ...]
    eta: tuple[str, ...] | None = None
    held_states: tuple[str, ...] = ()
    rhs: Callable | None = None
    description: str = ""


@dataclass(frozen=True)
class DrivelineState:
    """One state of a power train's driveline for the compiled forward stepper: a clutch state
    (open, slipping, locked), or the only one of a model without a clutch.

    Every function is written against ``ops`` like the model's ``rhs``, so that codegen prints
    it as scalar compiled code (:mod:`invdyn.forward_kernel` steps it).

    Parameters
    ----------
    name
        Identifier (``"locked"``), also used in the generated code.
    rhs
        ``(x, u, P, ops) -> rates`` while the vehicle moves; at rest the stepper holds the
        vehicle speed.
    fuel_rate
        ``(x, u, P, ops) -> fuel flow`` with the idle floor. [kg/s]
    drive_force
        ``(x, u, P, ops) -> force`` that would move the vehicle from rest, net of the road load
        at rest, evaluated with the speed at 0 (the dry-friction brake holds the vehicle while
        it does not exceed the brake force). [N]
    switch_margin
        ``(x, u, P, ops) -> value`` whose rise through zero switches the driveline to another
        state (a slipping clutch that locks at idle speed, a locked one that starts to slip as
        the engine falls to idle); ``None``: this state is left only by a gear change.
    switches_to, on_switch
        The state entered at that event and ``(x, P, ops) -> x`` there.
    """

    name: str
    rhs: Callable
    fuel_rate: Callable
    drive_force: Callable
    switch_margin: Callable | None = None
    switches_to: str | None = None
    on_switch: Callable | None = None


#: The clutch states of every power train's hybrid rules, in the order of their indices (0, 1, 2):
#: the compiled modules name them ``CLUTCH_OPEN``, ``CLUTCH_SLIPPING``, ``CLUTCH_LOCKED``, and the
#: forward FMU's ``clutch_code`` is the index.
CLUTCH_STATES = ("open", "slipping", "locked")


@dataclass(frozen=True)
class HybridRules:
    """How a power train's modes map onto the driver's actions and its clutch: what the hybrid
    inverse (:mod:`invdyn.inverse`) needs besides the equations. Written in the model's module,
    with the model's own functions.

    Parameters
    ----------
    throttle_modes, brake_modes
        Clutch state (``"locked"``, ``"slipping"``, ``"open"``) -> the mode that solves for the
        throttle (the brake released), and the one that solves for the brake (the throttle held
        closed, or at the idle area where the idle controller holds the engine).
    rejoin_time
        Length of the blend back onto the smoothed cycle after a gear change, a saturation or a
        clutch switch. [s]
    outputs
        The results the inverse reports (names of :class:`invdyn.results.SimulationResult`).
    idle_state
        ``idle_state(P) -> (omega_idle [rad/s], p_i [Pa], A_eff [m2])`` in neutral.
    initial_state
        ``initial_state(P) -> x``: the state at rest, idling in neutral (a dict).
    engine_speed
        ``engine_speed(x, drive_ratio, P) -> omega_e`` [rad/s].
    held_at_idle
        Clutch state -> the states the idle controller holds at idle speed there.
    driveline_of
        Clutch state -> the driveline state of the compiled forward step (:class:`DrivelineState`);
        ``clutch_of`` the other way.
    change_gear
        ``change_gear(x, clutch, ratio_old, ratio_new, P) -> (x, clutch)``: a gear change's effect
        on the state and the clutch (total ratios, 0 = neutral), the rule the forward stepper
        applies too; a wrapper of ``compiled_rules`` for dicts.
    compiled_rules
        The same rule as plain Python functions in the style of
        :data:`invdyn.forward_kernel.KERNEL`, helpers first, the last one
        ``change_gear_rule(clutch, x, ratio_old, ratio_new, P, out) -> clutch``: ``clutch`` an index
        of :data:`CLUTCH_STATES`, ``x`` and ``out`` (the new state) float arrays in the compiled
        module's ``X_<name>`` order, ``P`` its parameter array. Codegen copies them verbatim into
        the compiled forward module (whose names they use) and compiles them with numba.
    wheel_force
        ``wheel_force(v, accel, road_grade, P, ops) -> F`` [N]: the force at the wheels that gives
        the vehicle that acceleration, the reported ``F_wheel`` less the brake; the driver wants
        drive where the smoothed cycle's is positive. Written against ``ops``: codegen prints it
        into the compiled forward module too.
    """

    throttle_modes: Mapping[str, str]
    brake_modes: Mapping[str, str]
    rejoin_time: float
    outputs: tuple[str, ...]
    idle_state: Callable
    initial_state: Callable
    engine_speed: Callable
    change_gear: Callable
    wheel_force: Callable
    held_at_idle: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    driveline_of: Mapping[str, str] = field(default_factory=dict)
    clutch_of: Mapping[str, str] = field(default_factory=dict)
    compiled_rules: tuple[Callable, ...] = ()


@dataclass(frozen=True)
class ModelDefinition:
    """A model written once: states, inputs, outputs, equations, parameters and modes.

    Parameters
    ----------
    name
        Identifier of the model (``"SP"``, ``"FP"``, ...).
    params
        The frozen dataclass of parameters; each field carries ``unit`` and ``description``
        in its metadata.
    states, inputs, outputs
        :class:`Signal` tuples, in the order used by vectors.
    rhs, output
        The equations, see the module docstring.
    modes
        The input/output pairings the inverse uses.
    nominal
        ``nominal(P) -> (x, u)``: a stationary operating point (state and inputs as dicts) at
        which the engine checks beta and linearises the zero dynamics.
    generated
        Importable name of the module that ``python -m invdyn.codegen`` writes for it.
    driveline
        :class:`DrivelineState` tuple of a power train (the first one is where it starts), for
        the compiled forward stepper; empty for a model without one.
    speed_state
        The state that the standstill hold keeps at zero (a power train's vehicle speed).
    disturbances
        Inputs that no mode solves for and that vary in time as known smooth signals (a road
        grade): the inversion engine differentiates them in time by the chain rule, so the
        generated inverse takes their time derivatives as held values ``<name>_d1``,
        ``<name>_d2``, ... besides ``<name>`` itself. Any other held input is a constant.
    hybrid
        :class:`HybridRules` of a power train the hybrid inverse runs; ``None`` for a model
        inverted in one mode (:mod:`invdyn.generic`) or by its own method (DE).
    """

    name: str
    params: type
    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    outputs: tuple[Signal, ...]
    rhs: Callable
    output: Callable
    modes: tuple[Mode, ...]
    nominal: Callable
    generated: str
    description: str = ""
    driveline: tuple[DrivelineState, ...] = ()
    speed_state: str = "v"
    disturbances: tuple[str, ...] = ()
    hybrid: HybridRules | None = None

    def __post_init__(self):
        names = [s.name for s in (*self.states, *self.inputs)]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.name}: state and input names must be distinct: {names}")
        params = {f.name for f in fields(self.params)}
        clash = params & set(names)
        if clash:
            raise ValueError(f"{self.name}: parameter names clash with signals: {sorted(clash)}")
        inputs = {s.name for s in self.inputs}
        states = {s.name for s in self.states}
        for m in self.modes:
            if len(m.free) != len(self.outputs):
                raise ValueError(f"{self.name}/{m.name}: needs {len(self.outputs)} free inputs, got {m.free}")
            if not set(m.free) <= inputs:
                raise ValueError(f"{self.name}/{m.name}: free inputs {m.free} are not inputs of the model")
            if not set(m.held_states) <= states or not set(m.eta or ()) <= states:
                raise ValueError(f"{self.name}/{m.name}: unknown state in eta or held_states")
        for name in self.disturbances:
            if name not in inputs or any(name in m.free for m in self.modes):
                raise ValueError(f"{self.name}: disturbance {name!r} must be an input that no mode solves for")
        driveline = [d.name for d in self.driveline]
        for d in self.driveline:
            if (d.switch_margin is None) != (d.switches_to is None) or (d.switches_to is None) != (d.on_switch is None):
                raise ValueError(f"{self.name}/{d.name}: switch_margin, switches_to and on_switch go together")
            if d.switches_to is not None and d.switches_to not in driveline:
                raise ValueError(f"{self.name}/{d.name}: switches to an unknown driveline state {d.switches_to!r}")
        if self.driveline and self.speed_state not in states:
            raise ValueError(f"{self.name}: speed_state {self.speed_state!r} is not a state")
        if self.hybrid is not None:
            h = self.hybrid
            modes = {m.name for m in self.modes}
            for clutch, mode in (*h.throttle_modes.items(), *h.brake_modes.items()):
                if mode not in modes:
                    raise ValueError(f"{self.name}: hybrid rule {clutch} -> unknown mode {mode!r}")
            unknown = set(h.driveline_of.values()) - set(driveline)
            if unknown:
                raise ValueError(f"{self.name}: hybrid rules name unknown driveline states {sorted(unknown)}")
            if h.compiled_rules and h.compiled_rules[-1].__name__ != "change_gear_rule":
                raise ValueError(f"{self.name}: the last of the compiled rules must be change_gear_rule, "
                                 f"got {h.compiled_rules[-1].__name__}")

    @property
    def inverse_compiled(self) -> str:
        """Importable name of the compiled inverse module codegen writes (every mode as scalar
        numba code)."""
        return self.generated + "_compiled"

    @property
    def compiled(self) -> str:
        """Importable name of the compiled forward module codegen writes for a driveline."""
        return self.generated.rsplit(".", 1)[0] + "." + self.generated.rsplit(".", 1)[1].replace("_inverse", "") + "_compiled"

    @property
    def engine(self) -> str:
        """Importable name of the compiled hybrid inverse codegen instantiates for a model with
        hybrid rules and a driveline (:mod:`invdyn.engine`)."""
        return self.compiled.replace("_compiled", "_engine")

    def mode(self, name: str) -> Mode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(f"{self.name} has no mode {name!r}; modes: {[m.name for m in self.modes]}")

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.outputs)

    def disturbance_rate(self, name: str, k: int) -> str:
        """The symbol of the k-th time derivative of disturbance ``name`` (k = 0: itself)."""
        return name if k == 0 else f"{name}_d{k}"

    def rhs_of(self, mode: Mode) -> Callable:
        return mode.rhs or self.rhs


class SymbolicParams:
    """Stands in for a parameter dataclass: each scalar field becomes a real sympy symbol.

    Tuple fields (gear ratios, shift speeds) are not part of the equations: a mode receives
    the value it needs (the current total ratio) as a held input instead.
    """

    def __init__(self, params_type: type):
        import sympy as sp

        self._type = params_type
        self._symbols: Mapping[str, object] = {
            f.name: sp.Symbol(f.name, real=True) for f in fields(params_type)
            if not isinstance(f.default, tuple)
        }

    def __getattr__(self, name):
        try:
            return self._symbols[name]
        except KeyError:
            raise AttributeError(f"{self._type.__name__}.{name} is not a scalar parameter "
                                 f"and cannot enter the equations") from None

    @property
    def symbols(self) -> Mapping[str, object]:
        return self._symbols


def param_field(default, unit, doc, lo=None, hi=None):
    """A parameter dataclass field with its unit, one-line justification and valid range."""
    return field(default=default, metadata={"unit": unit, "description": doc, "min": lo, "max": hi})


# ----------------------------------------------------------------------------- the generated compiled modules
def param_vector(P, gen) -> np.ndarray:
    """The parameter dataclass ``P`` as the float array that the generated compiled module
    ``gen`` indexes: its ``PARAMS``, then the parameter-only subexpressions of its equations
    (``gen.derive`` fills them)."""
    out = np.empty(gen.N_PARAMS + gen.N_DERIVED)
    out[: gen.N_PARAMS] = [float(getattr(P, name)) for name in gen.PARAMS]
    gen.derive(out)
    return out


def change_gear(model, x: dict, clutch: str, ratio_old: float, ratio_new: float, P) -> tuple[dict, str]:
    """A power train's compiled gear-change rule (its ``HybridRules.compiled_rules``, in its
    generated compiled module) on a state dict: (the new state, the new clutch state).

    Parameters
    ----------
    model
        The :class:`~invdyn.modeldef.ModelDefinition`.
    x
        State by name; keys that are not states are kept.
    clutch
        One of :data:`~invdyn.modeldef.CLUTCH_STATES`.
    ratio_old, ratio_new
        Total drive ratios before and after [1], 0 = neutral.
    P
        The model's parameter dataclass.

    Raises
    ------
    ValueError
        For an unknown clutch state or a ratio that is not finite and >= 0 (numba's compiled
        code cannot raise with a message worth reading).
    """
    if clutch not in CLUTCH_STATES:
        raise ValueError(f"clutch state {clutch!r} is not one of {CLUTCH_STATES}")
    if not (np.isfinite(ratio_new) and ratio_new >= 0.0 and np.isfinite(ratio_old) and ratio_old >= 0.0):
        raise ValueError(f"drive ratios must be finite and >= 0, got {ratio_old} -> {ratio_new}")
    # imported at call time: codegen imports the model's module to write this generated one
    gen = importlib.import_module(model.compiled)
    z = np.array([x[name] for name in gen.STATES], dtype=float)
    out = np.empty_like(z)
    new = gen.change_gear_rule(CLUTCH_STATES.index(clutch), z, float(ratio_old), float(ratio_new),
                               param_vector(P, gen), out)
    return {**x, **dict(zip(gen.STATES, out.tolist()))}, CLUTCH_STATES[new]
