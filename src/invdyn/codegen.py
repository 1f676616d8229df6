"""Print the engine's symbolic inverse as a plain numpy module, so runtimes need no sympy.

``python -m invdyn.codegen`` regenerates the modules of the built-in models
(``src/invdyn/generated/``); ``python -m invdyn.codegen package.module:MODEL path.py`` does
it for a model of your own. The tests check that the committed modules are up to date.

Every generated function takes ``(x, Y, held, P)``, positionally: ``x`` maps state names to
values, ``Y[i][k]`` is the k-th time derivative of output i, ``held`` maps the mode's held
inputs, held states and the disturbances and their time derivatives (``road_grade``,
``road_grade_d1``, ...; absent ones are 0) to values, ``P`` is the parameter dataclass. Values may be floats or
numpy arrays (everything is elementwise). Per mode ``<m>`` the module defines

* ``<m>_state``: psi^-1, the non-eta states from (eta, Y) (absent if not explicit),
* ``<m>_inputs``: u_d = beta^-1 (Y^(r) - alpha) from the state and Y[i][r_i] (eq. 14),
* ``<m>_eta_rate``: eta' from the state and Y[i][r_i] (eq. 16 before substituting psi^-1),
* ``<m>_xi``: the output derivatives (y, y', ..., y^(r-1)) that a state implies,
* ``<m>_beta_det``: det beta (nonsingular where the inverse exists),
* ``<m>_zd_jacobian``: ds/deta flattened row by row (absent if psi^-1 is not explicit),

and ``MODES``, a dict of the metadata (relative degree, eta, free and held names).
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import sys
from dataclasses import fields
from pathlib import Path

import sympy as sp
from sympy.matrices.utilities import dotprodsimp
from sympy.printing.numpy import NumPyPrinter
from sympy.printing.pycode import PythonCodePrinter

from . import engine, forward_kernel
from .inversion import ModeAnalysis, analyse
from .modeldef import CLUTCH_STATES, ModelDefinition, SymbolicParams
from .ops import SYMBOLIC
from .registry import REGISTRY

GENERATED_DIR = Path(__file__).resolve().parent / "generated"
#: numba flags of a compiled function that allocates nothing: without the runtime's reference
#: counting. numba counts references to every array a call passes, atomically, at every call;
#: that was half of the hybrid inverse's time (SP on NEDC 19.4 -> 8.6 ms, FP 39.4 -> 23.6 ms)
NO_RUNTIME = "cache=True, _nrt=False"
#: the flags of one that allocates, explicit: a compiled callee inherits the caller's unless it sets them
RUNTIME = "cache=True, _nrt=True"


class _Printer(NumPyPrinter):
    def _print_Symbol(self, expr):
        return str(expr)

    def _print_Piecewise(self, expr):
        """Nested ``numpy.where`` (first true condition wins, as ``numpy.select``): select
        broadcasts every branch and costs tens of microseconds on the scalars of one grid point."""
        out = "numpy.nan"
        for value, condition in reversed(expr.args):
            if condition == sp.true:
                out = self._print(value)
            else:
                out = f"numpy.where({self._print(condition)}, {self._print(value)}, {out})"
        return out


def _cse(exprs: list) -> tuple[list, list, list[str]]:
    """Common subexpressions of ``exprs``: (replacements ``_c<i>``, the reduced expressions,
    the names of the model's symbols they use, sorted)."""
    exprs = [sp.sympify(e) for e in exprs]
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_c"), optimizations="basic")
    used = set()
    for e in [*reduced, *(r for _, r in replacements)]:
        used |= {s.name for s in e.free_symbols}
    return replacements, reduced, sorted(s for s in used if not s.startswith("_c"))


def _output_symbol(s: str) -> tuple[int, int] | None:
    """(output i, derivative k) of a reference symbol ``y<i>_<k>``; None for any other name."""
    if s.startswith("y") and "_" in s and s[1:].split("_")[0].isdigit():
        i, k = s[1:].split("_")
        return int(i), int(k)
    return None


def _function(name: str, doc: str, exprs: list, analysis: ModeAnalysis) -> str:
    replacements, reduced, used = _cse(exprs)
    model = analysis.model
    params = set(analysis_param_names(model))
    held = set(analysis.held_inputs) | set(analysis.mode.held_states)
    disturbances = set(model.disturbances) | set(analysis.disturbance_rates)
    # the arguments are underscored so that no model symbol (a state called x) can shadow them
    lines = [f"def {name}(_x, _Y, _held, _P):", f'    """{doc}"""']
    for s in used:
        if s in model.state_names and s not in held:
            lines.append(f"    {s} = _x[{s!r}]")
        elif s in disturbances:     # absent: level road (a disturbance of 0, constant)
            lines.append(f"    {s} = _held.get({s!r}, 0.0)")
        elif s in held:
            lines.append(f"    {s} = _held[{s!r}]")
        elif _output_symbol(s):
            lines.append(f"    {s} = _Y[{_output_symbol(s)[0]}][{_output_symbol(s)[1]}]")
        elif s in params:
            lines.append(f"    {s} = _P.{s}")
        else:
            raise ValueError(f"{model.name}: unknown symbol {s} in {name}")
    printer = _Printer({"fully_qualified_modules": True, "allow_unknown_functions": False})
    # numpy.select evaluates every branch of a Piecewise: silence the branches not taken
    lines.append("    with numpy.errstate(all='ignore'):")
    for sym, e in replacements:
        lines.append(f"        {sym} = {printer.doprint(e)}")
    body = ", ".join(printer.doprint(e) for e in reduced)
    lines.append(f"        return ({body}{',' if len(reduced) == 1 else ''})")
    return "\n".join(lines) + "\n"


def analysis_param_names(model: ModelDefinition):
    return [f.name for f in fields(model.params) if not isinstance(f.default, tuple)]


_ANALYSES: dict = {}


def _analysis(model: ModelDefinition, mode) -> ModeAnalysis:
    """:func:`invdyn.inversion.analyse` of a mode, once per run (the numpy and the compiled
    inverse modules are printed from the same analysis)."""
    key = (id(model), mode.name)
    if key not in _ANALYSES:
        _ANALYSES[key] = (model, analyse(model, mode))      # the model kept, so its id stays its own
    return _ANALYSES[key][1]


def _beta_det(a: ModeAnalysis):
    # sympy's intermediate simplification (dotprodsimp) blows a 2x2 determinant of DE up
    # a thousandfold; the plain product is what we want
    with dotprodsimp(False):
        return a.beta.det()


def generate_source(model: ModelDefinition) -> str:
    """The text of the generated module for ``model`` (deterministic)."""
    parts = [f'"""Generated by ``python -m invdyn.codegen`` from the {model.name} model definition: do not edit.\n\n'
             f'{model.description}\n"""\n', "import numpy\n\n", "MODES = {}\n"]
    for mode in model.modes:
        a = _analysis(model, mode)
        m = mode.name
        parts.append("\n")
        if a.solved is not None:
            parts.append(_function(f"{m}_state", f"psi^-1 of mode {m}: states {tuple(a.solved)} from eta and Y.",
                                   list(a.solved.values()), a) + "\n")
        parts.append(_function(f"{m}_inputs", f"Required inputs {mode.free} of mode {m} (eq. 14).",
                               [a.inputs[n] for n in mode.free], a) + "\n")
        if a.eta:
            parts.append(_function(f"{m}_eta_rate", f"Rates of eta = {a.eta} in mode {m} (eq. 16).",
                                   a.eta_rate, a) + "\n")
        parts.append(_function(f"{m}_xi", f"Output derivatives xi that a state implies in mode {m}.", a.xi, a) + "\n")
        parts.append(_function(f"{m}_beta_det", f"det beta of mode {m}.", [_beta_det(a)], a) + "\n")
        if a.zero_dynamics_jacobian is not None and a.eta:
            parts.append(_function(f"{m}_zd_jacobian", f"ds/deta of mode {m}, row by row.",
                                   list(a.zero_dynamics_jacobian), a) + "\n")
        eta_syms = [sp.Symbol(n, real=True) for n in a.eta]
        affine = a.zero_dynamics_jacobian is not None and not any(
            e.has(*eta_syms) for e in a.zero_dynamics_jacobian) if a.eta else False
        meta = {"relative_degree": a.relative_degree, "eta": a.eta, "eta_affine": affine, "free": tuple(mode.free),
                "held_inputs": a.held_inputs, "disturbance_rates": a.disturbance_rates, "held_states": tuple(mode.held_states), "states": a.states,
                "solved": tuple(a.solved) if a.solved is not None else None}
        parts.append(f"MODES[{m!r}] = {meta!r}\n")
    return "".join(parts)


class _ScalarPrinter(PythonCodePrinter):
    """Plain Python scalar code (math functions, conditional expressions) that numba compiles."""

    def _print_Symbol(self, expr):
        return str(expr)


def _forward_symbol(model: ModelDefinition, args: tuple[str, ...]):
    """Where a forward function's symbol lives: the state, input and parameter arrays."""
    params = set(analysis_param_names(model))

    def resolve(s):
        if s in model.state_names:
            return f"_x[X_{s}]"
        if s in model.input_names and "_u" in args:
            return f"_u[U_{s}]"
        return f"_P[P_{s}]" if s in params else None
    return resolve


class _Derived:
    """The parameter-only subexpressions of a compiled module, hoisted out of its functions.

    The functions run millions of times per cycle with the same parameters: a subexpression of
    parameters alone (``psi_linear_ratio**(2/heat_capacity_ratio)``, ``gravity*vehicle_mass``)
    is computed once, by the module's ``derive(_P)``, into the parameter array after the
    parameters (named indices ``D_<k>``), and the functions read it from there."""

    def __init__(self, params):
        self.params = set(params)
        self.exprs: dict = {}           # expression -> its symbol _d<k>

    def _symbol(self, e):
        if e not in self.exprs:
            self.exprs[e] = sp.Symbol(f"_d{len(self.exprs)}", real=True)
        return self.exprs[e]

    def _of_params(self, e) -> bool:
        return bool(e.free_symbols) and all(s.name in self.params for s in e.free_symbols)

    def hoist(self, e):
        """``e`` with every largest parameter-only subexpression (sum or product of parameter-only
        terms included) replaced by its symbol."""
        if e.is_Atom:
            return e
        if isinstance(e, sp.Expr) and self._of_params(e):
            return self._symbol(e)
        if isinstance(e, (sp.Add, sp.Mul)):
            fixed = [a for a in e.args if isinstance(a, sp.Expr) and self._of_params(a)]
            rest = [self.hoist(a) for a in e.args if not (isinstance(a, sp.Expr) and self._of_params(a))]
            if len(fixed) > 1 or (fixed and not fixed[0].is_Atom):
                fixed = [self._symbol(e.func(*fixed))]
            return e.func(*fixed, *rest)
        return e.func(*[self.hoist(a) for a in e.args])

    def is_derived(self, name: str) -> bool:
        return name.startswith("_d") and name[2:].isdigit()

    def source(self, names) -> str:
        """Their indices and ``derive(_P)``, which fills them (numpy's error model: a quantity
        of a branch a parameter set never takes may be infinite there without stopping it)."""
        n = len(names)
        lines = [f"N_PARAMS = {n}\n", f"N_DERIVED = {len(self.exprs)}\n"]
        lines += [f"D_{k} = {n + k}\n" for k in range(len(self.exprs))]
        body = _scalar_function("derive", "Fill the derived parameters ``_P[D_<k>]`` from the parameters.",
                                list(self.exprs), None, ("_P",), False,
                                lambda s: f"_P[P_{s}]" if s in self.params else None,
                                out=lambda i: f"_P[D_{i}]", error_model="numpy")
        return "".join(lines) + "\n\n" + body


def _scalar_function(name: str, doc: str, exprs: list, model: ModelDefinition, args: tuple[str, ...],
                     returns: bool, resolve=None, derived: _Derived | None = None, out=None,
                     error_model: str | None = None) -> str:
    """A numba function of arrays ``args`` that indexes them with the module's named indices
    (``resolve(symbol)``: the array element a symbol is; default the forward functions' state,
    input and parameter arrays); it returns the single expression, or writes all into ``_out``
    (``out(i)``: where the i-th goes instead). With ``derived`` its parameter-only
    subexpressions are read from the derived parameters."""
    if derived is not None:
        exprs = [derived.hoist(sp.sympify(e)) for e in exprs]
    replacements, reduced, used = _cse(exprs)
    resolve = resolve or _forward_symbol(model, args)
    flags = NO_RUNTIME + (f", error_model={error_model!r}" if error_model else "")
    lines = [f"@numba.njit({flags})", f"def {name}({', '.join(args)}):", f'    """{doc}"""']
    for s in used:
        where = f"_P[D_{s[2:]}]" if derived is not None and derived.is_derived(s) else resolve(s)
        if where is None:
            raise ValueError(f"{model.name if model else ''}: unknown symbol {s} in {name}")
        lines.append(f"    {s} = {where}")
    printer = _ScalarPrinter({"fully_qualified_modules": True, "allow_unknown_functions": False})
    for sym, e in replacements:
        lines.append(f"    {sym} = {printer.doprint(e)}")
    if returns:
        lines.append(f"    return float({printer.doprint(reduced[0])})")
    else:
        for i, e in enumerate(reduced):
            lines.append(f"    {out(i) if out else f'_out[{i}]'} = {printer.doprint(e)}")
    return "\n".join(lines) + "\n"


def _by_state(kind: str, args: str, states: list[str], returns: bool) -> str:
    """``kind(state, args)``: the driveline state's own ``kind_<name>`` by its index."""
    lines = [f"@numba.njit({NO_RUNTIME})", f"def {kind}(state, {args}):",
             f'    """{kind}_<name> of the driveline state with index ``state``."""']
    for i, name in enumerate(states):
        call = f"{kind}_{name}({args})"
        lines.append(f"    {'if' if i == 0 else 'elif'} state == {i}:")
        lines.append(f"        {'return ' if returns else ''}{call}")
    if returns:
        lines.append("    return 0.0")
    return "\n".join(lines) + "\n"


def generate_compiled_source(model: ModelDefinition) -> str:
    """The text of the compiled forward module of a model with a driveline (deterministic): per
    driveline state its rates with the fuel flow, the fuel flow alone, its drive force from rest, its lock-up margin
    and reset; the same chosen by state index; :mod:`invdyn.forward_kernel`'s kernel; and a power
    train's gear-change rule (``HybridRules.compiled_rules``, ``change_gear_rule``)."""
    P = SymbolicParams(model.params)
    x = {n: sp.Symbol(n, real=True) for n in model.state_names}
    u = {n: sp.Symbol(n, real=True) for n in model.input_names}
    names = analysis_param_names(model)
    states = [d.name for d in model.driveline]
    parts = [f'"""Generated by ``python -m invdyn.codegen`` from the {model.name} model definition: do not edit.\n\n'
             f'Scalar forward equations of every driveline state and the forward kernel of\n'
             f':mod:`invdyn.forward_kernel`, compiled by numba (arrays indexed by the named indices below;\n'
             f':func:`invdyn.forward_kernel.param_vector` builds the parameter array, the parameters\n'
             f'followed by the derived ones that ``derive`` fills).\n"""\n',
             "import math  # noqa: F401\n\nimport numba\nimport numpy as np\n\n",
             f"STATES = {model.state_names!r}\n", f"INPUTS = {model.input_names!r}\n",
             f"PARAMS = {tuple(names)!r}\n", f"DRIVELINE = {tuple(states)!r}\n",
             f"N_STATES = {len(model.states)}\n", f"N_INPUTS = {len(model.inputs)}\n",
             f"SWITCHES_TO = {tuple(states.index(d.switches_to) if d.switches_to else -1 for d in model.driveline)!r}\n",
             f"RELEASE_MARGIN = {forward_kernel.RELEASE_MARGIN!r}\n", f"BISECTIONS = {forward_kernel.BISECTIONS!r}\n",
             f"STABLE_LAMBDA_H = {forward_kernel.STABLE_LAMBDA_H!r}\n"]
    if model.hybrid is not None:      # the clutch states' indices, for the compiled rules
        parts.append(f"{', '.join(f'CLUTCH_{c.upper()}' for c in CLUTCH_STATES)} = "
                     f"{', '.join(str(i) for i in range(len(CLUTCH_STATES)))}\n")
    for i, n in enumerate(model.state_names):
        parts.append(f"X_{n} = {i}\n")
    for i, n in enumerate(model.input_names):
        parts.append(f"U_{n} = {i}\n")
    for i, n in enumerate(names):
        parts.append(f"P_{n} = {i}\n")
    derived, derived_at = _Derived(names), len(parts)
    arrays = ("_x", "_u", "_P")
    for d in model.driveline:
        rates = d.rhs(x, u, P, SYMBOLIC)
        exprs = [rates[n] for n in model.state_names] + [d.fuel_rate(x, u, P, SYMBOLIC)]
        margin = d.switch_margin(x, u, P, SYMBOLIC) if d.switch_margin else sp.Float(-1.0)
        after = d.on_switch(x, P, SYMBOLIC) if d.on_switch else x
        parts += ["\n\n" + _scalar_function(f"rates_{d.name}", f"dx/dt while moving, then the fuel flow, in {d.name}.",
                                             exprs, model, arrays + ("_out",), False, derived=derived),
                  "\n\n" + _scalar_function(f"fuel_rate_{d.name}", f"The fuel flow alone in {d.name}. [kg/s]",
                                             [d.fuel_rate(x, u, P, SYMBOLIC)], model, arrays, True, derived=derived),
                  "\n\n" + _scalar_function(f"drive_force_{d.name}", f"Drive force from rest net of the road load in {d.name}. [N]",
                                             [d.drive_force(x, u, P, SYMBOLIC)], model, arrays, True, derived=derived),
                  "\n\n" + _scalar_function(f"switch_margin_{d.name}", f"{d.name} switches to {d.switches_to} where this rises through 0."
                                             if d.switches_to else f"{d.name} never switches by itself (-1).",
                                             [margin], model, arrays, True, derived=derived),
                  "\n\n" + _scalar_function(f"on_switch_{d.name}", f"The state as {d.name} switches"
                                             + (f" to {d.switches_to}." if d.on_switch else " (unchanged)."),
                                             [after[n] for n in model.state_names], model, ("_x", "_P", "_out"), False,
                                             derived=derived)]
    if model.hybrid is not None:
        wheel = {n: sp.Symbol(n, real=True) for n in ("v", "accel", "road_grade")}
        where = {"v": "_v", "accel": "_a", "road_grade": "_grade"}
        parts.append("\n\n" + _scalar_function(
            "wheel_force", "The force at the wheels for acceleration _a at speed _v on grade _grade (HybridRules.wheel_force). [N]",
            [model.hybrid.wheel_force(wheel["v"], wheel["accel"], wheel["road_grade"], P, SYMBOLIC)], model,
            ("_v", "_a", "_grade", "_P"), True, lambda s: where.get(s, f"_P[P_{s}]" if s in set(names) else None),
            derived=derived))
    parts += ["\n\n" + _by_state("rates", "_x, _u, _P, _out", states, False),
              "\n\n" + _by_state("fuel_rate", "_x, _u, _P", states, True),
              "\n\n" + _by_state("drive_force", "_x, _u, _P", states, True),
              "\n\n" + _by_state("switch_margin", "_x, _u, _P", states, True),
              "\n\n" + _by_state("on_switch", "_x, _P, _out", states, False)]
    parts.insert(derived_at, derived.source(names))
    parts.append("\n\n# the kernel of invdyn.forward_kernel, verbatim\n")
    for fn in forward_kernel.KERNEL:
        parts.append(f"\n\n@numba.njit({RUNTIME})\n" + inspect.getsource(fn))
    if model.hybrid is not None and model.hybrid.compiled_rules:
        parts.append(f"\n\n# the gear-change rule of {model.hybrid.compiled_rules[-1].__module__} "
                     f"(HybridRules.compiled_rules), verbatim\n")
        for fn in model.hybrid.compiled_rules:
            parts.append(f"\n\n@numba.njit({RUNTIME})\n" + inspect.getsource(fn))
    return "".join(parts)


def _held_layout(model: ModelDefinition, analyses) -> tuple[str, ...]:
    """The values every mode's compiled functions take in their ``_h`` array, in order (one
    layout for the model, so an engine that switches modes fills it once): the model's inputs,
    then the disturbances' time derivatives any mode uses (0 on level road). A mode reads what
    it holds and ignores the rest; a state a mode holds (FP's engine speed at idle) is read from
    ``_x``, where the engine keeps it at its held value."""
    rates = dict.fromkeys(r for a in analyses for r in a.disturbance_rates)
    return tuple(dict.fromkeys((*model.input_names, *model.disturbances, *rates)))


def _index_table(rows, width) -> str:
    """A tuple of int tuples as numpy source, padded with -1 (numba reads a global array as a constant)."""
    return "np.array(" + repr([list(r) + [-1] * (width - len(r)) for r in rows] or [[-1]]) + ", dtype=np.int64)"


def _by_mode(kind: str, modes: list, has, returns: bool = False) -> str:
    """``kind(m, _x, _Y, _h, _P[, _out])``: mode ``m``'s own ``<mode>_kind`` by its index in
    ``MODE_NAMES`` (a mode without one does nothing)."""
    args = "_x, _Y, _h, _P" + ("" if returns else ", _out")
    lines = [f"@numba.njit({NO_RUNTIME})", f"def {kind}(m, {args}):",
             f'    """{kind} of the mode with index ``m`` (``MODE_NAMES``)."""']
    first = True
    for i, name in enumerate(modes):
        if not has(name):
            continue
        lines.append(f"    {'if' if first else 'elif'} m == {i}:")
        lines.append(f"        {'return ' if returns else ''}{name}_{kind}({args})")
        first = False
    if returns:
        lines.append("    return 0.0")
    elif first:
        lines.append("    pass")
    return "\n".join(lines) + "\n"


def generate_inverse_compiled_source(model: ModelDefinition) -> str:
    """The text of the compiled inverse module of ``model`` (deterministic): every mode's
    functions of the numpy module (psi^-1, the required inputs, the zero dynamics and their
    Jacobian, xi, det beta) as scalar numba code on arrays, from the same analysis, for the
    compiled engine, and the same chosen by the mode's index. Arguments: ``_x`` the state
    (``X_<name>``; a state the mode holds is read from there too), ``_Y`` the reference, output
    i's k-th derivative at ``[i, k]``, ``_h`` the held values (one layout for every mode:
    ``HELD``, ``H_<name>``), ``_P`` the parameters (``P_<name>``) and the derived parameters
    after them (``D_<k>``, filled by ``derive``: :func:`invdyn.forward_kernel.param_vector`
    builds the array); vector results go into ``_out``. Per mode (``MODE_NAMES`` order):
    ``MODE_R`` its relative degree, ``MODE_ETA`` the state indices of eta, ``MODE_SOLVED`` those
    of the states ``solve`` writes first (then the free inputs), padded with -1, and their
    numbers ``MODE_N_ETA``, ``MODE_N_SOLVED``."""
    names = analysis_param_names(model)
    analyses = [_analysis(model, mode) for mode in model.modes]
    held = _held_layout(model, analyses)
    modes = [mode.name for mode in model.modes]
    index = {n: i for i, n in enumerate(model.state_names)}
    parts = [f'"""Generated by ``python -m invdyn.codegen`` from the {model.name} model definition: do not edit.\n\n'
             f'The inverse of every mode as scalar numba code on arrays: the functions of\n'
             f'``{model.generated}``, from the same analysis (see\n'
             f':func:`invdyn.codegen.generate_inverse_compiled_source` for the arguments).\n"""\n',
             "import math  # noqa: F401\n\nimport numba\nimport numpy as np\n\n",
             f"STATES = {model.state_names!r}\n", f"PARAMS = {tuple(names)!r}\n", f"HELD = {held!r}\n",
             f"MODE_NAMES = {tuple(modes)!r}\n", "MODES = {}\n"]
    parts += [f"X_{n} = {i}\n" for i, n in enumerate(model.state_names)]
    parts += [f"P_{n} = {i}\n" for i, n in enumerate(names)]
    parts += [f"H_{n} = {i}\n" for i, n in enumerate(held)]
    parts += [f"M_{m} = {i}\n" for i, m in enumerate(modes)]
    parts += [f"MODE_R = np.array({[a.relative_degree[0] for a in analyses]!r}, dtype=np.int64)\n",
              f"MODE_ETA = {_index_table([[index[n] for n in a.eta] for a in analyses], len(model.states))}\n",
              f"MODE_SOLVED = {_index_table([[index[n] for n in (a.solved or ())] for a in analyses], len(model.states))}\n",
              f"MODE_N_ETA = np.array({[len(a.eta) for a in analyses]!r}, dtype=np.int64)\n",
              f"MODE_N_SOLVED = np.array({[len(a.solved or ()) for a in analyses]!r}, dtype=np.int64)\n"]
    derived, derived_at = _Derived(names), len(parts)
    params = set(names)
    args = ("_x", "_Y", "_h", "_P")
    emitted = set()                     # the functions printed, "<mode>_<kind>"
    for mode, a in zip(model.modes, analyses):
        m = mode.name

        def resolve(s):
            if s in model.state_names:
                return f"_x[X_{s}]"
            if s in held:
                return f"_h[H_{s}]"
            if _output_symbol(s):
                return f"_Y[{_output_symbol(s)[0]}, {_output_symbol(s)[1]}]"
            return f"_P[P_{s}]" if s in params else None

        def emit(name, doc, exprs, returns=False):
            emitted.add(f"{m}_{name}")
            parts.append("\n\n" + _scalar_function(f"{m}_{name}", doc, exprs, model, args if returns else args + ("_out",),
                                                  returns, resolve, derived=derived))
        if a.solved is not None:
            emit("state", f"psi^-1 of mode {m}: states {tuple(a.solved)} from eta and Y.", list(a.solved.values()))
        emit("inputs", f"Required inputs {mode.free} of mode {m} (eq. 14).", [a.inputs[n] for n in mode.free])
        if a.solved is not None:
            # both at once from (eta, Y), sharing their subexpressions: what a walk along the
            # reference needs at every point
            solved = {sp.Symbol(n, real=True): e for n, e in a.solved.items()}
            emit("solve", f"psi^-1 and the required inputs of mode {m} at once: states {tuple(a.solved)}, "
                          f"then inputs {mode.free}, from eta and Y.",
                 list(a.solved.values()) + [a.inputs[n].xreplace(solved) for n in mode.free])
        if a.eta:
            emit("eta_rate", f"Rates of eta = {a.eta} in mode {m} (eq. 16).", a.eta_rate)
        emit("xi", f"Output derivatives xi that a state implies in mode {m}.", a.xi)
        emit("beta_det", f"det beta of mode {m}.", [_beta_det(a)], returns=True)
        if a.zero_dynamics_jacobian is not None and a.eta:
            emit("zd_jacobian", f"ds/deta of mode {m}, row by row.", list(a.zero_dynamics_jacobian))
        meta = {"relative_degree": a.relative_degree, "eta": a.eta, "free": tuple(mode.free),
                "held": tuple(dict.fromkeys((*a.held_inputs, *mode.held_states, *model.disturbances, *a.disturbance_rates))),
                "solved": tuple(a.solved) if a.solved is not None else None}
        parts.append(f"\n\nMODES[{m!r}] = {meta!r}\n")
    for kind in ("solve", "inputs", "eta_rate", "xi", "zd_jacobian"):
        parts.append("\n\n" + _by_mode(kind, modes, lambda name, kind=kind: f"{name}_{kind}" in emitted))
    parts.insert(derived_at, derived.source(names))
    return "".join(parts)


def generate_engine_source(model: ModelDefinition) -> str:
    """The text of the compiled hybrid inverse of a model with hybrid rules and a driveline
    (deterministic): :mod:`invdyn.engine`'s functions verbatim, bound to the model's compiled
    inverse and forward modules and to its hybrid rules as tables over the clutch states."""
    from . import sp as _sp         # the gear selector's rule and its constants (shared by the power trains)
    h = model.hybrid
    modes = [m.name for m in model.modes]
    driveline = [d.name for d in model.driveline]
    by_name = {d.name: d for d in model.driveline}
    analyses = [_analysis(model, mode) for mode in model.modes]
    held = _held_layout(model, analyses)
    missing = [n for n in ("v", "p_i") if n not in model.state_names] + \
        [n for n in ("A_eff", "brake_force", "drive_ratio", "road_grade") if n not in model.input_names]
    if missing:
        raise ValueError(f"{model.name}: the compiled hybrid inverse needs the states v, p_i and the inputs A_eff, "
                         f"brake_force, drive_ratio, road_grade; missing {missing}")

    def index(table, names):
        return [names.index(table[c]) if c in table else -1 for c in CLUTCH_STATES]
    switch = [driveline.index(c) if c in by_name and by_name[c].switch_margin is not None and by_name[c].switches_to
              else -1 for c in CLUTCH_STATES]
    held_at_idle = [[int(s in h.held_at_idle.get(c, ())) for s in model.state_names] for c in CLUTCH_STATES]
    grade_at = [n for n in held if n == "road_grade" or n.startswith("road_grade_d")]
    gen, comp = model.inverse_compiled.rsplit(".", 1)[-1], model.compiled.rsplit(".", 1)[-1]
    parts = [f'"""Generated by ``python -m invdyn.codegen`` from the {model.name} model definition: do not edit.\n\n'
             f'The compiled hybrid inverse of :mod:`invdyn.engine`, verbatim, bound to {gen} (``inv``),\n'
             f'{comp} (``fwd``) and the hybrid rules of the model below.\n"""\n',
             "import math  # noqa: F401\n\nimport numba\nimport numpy as np\n\n",
             f"from . import {gen} as inv, {comp} as fwd  # noqa: F401\n\n",
             f"CLUTCH_STATES = {CLUTCH_STATES!r}\n"]
    parts += [f"{c.upper()} = {i}\n" for i, c in enumerate(CLUTCH_STATES)]
    parts += [f"N_STATES = {len(model.states)}\n",
              f"R = {max(a.relative_degree[0] for a in analyses)}\n",
              "X_V = inv.X_v\nX_P_I = inv.X_p_i\n",
              f"THROTTLE_MODE = np.array({index(h.throttle_modes, modes)!r}, dtype=np.int64)\n",
              f"BRAKE_MODE = np.array({index(h.brake_modes, modes)!r}, dtype=np.int64)\n",
              f"DRIVELINE_OF = np.array({index(h.driveline_of, driveline)!r}, dtype=np.int64)\n",
              f"CLUTCH_OF = np.array({[CLUTCH_STATES.index(h.clutch_of[d]) if d in h.clutch_of else -1 for d in driveline]!r}, "
              f"dtype=np.int64)\n",
              f"SWITCH_STATE = np.array({switch!r}, dtype=np.int64)\n",
              f"HELD_AT_IDLE = np.array({held_at_idle!r}, dtype=np.int64)\n",
              f"GRADE_AT = np.array([{', '.join(f'inv.H_{n}' for n in grade_at)}], dtype=np.int64)\n",
              f"STOP_SPEED = {_sp.STOP_SPEED!r}\n", f"SHORTEST_NEUTRAL = {_sp.SHORTEST_NEUTRAL!r}\n",
              f"SHORTEST_GEAR_HOLD = {_sp.SHORTEST_GEAR_HOLD!r}\n"]
    for name in ("THROTTLE", "BRAKE", "SATURATED", "CLOSED", "RELEASE", "TINY", "AT_CLOSED", "AT_REST",
                 "CLAMPED_SUBSTEP", "BISECTIONS", "MAX_VISITS", "MAX_EVENTS", "OK", "FAILED", "INV_FACTORIAL", "N_TRACE",
                 "N_COUNTS"):
        parts.append(f"{name} = {getattr(engine, name)!r}\n")
    parts.append(f"\n\n# the gear selector's rule, invdyn.sp.shift_rule, verbatim\n\n@numba.njit({NO_RUNTIME})\n"
                 + inspect.getsource(_sp.shift_rule))
    parts.append("\n\n# the hybrid inverse of invdyn.engine, verbatim\n")
    for fn in engine.ENGINE:
        # run_case allocates the scratch, run_cases each case's traces
        flags = {engine.run_case: RUNTIME, engine.run_cases: RUNTIME + ", parallel=True"}.get(fn, NO_RUNTIME)
        parts.append(f"\n\n@numba.njit({flags})\n" + inspect.getsource(fn))
    return "".join(parts)


def engine_path(model: ModelDefinition) -> Path:
    return GENERATED_DIR / (model.engine.rsplit(".", 1)[-1] + ".py")


def inverse_compiled_path(model: ModelDefinition) -> Path:
    return GENERATED_DIR / (model.inverse_compiled.rsplit(".", 1)[-1] + ".py")


def compiled_path(model: ModelDefinition) -> Path:
    return GENERATED_DIR / (model.compiled.rsplit(".", 1)[-1] + ".py")


def write(model: ModelDefinition, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(generate_source(model))
    return path


def builtin_models() -> list[ModelDefinition]:
    return [e.definition for e in REGISTRY.values()]


def generated_path(model: ModelDefinition) -> Path:
    return GENERATED_DIR / (model.generated.rsplit(".", 1)[-1] + ".py")


def _load(spec: str) -> ModelDefinition:
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr or "MODEL")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", nargs="?", help="package.module:ATTR of a ModelDefinition (default: all built-ins)")
    parser.add_argument("path", nargs="?", type=Path, help="where to write the module")
    args = parser.parse_args(argv)
    if args.model:
        model = _load(args.model)
        print(write(model, args.path or generated_path(model)))
    else:
        for model in builtin_models():
            print(write(model, generated_path(model)))
            inverse_compiled_path(model).write_text(generate_inverse_compiled_source(model))
            print(inverse_compiled_path(model))
            if model.driveline:
                compiled_path(model).write_text(generate_compiled_source(model))
                print(compiled_path(model))
            if model.driveline and model.hybrid is not None:
                engine_path(model).write_text(generate_engine_source(model))
                print(engine_path(model))
    return 0


if __name__ == "__main__":
    sys.exit(main())
