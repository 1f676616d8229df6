"""Math backends for model definitions: one physical definition, evaluated two ways.

A model's equations are written once as Python functions that take an ``ops`` namespace.
With :data:`NUMERIC` they evaluate numpy arrays (forward simulation, FMUs); with
:data:`SYMBOLIC` they build sympy expressions, from which the inversion engine
(:mod:`invdyn.inversion`) derives Lie derivatives, the normal form and the inverse.

Only what both backends do identically belongs here: arithmetic goes through Python
operators, everything else through these names.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np


def _np_where(cond, a, b):
    return np.where(cond, a, b)


def _np_clip(x, lo, hi):
    return np.clip(x, lo, hi)


NUMERIC = SimpleNamespace(
    name="numeric", pi=np.pi, sqrt=np.sqrt, exp=np.exp, log=np.log, tanh=np.tanh, abs=np.abs,
    sin=np.sin, cos=np.cos, where=_np_where, clip=_np_clip,
)
"""numpy backend: functions of floats or arrays."""


def _symbolic():
    import sympy as sp

    def where(cond, a, b):
        return sp.Piecewise((a, cond), (b, True))

    def clip(x, lo, hi):
        return sp.Piecewise((lo, x < lo), (hi, x > hi), (x, True))

    return SimpleNamespace(
        name="symbolic", pi=sp.pi, sqrt=sp.sqrt, exp=sp.exp, log=sp.log, tanh=sp.tanh, abs=sp.Abs,
        sin=sp.sin, cos=sp.cos, where=where, clip=clip,
    )


class _LazySymbolic:
    """The sympy backend, imported on first use (the runtime never needs sympy)."""

    _ns = None

    def __getattr__(self, name):
        if _LazySymbolic._ns is None:
            _LazySymbolic._ns = _symbolic()
        return getattr(_LazySymbolic._ns, name)


SYMBOLIC = _LazySymbolic()
"""sympy backend: functions of sympy expressions (``where`` and ``clip`` give Piecewise)."""
