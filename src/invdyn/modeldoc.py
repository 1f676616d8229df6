"""docs/models.md, generated from the model definitions: ``python -m invdyn.modeldoc [--check]``.

For every model of :data:`invdyn.registry.REGISTRY` the document gives its states, inputs and
outputs, its equations as sympy prints them (LaTeX), the input-affine split
dx/dt = f(x) + g(x) u and y = h(x) of every mode, the relative degrees and internal
coordinates eta (read from the generated modules' ``MODES``: the symbolic analysis of
:mod:`invdyn.inversion` is not rerun), the eigenvalues of the zero dynamics and of the forward
model at stated operating points (numerically, with :mod:`invdyn.stable_inversion`), and every
parameter with its unit, default, range and meaning.

The equations are the model's own functions evaluated with sympy symbols, never retyped.
Where they are long they are shown with named sub-expressions (:class:`Term`): each name is
one of the model's helper functions (throttle flow, engine torque, ...) evaluated the same
way, and the generator checks numerically that putting the definitions back gives the
model's expressions (:class:`Namer`). Which helpers get a name, and the short symbols of the
parameters, are the presentation choices of this module (:data:`SPECS`); a model without a
spec is printed in full with field names as symbols.

The output is deterministic: no dates or timings, numbers rounded to a fixed number of
significant digits (eigenvalues to 3), so that ``--check`` (and ``tests/test_modeldoc.py``)
can compare the committed file with a fresh generation on any machine. It does depend on
sympy's LaTeX printer: another sympy release may print the same equations differently, and
then the file is regenerated like any other generated file.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import math
import re
import sys
from collections import Counter
from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import sympy as sp
from sympy.core.function import AppliedUndef
from sympy.printing.latex import LatexPrinter

from . import de, fp
from . import sp as sp_model
from .modeldef import ModelDefinition, SymbolicParams
from .registry import REGISTRY
from .ops import NUMERIC, SYMBOLIC
from .stable_inversion import ZeroDynamics, classify, constant_Y

DOC_PATH = Path(__file__).resolve().parents[2] / "docs" / "models.md"
"""Where ``python -m invdyn.modeldoc`` writes the document (the repository's docs/)."""

EIG_DIGITS = 3
"""Significant digits of eigenvalues: far above the solvers' round-off, so the same everywhere."""

VALUE_DIGITS = 4
"""Significant digits of operating-point values."""

DISPLAY = ("$$", "$$")
"""Delimiters of display math, each on its own line (GitHub renders them; ```math fences also work)."""


def _display(*lines: str) -> list[str]:
    """A display-math block and the blank line after it."""
    return [DISPLAY[0], *lines, DISPLAY[1], ""]


# --------------------------------------------------------------------------- expressions
class _BranchlessOps:
    """The sympy backend with every ``where`` taking its else-branch and ``clip`` the identity.

    Evaluating a regularised flow function with it gives the unregularised one (the exact
    isentropic Psi), which then names the branches of the regularised one.
    """

    def __getattr__(self, name):
        return getattr(SYMBOLIC, name)

    @staticmethod
    def where(cond, a, b):
        return b

    @staticmethod
    def clip(x, lo, hi):
        return x


BRANCHLESS = _BranchlessOps()


@lru_cache(maxsize=None)
def _exact_number(value: float):
    """The exact number a float literal stands for (0.5 -> 1/2, 1.4142135623731 -> sqrt(2)), or None."""
    g = sp.nsimplify(value)
    if value == 0.0 or (abs(float(g) - value) <= 1e-14 * abs(value) and sp.count_ops(g) <= 4):
        return g
    return None


def canonical(expr, seen: set | None = None) -> sp.Expr:
    """``expr`` with exact numbers where the model wrote them as floats, and sympy's own Abs.

    The models compute with float literals (0.5, 4.0, sqrt(2.0 x)); printed exactly they read
    as 1/2, 4 and sqrt(2). FP's road load uses an Abs subclass (DiracDelta-free derivative);
    for printing it is |v|. ``seen`` collects the results and returns them unchanged (the
    function is idempotent, and a walk over a large tree per call adds up).
    """
    expr = sp.sympify(expr)
    if seen is not None and expr in seen:
        return expr
    reps = {}
    for a in expr.atoms(sp.Float, sp.Abs):                  # one walk for both
        if isinstance(a, sp.Float) and _exact_number(float(a)) is not None:
            reps[a] = _exact_number(float(a))
        elif isinstance(a, sp.Abs) and type(a) is not sp.Abs:
            reps[a] = sp.Abs(canonical(a.args[0]))
    out = expr.xreplace(reps) if reps else expr
    if seen is not None:
        seen.add(out)
    return out


def _replace(expr, old, new):
    """``expr`` with ``old`` replaced by ``new``, also where ``old`` is part of a sum or product.

    Structural, like :meth:`xreplace`, plus: a sum ``old`` inside a longer sum, and a product
    ``old`` among the factors of a longer product (a numeric factor may differ: -W_cyl).
    sympy's ``subs`` does this and more, but takes tens of seconds here.
    """
    if isinstance(old, sp.Add):
        # a sum also occurs negated: -F_road among the other forces
        candidates = [(Counter(old.args), new), (Counter((-old).args), -new)]

        def match(e):
            have = Counter(e.args)
            for need, value in candidates:
                if all(have[k] >= n for k, n in need.items()):
                    return sp.Add(value, *(have - need).elements())
            return e
    elif isinstance(old, sp.Mul):
        c_old, f_old = old.as_coeff_mul()
        need_f = Counter(f_old)

        def match(e):
            c, fs = e.as_coeff_mul()
            have = Counter(fs)
            if all(have[k] >= n for k, n in need_f.items()):
                return sp.Mul(new * (c / c_old), *(have - need_f).elements())
            return e
    else:
        return expr.xreplace({old: new})

    def visit(e):
        if e.is_Atom:
            return e
        args = [visit(a) for a in e.args]
        e = e.func(*args) if args != list(e.args) else e
        return match(e) if type(e) is type(old) else e

    return visit(expr)


@dataclass
class Term:
    """A named sub-expression: one of the model's helpers, evaluated with sympy symbols.

    Parameters
    ----------
    name
        Key of the term; its LaTeX comes from the spec's notation (default: sympy's rendering).
    meaning
        One line for the document.
    unit
        SI unit of its value.
    expr
        Its definition in the formal arguments ``args`` (may contain earlier terms).
    args
        Formal arguments (sympy symbols, often the model's own states); () for a plain symbol.
    uses
        Argument tuples at which the equations use it (default: ``args``).
    fold
        Print the definition with its Piecewise lifted to the top (one case distinction
        instead of nested ones); it is matched in the model's own, unfolded form.
    auto
        Find the uses in each expression instead (a term of one argument used at arguments not
        known in advance, such as Psi_0 at the critical ratio), see :meth:`Namer._uses`.
    placeholder
        Filled in by :class:`Namer`: the sympy Function (or Symbol) that stands for it.
    named
        Filled in by :class:`Namer`: ``expr`` with the earlier terms named.
    """

    name: str
    meaning: str
    unit: str
    expr: object
    args: tuple = ()
    uses: list | None = None
    fold: bool = False
    auto: bool = False
    placeholder: object = None
    named: object = None

    def at(self, *values):
        """The placeholder applied to ``values`` (the symbol itself for a term without arguments)."""
        return self.placeholder(*values) if self.args else self.placeholder


class NamingError(AssertionError):
    """Naming sub-expressions changed an expression's value: a term or one of its uses is wrong."""


class Namer:
    """Names sub-expressions of a model's equations (:class:`Term`, innermost first) and checks
    that naming preserved every expression's value.

    Parameters
    ----------
    values
        Points at which to compare expressions: each a dict symbol -> float covering every
        parameter, state and input symbol.
    """

    def __init__(self, values: list[dict]):
        self.terms: list[Term] = []
        self.values = values
        self._canonical: set = set()

    def canonical(self, expr):
        """:func:`canonical`, remembering its results."""
        return canonical(expr, self._canonical)

    def define(self, term: Term):
        """Add ``term`` (its definition is named with the terms before it) and return it."""
        term.expr = self.canonical(term.expr)
        term.placeholder = sp.Function(term.name) if term.args else sp.Symbol(term.name)
        term.named = self.name(term.expr)
        self.terms.append(term)
        return term

    def name(self, expr, before: Term | None = None):
        """``expr`` with every defined term (those defined before ``before``) replaced by its
        placeholder where it occurs."""
        expr = self.canonical(expr)
        terms = self.terms[:self.terms.index(before)] if before is not None else self.terms
        for t in terms:
            for values in self._uses(t, expr):
                old = t.named.xreplace(dict(zip(t.args, values))) if t.args else t.named
                expr = _replace(expr, old, t.at(*values))
        return expr

    @staticmethod
    def _uses(t: Term, expr) -> list:
        """The argument tuples at which to look for ``t`` in ``expr``.

        An ``auto`` term of one argument is looked for wherever ``expr`` raises something to a
        power to which the definition raises its argument (Psi_0: Pi^(2/gamma)); a search by
        sympy's Wild patterns finds the same but takes minutes on these expressions.
        """
        if not t.auto:
            return t.uses if t.uses is not None else [t.args]
        (arg,) = t.args
        exps = {e.exp for e in sp.preorder_traversal(t.named) if e.is_Pow and e.base == arg}
        found = {e.base for e in sp.preorder_traversal(expr) if e.is_Pow and e.exp in exps}
        return [(b,) for b in sorted(found, key=sp.default_sort_key)]

    def evaluate(self, expr, point: dict) -> float:
        """``expr`` at ``point`` (symbol -> float), each placeholder by its definition there.

        A walk over the tree in floats (:func:`_evaluate`): substituting numbers into the sympy
        trees rebuilds every Piecewise, and lambdify prints every tree; both take seconds here.
        """
        functions = {t.name: t for t in self.terms if t.args}
        symbols = {t.placeholder: t for t in self.terms if not t.args}
        memo: dict = {}

        def value(e, env):
            if e.is_Symbol:
                if e in env:
                    return env[e]
                if e in symbols:
                    return value(symbols[e].expr, point)
                raise KeyError(f"no value for {e}")
            name = type(e).__name__
            if isinstance(e, AppliedUndef) and name in functions:
                t = functions[name]
                args = [value(a, env) for a in e.args]
                return value(t.expr, {**point, **dict(zip(t.args, args))})
            return _evaluate(e, lambda a: value(a, env), memo if env is point else None)

        return value(sp.sympify(expr), point)

    def check(self, original, named, what: str):
        """Raise :class:`NamingError` unless ``named`` has the value of ``original`` (the model's).

        Symbols the points do not cover (a formal argument such as Pi) take the values 0.3, 0.7
        and 0.97 in turn: every branch of a flow function.
        """
        original = self.canonical(original)
        known = set(self.values[0]) | {t.placeholder for t in self.terms if not t.args}
        extra = sorted((original.free_symbols | named.free_symbols) - known, key=sp.default_sort_key)
        samples = [{s: value for s in extra} for value in (0.3, 0.7, 0.97)] if extra else [{}]
        for point in ({**p, **q} for p in self.values for q in samples):
            try:
                a, b = self.evaluate(original, point), self.evaluate(named, point)
            except (ValueError, ZeroDivisionError, OverflowError) as err:
                raise NamingError(f"{what}: cannot evaluate at the check point: {err}") from None
            if not abs(a - b) <= 1e-9 * max(abs(a), 1e-300):
                raise NamingError(f"{what}: the named form gives {b}, the model {a}")


_FLOAT_FUNCTIONS = {"tanh": math.tanh, "sin": math.sin, "cos": math.cos, "exp": math.exp, "log": math.log,
                    "Abs": abs, "sign": lambda x: float(np.sign(x))}
_RELATIONS = {"StrictLessThan": lambda a, b: a < b, "StrictGreaterThan": lambda a, b: a > b,
              "LessThan": lambda a, b: a <= b, "GreaterThan": lambda a, b: a >= b}


def _evaluate(e, value: Callable, memo: dict | None):
    """One node of a sympy tree in floats; ``value`` evaluates the children (``memo``: by node)."""
    if memo is not None and e in memo:
        return memo[e]
    name = type(e).__name__
    if e.is_Number or e is sp.pi or e.is_NumberSymbol:
        out = float(e)
    elif e.is_Add:
        out = math.fsum(value(a) for a in e.args)
    elif e.is_Mul:
        out = math.prod(value(a) for a in e.args)
    elif e.is_Pow:
        out = value(e.base) ** value(e.exp)
    elif isinstance(e, sp.Piecewise):
        out = next(value(expr) for expr, cond in e.args if value(cond))
    elif e in (sp.true, sp.false):
        out = bool(e)
    elif name in _RELATIONS:
        out = _RELATIONS[name](value(e.args[0]), value(e.args[1]))
    elif isinstance(e, sp.And):
        out = all(value(a) for a in e.args)
    elif isinstance(e, sp.Or):
        out = any(value(a) for a in e.args)
    elif isinstance(e, sp.Not):
        out = not value(e.args[0])
    elif name in _FLOAT_FUNCTIONS or isinstance(e, sp.Abs):
        out = _FLOAT_FUNCTIONS["Abs" if isinstance(e, sp.Abs) else name](value(e.args[0]))
    else:
        raise ValueError(f"cannot evaluate {name} in floats")
    if isinstance(out, complex):
        raise ValueError(f"complex value of {e}")
    if memo is not None:
        memo[e] = out
    return out


# --------------------------------------------------------------------------- printing
class _Printer(LatexPrinter):
    """sympy's LaTeX printer with the notation of a model: symbol and function names."""

    def __init__(self, notation: dict[str, str]):
        self.notation = notation
        super().__init__({"symbol_names": {}, "fold_short_frac": False})

    def _print_Symbol(self, expr, style="plain"):
        if expr.name in self.notation:
            return self.notation[expr.name]
        return super()._print_Symbol(expr, style)

    def _hprint_Function(self, func: str) -> str:
        if func in self.notation:
            return self.notation[func]
        return super()._hprint_Function(func)


def _fold(expr):
    """Lift Piecewise out of sums and functions (clip inside Psi's square root) and drop
    branches that can never be taken: one case distinction instead of nested ones."""
    return sp.piecewise_fold(expr)


def constants(expr, free: set, start: int = 1):
    """Repeated sub-expressions of ``expr`` that depend on parameters only, as named constants.

    sympy's cse finds every repeated sub-expression; the small ones and those that depend on a
    state, input or argument (``free``) are put back. Returns (expr, [(symbol, definition)]),
    the symbols named kappa_start, kappa_start+1, ...
    """
    reps, (reduced,) = sp.cse(expr, symbols=sp.numbered_symbols("_cse"), optimizations=None)
    env, kept = {}, []
    for sym, value in reps:
        value = value.xreplace(env)
        if not (value.free_symbols & free) and sp.count_ops(value) >= 8:
            name = sp.Symbol(f"kappa_{start + len(kept)}")
            kept.append((name, value))
            env[sym] = name
        else:
            env[sym] = value
    return reduced.xreplace(env), kept


def _sig(value: float, digits: int, keep_zeros: bool = True) -> str:
    """``value`` to ``digits`` significant digits: with ``keep_zeros`` trailing zeros kept (-6.80)
    and an exponent outside [1e-3, 1e5); otherwise Python's shortest ``g`` form.

    A value within 1e-7 (relative) of a rounding tie gets one digit more: FP's engine speed at
    50 km/h in 3rd is 246.25 rad/s exactly, and a Newton solve lands on either side of the tie
    depending on the machine's last bits.
    """
    if value == 0.0 or not np.isfinite(value):
        return "0" if value == 0.0 else str(value)
    scaled = abs(value) / 10.0 ** (math.floor(math.log10(abs(value))) - digits + 1)
    if abs(scaled - math.floor(scaled) - 0.5) < 1e-7 * scaled and digits < 17:
        return _sig(value, digits + 1, keep_zeros)
    if not keep_zeros:
        text = f"{value:.{digits}g}"                      # parameter values: as written, 101325
    elif 1e-3 <= abs(value) < 1e5:
        text = f"{value:#.{digits}g}"
    else:
        text = f"{value:.{digits - 1}e}"                 # 1.000e-4 rather than 0.0001000
    mant, _, exp = text.partition("e")
    mant = mant.rstrip(".")
    return f"{mant}e{int(exp)}" if exp else mant


def _eigenvalues(ev) -> str:
    """Eigenvalues to :data:`EIG_DIGITS` significant digits, conjugate pairs as a ± bi, by real part."""
    out, seen = [], []
    for z in sorted((complex(z) for z in ev), key=lambda z: (round(z.real, 9), abs(z.imag))):
        re, im = float(_sig(z.real, EIG_DIGITS)), abs(z.imag)
        if im <= 1e-9 * max(abs(z), 1e-300):
            out.append(_sig(z.real, EIG_DIGITS))
            continue
        key = (re, float(_sig(im, EIG_DIGITS)))
        if key in seen:
            continue
        seen.append(key)
        out.append(f"{_sig(z.real, EIG_DIGITS)} ± {_sig(im, EIG_DIGITS)}i")
    return ", ".join(out)


def _value(v) -> str:
    if isinstance(v, tuple):
        return ", ".join(_value(x) for x in v)
    return _sig(float(v), 6, keep_zeros=False)


def _prose(doc: str | None, paragraphs: int | None = None) -> str:
    """A docstring as one line of Markdown: its first ``paragraphs`` (all before a numpydoc
    section), reST literals and roles as code."""
    text = inspect.cleandoc(doc or "")
    text = re.split(r"\n[^\n]+\n-{3,}\n", text)[0]
    parts = [" ".join(p.split()) for p in text.split("\n\n") if p.strip()][:paragraphs]
    text = " ".join(parts).replace("``", "`")
    return re.sub(r":\w+:`~?([\w.]+)`", lambda m: f"`{m.group(1).rsplit('.', 1)[-1]}`", text)


def _latex_name(name: str) -> str:
    r"""A field name as an upright LaTeX name: \mathrm{vehicle\_mass}."""
    return r"\mathrm{" + name.replace("_", r"\_") + "}"


# --------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class OperatingPoint:
    """Where the zero dynamics of one mode are linearised.

    Parameters
    ----------
    mode
        Mode name.
    label
        The point in words.
    x
        A state: its outputs h(x), held constant, define the point, and its eta is the start of
        the search for the stationary eta.
    held
        The mode's held inputs and held states.
    stationary
        True: linearise at the stationary eta for the outputs h(x) (:func:`classify`);
        False: linearise at x itself (a point that is stationary only to the digits given).
    reference
        Published eigenvalues to compare with, and where they are from.
    """

    mode: str
    label: str
    x: dict
    held: dict
    stationary: bool = True
    reference: tuple | None = None


@dataclass(frozen=True)
class DocSpec:
    """How one model is presented: notation, named sub-expressions, operating points.

    Parameters
    ----------
    notation
        LaTeX of parameter, signal and term names (missing ones: field names, upright).
    terms
        ``terms(ctx) -> list of Term``, innermost first (see :class:`_Context`).
    points
        ``points(P) -> list of OperatingPoint`` for the zero dynamics (default: every mode
        with zero dynamics at the model's nominal point).
    forward_reference
        Published eigenvalues of the linearised forward model, and where they are from.
    see_also
        One line of further reading.
    """

    notation: dict = field(default_factory=dict)
    terms: Callable | None = None
    points: Callable | None = None
    forward_reference: tuple | None = None
    see_also: str = ""


class _Context:
    """The sympy symbols of one model: parameters ``P``, states ``x``, inputs ``u``."""

    def __init__(self, model: ModelDefinition):
        self.P = SymbolicParams(model.params)
        self.x = {n: sp.Symbol(n, real=True) for n in model.state_names}
        self.u = {n: sp.Symbol(n, real=True) for n in model.input_names}

    @staticmethod
    def formal(name: str):
        """A formal argument of a term (printed by the notation under ``name``)."""
        return sp.Symbol(name, real=True)


# Symbols of the parameters that enter the equations (the others are printed as "—"), of the
# signals and of the named terms. SP and FP share one notation: FP calls SP's functions.
_SP_NOTATION = {
    # signals
    "brake_force": r"F_\mathrm{b}", "drive_ratio": "i", "A_eff": r"A_\mathrm{eff}", "p_i": r"p_\mathrm{i}",
    "omega_e": r"\omega_\mathrm{e}", "theta_d": r"\theta_\mathrm{d}",
    # parameters
    "vehicle_mass": "m", "wheel_radius": r"r_\mathrm{w}", "drag_coefficient": r"c_\mathrm{d}",
    "frontal_area": r"A_\mathrm{f}", "air_density": r"\rho_\mathrm{a}", "rolling_coefficient": r"c_\mathrm{r}",
    "rolling_speed_scale": r"v_\mathrm{r}", "road_grade": r"\alpha", "gravity": "g",
    "wheel_inertia": r"J_\mathrm{w}", "driveline_efficiency": r"\eta_\mathrm{d}",
    "launch_slip_width": r"\Delta\omega_\mathrm{slip}",
    "engine_displacement": r"V_\mathrm{d}", "engine_inertia": r"J_\mathrm{e}", "idle_speed": r"\omega_\mathrm{idle}", "max_engine_speed": r"\omega_\mathrm{max}",
    "intake_manifold_volume": r"V_\mathrm{i}", "intake_temperature": r"T_\mathrm{i}",
    "ambient_pressure": r"p_\mathrm{a}", "ambient_temperature": r"T_\mathrm{a}",
    "exhaust_pressure": r"p_\mathrm{ex}", "gas_constant": "R", "heat_capacity_ratio": r"\gamma",
    "volumetric_efficiency": r"\eta_\mathrm{v}", "air_fuel_ratio": r"\mathrm{AFR}",
    "fuel_heating_value": r"q_\mathrm{LHV}", "indicated_efficiency": r"\eta_\mathrm{ind}",
    "friction_mep_0": r"\mathrm{fmep}_0", "friction_mep_1": r"\mathrm{fmep}_1", "friction_mep_2": r"\mathrm{fmep}_2",
    "psi_linear_ratio": r"\Pi_\mathrm{lin}",
    # FP
    "driveshaft_stiffness": "k", "driveshaft_damping": "c",
    # terms and formal arguments
    "Pi": r"\Pi", "Psi_0": r"\Psi_0", "Psi": r"\Psi", "W_th": r"W_\mathrm{th}", "W_cyl": r"W_\mathrm{cyl}",
    "T_e": r"T_\mathrm{e}", "m_eff": r"m_\mathrm{eff}", "F_road": r"F_\mathrm{road}", "m_w": r"m_\mathrm{w}",
    "T_s": r"T_\mathrm{s}", "omega_e_term": r"\omega_\mathrm{e}",
}


def _psi_terms(ctx: _Context, psi: Callable, ratio) -> list[Term]:
    """Psi_0 (the exact isentropic flow function, wherever it occurs) and the model's Psi, used
    at the pressure ratio ``ratio``; ``psi(Pi, ops)`` is the model's flow function."""
    Pi = ctx.formal("Pi")
    return [
        Term("Psi_0", "isentropic compressible-flow function (the model's Psi without its regularisation)", "1",
             psi(Pi, BRANCHLESS), (Pi,), auto=True),
        Term("Psi", "compressible-flow function of the model: choked below the critical ratio, "
                    "regularised near 1", "1", psi(Pi, SYMBOLIC), (Pi,), uses=[(ratio,)], fold=True),
    ]


def _sp_terms(ctx: _Context) -> list[Term]:
    P, x, u = ctx.P, ctx.x, ctx.u
    v, p, i, A = x["v"], x["p_i"], u["drive_ratio"], u["A_eff"]
    w = sp.Symbol("omega_e_term")
    return [
        *_psi_terms(ctx, lambda pr, ops: sp_model.psi(pr, P, ops), p / P.ambient_pressure),
        Term("W_th", "air mass flow through the throttle (`sp.throttle_flow`)", "kg/s",
             sp_model.throttle_flow(A, p, P, SYMBOLIC), (A, p), uses=[(A, p), (1, p)]),
        Term("omega_e_term", "engine speed: the wheel-side speed i v / r_w, smoothly limited to idle "
                             "(`sp.engine_speed_at`)", "rad/s", sp_model.engine_speed_at(v, i, P, SYMBOLIC)[0]),
        Term("W_cyl", "air mass flow into the cylinders (`sp.cylinder_air_flow`)", "kg/s",
             sp_model.cylinder_air_flow(w, p, P, SYMBOLIC), (w, p)),
        Term("T_e", "net engine torque (`sp.engine_torque`)", "N.m", sp_model.engine_torque(w, p, P, SYMBOLIC), (w, p)),
        Term("m_eff", "effective mass: vehicle, wheels and engine inertia seen at the wheels "
                      "(`sp.effective_mass_at`)", "kg", sp_model.effective_mass_at(v, i, P, SYMBOLIC)[0]),
        Term("F_road", "road load: drag, rolling resistance, grade (`sp.road_load`)", "N",
             sp_model.road_load(v, u["road_grade"], P, SYMBOLIC)[0]),
    ]


def _fp_terms(ctx: _Context) -> list[Term]:
    P, x, u = ctx.P, ctx.x, ctx.u
    v, w, p, i, A = x["v"], x["omega_e"], x["p_i"], u["drive_ratio"], u["A_eff"]
    idle = P.idle_speed
    return [
        *_psi_terms(ctx, lambda pr, ops: sp_model.psi(pr, P, ops), p / P.ambient_pressure),
        Term("W_th", "air mass flow through the throttle (`sp.throttle_flow`)", "kg/s",
             sp_model.throttle_flow(A, p, P, SYMBOLIC), (A, p), uses=[(A, p), (1, p)]),
        Term("W_cyl", "air mass flow into the cylinders (`sp.cylinder_air_flow`)", "kg/s",
             sp_model.cylinder_air_flow(w, p, P, SYMBOLIC), (w, p), uses=[(w, p), (idle, p)]),
        Term("T_e", "net engine torque (`sp.engine_torque`)", "N.m", sp_model.engine_torque(w, p, P, SYMBOLIC), (w, p),
             uses=[(w, p), (idle, p)]),
        Term("F_road", "road load: drag, rolling resistance, grade (`sp.road_load`)", "N",
             sp_model.road_load(v, u["road_grade"], P, SYMBOLIC)[0], (v,)),
        Term("m_w", "vehicle mass plus wheel inertia at the contact patch (`sp.wheel_mass`)", "kg", sp_model.wheel_mass(P)),
        Term("T_s", "shaft torque at the wheels, clutch locked (`fp.shaft_torque_locked`)", "N.m",
             fp.shaft_torque_locked(x, i, P)),
    ]


_DE_NOTATION = {
    "p_i": r"p_\mathrm{i}", "p_e": r"p_\mathrm{e}", "omega_t": r"\omega_\mathrm{t}", "A_egr": r"A_\mathrm{egr}",
    "u_egr": r"u_\mathrm{egr}", "A_vgt": r"A_\mathrm{vgt}", "lambda": r"\lambda", "x_egr": r"x_\mathrm{egr}",
    "engine_speed": r"\omega_\mathrm{e}", "fuel_flow": r"W_\mathrm{f}", "engine_displacement": r"V_\mathrm{d}",
    "volumetric_efficiency": r"\eta_\mathrm{v}", "intake_manifold_volume": r"V_\mathrm{i}",
    "exhaust_manifold_volume": r"V_\mathrm{e}", "intake_temperature": r"T_\mathrm{i}",
    "exhaust_temperature": r"T_\mathrm{e}", "ambient_pressure": r"p_\mathrm{a}", "ambient_temperature": r"T_\mathrm{a}",
    "gas_constant": "R", "air_heat_capacity_ratio": r"\gamma_\mathrm{a}",
    "exhaust_heat_capacity_ratio": r"\gamma_\mathrm{e}", "stoichiometric_afr": r"\mathrm{AFR}_\mathrm{s}",
    "egr_time_constant": r"\tau_\mathrm{egr}", "egr_psi_linear_ratio": r"\Pi_\mathrm{lin}",
    "turbo_inertia": r"J_\mathrm{t}",
    "compressor_flow_coefficient": r"k_\mathrm{c}", "compressor_efficiency": r"\eta_\mathrm{c}",
    "turbine_efficiency": r"\eta_\mathrm{t}", "turbine_flow_exponent": r"K_\mathrm{t}",
    "Pi": r"\Pi", "Psi_0": r"\Psi_0", "Psi": r"\Psi_\mathrm{egr}", "W_cyl": r"W_\mathrm{cyl}",
    "W_egr": r"W_\mathrm{egr}", "W_c": r"W_\mathrm{c}", "W_t": r"W_\mathrm{t}", "P_c": r"P_\mathrm{c}",
    "P_t": r"P_\mathrm{t}",
}


def _de_terms(ctx: _Context) -> list[Term]:
    P, x, u = ctx.P, ctx.x, ctx.u
    p_i, p_e, w_t, A_egr, A_vgt = x["p_i"], x["p_e"], x["omega_t"], x["A_egr"], u["A_vgt"]
    g, lin = P.exhaust_heat_capacity_ratio, P.egr_psi_linear_ratio
    return [
        *_psi_terms(ctx, lambda pr, ops: de.psi(pr, g, lin, ops), p_i / p_e),
        Term("W_cyl", "gas mass flow into the cylinders (`de.cylinder_flow`)", "kg/s",
             de.cylinder_flow(p_i, P, SYMBOLIC), (p_i,)),
        Term("W_egr", "EGR mass flow, exhaust to intake (`de.egr_flow`)", "kg/s",
             de.egr_flow(p_i, p_e, A_egr, P, SYMBOLIC), (p_i, p_e, A_egr)),
        Term("W_c", "compressor mass flow (`de.compressor_flow`)", "kg/s", de.compressor_flow(w_t, P, SYMBOLIC), (w_t,)),
        Term("W_t", "turbine mass flow (`de.turbine_flow`)", "kg/s", de.turbine_flow(p_e, A_vgt, P, SYMBOLIC),
             (p_e, A_vgt), uses=[(p_e, A_vgt), (p_e, 1)]),
        Term("P_c", "compressor power (`de.compressor_power`)", "W", de.compressor_power(p_i, w_t, P, SYMBOLIC),
             (p_i, w_t)),
        Term("P_t", "turbine power (`de.turbine_power`)", "W", de.turbine_power(p_e, A_vgt, P, SYMBOLIC),
             (p_e, A_vgt), uses=[(p_e, A_vgt), (p_e, 1)]),
    ]


def _sp_points(P) -> list[OperatingPoint]:
    x, u = sp_model.nominal(P)
    return [OperatingPoint("braking", "50 km/h in 3rd gear, throttle closed (A_eff = throttle_area_min)", x,
                           {"A_eff": P.throttle_area_min, "drive_ratio": u["drive_ratio"]})]


def _fp_points(P) -> list[OperatingPoint]:
    x, u = fp.nominal(P)
    ratio1 = float(sp_model.total_ratio(1, P))
    v5 = 5.0 / 3.6
    _, _, idle_area = fp.idle_state(P)
    slow = {**x, "v": v5, "omega_e": P.idle_speed}
    return [
        OperatingPoint("traction", "50 km/h in 3rd gear, clutch locked (`fp.nominal`)", x,
                       {"brake_force": 0.0, "drive_ratio": u["drive_ratio"]}),
        OperatingPoint("braking", "50 km/h in 3rd gear, clutch locked, throttle closed (A_eff = throttle_area_min)",
                       x, {"A_eff": P.throttle_area_min, "drive_ratio": u["drive_ratio"]}),
        OperatingPoint("launch", "5 km/h in 1st gear, clutch slipping, engine at idle", slow,
                       {"brake_force": 0.0, "drive_ratio": ratio1, "omega_e": P.idle_speed}),
        OperatingPoint("coast", "5 km/h in neutral (i = 0), engine at idle, idle throttle area (`fp.idle_state`)",
                       {**slow, "theta_d": 0.0}, {"A_eff": idle_area, "drive_ratio": 0.0, "omega_e": P.idle_speed}),
    ]


def _de_points(P) -> list[OperatingPoint]:
    x, _ = de.nominal(P)
    ref = (de.PAPER_EIGENVALUES["zero_dynamics"], "the paper, Sec. IV-B")
    return [
        OperatingPoint("gas_flow", "`de.nominal(P)`: the stationary state for the inputs that hold the paper's "
                                   "p_e and A_egr", x, {}, reference=ref),
        OperatingPoint("gas_flow", "the paper's point `de.PAPER_POINT`, linearised there", dict(de.PAPER_POINT), {},
                       stationary=False, reference=ref),
    ]


SPECS: dict[str, DocSpec] = {
    "SP": DocSpec(_SP_NOTATION, _sp_terms, _sp_points),
    "FP": DocSpec(_SP_NOTATION, _fp_terms, _fp_points),
    "DE": DocSpec(_DE_NOTATION, _de_terms, _de_points,
                  forward_reference=(de.PAPER_EIGENVALUES["forward"], "the paper, Sec. IV-B"),
                  see_also="More on DE (calibration, stable inversion, numbers): [DE.md](DE.md)."),
}
"""The presentation of each built-in model, by name."""


# --------------------------------------------------------------------------- one model
class _ModelDoc:
    """The document section of one model."""

    def __init__(self, model: ModelDefinition, spec: DocSpec, base: ModelDefinition | None):
        self.model, self.spec, self.base = model, spec, base
        self.P = model.params()
        self.ctx = _Context(model)
        self.gen = importlib.import_module(model.generated)
        self.printer = _Printer({**{n: _latex_name(n) for n in self.ctx.P.symbols}, **spec.notation})
        self.namer = Namer(self._check_points())
        for t in spec.terms(self.ctx) if spec.terms else []:
            self.namer.define(t)
        self.used_symbols: set[str] = set()
        self._rate_cache: dict = {}

    # ------------------------------------------------------------ helpers
    def _check_points(self) -> list[dict]:
        """The point at which :meth:`Namer.check` compares expressions, as symbol -> value: the
        nominal point moved by 3 % (states up, inputs down) so that no rate is zero by design."""
        x, u = self.model.nominal(self.P)
        point = {s: float(getattr(self.P, n)) for n, s in self.ctx.P.symbols.items()}
        point.update({self.ctx.x[n]: float(x[n]) * 1.03 for n in self.model.state_names})
        point.update({self.ctx.u[n]: float(u[n]) * 0.97 for n in self.model.input_names})
        return [point]

    def tex(self, expr) -> str:
        """LaTeX of ``expr``; records its symbols (the parameter table marks those never printed)."""
        self.used_symbols |= {s.name for s in sp.sympify(expr).free_symbols}
        return self.printer.doprint(expr)

    def sym(self, name: str) -> str:
        return self.printer.doprint(sp.Symbol(name, real=True))

    def dot(self, name: str) -> str:
        r"""The time derivative of a state: the dot on the base letter, \dot{p}_\mathrm{i}."""
        base, sep, sub = self.sym(name).partition("_")
        return rf"\dot{{{base}}}{sep}{sub}"

    def output_sym(self, name: str) -> str:
        """An output's symbol; y (y_k) where the output is a state (y = v reads better than v = v)."""
        if name not in self.model.state_names:
            return self.sym(name)
        outs = self.model.output_names
        return "y" if len(outs) == 1 else f"y_{outs.index(name) + 1}"

    def named(self, expr, what: str):
        """``expr`` with named sub-expressions, checked against the model's value."""
        out = self.namer.name(expr)
        self.namer.check(expr, out, f"{self.model.name}: {what}")
        return out

    def signal_table(self, signals) -> list[str]:
        rows = ["| name | symbol | unit | description |", "|---|---|---|---|"]
        rows += [f"| `{s.name}` | ${self.sym(s.name)}$ | {s.unit} | {s.description} |" for s in signals]
        return rows

    # ------------------------------------------------------------ sections
    def render(self) -> str:
        m = self.model
        out = [f"## {m.name}", "", m.description or "", ""]
        if self.spec.see_also:
            out += [self.spec.see_also, ""]
        out += ["### States, inputs, outputs", "", "States x:", "", *self.signal_table(m.states), "",
                "Inputs u:", "", *self.signal_table(m.inputs), "", "Outputs y:", "", *self.signal_table(m.outputs), ""]
        out += self.terms_section()
        out += self.equations_section()
        out += self.modes_section()
        out += self.inversion_section()
        out += self.parameter_section()        # last: it lists which parameters were printed
        return "\n".join(out)

    def terms_section(self) -> list[str]:
        if not self.namer.terms:
            return []
        out = ["### Named sub-expressions", "",
               "Each is one of the model's helper functions evaluated with sympy symbols; the equations below "
               "use them by name.", ""]
        free = {*self.ctx.x.values(), *self.ctx.u.values()}
        n_const = 0
        for t in self.namer.terms:
            head = self.tex(t.at(*t.args))
            # folding exposes the branches' arguments (Psi_0 at the critical ratio): name again
            body = self.namer.name(_fold(t.named), before=t) if t.fold else t.named
            body, kept = constants(body, free | set(t.args), n_const + 1)
            n_const += len(kept)
            self.namer.check(t.expr, body.xreplace(dict(kept)), f"{self.model.name}: definition of {t.name}")
            out += [f"- {t.meaning} [{t.unit}]:", "", *_display(f"{head} = {self.tex(body)}")]
            for sym, value in kept:
                out += ["  with the constant", "", *_display(f"{self.tex(sym)} = {self.tex(value)}")]
        return out

    def _rhs_groups(self):
        """The distinct right-hand sides and the modes that use each, in mode order."""
        groups: list[tuple[Callable, list[str]]] = []
        for mode in self.model.modes:
            fn = self.model.rhs_of(mode)
            for g in groups:
                if g[0] is fn:
                    g[1].append(mode.name)
                    break
            else:
                groups.append((fn, [mode.name]))
        if not any(g[0] is self.model.rhs for g in groups):
            groups.insert(0, (self.model.rhs, []))
        return groups

    def _rates(self, fn) -> dict:
        """The right-hand side ``fn`` in sympy, exact numbers (evaluated once per function)."""
        if fn not in self._rate_cache:
            rates = fn(self.ctx.x, self.ctx.u, self.ctx.P, SYMBOLIC)
            self._rate_cache[fn] = {k: self.namer.canonical(v) for k, v in rates.items()}
        return self._rate_cache[fn]

    def equations_section(self) -> list[str]:
        m = self.model
        out = ["### Equations", ""]
        for fn, modes in self._rhs_groups():
            doc = _prose(fn.__doc__)
            used = f" (modes {', '.join(f'`{n}`' for n in modes)})" if modes else " (no mode)"
            rates = self._rates(fn)
            lines = [rf"{self.dot(n)} &= {self.tex(self.named(rates[n], f'd{n}/dt of {fn.__name__}'))}"
                     for n in m.state_names]
            out += [f"Right-hand side `{fn.__module__.rsplit('.', 1)[-1]}.{fn.__name__}`{used}: {doc}", "",
                    *_display(r"\begin{aligned}", " \\\\\n".join(lines), r"\end{aligned}")]
        outs = m.output(self.ctx.x, self.ctx.P, SYMBOLIC)
        lines = [f"{self.output_sym(n)} &= {self.tex(self.named(outs[n], f'output {n}'))}" for n in m.output_names]
        out += ["Outputs:", "", *_display(r"\begin{aligned}", " \\\\\n".join(lines), r"\end{aligned}")]
        return out

    def modes_section(self) -> list[str]:
        m = self.model
        out = ["### Modes: $\\dot x = f(x) + g(x) u$, $y = h(x)$", "",
               "Per mode, u are the free inputs (solved for by the inverse); the held inputs are constants that "
               "enter f, and held states are frozen (rate 0) and left out of x.", ""]
        outs = m.output(self.ctx.x, self.ctx.P, SYMBOLIC)
        for mode in m.modes:
            meta = self.gen.MODES[mode.name]
            states, free = meta["states"], meta["free"]
            rates = self._rates(m.rhs_of(mode))
            zero = {self.ctx.u[n]: 0 for n in free}
            F = [sp.sympify(rates[n]) for n in states]
            f = [self.named(e.xreplace(zero), f"f of mode {mode.name}") for e in F]
            g = [[self.named(sp.diff(e, self.ctx.u[n]), f"g of mode {mode.name}") for n in free] for e in F]
            h = [self.named(outs[n], f"h of mode {mode.name}") for n in m.output_names]

            def vec(names):
                return "(" + ", ".join(self.sym(n) for n in names) + ")"

            def mat(rows):
                return r"\begin{bmatrix} " + r" \\ ".join(" & ".join(self.tex(e) for e in r) for r in rows) + \
                    r" \end{bmatrix}"

            held_in = ", ".join(f"${self.sym(n)}$" for n in meta["held_inputs"]) or "none"
            held_x = ", ".join(f"${self.sym(n)}$" for n in meta["held_states"]) or "none"
            out += [f"#### Mode `{mode.name}`: {mode.description}", "",
                    f"x = ${vec(states)}$, u = ${vec(free)}$; held inputs: {held_in}; held states: {held_x}.",
                    "", *_display(f"f(x) = {mat([[e] for e in f])}"), *_display(f"g(x) = {mat(g)}"),
                    *_display(f"h(x) = {mat([[e] for e in h])}")]
        return out

    def inversion_section(self) -> list[str]:
        m = self.model
        out = ["### Relative degree and zero dynamics", "",
               f"From the generated module `{m.generated}` (`MODES`), which `python -m invdyn.codegen` derives "
               "with Lie derivatives (`invdyn.inversion`).", "",
               r"| mode | free inputs | relative degree | $\eta$ | $\psi^{-1}$ | zero dynamics |",
               "|---|---|---|---|---|---|"]
        for mode in m.modes:
            meta = self.gen.MODES[mode.name]
            eta = meta["eta"]
            deg = ", ".join(str(r) for r in meta["relative_degree"])
            deg = f"({deg})" if len(meta["relative_degree"]) > 1 else deg
            if meta["solved"] is None:
                psi = r"numeric (Newton on $\xi(x) = Y$)"
            else:
                psi = "explicit for " + ", ".join(f"`{n}`" for n in meta["solved"])
            if not eta:
                zd, psi = "none: the inverse is static", psi if meta["solved"] else "—"
            else:
                zd = f"order {len(eta)}" + (r", affine in $\eta$ (linear)" if meta["eta_affine"] else ", nonlinear")
            out.append(f"| `{mode.name}` | {', '.join(f'`{n}`' for n in meta['free'])} | {deg} | "
                       f"{', '.join(f'`{n}`' for n in eta) or '—'} | {psi} | {zd} |")
        out += [""]
        out += self.eigen_section()
        return out

    def _points(self) -> list[OperatingPoint]:
        if self.spec.points is not None:
            return self.spec.points(self.P)
        x, u = self.model.nominal(self.P)
        pts = []
        for mode in self.model.modes:
            meta = self.gen.MODES[mode.name]
            if meta["eta"]:
                held = {**{n: u[n] for n in meta["held_inputs"]}, **{n: x[n] for n in meta["held_states"]}}
                pts.append(OperatingPoint(mode.name, "the model's nominal point", x, held))
        return pts

    def _state_text(self, values: dict) -> str:
        units = {s.name: s.unit for s in (*self.model.states, *self.model.inputs, *self.model.outputs)}
        units = {n: "" if u == "1" else u for n, u in units.items()}
        return ", ".join(f"`{n}` = {_sig(float(v), VALUE_DIGITS)} {units.get(n, '')}".rstrip()
                         for n, v in values.items())

    def eigen_section(self) -> list[str]:
        m = self.model
        out = [r"Eigenvalues of the linearised zero dynamics, $\partial\dot\eta/\partial\eta$ at a stationary "
               "point of the mode for constant outputs (`invdyn.stable_inversion.classify`; the Jacobian of "
               f"`ZeroDynamics` where a point is not stationary), in 1/s to {EIG_DIGITS} significant digits:", "",
               r"| mode | operating point | held | $\eta$ there | eigenvalues [1/s] | class |",
               "|---|---|---|---|---|---|"]
        refs = []
        for pt in self._points():
            meta = self.gen.MODES[pt.mode]
            zd = ZeroDynamics(m, self.gen, pt.mode, self.P, pt.held)
            y = m.output(pt.x, self.P, NUMERIC)
            Y0 = constant_Y([float(y[n]) for n in m.output_names], meta["relative_degree"])
            if pt.stationary:
                c = classify(zd, Y0, guess=[pt.x[n] for n in meta["eta"]])
                eta, ev, kind = c.eta, c.eigenvalues, c.kind
            else:
                eta = np.array([pt.x[n] for n in meta["eta"]], dtype=float)
                ev = np.linalg.eigvals(zd.jacobian(eta, Y0))
                kind = "unstable" if np.any(ev.real > 0) else "stable"
            held = self._state_text(pt.held) or "—"
            out.append(f"| `{pt.mode}` | {pt.label}; outputs {self._state_text({n: y[n] for n in m.output_names})} | "
                       f"{held} | {self._state_text(dict(zip(meta['eta'], eta)))} | {_eigenvalues(ev)} | {kind} |")
            if pt.reference and pt.reference not in refs:
                refs.append(pt.reference)
        for mode in m.modes:
            if not self.gen.MODES[mode.name]["eta"]:
                out.append(f"| `{mode.name}` | any | — | — | none | no zero dynamics |")
        out.append("")
        for values, source in refs:
            out += [f"For comparison, {source}: {', '.join(str(v) for v in values)} 1/s.", ""]
        x, u = m.nominal(self.P)
        ev = np.linalg.eigvals(_jacobian(m, x, u, self.P))
        nominal = m.nominal.__name__ if m.nominal.__name__.isidentifier() else "nominal"   # not "<lambda>"
        out += [f"Eigenvalues of the forward model `{m.rhs.__name__}` linearised at the nominal point "
                f"(`{m.nominal.__module__.rsplit('.', 1)[-1]}.{nominal}`: {self._state_text(x)}; "
                f"{self._state_text(u)}), central differences: {_eigenvalues(ev)} 1/s.", ""]
        if self.spec.forward_reference:
            values, source = self.spec.forward_reference
            out += [f"For comparison, {source}: {', '.join(str(v) for v in values)} 1/s.", ""]
        return out

    def parameter_section(self) -> list[str]:
        cls = self.model.params
        doc = _prose(cls.__doc__, 1)
        out = ["### Parameters", "", f"`{cls.__module__.rsplit('.', 1)[-1]}.{cls.__name__}`: {doc}", ""]
        own = list(fields(cls))
        if self.base is not None:
            inherited = {f.name: f for f in fields(self.base.params)}
            same = [f for f in own if f.name in inherited and f.default == inherited[f.name].default
                    and f.metadata == inherited[f.name].metadata]
            own = [f for f in own if f not in same]
            out += [f"{self.model.name} has every parameter of {self.base.name} ({len(same)}, same units, defaults "
                    f"and ranges: see the {self.base.name} table) and these:", ""]
        out += ["Symbol —: the parameter does not enter the equations above (its meaning says where it is used).",
                "",
                "| parameter | symbol | unit | default | range | meaning |", "|---|---|---|---|---|---|"]
        for f in own:
            md = f.metadata
            symbol = f"${self.sym(f.name)}$" if f.name in self.used_symbols else "—"
            lo, hi = md.get("min"), md.get("max")
            rng = "—" if lo is None and hi is None else f"[{_value(lo) if lo is not None else '-inf'}, " \
                                                        f"{_value(hi) if hi is not None else 'inf'}]"
            out.append(f"| `{f.name}` | {symbol} | {md.get('unit', '')} | {_value(f.default)} | {rng} | "
                       f"{md.get('description', '').replace('|', '/')} |")
        return out + [""]


def _jacobian(model: ModelDefinition, x: dict, u: dict, P, rel: float = 1e-6) -> np.ndarray:
    """d(dx/dt)/dx of the model's default right-hand side at (x, u), central differences."""
    names = model.state_names
    x0 = np.array([float(x[n]) for n in names])
    jac = np.zeros((len(names), len(names)))
    for j in range(len(names)):
        d = np.zeros(len(names))
        d[j] = rel * max(abs(x0[j]), 1e-12)
        hi = model.rhs(dict(zip(names, x0 + d)), u, P, NUMERIC)
        lo = model.rhs(dict(zip(names, x0 - d)), u, P, NUMERIC)
        jac[:, j] = [(float(hi[n]) - float(lo[n])) / (2.0 * d[j]) for n in names]
    return jac


# --------------------------------------------------------------------------- the document
_HEADER = """# Model equations: SP, FP, DE

Generated by `python -m invdyn.modeldoc` from the model definitions (`src/invdyn/sp.py`, `fp.py`, `de.py`, \
registered in `invdyn.registry.REGISTRY`) and the generated inverse modules; do not edit by hand. \
`python -m invdyn.modeldoc --check` (and `tests/test_modeldoc.py`) fails when this file is stale.

Every equation is the model's own function evaluated with sympy symbols and printed by sympy; long ones use \
named sub-expressions, each one of the model's helper functions, and the generator checks numerically that \
substituting them back gives the model's expressions. Floats the code writes as 0.5 or 4.0 are printed exactly. \
Each model's tables give the symbols with the names they have in the code. All units SI. \
Inverse method: Fröberg & Nielsen, "Efficient Drive Cycle Simulation", IEEE TVT 57(3), 2008, Sec. II: \
in each mode $\\dot x = f(x) + g(x) u$, $y = h(x)$; the relative degree $r_i$ of output $i$ is the first $k$ \
with $L_g L_f^{k-1} h_i \\ne 0$; $\\eta$ are the states that the outputs and their derivatives leave free, and \
the zero dynamics $\\dot\\eta = s(\\eta, Y)$ are their dynamics with the outputs held on their desired \
trajectory $Y$.

"""


def generate() -> str:
    """The text of docs/models.md (deterministic)."""
    models = [e.definition for e in REGISTRY.values()]
    parts = [_HEADER.rstrip("\n") + "\n", "Models: " + ", ".join(f"[{m.name}](#{m.name.lower()})" for m in models) + ".", ""]
    for model in models:
        base = next((b for b in models if b is not model and b.params is not model.params
                     and issubclass(model.params, b.params)), None)
        parts.append(_ModelDoc(model, SPECS.get(model.name, DocSpec()), base).render())
    return "\n".join(parts).rstrip("\n") + "\n"


def main(argv=None) -> int:
    """Write the document, or with ``--check`` report whether the file on disk is current (exit 1 if not)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file differs from a fresh generation")
    parser.add_argument("--output", type=Path, default=DOC_PATH, help=f"where to write (default {DOC_PATH})")
    args = parser.parse_args(argv)
    text = generate()
    if args.check:
        current = args.output.read_text(encoding="utf-8") if args.output.exists() else None
        if current != text:
            print(f"{args.output} is stale: run python -m invdyn.modeldoc", file=sys.stderr)
            return 1
        print(f"{args.output} is up to date")
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text, encoding="utf-8")
    print(args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
