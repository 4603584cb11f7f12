"""Model files: the reference model loads as MODEL.md says, and every non-physical or malformed file is
refused with a ModelError that names the body and the field."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from codegen.spec import inertia_from_parameters, load_model, model_from_dict, parameters_from_body
from conftest import PAPER_TOML
from spacecl.errors import ModelError

PAPER = tomllib.loads(PAPER_TOML.read_text())


def test_reference_model(paper_spec):
    assert paper_spec.n == 6
    assert [b.mass for b in paper_spec.bodies] == [400, 12, 10, 10, 8, 6, 30]
    assert [b.axis for b in paper_spec.bodies[1:]] == [(0, 0, 1), (0, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 0), (0, 1, 0)]
    assert all(b.limits.position == np.pi / 3 and b.limits.rate == 0.5 and b.limits.acceleration == 2.0
               for b in paper_spec.bodies[1:])
    assert paper_spec.unknown.name == "link6"
    np.testing.assert_array_equal(inertia_from_parameters(paper_spec.h_true), paper_spec.unknown.inertia)


def test_parameters_round_trip():
    inertia = [[40.0, 2.0, -1.5], [2.0, 35.0, 0.8], [-1.5, 0.8, 30.0]]
    h = parameters_from_body(80.0, (0.1, -0.2, 0.6), inertia)
    np.testing.assert_array_equal(h, [1 / 80, 0.1, -0.2, 0.6, 40.0, 2.0, -1.5, 35.0, 0.8, 30.0])
    np.testing.assert_array_equal(inertia_from_parameters(h), inertia)


def test_model_hash_ignores_layout_but_not_values(tmp_path, paper_spec):
    relaid = tmp_path / "paper.toml"
    relaid.write_text("# a comment\n" + PAPER_TOML.read_text().replace("mass = 400.0", "mass   =   400.0"))
    assert load_model(relaid).model_hash == paper_spec.model_hash
    relaid.write_text(PAPER_TOML.read_text().replace("mass = 400.0", "mass = 401.0"))
    assert load_model(relaid).model_hash != paper_spec.model_hash


def mutated(edit):
    data = copy.deepcopy(PAPER)
    edit(data)
    return data


def set_body(index, key, value):
    return lambda data: data["bodies"][index].__setitem__(key, value)


REFUSALS = [
    ("non-positive mass", set_body(3, "mass", 0.0), r"bodies\[3\] \(link3\)\.mass: must be positive"),
    ("negative mass", set_body(0, "mass", -400.0), r"bodies\[0\] \(base\)\.mass: must be positive"),
    ("mass not a number", set_body(2, "mass", "ten"), r"bodies\[2\] \(link2\)\.mass: must be a number"),
    ("asymmetric inertia", set_body(2, "inertia", [[0.278, 0, 0.263], [0, 1.811, 0], [0.2, 0, 1.69]]),
     r"bodies\[2\] \(link2\)\.inertia: not symmetric"),
    ("indefinite inertia", set_body(1, "inertia", [[0.5, 0, 0], [0, -0.5, 0], [0, 0, 0.2]]),
     r"bodies\[1\] \(link1\)\.inertia: not positive definite"),
    ("triangle inequality", set_body(6, "inertia", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 2.5]]),
     r"bodies\[6\] \(link6\)\.inertia: breaks the triangle inequality"),
    ("inertia not 3x3", set_body(4, "inertia", [[0.5, 0, 0], [0, 0.5, 0]]),
     r"bodies\[4\] \(link4\)\.inertia: must be a 3x3 matrix"),
    ("non-unit axis", set_body(5, "axis", [1.0, 0.1, 0.0]), r"bodies\[5\] \(link5\)\.axis: must be a unit vector"),
    ("short vector", set_body(2, "a", [0.27, 0.0]), r"bodies\[2\] \(link2\)\.a: must be a list of 3 numbers"),
    ("long vector", set_body(0, "b", [0.3, 0.0, 0.4, 0.0]), r"bodies\[0\] \(base\)\.b: must be a list of 3 numbers"),
    ("NaN entry", set_body(1, "b", [0.0, float("nan"), 0.15]), r"bodies\[1\] \(link1\)\.b\[1\]: must be finite"),
    ("unknown body key", set_body(1, "colour", "red"), r"bodies\[1\]: unknown key\(s\) \['colour'\]"),
    ("unknown top key", lambda d: d.__setitem__("gravity", 9.81), r"unknown key\(s\) \['gravity'\]"),
    ("unknown limit key", lambda d: d["joint_limits"].__setitem__("jerk", 1.0),
     r"joint_limits.*unknown key\(s\) \['jerk'\]|limits: unknown key\(s\) \['jerk'\]"),
    ("non-positive limit", lambda d: d["joint_limits"].__setitem__("rate", 0.0), r"limits\.rate: must be positive"),
    ("missing axis", lambda d: d["bodies"][2].pop("axis"), r"bodies\[2\] \(link2\): missing key 'axis'"),
    ("axis on the base", set_body(0, "axis", [0.0, 0.0, 1.0]), r"bodies\[0\] \(base\): the base has no joint"),
    ("unknown body not last", lambda d: d.__setitem__("unknown_body", "link3"), r"only the last body \('link6'\)"),
    ("duplicate names", set_body(2, "name", "link1"), r"body names must be unique"),
    ("bad model name", lambda d: d.__setitem__("name", "paper-6dof"), r"name: must be a C identifier"),
    ("no links", lambda d: d.__setitem__("bodies", d["bodies"][:1]), r"at least one link"),
]


@pytest.mark.parametrize("what, edit, message", REFUSALS, ids=[r[0] for r in REFUSALS])
def test_refusals_name_body_and_field(what, edit, message):
    with pytest.raises(ModelError, match=message):
        model_from_dict(mutated(edit), where="paper6dof.toml")


def test_refuses_file_that_is_not_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = paper6dof\n[[bodies]\n")
    with pytest.raises(ModelError, match=r"bad.toml: not valid TOML"):
        load_model(bad)
    with pytest.raises(ModelError, match=r"no such model file"):
        load_model(tmp_path / "missing.toml")
