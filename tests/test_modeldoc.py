"""docs/models.md is generated from the model definitions (``python -m invdyn.modeldoc``): the
committed file must be what the definitions give now, and the generator's pieces must do what
the document claims (named sub-expressions equal to the model's, the numbers the package's).

One generation (about 10 s on the 2-core machine) is shared by the module.
"""
from __future__ import annotations

import difflib

import numpy as np
import pytest
import sympy as sp

from invdyn import de, fp, modeldoc
from invdyn.generated import de_inverse, fp_inverse
from invdyn.stable_inversion import ZeroDynamics, classify, constant_Y


@pytest.fixture(scope="module")
def text():
    return modeldoc.generate()


def _section(text, name):
    start = text.index(f"\n## {name}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def test_committed_document_is_current(text):
    on_disk = modeldoc.DOC_PATH.read_text(encoding="utf-8")
    if on_disk != text:
        diff = "".join(list(difflib.unified_diff(on_disk.splitlines(True), text.splitlines(True),
                                                 "docs/models.md", "generated", n=1))[:40])
        pytest.fail(f"docs/models.md is stale: run `python -m invdyn.modeldoc`\n{diff}")


def test_check_option_exits_1_on_a_stale_file(tmp_path, monkeypatch, text):
    monkeypatch.setattr(modeldoc, "generate", lambda: text)   # the CLI, not a second generation
    path = tmp_path / "models.md"
    assert modeldoc.main(["--check", "--output", str(path)]) == 1        # missing
    path.write_text(text.replace("Fröberg", "Froberg"), encoding="utf-8")
    assert modeldoc.main(["--check", "--output", str(path)]) == 1        # one word differs
    assert modeldoc.main(["--output", str(path)]) == 0
    assert path.read_text(encoding="utf-8") == text
    assert modeldoc.main(["--check", "--output", str(path)]) == 0


def test_every_model_and_parameter_is_documented(text):
    from dataclasses import fields

    from invdyn.registry import REGISTRY

    for name, model in ((n, e.definition) for n, e in REGISTRY.items()):
        section = _section(text, name)
        for heading in ("### States, inputs, outputs", "### Equations", "### Modes", "### Relative degree",
                        "### Parameters"):
            assert heading in section, (name, heading)
        for mode in model.modes:
            assert f"#### Mode `{mode.name}`" in section, (name, mode.name)
        # FP lists only what it adds to SP's parameters
        base = REGISTRY["SP"].params if name == "FP" else None
        for f in fields(model.params):
            if base is None or f.name not in {g.name for g in fields(base)}:
                assert f"| `{f.name}` |" in section, (name, f.name)


def test_document_reports_the_generated_relative_degrees(text):
    section = _section(text, "FP")
    for mode, meta in fp_inverse.MODES.items():
        assert f"| `{mode}` | `{meta['free'][0]}` | {meta['relative_degree'][0]} |" in section, mode
    assert "| `gas_flow` | `u_egr`, `A_vgt` | (1, 1) | `p_i`, `p_e` |" in _section(text, "DE")


def test_document_eigenvalues_are_the_packages(text):
    """Computed here without the generator: FP's traction zero dynamics are -k/c (the
    FPParams docstring) and DE's those of classify at de.nominal (as tests/test_de.py checks);
    the document prints them to 3 significant digits."""
    P = fp.FPParams()
    k_c = -P.driveshaft_stiffness / P.driveshaft_damping
    assert f"| {modeldoc._sig(k_c, 3)} | stable |" in _section(text, "FP")
    Q = de.DEParams()
    x, _ = de.nominal(Q)
    y = de.output(x, Q)
    c = classify(ZeroDynamics(de.MODEL, de_inverse, "gas_flow", Q), constant_Y([y["lambda"], y["x_egr"]], (1, 1)))
    assert modeldoc._eigenvalues(c.eigenvalues) == "-6.80, 15.8"
    assert "| -6.80, 15.8 | unstable |" in _section(text, "DE")


# --------------------------------------------------------------------------- the generator's pieces
X, Y, Z = sp.symbols("X Y Z", real=True)


@pytest.mark.parametrize("expr, old, expected", [
    (X + Y + Z, X + Y, sp.Symbol("T") + Z),                    # a sum inside a longer sum
    (Z - X - Y, X + Y, Z - sp.Symbol("T")),                    # ... negated
    (-3 * X * Y * Z, 2 * X * Y, -sp.Rational(3, 2) * sp.Symbol("T") * Z),   # a product, other coefficient
    (sp.sqrt(X + Y) + X, X + Y, sp.sqrt(sp.Symbol("T")) + X),
])
def test_replace_finds_partial_sums_and_products(expr, old, expected):
    assert modeldoc._replace(expr, old, sp.Symbol("T")) == expected


def test_namer_names_and_catches_a_wrong_name():
    point = {X: 0.7, Y: 1.9, Z: -0.4}
    namer = modeldoc.Namer([point])
    namer.define(modeldoc.Term("Q", "a product", "1", 2.0 * X * Y, (X, Y), uses=[(X, Y), (Z, Y)]))
    Q = sp.Function("Q")
    original = 0.5 * Z - 4.0 * X * Y * Z + 2.0 * Z * Y
    named = namer.name(original)
    assert named == Z / 2 - 2 * Q(X, Y) * Z + Q(Z, Y)         # floats made exact, both uses named
    namer.check(original, named, "right")
    with pytest.raises(modeldoc.NamingError, match="wrong"):
        namer.check(original, named + Q(X, Z) - Q(X, Y), "wrong")    # 2 X Z != 2 X Y here


def test_eigenvalue_formatting_is_fixed_and_pairs_conjugates():
    ev = np.array([15.80000000001, -6.8 + 0j, -11.2 + 28.7j, -11.2 - 28.7j, -0.04963])
    assert modeldoc._eigenvalues(ev) == "-11.2 ± 28.7i, -6.80, -0.0496, 15.8"
    assert modeldoc._sig(123456.0, 4) == "1.235e5" and modeldoc._sig(-0.0, 3) == "0"
    # a value on a rounding tie (FP's 246.25 rad/s) prints the same from either side of it
    assert {modeldoc._sig(246.25 * (1 + d), 4) for d in (-1e-12, 0.0, 1e-12)} == {"246.25"}
