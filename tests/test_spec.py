"""Model files: the reference model loads as docs/conventions.md says; a refusal names the file, the body and the field
(every kind of bad model file is a case of runtime/input_cases.py, run by tests/test_inputs.py)."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import inertia_from_parameters, model_from_dict, parameters_from_body
from conftest import PAPER_TOML
from spacecl.errors import ModelError

PAPER = tomllib.loads(PAPER_TOML.read_text())


def test_reference_model(paper_spec):
    assert paper_spec.n == 6
    assert [b.mass for b in paper_spec.bodies] == [400, 12, 10, 10, 8, 6, 30]
    assert [b.axis for b in paper_spec.bodies[1:]] == [(0, 0, 1), (0, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 0), (0, 1, 0)]
    assert all((b.limits.lower, b.limits.upper, b.limits.rate, b.limits.acceleration, b.limits.effort)
               == (-np.pi / 3, np.pi / 3, 0.5, 2.0, np.inf) for b in paper_spec.bodies[1:])    # position = pi/3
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


def test_a_refusal_lists_every_problem_naming_the_file_and_key():
    """(Each kind of bad model file, and the message printed, is a case of runtime/input_cases.py.)"""
    data = copy.deepcopy(PAPER)
    data["bodies"][1]["mass"] = "ten"
    data["joint_limits"]["rate"] = -1.0
    with pytest.raises(ModelError) as err:
        model_from_dict(data, where="m.toml")
    lines = str(err.value).splitlines()
    assert len(lines) == 2 and all(line.startswith("m.toml: ") for line in lines)
    assert any(": joint_limits.rate: " in line for line in lines)
    assert any(": bodies[1] (link1).mass: " in line for line in lines)


@pytest.mark.parametrize("position, expected", [
    (1.0, (-1.0, 1.0)),                          # a number: symmetric
    ([0.82, 5.46], (0.82, 5.46)),                # a range, not holding 0 (the Kinova Jaco2's joint 2)
    ([-3.07, -0.07], (-3.07, -0.07)),            # the Panda's joint 4
    ("unbounded", (-np.inf, np.inf)),            # a continuous joint
])
def test_position_limits_as_the_arm_has_them(position, expected):
    data = copy.deepcopy(PAPER)
    data["bodies"][2]["limits"] = {"position": position, "rate": 0.7, "acceleration": 3.0, "effort": 40.0}
    spec = model_from_dict(data)
    own, other = spec.bodies[2].limits, spec.bodies[1].limits
    assert (own.lower, own.upper, own.rate, own.acceleration, own.effort) == (*expected, 0.7, 3.0, 40.0)
    assert (other.lower, other.upper, other.effort) == (-np.pi / 3, np.pi / 3, np.inf)    # [joint_limits]
    json_limits = spec.to_dict()["bodies"][2]["limits"]                                   # the manifest's form
    assert json_limits["lower"] == (None if expected[0] == -np.inf else expected[0])
    assert spec.to_dict()["bodies"][1]["limits"]["effort"] is None


@pytest.mark.parametrize("position, says", [
    ([1.0, 0.5], "lower < upper"), ([0.0, 0.0], "lower < upper"), ([-20.0, 1.0], "two turns"),
    (7.0, "(0, 2 pi]"), (0.0, "(0, 2 pi]"), ("free", "unbounded"), ([1.0], "a range"),
])
def test_a_bad_position_limit_is_refused_naming_the_key(position, says):
    data = copy.deepcopy(PAPER)
    data["bodies"][2]["limits"] = {"position": position, "rate": 0.7, "acceleration": 3.0}
    with pytest.raises(ModelError) as err:
        model_from_dict(data, where="m.toml")
    assert "m.toml: bodies[2] (link2).limits.position: " in str(err.value) and says in str(err.value)
