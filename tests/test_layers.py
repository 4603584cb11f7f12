"""The tower: spacecl (errors, paths) at the bottom, codegen above it, runtime on top; no import goes down-up."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the project packages it may import
ALLOWED = {"spacecl": {"spacecl"}, "codegen": {"spacecl", "codegen"}, "runtime": {"spacecl", "codegen", "runtime"}}


def _imports(path: Path) -> set[str]:
    """Top-level package names a module imports (anywhere in it, lazy imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names & set(ALLOWED)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_package_imports_one_above_it(package):
    wrong = {f"{path.relative_to(ROOT)} imports {sorted(_imports(path) - ALLOWED[package])}"
             for path in sorted((ROOT / package).glob("*.py")) if _imports(path) - ALLOWED[package]}
    assert not wrong


def test_the_generated_folder_is_defined_once_and_honours_the_environment(tmp_path):
    """codegen writes where the runtime reads: both take SPACECL_GENERATED."""
    script = "from codegen import emit, cross; from runtime import library, model; from spacecl import paths; " \
             "print(paths.GENERATED_DIR, emit.GENERATED_DIR, cross.GENERATED_DIR, model.GENERATED_DIR)"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={"SPACECL_GENERATED": str(tmp_path), "PATH": "/usr/bin:/bin"}).stdout.split()
    assert out == [str(tmp_path)] * 4
