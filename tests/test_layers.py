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


def _module_graph() -> dict[str, set[str]]:
    """The project's modules (spacecl, codegen, runtime) -> those of them each imports, lazy imports included."""
    modules = {f"{package}.{path.stem}" if path.stem != "__init__" else package: path
               for package in ALLOWED for path in sorted((ROOT / package).glob("*.py"))}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names if alias.name in modules}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found |= {node.module} & set(modules)
                found |= {f"{node.module}.{alias.name}" for alias in node.names} & set(modules)
        graph[name] = found - {name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of the graph (its modules in order, the first again at the end), or None."""
    state, path = {}, []

    def visit(node):
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = "done"
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_cycle_among_the_projects_modules():
    assert _cycle(_module_graph()) is None, " -> ".join(_cycle(_module_graph()))


def test_the_cycle_finder_finds_a_cycle():
    """The finder on a graph with a cycle of three through a module that starts none (and a self-free tail)."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"d", "b"}, "d": set(), "e": {"a"}}
    assert _cycle(graph) == ["b", "c", "b"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
