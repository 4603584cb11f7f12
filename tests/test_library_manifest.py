"""The runtime checks what it loads against the manifest: a generated folder whose manifest was edited (a work
size, a port's shape, the JSON itself) is refused with a message naming the file and the function, before any
call (a work size too small let the C write past its buffers: SIGSEGV or heap corruption)."""

from __future__ import annotations

import json
import shutil

import pytest

from spacecl.errors import LibraryError
from spacecl.runtime.model import Model
from spacecl.paths import GENERATED_DIR


@pytest.fixture
def copied(tmp_path, paper_model):
    """A copy of generated/paper6dof (mtimes kept: not stale) and an editor of its manifest."""
    folder = tmp_path / "generated" / "paper6dof"
    shutil.copytree(GENERATED_DIR / "paper6dof", folder)
    path = folder / "manifest.json"

    def edit(change):
        manifest = json.loads(path.read_text())
        change(manifest)
        path.write_text(json.dumps(manifest))
    return folder.parent, edit, path


def _function(manifest, short):
    return next(f for f in manifest["functions"] if f["short"] == short)


def test_the_copy_loads(copied):
    generated, _, _ = copied
    assert Model.load("paper6dof", generated_dir=generated).n == 6


def test_a_work_size_below_the_librarys_is_refused(copied):
    generated, edit, _ = copied
    edit(lambda m: _function(m, "estimator_step")["work"].update(sz_w=1))
    with pytest.raises(LibraryError, match=r"paper6dof_estimator_step: the manifest's work sizes .* smaller .*sz_w"):
        Model.load("paper6dof", generated_dir=generated)


def test_a_shape_the_library_does_not_have_is_refused(copied):
    generated, edit, _ = copied
    edit(lambda m: _function(m, "dynamics")["outputs"][0].update(shape=[12, 11]))
    with pytest.raises(LibraryError, match=r"paper6dof_dynamics: output 'H' is 12x12 in the library, 12x11"):
        Model.load("paper6dof", generated_dir=generated)
    edit(lambda m: _function(m, "dynamics")["inputs"].pop())
    with pytest.raises(LibraryError, match=r"paper6dof_dynamics: the manifest lists 3 inputs, the library has 4"):
        Model.load("paper6dof", generated_dir=generated)


@pytest.mark.parametrize("text, message", [("{not json", "not a readable manifest"),
                                           ("[1, 2]", "not a spacecl manifest"),
                                           ('{"model": "paper6dof"}', r"not a spacecl manifest \(no model_hash")])
def test_a_malformed_manifest_is_refused_naming_it(copied, text, message):
    generated, _, path = copied
    path.write_text(text)
    with pytest.raises(LibraryError, match=rf"manifest.json: {message}"):
        Model.load("paper6dof", generated_dir=generated)
