"""The layering of DESIGN.md section 2, read from the source: who may import whom, no import circles,
and the product never importing the benchmarks, fuzzers or studies (only `formation VERB` loads them)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "vehicle_sim", "gcs", "tools")
# Beside the product, not part of it: nothing outside each folder imports it (formation_cli loads the
# CLI verbs' modules by name, tools.formation_cli.LAZY_VERBS).
SIDE_PACKAGES = ("tools.bench", "tools.fuzz", "tools.studies")
# The plain references the tests hold production to (and the benchmarks' baselines): never the product's.
ORACLES = ("vehicle_sim.reference", "gcs.formation_reference")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


MODULES = _modules()


def read_imports(path: Path, module: str) -> tuple[set[str], set[str]]:
    """(imports at module level, imports inside functions) of the file `path` holding `module`: every
    name an import statement can bring in, relative imports resolved (`from pkg import name` counts
    pkg and pkg.name), limited to this project's packages."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    top: set[str] = set()
    lazy: set[str] = set()

    def names_of(node: ast.AST) -> list[str]:
        if isinstance(node, ast.Import):
            return [a.name for a in node.names]
        if isinstance(node, ast.ImportFrom):
            base = (".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
                    if node.level else node.module or "")
            return [base] + [f"{base}.{a.name}" for a in node.names]
        return []

    def visit(node: ast.AST, inside_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            found = {n for n in names_of(child) if n.split(".")[0] in PACKAGES}
            (lazy if inside_function else top).update(found)
            visit(child, inside_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))
    visit(ast.parse(path.read_text(), str(path)), False)
    return top, lazy


def imports(module: str) -> tuple[set[str], set[str]]:
    """read_imports of one of the project's modules, project modules only."""
    top, lazy = read_imports(MODULES[module], module)
    return top & MODULES.keys(), lazy & MODULES.keys()


def _all_imports(module: str) -> set[str]:
    top, lazy = imports(module)
    return top | lazy


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_the_layers_import_only_downwards():
    wrong = []
    for m in MODULES:
        for target in _all_imports(m):
            if _in(m, "protocol") and not _in(target, "protocol"):
                wrong.append((m, target))
            for a, b in (("gcs", "vehicle_sim"), ("vehicle_sim", "gcs")):
                if _in(m, a) and (_in(target, b) or _in(target, "tools")):
                    wrong.append((m, target))
    assert not wrong, f"imports against DESIGN.md section 2: {wrong}"


@pytest.mark.parametrize("side", SIDE_PACKAGES)
def test_the_product_does_not_import_benchmarks_fuzzers_or_studies(side):
    wrong = sorted((m, t) for m in MODULES if not _in(m, side) for t in _all_imports(m) if _in(t, side))
    assert not wrong, f"{side} is imported from outside it: {wrong}"


@pytest.mark.parametrize("oracle", ORACLES)
def test_no_product_module_imports_a_reference(oracle):
    wrong = sorted((m, t) for m in MODULES if m != oracle and not _in(m, "tools.bench")
                   for t in _all_imports(m) if _in(t, oracle))
    assert oracle in MODULES and not wrong, f"the product imports the oracle {oracle}: {wrong}"


@pytest.mark.parametrize("text", ["from . import formation_reference\n", "from .formation_reference import eq4\n",
                                  "import gcs.formation_reference as r\n",
                                  "def f():\n    from gcs import formation_reference\n"])
def test_every_spelling_of_an_import_is_seen(tmp_path, text):
    probe = tmp_path / "probe.py"
    probe.write_text(text)
    top, lazy = read_imports(probe, "gcs.probe")
    assert "gcs.formation_reference" in top | lazy
    probe.write_text("from . import formation, formation_kernel\nimport gcs.references\n")
    assert not {n for n in set.union(*read_imports(probe, "gcs.probe")) if _in(n, "gcs.formation_reference")}


def test_the_cli_names_modules_that_exist():
    from tools.formation_cli import LAZY_VERBS, OWN_PARSER_VERBS
    assert {module for module, _ in [*LAZY_VERBS.values(), *OWN_PARSER_VERBS.values()]} <= set(MODULES)


def test_no_import_circle():
    graph = {m: {t for t in _all_imports(m) if t in MODULES and t != m} for m in MODULES}
    # lazy (in-function) imports count too: a circle through one still ties the modules together. Tarjan.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for m in graph:
        if m not in index:
            connect(m)
    assert not cycles, f"import circles: {cycles}"


def test_the_checker_sees_module_level_and_lazy_imports():
    """The rules above would pass on a checker that saw nothing: it must see formation_cli's imports."""
    top, lazy = imports("tools.formation_cli")
    assert "gcs.outcome" in top and "tools.batch" in lazy
