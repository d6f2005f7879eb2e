"""The package's shape: one folder a layer, imports that only go down, no import cycle.

Every import is read from the source with the AST, function-local and `TYPE_CHECKING` ones included,
since those are the imports that hide a cycle from an import-time check. The layers, lowest first:
what may import what is the order of `LAYERS` (a folder may import its own modules and any folder
before it, never one after it).
"""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import slam_ogm

LAYERS = ("core", "io", "sim", "poses", "graph", "model", "solvers", "eval", "maps", "mapping", "distributed", "viz",
          "app")
PACKAGE = Path(slam_ogm.__file__).parent
MODULES = sorted(m.name for m in pkgutil.walk_packages(slam_ogm.__path__, "slam_ogm.")
                 if m.name != "slam_ogm.__main__")


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_imports(root: Path) -> dict[str, dict[str, list[tuple[int, bool]]]]:
    """module -> {imported package module: [(line, function-local?)]}, for every module under `root`."""
    modules = {module_name(p, root): p for p in root.rglob("*.py")}
    found: dict[str, dict[str, list[tuple[int, bool]]]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        local = {id(node) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                 for node in ast.walk(fn)}
        here = found.setdefault(name, {})
        for node in ast.walk(tree):
            for target in set(_targets(node, name, path.name == "__init__.py", modules)):
                if target in modules and target != name:
                    here.setdefault(target, []).append((node.lineno, id(node) in local))
    return found


def _targets(node: ast.AST, module: str, is_package: bool, modules) -> list[str]:
    """The modules an import statement names: `from . import x` names module x, `from .x import y` module x."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:
        base = module.split(".")[: None if is_package else -1]
        base = base[: len(base) - (node.level - 1)]
        source = ".".join(base + ([node.module] if node.module else []))
    else:
        source = node.module or ""
    return [f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of `graph` (module -> modules it imports), as a closed path, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def layer_of(module: str) -> int | None:
    """Index in LAYERS of the folder holding `module` (None: the package root's own __init__ and __main__)."""
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def upward_imports(imports) -> list[str]:
    offenders = []
    for module, targets in imports.items():
        low = layer_of(module)
        for target, lines in targets.items():
            high = layer_of(target)
            if low is not None and high is not None and high > low:
                offenders.append(f"{module}:{lines[0][0]} imports {target} ({LAYERS[high]} is above {LAYERS[low]})")
    return offenders


IMPORTS = package_imports(PACKAGE)


def test_no_import_cycle():
    cycle = find_cycle({m: set(t) for m, t in IMPORTS.items()})
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_imports_only_go_down_the_layers():
    offenders = upward_imports(IMPORTS)
    assert not offenders, "\n".join(offenders)


def test_every_module_lives_in_a_layer():
    loose = [m for m in IMPORTS if layer_of(m) is None and m not in ("slam_ogm", "slam_ogm.__main__")]
    assert not loose, f"modules outside the layer folders {LAYERS}: {loose}"


def test_function_local_package_imports_say_why():
    """A function-local import of the package is there for start-up time (a command that does not need a
    heavy module should not load it), and says so in a comment on its line or the line above."""
    silent = []
    for path in PACKAGE.rglob("*.py"):
        module = module_name(path, PACKAGE)
        lines = path.read_text().splitlines()
        for target, where in IMPORTS.get(module, {}).items():
            for line, local in where:
                if local and "#" not in lines[line - 1] and not lines[line - 2].strip().startswith("#"):
                    silent.append(f"{path.relative_to(PACKAGE.parent)}:{line}")
    assert not silent, "function-local imports without a reason:\n" + "\n".join(sorted(set(silent)))


def test_the_checks_see_a_planted_cycle_and_an_upward_import(tmp_path):
    """The checks above, run on a package with a hidden cycle (a function-local import) and a core
    module importing the app layer."""
    root = tmp_path / "slam_ogm"
    for rel, text in {"__init__.py": "", "core/__init__.py": "", "app/__init__.py": "",
                      "core/a.py": "def f():\n    from . import b  # start-up\n",
                      "core/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import f\n",
                      "core/c.py": "from ..app import cli\n", "app/cli.py": ""}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    imports = package_imports(root)
    assert find_cycle({m: set(t) for m, t in imports.items()}) == ["slam_ogm.core.a", "slam_ogm.core.b",
                                                                    "slam_ogm.core.a"]
    assert upward_imports(imports) == ["slam_ogm.core.c:1 imports slam_ogm.app.cli (app is above core)"]


def test_every_module_imports():
    """Every module imports, in a fresh interpreter (a cycle is the AST check's to find: an import-time
    check sees one only when a module of it happens to come first)."""
    code = ("import importlib, sys, traceback\nfailed = []\nfor m in sys.argv[1:]:\n    try:\n"
            "        importlib.import_module(m)\n    except Exception as e:\n        failed.append(f'{m}: {e!r}')\n"
            "print('\\n'.join(failed))\nsys.exit(1 if failed else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code, *MODULES], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
