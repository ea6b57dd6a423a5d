"""Every third-party package the library imports is declared in setup.py (install_requires or
an extra), so a fresh ``pip install`` of the package brings what its code imports; and the
package's own imports point one way: no library module imports a command, no module takes
another's private names, no import cycle."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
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


# ---------------------------------------------------------------- the package's own imports
PACKAGE = ROOT / "torchrl_modip"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def is_entry_point(path: Path) -> bool:
    """A command (``python -m ...``): the module runs ``main`` under ``__name__ == "__main__"``."""
    return any(
        isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)
        for node in ast.parse(path.read_text(encoding="utf-8")).body
    )


ENTRY_POINTS = {name for name, path in MODULES.items() if is_entry_point(path)}
LIBRARY = sorted(set(MODULES) - ENTRY_POINTS)


def ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def imports_of(name: str) -> dict[str, set[str]]:
    """``{module it loads: names taken from it}`` for every import statement of ``name``, at
    any depth (function-level imports included). Loading ``a.b.c`` from outside ``a.b`` runs
    ``a.b``'s ``__init__`` first, so that package counts as loaded too."""
    loaded = {}
    for node in ast.walk(ast.parse(MODULES[name].read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = {alias.name: set() for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert not node.level, f"{name}: a relative import (the scan reads absolute ones)"
            base = node.module
            targets = {base: {alias.name for alias in node.names}}
            targets.update({f"{base}.{alias.name}": set() for alias in node.names})
        else:
            continue
        for target, names in targets.items():
            if target not in MODULES:
                continue
            loaded.setdefault(target, set()).update(names)
            for parent in ancestors(target):
                if parent not in ancestors(name) and parent != name:
                    loaded.setdefault(parent, set())
    loaded.pop(name, None)
    return loaded


GRAPH = {name: imports_of(name) for name in MODULES}


def test_the_import_rules_see_the_commands():
    """The rules below are only as good as these sets: the commands are where they should be."""
    assert {"torchrl_modip.collect", "torchrl_modip.train", "torchrl_modip.evaluate",
            "torchrl_modip.behaviour", "torchrl_modip.baselines.rlpd"} <= ENTRY_POINTS  # fmt: skip
    assert "torchrl_modip.training.recording" in LIBRARY
    assert "torchrl_modip.training.recording" in GRAPH["torchrl_modip.training.tasks"]
    assert "torchrl_modip.training" in GRAPH["torchrl_modip.baselines.online"]  # via a submodule


def test_no_library_module_imports_a_command():
    """Dependency arrows point one way: the library never imports an entry point, not even
    inside a function (a hidden cycle: the command imports the library)."""
    wrong = {
        name: sorted(set(GRAPH[name]) & ENTRY_POINTS)
        for name in LIBRARY
        if set(GRAPH[name]) & ENTRY_POINTS
    }
    assert not wrong, f"library modules importing a command: {wrong}"


def test_no_module_takes_another_modules_private_names():
    wrong = [
        f"{name} <- {target}.{imported}"
        for name, targets in GRAPH.items()
        for target, names in targets.items()
        for imported in sorted(names)
        if imported.startswith("_") and imported != "__version__"
    ]
    assert not wrong, f"private names imported across modules: {wrong}"


def test_no_import_cycle():
    """Depth-first search for a back edge in the module graph (function-level imports count)."""
    state: dict[str, str] = {}  # "open" while on the current path, "done" after

    def visit(name: str, path: list[str]) -> list[str] | None:
        state[name] = "open"
        for target in sorted(GRAPH[name]):
            if state.get(target) == "open":
                return [*path[path.index(target) :], target] if target in path else [name, target]
            if target not in state and (cycle := visit(target, [*path, target])):
                return cycle
        state[name] = "done"
        return None

    for name in sorted(MODULES):
        if name not in state and (cycle := visit(name, [name])):
            raise AssertionError(f"import cycle: {' -> '.join(cycle)}")


def test_importing_the_library_loads_no_command():
    """What Python really loads (also imports the source scan cannot see), in a fresh process."""
    code = (
        "import importlib, json, sys\n"
        f"for name in {LIBRARY!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert result.returncode == 0, result.stderr
    loaded = set(json.loads(result.stdout.splitlines()[-1]))
    assert set(LIBRARY) <= loaded
    commands = sorted(loaded & ENTRY_POINTS)
    assert not commands, f"loaded by the library: {commands}"
