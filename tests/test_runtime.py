"""The runtime loader: cached build, checked calls that refuse bad input before C, the unchecked hot-loop
path, and refusals of missing, stale or foreign libraries and of stale generated folders."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import random_state
from spacecl.errors import LibraryError, ModelError, NonFiniteError, ShapeError, StaleLibraryError
from spacecl.runtime.library import BUILD_LOG, build_library, library_path
from spacecl.runtime.model import Model
from spacecl import paths
from spacecl.paths import c_sources, read_manifest


@pytest.fixture()
def state(paper_model):
    return random_state(np.random.default_rng(30), paper_model.n)


def test_checked_call_returns_named_copies(paper_model, state):
    out = paper_model.dynamics(*state, paper_model.h_true)
    assert out.H.shape == (12, 12) and out.c.shape == (12,)
    out.H[0, 0] = -1.0
    assert paper_model.dynamics(*state, paper_model.h_true).H[0, 0] == 476.0
    column = paper_model.dynamics(state[0][:, None], state[1], state[2], paper_model.h_true)
    np.testing.assert_array_equal(column.H, paper_model.dynamics(*state, paper_model.h_true).H)


def test_unchecked_path_equals_checked(paper_model, state):
    ws = paper_model.workspace()
    fn = ws.regressor
    dnu = np.random.default_rng(31).normal(size=12)
    for buffer, value in zip(fn.inputs, (*state, dnu)):
        buffer[:] = value
    fn.call_unchecked()
    checked = paper_model.regressor(*state, dnu)
    np.testing.assert_array_equal(fn.outputs[0], checked.z)
    np.testing.assert_array_equal(fn.outputs[1], checked.Psi)
    assert paper_model.workspace().regressor.inputs[0] is not fn.inputs[0], "workspaces must not share buffers"


def test_spans_are_consecutive_ports(paper_model, state):
    """input_span / output_span: the ports from first to last, in order, as one view of the buffers the C uses."""
    fn = paper_model.workspace().plant_step
    inputs = fn.input_span("qb", "nu")
    inputs[:] = np.concatenate(state)
    for buffer, value in zip(fn.inputs[:3], state):
        np.testing.assert_array_equal(buffer, value)
    fn.inputs[4][:] = paper_model.h_true
    fn.inputs[5][:] = 0.01
    fn.call_unchecked()
    np.testing.assert_array_equal(fn.output_span("qb_next", "dnu"), np.concatenate(fn.outputs))
    np.testing.assert_array_equal(fn.output_span("theta_next", "theta_next"), fn.outputs[1])
    ctl = paper_model.workspace().controller_step          # a matrix port, column-major inside the span
    ctl.output_span("Hbmo", "Hbmo")[:] = np.arange(18.0)
    np.testing.assert_array_equal(ctl.outputs[3], np.arange(18.0).reshape((3, 6), order="F"))
    with pytest.raises(ValueError, match="comes before"):
        fn.input_span("nu", "qb")


@pytest.mark.parametrize("index, value, error, message", [
    (0, np.zeros(6), ShapeError, r"paper6dof_dynamics: argument 'qb' must have shape \(7,\), got \(6,\)"),
    (2, np.zeros((12, 2)), ShapeError, r"argument 'nu' must have shape \(12,\), got \(12, 2\)"),
    (3, np.zeros(9), ShapeError, r"argument 'h' must have shape \(10,\)"),
    (1, np.array([0, 0, np.nan, 0, 0, 0]), NonFiniteError, r"argument 'theta' has a non-finite entry at index 2"),
    (2, np.r_[np.zeros(11), np.inf], NonFiniteError, r"argument 'nu' has a non-finite entry at index 11"),
])
def test_checked_call_refuses_bad_input(paper_model, state, index, value, error, message):
    args = [*state, paper_model.h_true]
    args[index] = value
    with pytest.raises(error, match=message):
        paper_model.dynamics(*args)


def test_checked_call_refuses_non_physical_input(paper_model, state):
    qb, theta, nu = state
    with pytest.raises(ModelError, match=r"quaternion qb\[3:7\] must be unit, got norm 2"):
        paper_model.dynamics(np.r_[qb[:3], 2 * qb[3:]], theta, nu, paper_model.h_true)
    h = paper_model.h_true.copy()
    h[0] = 0.0
    with pytest.raises(ModelError, match=r"h\[0\] = 1/m must be positive"):
        paper_model.attitude_dynamics(qb, theta, nu, h)
    with pytest.raises(ShapeError, match=r"takes 4 arguments"):
        paper_model.dynamics(qb, theta, nu)
    with pytest.raises(AttributeError, match="no attribute 'inverse_dynamics'"):
        paper_model.inverse_dynamics


@pytest.fixture()
def generated_copy(tmp_path) -> Path:
    """A private copy of generated/ (so tests can break it) and an empty cache beside it."""
    shutil.copytree(paths.GENERATED_DIR / "paper6dof", tmp_path / "generated" / "paper6dof")
    return tmp_path


def test_missing_build_says_how_to_fix(generated_copy):
    with pytest.raises(LibraryError, match=r"no compiled library .* run `spacecl build paper6dof`"):
        Model.load(generated_dir=generated_copy / "generated", cache_dir=generated_copy / "cache", build=False)
    with pytest.raises(LibraryError, match=r"no such library; run `spacecl build paper6dof`"):
        Model.load(generated_dir=generated_copy / "generated", library=generated_copy / "nothing.so")
    with pytest.raises(ModelError, match=r"unknown model 'paper7dof'.*generated models: \['paper6dof'\] \(nor a model "
                                         r"file codegen/models/paper7dof.toml: write one, then `spacecl codegen FILE`\)"):
        Model.load("paper7dof", generated_dir=generated_copy / "generated")


def test_missing_manifest_says_how_to_fix(generated_copy):
    (generated_copy / "generated" / "paper6dof" / "manifest.json").unlink()
    with pytest.raises(LibraryError, match=r"manifest.json: missing; run `spacecl codegen codegen/models/paper6dof.toml "
                                           r"--out "):
        Model.load(generated_dir=generated_copy / "generated", cache_dir=generated_copy / "cache")


def test_edited_sources_are_refused(generated_copy):
    c_file = generated_copy / "generated" / "paper6dof" / "paper6dof.c"
    c_file.write_text(c_file.read_text() + "\n/* local edit */\n")
    with pytest.raises(StaleLibraryError, match=r"paper6dof.c: does not match its manifest.*`spacecl codegen "
                                                r"codegen/models/paper6dof.toml --out "):
        Model.load(generated_dir=generated_copy / "generated", cache_dir=generated_copy / "cache")


def test_library_of_another_model_version_is_refused(generated_copy, paper_model):
    """A library loaded by path whose embedded model hash is not the manifest's is refused."""
    folder = generated_copy / "generated" / "paper6dof"
    manifest = read_manifest(folder)
    manifest["model_hash"] = "0" * 64      # as if generated/ had been regenerated for another model, from a
    manifest["source"] = "elsewhere.toml"   # model file that is not here (its own check is the next test's)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StaleLibraryError, match=r"built for model hash .* run `spacecl build paper6dof`"):
        Model.load(generated_dir=generated_copy / "generated", library=paper_model.library)


