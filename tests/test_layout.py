"""The package's shape: every module imports on its own (no import cycle), the app layer stays apart."""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import slam_ogm

MODULES = sorted(m.name for m in pkgutil.walk_packages(slam_ogm.__path__, "slam_ogm.")
                 if m.name != "slam_ogm.__main__")
PACKAGE = Path(slam_ogm.__file__).parent


def test_every_module_imports_alone():
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
    failed = []
    for name in MODULES:  # one fresh interpreter per module: an import cycle shows only when a module comes first
        proc = subprocess.run([sys.executable, "-c", code, name], capture_output=True, text=True)
        if proc.returncode:
            failed.append(f"{name}: {proc.stderr.strip().splitlines()[-1]}")
    assert not failed, "\n".join(failed)


def test_core_never_imports_the_app_layer():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] in ("tools", "__main__.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and "tools" in node.module.split("."):
                offenders.append(str(rel))
    assert not offenders, f"core modules import slam_ogm.app: {offenders}"
