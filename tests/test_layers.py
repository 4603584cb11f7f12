"""One installed package, spacecl, and a tower inside it: spacecl (errors, paths) at the bottom, spacecl.codegen
(the folder codegen/) above it, spacecl.runtime (runtime/) on top; no import goes down-up, none is circular, and no
module imports codegen or runtime under their folder names."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# folder -> the name it is installed under
PACKAGES = {"spacecl": "spacecl", "codegen": "spacecl.codegen", "runtime": "spacecl.runtime"}
# folder -> the folders whose modules it may import
ALLOWED = {"spacecl": {"spacecl"}, "codegen": {"spacecl", "codegen"}, "runtime": {"spacecl", "codegen", "runtime"}}
SOURCES = ("spacecl", "codegen", "runtime", "tests", "tests/reference", "benchmarks")


def _imported(path: Path) -> set[str]:
    """The absolute module names a file imports (anywhere in it, lazy imports included); for `from M import a`, M
    and M.a."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def _folder(module: str) -> str | None:
    """The project folder a module name belongs to (spacecl.codegen.spec -> codegen), or None."""
    for folder, package in sorted(PACKAGES.items(), key=lambda item: -len(item[1])):
        if module == package or module.startswith(package + "."):
            return folder
    return None


def _layers(path: Path) -> set[str]:
    return {_folder(name) for name in _imported(path)} - {None}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_package_imports_one_above_it(package):
    wrong = {f"{path.relative_to(ROOT)} imports {sorted(_layers(path) - ALLOWED[package])}"
             for path in sorted((ROOT / package).glob("*.py")) if _layers(path) - ALLOWED[package]}
    assert not wrong


def test_nothing_imports_the_folders_by_their_own_names():
    """`import codegen` / `from runtime.x import` would load a second copy of a module beside spacecl.codegen's."""
    wrong = sorted(f"{path.relative_to(ROOT)}: {name}" for folder in SOURCES for path in (ROOT / folder).glob("*.py")
                   for name in _imported(path) if name.split(".")[0] in {"codegen", "runtime"})
    assert not wrong


def test_a_wheel_installs_only_spacecl(tmp_path):
    """A non-editable install (the wheel pip builds from the repository) adds one top-level package, spacecl, with
    the folders' modules under it and generated/, embedded/ and scenarios/ as its data."""
    source = tmp_path / "source"      # a copy: setuptools builds in the source tree (build/, *.egg-info)
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".*", "build", "out", "*.egg-info", "__pycache__",
                                                                 "docs", "benchmarks", "tests"))
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                            "--wheel-dir", str(tmp_path), str(source)], capture_output=True, text=True, cwd=tmp_path)
    assert built.returncode == 0, built.stdout + built.stderr
    names = zipfile.ZipFile(next(tmp_path.glob("spacecl-*.whl"))).namelist()
    assert {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")} == {"spacecl"}
    for member in ("spacecl/codegen/emit.py", "spacecl/runtime/cli.py", "spacecl/codegen/models/paper6dof.toml",
                   "spacecl/generated/paper6dof/manifest.json", "spacecl/embedded/loop.c",
                   "spacecl/scenarios/paper_80pct.toml"):
        assert member in names
    entry = next(name for name in names if name.endswith("entry_points.txt"))
    assert "spacecl = spacecl.runtime.cli:main" in zipfile.ZipFile(next(tmp_path.glob("*.whl"))).read(entry).decode()


def test_the_generated_folder_is_defined_once_and_honours_the_environment(tmp_path):
    """codegen writes where the runtime reads: both take SPACECL_GENERATED."""
    script = "from spacecl.codegen import emit, cross; from spacecl.runtime import library, model; " \
             "from spacecl import paths; " \
             "print(paths.GENERATED_DIR, emit.GENERATED_DIR, cross.GENERATED_DIR, model.GENERATED_DIR)"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=tmp_path,
                         env={"SPACECL_GENERATED": str(tmp_path), "PATH": "/usr/bin:/bin"}).stdout.split()
    assert out == [str(tmp_path)] * 4


def _module_graph() -> dict[str, set[str]]:
    """The project's modules (by their installed names) -> those of them each imports, lazy imports included."""
    modules = {(PACKAGES[folder] if path.stem == "__init__" else f"{PACKAGES[folder]}.{path.stem}"): path
               for folder in PACKAGES for path in sorted((ROOT / folder).glob("*.py"))}
    return {name: (_imported(path) & set(modules)) - {name} for name, path in modules.items()}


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
