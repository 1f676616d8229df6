"""The registry (invdyn.registry): one entry per model, and what derives from it.

Checked: every entry is complete and consistent with its model; the FMU catalogue, the slaves in
fmu_src/, the CLI's choices, the sweeps' models and the FMU build's precompiled kernels all come
from it; no module outside the model modules and the registry branches on a model's name; the
package's imports (at module level or inside functions) form no cycle.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from invdyn import de, fp, sp
from invdyn.registry import POWERTRAINS, REGISTRY, SPECS, ModelEntry, entry, entry_for

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "invdyn"


def test_every_entry_is_its_model_with_both_fmus():
    assert list(REGISTRY) == ["SP", "FP", "DE"]
    for name, e in REGISTRY.items():
        assert e.name == name == e.definition.name
        inverse, forward = e.fmus
        assert inverse.model_identifier.endswith("Inverse") and forward.model_identifier.endswith("Forward")
        assert inverse.model_identifier[:-len("Inverse")] == forward.model_identifier[:-len("Forward")]
    assert POWERTRAINS == ("SP", "FP")
    for name in POWERTRAINS:
        e = REGISTRY[name]
        assert e.forward_stepper.model is e.definition and e.definition.hybrid is not None
        # the results the inverse reports are its inverse FMU's outputs
        assert {row[0] for row in e.outputs} <= {v.name for v in e.inverse_fmu.outputs}


def test_lookup_by_name_and_by_parameters():
    assert entry_for(sp.SPParams()) is REGISTRY["SP"]
    assert entry_for(fp.FPParams()) is REGISTRY["FP"]          # FPParams extends SPParams: exact type
    assert entry_for(de.DEParams()) is REGISTRY["DE"]
    with pytest.raises(TypeError, match="no registered model takes parameters of type dict"):
        entry_for({})
    with pytest.raises(KeyError, match="unknown model 'XX'; known: SP, FP, DE"):
        entry("XX")


def test_an_incomplete_power_train_entry_is_refused():
    e = REGISTRY["SP"]
    with pytest.raises(ValueError, match="needs a forward stepper and hybrid rules"):
        ModelEntry(e.definition, *e.fmus, "cycle")
    with pytest.raises(ValueError, match="driven_by"):
        ModelEntry(e.definition, *e.fmus, "wind")


def test_the_fmu_catalogue_and_the_slaves_are_the_registry():
    slaves = {p.stem for p in (ROOT / "fmu_src").glob("*.py") if not p.name.startswith("_")}
    assert slaves == set(SPECS)
    assert list(SPECS) == [s.model_identifier for e in REGISTRY.values() for s in e.fmus]


def test_the_tools_offer_what_the_registry_holds(build_fmus, capsys):
    from invdyn import cli, sweep

    assert tuple(sweep.MODELS) == POWERTRAINS
    assert all(sweep.MODELS[n] is REGISTRY[n].params for n in POWERTRAINS)
    for e in REGISTRY.values():
        if e.precompile:
            assert e.precompile in build_fmus.PRECOMPILE
    for command, models in (("simulate", tuple(REGISTRY)), ("params", tuple(REGISTRY)), ("sweep", POWERTRAINS),
                            ("check", POWERTRAINS)):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        assert "--model {" + ",".join(models) + "}" in capsys.readouterr().out.replace("\n", " ")


_NAME_BRANCH = re.compile(r"""(==|!=)\s*["'](SP|FP|DE)["']|["'](SP|FP|DE)["']\s*(==|!=|:\s)|in\s*\(\s*["'](SP|FP|DE)["']""")
#: modules that may name models: the model modules, the registry, the generated code, and the
#: model document's presentation table (notation and figures chosen per model; a model without
#: a row is documented from its definition alone)
_MAY_NAME = {"sp.py", "fp.py", "de.py", "registry.py", "modeldoc.py"}


def test_no_module_outside_the_models_and_the_registry_branches_on_a_model_name():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name in _MAY_NAME or path.parent.name == "generated":
            continue
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            if _NAME_BRANCH.search(line.split("#", 1)[0]):
                offenders.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def _module_imports(path: Path, everywhere: bool = False) -> set[str]:
    """The package modules ``path`` imports at module level (``everywhere``: also inside functions)."""
    tree = ast.parse(path.read_text())
    package = path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1]
    out = set()
    for node in (ast.walk(tree) if everywhere else tree.body):
        if isinstance(node, ast.ImportFrom):
            base = list(package[:len(package) - node.level + 1]) if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            if node.level == 0 and not (node.module or "").startswith("invdyn"):
                continue
            if node.module is None or node.level and not node.module:
                out.update(f"{module}.{a.name}" for a in node.names)
            else:
                out.add(module)
                out.update(f"{module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("invdyn"))
    return out


def test_the_package_has_no_import_cycle():
    modules = {".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): p
               for p in PACKAGE.rglob("*.py")}
    # imports inside functions too: a lazy import does not make a cycle go away, it hides it
    graph = {m: {d for d in _module_imports(p, everywhere=True) if d in modules and d != m} for m, p in modules.items()}
    graph = {m: {d for d in deps if d != "invdyn"} for m, deps in graph.items()}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
