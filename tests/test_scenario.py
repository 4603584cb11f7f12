"""Scenario files: defaults are the paper's, and bad files are refused naming the key (CLI: exit 1, no traceback;
every kind of bad scenario file is a case of runtime/input_cases.py, run by tests/test_inputs.py)."""

from __future__ import annotations


import numpy as np
import pytest

from spacecl.codegen.layout import CONTROLLER_PARAMETERS
from spacecl.runtime.cli import main as cli
from spacecl.errors import ModelError, ScenarioError
from spacecl.runtime.model import Model
from spacecl.paths import SCENARIOS_DIR
from spacecl.runtime.scenario import (ControllerConfig, EstimatorConfig, Scenario, check_model, joint_poses, load_scenario,
                              truth_parameters)


def test_defaults_are_the_papers_gains_with_the_robust_estimator_and_nominal_sensors():
    s = Scenario()
    assert (s.model, s.duration, s.dt, s.seed, s.steps) == ("paper6dof", 200.0, 0.01, 0, 20000)
    e, c = s.estimator, s.controller
    assert (e.form, e.law, e.bias_compensation, s.sensors.preset) == ("reduced", "information", True, "nominal")
    assert (e.initial, e.stack, e.gamma, e.xi1, e.xi2_threshold, e.p_high, e.p_low) == \
        (0.8, "fifo", 1.0, 0.01, 0.001, 20, 1)                      # Eq. (35)-(36), for the concurrent law
    assert (c.k_o1, c.k_o2, c.k_theta1, c.k_theta2, c.xi3, c.xi4) == (5.0, 10.0, 5.0, 10.0, 1e-5, 0.1)  # Eq. (35), (37)
    assert c.amplitude is None and c.harmonics is None and c.period == 100.0 and c.prioritization == "pinv" and c.joint_feedback
    assert c.qp_solver == "generated"
    for name in ("qp_slack_weight", "qp_rel_tol", "k_o1", "xi3", "sigma_min", "fault_hold"):   # p's defaults
        assert getattr(c, name) == CONTROLLER_PARAMETERS.default(name), name


def test_shipped_scenarios_load():
    paper = load_scenario(SCENARIOS_DIR / "paper_80pct.toml")
    # the file names the paper's choices; everything else is the default
    assert paper == Scenario(truth=paper.truth).replace(
        sensors={"preset": "none"}, estimator={"form": "derivative", "accelerations": "exact_plant", "law": "concurrent"})
    for name in ("paper_10pct", "paper_gradient", "paper_max_min_eig", "paper_no_feedback", "other_target"):
        s = load_scenario(SCENARIOS_DIR / f"{name}.toml")
        assert (s.sensors.preset, s.estimator.form, s.estimator.accelerations) == ("none", "derivative", "exact_plant")
    np.testing.assert_allclose(truth_parameters(paper, Model.load().h_true), Model.load().h_true, rtol=1e-15)
    for path in sorted(SCENARIOS_DIR.glob("*.toml")):
        load_scenario(path)


def test_the_truth_is_checked_against_the_model_at_run_time_too():
    """A scenario made in code (no file, or a model outside codegen/models) meets the same rules when it starts."""
    with pytest.raises(ScenarioError, match=r"^scenario: truth.com: \|com\| = 100 m"):
        truth_parameters(Scenario().replace(truth={"com": (100.0, 0.0, 0.0)}), Model.load().h_true)
    with pytest.raises(ScenarioError, match=r"^scenario: truth.mass: not scaled to the mass"):
        truth_parameters(Scenario().replace(truth={"mass": 1e6}), Model.load().h_true)


