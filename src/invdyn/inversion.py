"""The inversion engine: Sec. II of Froberg & Nielsen (eqs. 5-17), done symbolically, once.

For each :class:`~invdyn.modeldef.Mode` of a :class:`~invdyn.modeldef.ModelDefinition`:

1. Evaluate the model's equations with sympy symbols; split dx/dt = f(x) + g(x) u over the
   mode's free inputs and check that the equations are affine in them.
2. Relative degree r_i of every output by Lie derivatives: the first k with
   L_g L_f^(k-1) h_i not identically zero (eq. 5). A disturbance (a known signal w(t) such as
   the road grade) enters by the chain rule: the Lie derivatives run along (f, w', w'', ...)
   on (x, w, w', ...), so u_d and the zero dynamics take w and its derivatives as held values.
3. xi = (h_i, L_f h_i, ..., L_f^(r_i - 1) h_i), alpha_i = L_f^(r_i) h_i,
   beta_ij = L_(g_j) L_f^(r_i - 1) h_i (eqs. 8-13).
4. eta: the remaining states, chosen among the mode's states so that psi^-1, the state as a
   function of (xi, eta), is explicit (each equation xi_k(x) = Y_k solved for a state in which
   it is linear, in turn). The model may insist on its own choice (``Mode.eta``).
5. u_d = beta^-1 (Y^(r) - alpha) (eq. 14) and the zero dynamics eta' = s(eta, Y) (eq. 16),
   with the Jacobian ds/deta for the stability classification and for implicit integration.

:func:`analyse` returns the expressions; :mod:`invdyn.codegen` prints them as numpy code.
Only this module and :mod:`invdyn.codegen` import sympy.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import sympy as sp

from .modeldef import ModelDefinition, Mode, SymbolicParams
from .ops import SYMBOLIC


class InversionError(ValueError):
    """The model cannot be inverted in this mode (not affine, no relative degree, ...)."""


@dataclass
class ModeAnalysis:
    """Symbolic inverse of one mode. Symbols: states and held inputs by name, ``y{i}_{k}``
    for the k-th derivative of output i, parameters by field name."""

    model: ModelDefinition
    mode: Mode
    states: tuple[str, ...]               # the mode's active states (held ones removed)
    held_inputs: tuple[str, ...]          # inputs held constant (not solved for, not disturbances)
    relative_degree: tuple[int, ...]
    xi: list                               # xi_k(x), flattened output by output
    alpha: list
    beta: sp.Matrix
    eta: tuple[str, ...]
    solved: dict | None                    # state -> expr of (eta, Y, held), None if not explicit
    disturbance_rates: tuple[str, ...]     # symbols of the disturbances' time derivatives used
    inputs: dict                           # free input -> expr of (x, Y top, held)
    eta_rate: list                         # eta' as expr of (x, Y top, held)
    zero_dynamics: list | None             # s(eta, Y) if psi^-1 is explicit
    zero_dynamics_jacobian: sp.Matrix | None
    y_symbols: list                        # [[y{i}_0, ..., y{i}_{r_i}], ...]

    @property
    def order(self) -> int:
        """Order of the zero dynamics (number of eta states)."""
        return len(self.eta)


def _is_zero(expr) -> bool:
    """Structurally zero, or zero after cancelling (no general simplify: it is far too slow on
    physical models, and Lie derivatives of a state-free term come out as literal zeros)."""
    if expr == 0:
        return True
    if expr.is_number:
        return bool(sp.Abs(expr) < 1e-300)
    return sp.expand(expr) == 0


def _lie(expr, vector, xs):
    return sum((sp.diff(expr, x) * v for x, v in zip(xs, vector)), sp.Integer(0))


def _solve_explicit(equations, unknowns):
    """Solve equations (expr == 0) for unknowns one at a time where an equation is linear in
    exactly one remaining unknown; returns {unknown: expr} or None if that gets stuck."""
    remaining = list(equations)
    solution = {}
    left = list(unknowns)
    while left:
        progress = False
        for eq in list(remaining):
            eq_s = eq.subs(solution)
            present = [u for u in left if eq_s.has(u)]
            if len(present) != 1:
                continue
            u = present[0]
            coeff = sp.diff(eq_s, u)
            if coeff.has(u) or _is_zero(coeff):
                continue
            solution[u] = -eq_s.subs(u, 0) / coeff
            solution = {k: v.subs(u, solution[u]) for k, v in solution.items()}
            left.remove(u)
            remaining.remove(eq)
            progress = True
        if not progress:
            return None
    return solution


def analyse(model: ModelDefinition, mode: Mode | str) -> ModeAnalysis:
    """Invert one mode of ``model`` symbolically (see the module docstring)."""
    if isinstance(mode, str):
        mode = model.mode(mode)
    P = SymbolicParams(model.params)
    x_all = {name: sp.Symbol(name, real=True) for name in model.state_names}
    u_all = {name: sp.Symbol(name, real=True) for name in model.input_names}
    states = tuple(n for n in model.state_names if n not in mode.held_states)
    # the disturbances are inputs no mode solves for, but known signals of time, not constants
    held_inputs = tuple(n for n in model.input_names if n not in mode.free and n not in model.disturbances)
    xs = [x_all[n] for n in states]
    us = [u_all[n] for n in mode.free]
    where = f"{model.name}/{mode.name}"

    rates = model.rhs_of(mode)(x_all, u_all, P, SYMBOLIC)
    missing = set(states) - set(rates)
    if missing:
        raise InversionError(f"{where}: rhs gives no rate for {sorted(missing)}")
    F = [sp.sympify(rates[n]) for n in states]
    zero_u = {u: 0 for u in us}
    f = [e.subs(zero_u) for e in F]
    g = [[sp.diff(e, u) for e in F] for u in us]        # g[j] = column of input j
    for e in F:
        for u1, u2 in itertools.combinations_with_replacement(us, 2):
            if not _is_zero(sp.diff(e, u1, u2)):
                raise InversionError(f"{where}: the equations are not affine in {u1} and {u2}")

    # the disturbances as an exosystem: w_k' = w_(k+1), appended to the states of the Lie
    # derivatives (never to eta or psi^-1); deep enough for the highest derivative any output needs
    chain = [[u_all[d]] + [sp.Symbol(model.disturbance_rate(d, k), real=True) for k in range(1, len(xs) + 2)]
             for d in model.disturbances]
    xs_lie = xs + [w for c in chain for w in c[:-1]]
    f_lie = f + [w for c in chain for w in c[1:]]
    g = [col + [sp.Integer(0)] * (len(xs_lie) - len(xs)) for col in g]

    outs = model.output(x_all, P, SYMBOLIC)
    h = [sp.sympify(outs[n]) for n in model.output_names]
    for n, e in zip(model.output_names, h):
        if any(e.has(u) for u in u_all.values()):
            raise InversionError(f"{where}: output {n} depends on an input directly")

    degrees, xi, alpha, beta_rows = [], [], [], []
    for i, hi in enumerate(h):
        L = hi
        for k in range(len(xs) + 1):
            lg = [_lie(L, g[j], xs_lie) for j in range(len(us))]
            if not all(_is_zero(c) for c in lg):
                degrees.append(k + 1)
                xi.extend(_lie_chain(hi, f_lie, xs_lie, k + 1))
                alpha.append(_lie(L, f_lie, xs_lie))
                beta_rows.append(lg)
                break
            L = _lie(L, f_lie, xs_lie)
        else:
            raise InversionError(f"{where}: output {model.output_names[i]} has no relative degree: "
                                 f"no input reaches it")
    rho = sum(degrees)
    if rho > len(xs):
        raise InversionError(f"{where}: relative degree {rho} exceeds the number of states {len(xs)}")
    beta = sp.Matrix(beta_rows)

    y_syms = [[sp.Symbol(f"y{i}_{k}", real=True) for k in range(r + 1)] for i, r in enumerate(degrees)]
    y_low = [s for i, r in enumerate(degrees) for s in y_syms[i][:r]]
    y_top = sp.Matrix([y_syms[i][r] for i, r in enumerate(degrees)])
    u_d = beta.LUsolve(y_top - sp.Matrix(alpha)) if len(us) > 1 else sp.Matrix([(y_top[0] - alpha[0]) / beta[0, 0]])
    inputs = {n: u_d[j] for j, n in enumerate(mode.free)}

    candidates = [tuple(mode.eta)] if mode.eta is not None else \
        [c for c in itertools.combinations(states, len(xs) - rho)]
    eta, solved = None, None
    for cand in candidates:
        if len(cand) != len(xs) - rho:
            raise InversionError(f"{where}: eta {cand} must have {len(xs) - rho} states")
        unknowns = [x_all[n] for n in states if n not in cand]
        sol = _solve_explicit([e - y for e, y in zip(xi, y_low)], unknowns)
        if sol is not None:
            eta, solved = cand, {str(k): v for k, v in sol.items()}
            break
    if eta is None:
        if mode.eta is None:
            raise InversionError(f"{where}: no choice of eta gives an explicit psi^-1 "
                                 f"(set Mode.eta; numeric psi^-1 is not implemented)")
        eta = tuple(mode.eta)

    sub_u = {u_all[n]: inputs[n] for n in mode.free}
    eta_rate = [F[states.index(n)].subs(sub_u) for n in eta]
    zd, zd_jac = None, None
    if solved is not None:
        to_x = {x_all[k]: v for k, v in solved.items()}
        zd = [e.subs(to_x) for e in eta_rate]
        zd_jac = sp.Matrix(zd).jacobian([x_all[n] for n in eta]) if eta else sp.zeros(0, 0)
        # cancellations decide whether the zero dynamics are affine (FP: -k/c); simplify only
        # entries small enough for it to be quick
        zd_jac = zd_jac.applyfunc(lambda e: sp.simplify(e) if sp.count_ops(e) < 400 else e)
    used = set().union(*(e.free_symbols for e in [*xi, *alpha, *beta]))
    rates = tuple(str(w) for c in chain for w in c[1:] if w in used)
    return ModeAnalysis(model=model, mode=mode, states=states, held_inputs=held_inputs, disturbance_rates=rates,
                        relative_degree=tuple(degrees), xi=xi, alpha=alpha, beta=beta, eta=tuple(eta),
                        solved=solved, inputs=inputs, eta_rate=eta_rate, zero_dynamics=zd,
                        zero_dynamics_jacobian=zd_jac, y_symbols=y_syms)


def _lie_chain(h, f, xs, r):
    chain, L = [], h
    for _ in range(r):
        chain.append(L)
        L = _lie(L, f, xs)
    return chain
