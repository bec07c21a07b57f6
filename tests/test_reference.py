"""vehicle_sim.reference is the tests' oracle and the benchmark's baseline, never part of the product:
no module of vehicle_sim, gcs or protocol imports it (read from their import statements)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def imported_modules(path: Path) -> set[str]:
    """Absolute names of every module an `import` or `from ... import` in `path` names (relative
    imports resolved against the file's package; `from pkg import name` counts pkg and pkg.name)."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def test_imported_modules_resolves_relative_imports(tmp_path):
    assert "vehicle_sim.reference" in imported_modules(ROOT / "tests" / "test_kernels.py")
    assert {"vehicle_sim.control", "vehicle_sim.fleet"} <= imported_modules(ROOT / "vehicle_sim" / "reference.py")
    assert "vehicle_sim.kernels" in imported_modules(ROOT / "vehicle_sim" / "fleet.py")  # a lazy `from . import`


def test_no_product_module_imports_the_reference():
    offenders = []
    for package in ("vehicle_sim", "gcs", "protocol"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path == ROOT / "vehicle_sim" / "reference.py":
                continue
            if "vehicle_sim.reference" in imported_modules(path):
                offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, f"product modules importing the oracle: {offenders}"
