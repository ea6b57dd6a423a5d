"""Every third-party package the library imports is declared in setup.py (install_requires or
an extra), so a fresh ``pip install`` of the package brings what its code imports."""

from __future__ import annotations

import ast
import re
import sys
from importlib.metadata import packages_distributions
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def declared_distributions() -> set[str]:
    """Names in setup()'s install_requires and extras_require, normalised (PEP 503)."""
    call = next(
        node
        for node in ast.walk(ast.parse((ROOT / "setup.py").read_text(encoding="utf-8")))
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "setup"
    )
    wanted = ("install_requires", "extras_require")
    kwargs = {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords if kw.arg in wanted}
    requirements = [*kwargs["install_requires"], *sum(kwargs["extras_require"].values(), [])]
    return {normalise(re.match(r"[A-Za-z0-9_.-]+", req).group()) for req in requirements}


def normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def imported_top_level_modules() -> set[str]:
    modules = set()
    for path in (ROOT / "torchrl_modip").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                modules.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules.add(node.module.split(".")[0])
    return modules - set(sys.stdlib_module_names) - {"torchrl_modip", "__future__"}


def test_every_imported_package_is_declared():
    owners = packages_distributions()
    declared = declared_distributions()
    missing = {}
    for module in sorted(imported_top_level_modules()):
        dists = {normalise(d) for d in owners.get(module, [module])}
        if not dists & declared:
            missing[module] = sorted(dists)
    assert not missing, f"imported but not declared in setup.py: {missing}"