def test_cli_refuses_bad_files_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = [\n")
    assert cli(["simulate", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "not valid TOML" in capsys.readouterr().err
    bad.write_text('model = "paper7dof"\n')
    assert cli(["simulate", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "unknown model 'paper7dof'" in capsys.readouterr().err
    bad.write_text('[estimator]\nlaw = "kalman"\n')
    assert cli(["simulate", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "estimator.law" in capsys.readouterr().err
    assert cli(["simulate", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 1
    assert "no such scenario file" in capsys.readouterr().err
    assert cli(["simulate", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert f"{tmp_path}: is a directory" in capsys.readouterr().err
    bad.write_bytes(b"\x1f\x8b\x08\x00\x00")
    assert cli(["simulate", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert f"{bad}: a binary file" in capsys.readouterr().err


def test_cli_prints_a_warning_as_one_line_and_runs(tmp_path, capsys):
    unusual = tmp_path / "unusual.toml"
    unusual.write_text("duration = 0.05\n[estimator]\ninitial = 5.0\n")
    assert cli(["simulate", str(unusual), "--out", str(tmp_path / "o"), "--no-plots", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"spacecl simulate: warning: {unusual}: estimator.initial: 5 is legal but outside" in err
    assert "InputWarning" not in err and (tmp_path / "o" / "summary.json").is_file()


def test_unknown_model_is_a_model_error():
    with pytest.raises(ModelError, match="unknown model"):
        Model.load("nope")


@pytest.mark.parametrize("changes, message", [
    ({"estimator": {"law": "Concurrent"}}, r"estimator.law: must be one of"),
    ({"controller": {"prioritization": "QP"}}, r"controller.prioritization: must be one of 'pinv', 'qp', got 'QP'"),
    ({"duration": -5.0}, r"duration: must be > 0 s"),
    ({"duration": 1.005}, r"duration: must be a whole number \(>= 1\) of steps dt = 0.01"),
    ({"duration": 0.004}, r"duration: must be a whole number"),
    ({"controller": {"qp_braking": 1.5}}, r"controller.qp_braking: must be <= 1"),
    ({"seed": -1}, r"seed: must be >= 0"),
    ({"truth": {"com": (float("nan"), 0.0, 0.0)}}, r"truth.com\[0\]: must be finite"),
    ({"colour": "red"}, r"colour: unknown key"),
    ({"estimator": {"p_low": 30}}, r"estimator.p_low: must not exceed estimator.p_high"),
])
def test_scenarios_made_in_code_are_validated_too(changes, message):
    """Scenario.replace (used by compare, reproduce --duration and the benchmarks) checks like a file does."""
    with pytest.raises(ScenarioError, match=message):
        Scenario().replace(**changes)


@pytest.mark.parametrize("section, key, value", [
    (EstimatorConfig, "stack", "lifo"), (EstimatorConfig, "select", "nearest"), (EstimatorConfig, "law", "rls"),
    (ControllerConfig, "prioritization", "QP"), (ControllerConfig, "sigma_min", -1.0)])
def test_a_section_made_in_code_is_checked_too(section, key, value):
    """A misspelt option is refused however the section is made, not silently run as another variant."""
    with pytest.raises(ScenarioError, match=rf"{section.__name__}: \w+\.{key}: must be"):
        section(**{key: value})


@pytest.mark.parametrize("changes, says", [
    ({"capture": {"theta": [0.0, 1.2, 0.0, 0.0, 0.0, 0.0]}},
     r"capture.theta\[1\]: joint 2 at 1.2 rad is outside its position limits \[-1.0472, 1.0472\] rad"),
    ({"controller": {"theta_home": [0.0, 0.0, 0.0, 0.0, -1.1, 0.0]}},
     r"controller.theta_home\[4\]: joint 5 at -1.1 rad is outside its position limits"),
    ({"capture": {"theta": [0.0, 0.0]}}, r"capture.theta: the model has 6 joints, got 2 angles"),
    ({"controller": {"theta_home": [0.0, 0.0]}}, r"controller.theta_home: one number or 6 \(one per joint\), got 2"),
])
def test_a_capture_pose_or_home_outside_the_limits_is_refused_naming_the_joint(paper_spec, changes, says):
    with pytest.raises(ScenarioError, match=says):
        check_model(Scenario().replace(**changes), paper_spec, "s.toml")


def test_the_default_home_is_the_middle_of_a_range_and_zero_where_symmetric():
    lower, upper = np.array([-1.0, 0.82, -3.07, -np.inf]), np.array([1.0, 5.46, -0.07, np.inf])
    home, capture = joint_poses(Scenario(), lower, upper)
    np.testing.assert_allclose(home, [0.0, 3.14, -1.57, 0.0], rtol=1e-15, atol=0)
    np.testing.assert_array_equal(capture, home)          # no capture pose given: captured at home
    _, capture = joint_poses(Scenario().replace(capture={"theta": [0.5, 1.0, -1.0, 12.0]}), lower, upper)
    np.testing.assert_array_equal(capture, [0.5, 1.0, -1.0, 12.0])