def test_foreign_library_is_refused(generated_copy, tmp_path):
    with pytest.raises(StaleLibraryError, match=r"has no paper6dof_model_hash"):
        Model.load(generated_dir=generated_copy / "generated", library=Path(np.__file__).parent / "_core" /
                   next(p.name for p in (Path(np.__file__).parent / "_core").glob("_multiarray_umath*.so")))
    broken = tmp_path / "libbroken.so"
    broken.write_text("not a library")
    with pytest.raises(LibraryError, match=r"cannot be loaded"):
        Model.load(generated_dir=generated_copy / "generated", library=broken)


def test_generated_folder_older_than_model_file_is_refused(tmp_path, arm3_generated, monkeypatch):
    """generated/ made from a model file that has changed since: the runtime says to regenerate, before it
    spends a minute compiling."""
    from conftest import ARM3_TOML
    assert read_manifest(arm3_generated / "arm3")["source"] == "tests/models/arm3.toml"
    root = tmp_path / "project"               # a project whose model file was edited after generation
    (root / "tests" / "models").mkdir(parents=True)
    (root / "tests" / "models" / "arm3.toml").write_text(ARM3_TOML.read_text().replace("mass = 150.0", "mass = 151.0"))
    monkeypatch.setattr("spacecl.runtime.model.PACKAGE_ROOT", root)
    with pytest.raises(StaleLibraryError, match=r"generated from an older tests/models/arm3.toml; run `spacecl codegen tests/models/arm3.toml --out "):
        Model.load("arm3", generated_dir=arm3_generated, cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists(), "refused after compiling"


def test_build_is_cached_and_keyed_by_sources(paper_model):
    folder = paths.GENERATED_DIR / "paper6dof"
    path = library_path(folder, read_manifest(folder))
    assert path.is_file()
    mtime = path.stat().st_mtime_ns
    Model.load()
    assert path.stat().st_mtime_ns == mtime, "a second load must not rebuild"


def test_compiler_failure_is_reported(generated_copy, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    with pytest.raises(LibraryError, match=r"no C compiler 'no-such-compiler-xyz' found"):
        build_library(generated_copy / "generated" / "paper6dof", generated_copy / "cache")


def test_concurrent_builds_compile_once(generated_copy, monkeypatch):
    """Processes building the same library at once (a process pool on a fresh cache) wait for the first build
    instead of compiling again. The compiler here is a script that takes half a second and counts its calls."""
    import subprocess
    import sys
    calls = generated_copy / "calls"
    cc = generated_copy / "slowcc"
    cc.write_text(f'#!/bin/sh\nsleep 0.5\necho x >> "{calls}"\n'
                  'while [ "$#" -gt 0 ]; do if [ "$1" = "-o" ]; then echo lib > "$2"; fi; shift; done\n')
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    folder, cache = generated_copy / "generated" / "paper6dof", generated_copy / "cache"
    code = f"from spacecl.runtime.library import build_library; print(build_library({str(folder)!r}, {str(cache)!r}))"
    workers = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                                cwd=paths.PACKAGE_ROOT) for _ in range(3)]
    built = {worker.communicate()[0].strip() for worker in workers}
    assert all(worker.returncode == 0 for worker in workers)
    assert len(built) == 1 and Path(built.pop()).read_text() == "lib\n"
    units = c_sources(read_manifest(folder))      # a build: each translation unit compiled, then one link
    assert calls.read_text().count("x") == len(units) + 1, "the library was compiled more than once"
    assert (cache / next(p.name for p in cache.iterdir()) / BUILD_LOG).is_file()


def test_the_plots_without_matplotlib_name_the_extra(monkeypatch):
    """matplotlib is an optional dependency (extra `plots`): without it the plotting module says what to install."""
    import importlib
    import sys
    from spacecl.errors import MissingDependency
    monkeypatch.setitem(sys.modules, "matplotlib", None)       # as if not installed
    monkeypatch.delitem(sys.modules, "spacecl.runtime.report", raising=False)
    with pytest.raises(MissingDependency, match=r"pip install 'spacecl\[plots\]' \(or run with --no-plots\)"):
        importlib.import_module("spacecl.runtime.report")
