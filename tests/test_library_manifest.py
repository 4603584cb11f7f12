"""The runtime checks what it loads against the manifest: a generated folder whose manifest was edited (a work
size, a port's shape, h_true, a layout offset, the JSON itself) is refused with a message naming the file and the
function or key, before any call (a work size too small let the C write past its buffers: SIGSEGV or heap
corruption; an edited h_true or offset changed results silently)."""

from __future__ import annotations

import functools
import json
import shutil

import pytest

from spacecl import manifest_schema
from spacecl.errors import LibraryError, StaleLibraryError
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
    edit(lambda m: _function(m, "dynamics")["inputs"].extend([{"name": "a", "shape": [1, 1]}] * 2))
    with pytest.raises(LibraryError, match=r"paper6dof_dynamics: the manifest lists 5 inputs, the library has 4"):
        Model.load("paper6dof", generated_dir=generated)


@pytest.mark.parametrize("text, message", [
    ("{not json", "not a readable manifest"),
    ("[1, 2]", r"not a spacecl manifest: \(top\): Input should be a valid dictionary"),
    ('{"model": "paper6dof"}', r"not a spacecl manifest: format_version: Field required; .* \(and 9 more\)")])
def test_a_malformed_manifest_is_refused_naming_it(copied, text, message):
    generated, _, path = copied
    path.write_text(text)
    with pytest.raises(LibraryError, match=rf"manifest.json: {message}"):
        Model.load("paper6dof", generated_dir=generated)


@pytest.mark.parametrize("change, where", [
    (lambda m: _function(m, "dynamics")["work"].update(sz_w="170"), r"functions\.0\.work\.sz_w: Input should be a valid integer"),
    (lambda m: _function(m, "dynamics")["outputs"][0].update(shape=[12, 0]), r"functions\.0\.outputs\.0\.shape\.1: .*greater than or equal to 1"),
    (lambda m: m["layouts"]["estimator_state"][1].update(offset=-13), r"layouts\.estimator_state\.1\.offset: .*greater than or equal to 0"),
    (lambda m: m["parameters"]["h_true"].__setitem__(0, None), r"parameters\.h_true\.0: Input should be a valid"),
    (lambda m: m.update(format_version=3), r"format_version: Input should be 2"),
    (lambda m: m.update(extra=1), r"extra: Extra inputs are not permitted"),
    (lambda m: m["files"].update({"paper6dof.c": "00"}), r"files\.paper6dof\.c: String should match pattern"),
])
def test_a_manifest_outside_its_schema_is_refused_naming_the_key(copied, change, where):
    generated, edit, _ = copied
    edit(change)
    with pytest.raises(LibraryError, match=rf"manifest.json: not a spacecl manifest: {where}"):
        Model.load("paper6dof", generated_dir=generated)


@pytest.mark.parametrize("change, keys", [
    (lambda m: m["parameters"]["h_true"].__setitem__(0, 0.05), "parameters"),
    (lambda m: m["layouts"]["estimator_state"][1].update(offset=14), "layouts"),
    (lambda m: m["joint_limits"]["upper"].__setitem__(2, 2.0), "joint_limits"),
    (lambda m: _function(m, "estimator_step")["work"].update(sz_w=10 ** 12), "functions"),
    (lambda m: (m["bodies"][6].update(mass=31.0), m.update(description="x")), "bodies, description"),
])
def test_an_edited_manifest_is_refused_naming_what_differs(copied, change, keys):
    """Edits the signature checks cannot see (h_true, a layout offset, a limit, a larger work size) differ from the
    digest the library carries of the manifest it was generated with."""
    generated, edit, _ = copied
    edit(change)
    with pytest.raises(StaleLibraryError, match=rf"manifest.json: {keys} differ from what the library was generated"):
        Model.load("paper6dof", generated_dir=generated)


def _numeric_leaves(value, path=()):
    """(path, number) of every number in a parsed JSON value."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _numeric_leaves(item, path + (key,))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _numeric_leaves(item, path + (i,))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield path, value


def test_no_number_of_the_manifest_can_be_edited_unnoticed(copied):
    """Every 9th number of the manifest (a few hundred: work sizes, shapes, offsets, limits, masses, h_true, ...),
    one at a time, plus one: each edit is refused with a spacecl error, none reaches a call."""
    generated, edit, path = copied
    original = path.read_text()
    leaves = list(_numeric_leaves(json.loads(original)))[::9]
    assert len(leaves) > 100
    for where, number in leaves:
        def change(manifest, where=where, number=number):
            container = functools.reduce(lambda node, key: node[key], where[:-1], manifest)
            container[where[-1]] = number + 1
        edit(change)
        with pytest.raises(LibraryError):
            Model.load("paper6dof", generated_dir=generated)
        path.write_text(original)
    assert Model.load("paper6dof", generated_dir=generated).n == 6


@pytest.mark.parametrize("text", ["model=abc layouts=0123456789abcdef", "a", "=0123456789abcdef", "a=b=c", ""])
def test_a_string_that_is_not_a_digest_is_refused(text):
    with pytest.raises(ValueError, match="not a manifest digest"):
        manifest_schema.parse_digest_text(text)


def test_a_library_whose_digest_cannot_be_read_is_stale(copied, monkeypatch):
    """A library whose <model>_manifest_digest() does not give a digest (an older or foreign build) is refused
    as stale, saying how to regenerate it, not with a bare ValueError."""
    generated, _, _ = copied

    def unreadable(text):
        raise ValueError(f"not a manifest digest: {text[:8]!r}")
    monkeypatch.setattr(manifest_schema, "parse_digest_text", unreadable)
    with pytest.raises(StaleLibraryError, match="no manifest digest .*spacecl codegen"):
        Model.load("paper6dof", generated_dir=generated)
