"""URDF arms on a spacecraft base (codegen/urdf.py) and fixed joint-frame rotations (`rpy`/`rotation`), against
Pinocchio built from the same URDF by its own parser (tests/reference/pinocchio_ref.py: urdf_model).

Models: tests/models/arm7_sat.toml (a 7-joint test arm with rpy offsets, fixed joints on and off the chain,
unaligned and default axes, a continuous joint, massless links, inertial origins with rpy, a hand beyond the tip
with prismatic and mimic fingers), tests/models/arm4_sat.toml (LOCAL says what it adds) and public arms of the `example-robot-data` package (a test extra: skipped,
saying so, when it is not installed). The generated functions are evaluated by CasADi (no C build): H, c, the
momentum and forward dynamics to 1e-10 against Pinocchio, and along a free motion the identification identities
of tests/test_identification.py.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import sys
import tomllib
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest

from spacecl.codegen import command, emit
from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import model_from_dict
from spacecl.codegen.urdf import find_package, model_data, urdf_path
from conftest import TESTS, chain_dict, random_state, symbolic_model
from test_identification import free_motion, split, test_momentum_conserved as momentum_conserved
from spacecl.errors import ModelError, StaleGeneratedError
from spacecl.paths import MODELS_DIR
from tests.reference.pinocchio_ref import PinocchioChain, urdf_model

TOL = 1e-10            # relative to the largest entry of Pinocchio's value (and at least 1)
ARM7 = TESTS / "models" / "arm7_sat.toml"
# arm4: a massless root with a massive fixed child, a continuous joint without limits, an origin at pitch = pi/2,
# a negative axis, a prismatic side branch on the chain, the tip the last joint's child, a revolute joint beyond it
LOCAL = {"arm7": ARM7, "arm4": TESTS / "models" / "arm4_sat.toml"}
SPACECRAFT = {"mass": 500.0, "inertia": [[40.0, 0.5, -0.3], [0.5, 36.0, 0.4], [-0.3, 0.4, 44.0]],
              "mount": {"xyz": [0.3, -0.05, 0.7], "rpy": [0.2, -0.1, 0.6]}}
TARGET = {"mass": 30.0, "com": [0.01, 0.02, 0.2], "inertia": [[1.1, 0.04, -0.02], [0.04, 1.3, 0.03],
                                                              [-0.02, 0.03, 0.8]]}
# example-robot-data arms: (URDF inside the package, tip link, joint overrides). The Panda's joint 4 range
# [-3.07, -0.07] and joint 6 range [-0.02, 3.75] do not hold theta = 0 inside: taken as they are.
PUBLIC = {"ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0", {}),
          "panda": ("panda_description/urdf/panda.urdf", "panda_hand", {})}


def robot_urdf(relative: str) -> Path:
    """A URDF of the example-robot-data package; skips when the package (a test extra) is absent."""
    try:
        package = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed (pip install -e '.[test]' installs it): no public arms")
    found = next((f for f in package.files or () if str(f).endswith(relative)), None)
    if found is None:
        pytest.skip(f"example-robot-data {package.version} has no {relative}")
    return Path(found.locate())


def public_model(name: str, folder: Path):
    """A model file for a public arm on SPACECRAFT holding TARGET, written into `folder`, and its Pinocchio twin."""
    relative, tip, joints = PUBLIC[name]
    urdf = robot_urdf(relative)
    lines = [f'name = "{name}_sat"', f'urdf = "{urdf}"', f'tip = "{tip}"', "[joint_limits]", "acceleration = 2.0",
             "[base]", f"mass = {SPACECRAFT['mass']}", f"inertia = {SPACECRAFT['inertia']}",
             f"mount = {{ xyz = {SPACECRAFT['mount']['xyz']}, rpy = {SPACECRAFT['mount']['rpy']} }}", "[target]",
             *(f"{k} = {v}" for k, v in TARGET.items())]
    lines += [f"[joints.{joint}]\n" + "\n".join(f"{k} = {v}" for k, v in values.items())
              for joint, values in joints.items()]
    path = folder / f"{name}_sat.toml"
    path.write_text("\n".join(lines) + "\n")
    return load_model(path), urdf_model(urdf, tip, SPACECRAFT, TARGET)


def local_model(path: Path):
    """A model file of tests/models naming a URDF, and its Pinocchio twin."""
    data = tomllib.loads(path.read_text())
    return load_model(path), urdf_model(path.parent / data["urdf"], data["tip"], data["base"], data["target"])


@pytest.fixture(scope="module", params=["arm7", "arm4", "ur5", "panda"])
def robot(request, tmp_path_factory):
    """(name, spec, Pinocchio twin) of each arm."""
    if request.param in LOCAL:
        return (request.param, *local_model(LOCAL[request.param]))
    return (request.param, *public_model(request.param, tmp_path_factory.mktemp(request.param)))


class SymbolicRuntime:
    """The generated functions of a spec evaluated by CasADi, called as runtime.model.Model's checked calls are
    (vectors 1-D, results named by the outputs): the identification tests run on it without a C build."""

    def __init__(self, spec):
        self.spec, self.n, self.h_true = spec, spec.n, spec.h_true
        self._symbolic = symbolic_model(spec)

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        fn = self._symbolic.function(name)
        result = namedtuple(name, fn.name_out())

        def call(*args):
            outputs = [np.array(out) for out in fn(*args)] if fn.n_out() > 1 else [np.array(fn(*args))]
            return result(*(out.ravel() if out.shape[1] == 1 else out for out in outputs))
        return call


def error(ours, theirs) -> float:
    """max |ours - theirs| / max(1, max |theirs|)."""
    return float(np.abs(np.asarray(ours) - theirs).max() / max(1.0, np.abs(theirs).max()))


def test_dynamics_and_momentum_match_pinocchio_from_the_urdf(robot):
    """H, c, P, L and forward dynamics of the imported model against Pinocchio's reading of the same URDF."""
    name, spec, pin_model = robot
    ours, ref = SymbolicRuntime(spec), PinocchioChain.from_model(pin_model)
    assert ref.n == spec.n
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(5):
        qb, theta, nu = random_state(rng, spec.n)
        tau = rng.normal(scale=3.0, size=spec.n)
        H, c = ours.dynamics(qb, theta, nu, spec.h_true)
        P, L = ours.momentum(qb, theta, nu, spec.h_true)
        (dnu,) = ours.forward_dynamics(qb, theta, nu, tau, spec.h_true)
        P_ref, L_ref = ref.momentum(qb, theta, nu)
        errors = [error(H, ref.mass_matrix(qb, theta)), error(c, ref.bias(qb, theta, nu)), error(P, P_ref),
                  error(L, L_ref), error(dnu, ref.forward_dynamics(qb, theta, nu, tau))]
        assert max(errors) <= TOL, f"{name}: H, c, P, L, dnu errors {errors}"
        worst = max(worst, *errors)
    print(f"{name}: max error against Pinocchio {worst:.2e}")


def test_fixed_rotations_match_pinocchio_from_the_spec(robot):
    """The spec's bodies (with their `rotation`s) as a chain dict, built into Pinocchio joint by joint: the format
    itself against an oracle that never saw the URDF."""
    _, spec, pin_model = robot
    ours, ref = SymbolicRuntime(spec), PinocchioChain(chain_dict(spec))
    rng = np.random.default_rng(12)
    for _ in range(3):
        qb, theta, nu = random_state(rng, spec.n)
        H, c = ours.dynamics(qb, theta, nu, spec.h_true)
        assert error(H, ref.mass_matrix(qb, theta)) <= TOL
        assert error(c, ref.bias(qb, theta, nu)) <= TOL


# An identity's residual, relative to the size of its terms (|Phi| |h*| + |y|, |Psi| |h*| + |z|). Psi's entries are
# themselves sums that cancel (the known bodies' momentum rate, of a 500 kg base, against the last body's), so its
# round-off is larger: measured 2.5e-12 (arm7), 5.7e-13 (panda), 8.4e-15 (ur5); Phi's at most 7.1e-14.
PHI_ROUNDOFF, PSI_ROUNDOFF = 1e-13, 1e-11
LSQ_TOL = 1e-8          # h* by least squares over the stacked Psi, relative


@pytest.fixture(scope="module")
def motion(robot):
    """A gentle free motion (torques of 0.05 N m, 0.3 times the random state's rates): the wrists of these arms
    are light, and the paper's 5 N m would spin them up so fast that RK4 at 1 ms drifts P above round-off."""
    return free_motion(SymbolicRuntime(robot[1]), torque=0.05, speed=0.3)


def test_identification_identities_along_a_free_motion(motion):
    """P = 0 and L constant along the motion (tests/test_identification.py's check); at every step
    Phi h* - y = [0; L] and z = Psi h* to round-off of their terms; h* back from least squares over Psi."""
    model, states, accels = motion
    momentum_conserved(motion)
    h = model.h_true
    _, L0 = model.momentum(*split(model, states[0]), h)
    constant = np.concatenate([np.zeros(3), L0])
    worst, rows, rhs = [0.0, 0.0], [], []
    for x, dnu in zip(states, accels):
        y, Phi = model.momentum_regressor(*split(model, x))
        z, Psi = model.regressor(*split(model, x), dnu)
        worst[0] = max(worst[0], np.abs(Phi @ h - y - constant).max() / (np.abs(Phi) @ np.abs(h) + np.abs(y)).max())
        worst[1] = max(worst[1], np.abs(Psi @ h - z).max() / (np.abs(Psi) @ np.abs(h) + np.abs(z)).max())
        rows.append(Psi)
        rhs.append(z)
    assert worst[0] <= PHI_ROUNDOFF and worst[1] <= PSI_ROUNDOFF, f"Phi h* - y - [0; L], Psi h* - z: {worst}"
    h_ls = np.linalg.lstsq(np.concatenate(rows[::10]), np.concatenate(rhs[::10]), rcond=None)[0]
    assert np.abs(h_ls - h).max() <= LSQ_TOL * np.abs(h).max()
    print(f"{model.spec.name}: identities {worst[0]:.1e}, {worst[1]:.1e} of their terms; h* by least squares "
          f"{np.abs(h_ls - h).max() / np.abs(h).max():.1e}")


def test_arm7_import():
    """The rules, on the test arm: the composite base, massless and merged links, the last body with the target."""
    spec = load_model(ARM7)
    names = [b.name for b in spec.bodies]
    assert names == ["base", "shoulder", "upper_arm", "forearm", "wrist1", "wrist2", "wrist3", "tool_plate"]
    masses = [b.mass for b in spec.bodies]
    # base: spacecraft + arm_base + mount_plate (camera_frame: no <inertial>); forearm + its cover; wrist2 + its
    # housing; tool_plate + flange (massless) + gripper + both fingers + tcp (massless) + the target
    np.testing.assert_allclose(masses, [505.5, 3.5, 4.0, 2.9, 1.8, 1.8, 0.9, 0.5 + 0.8 + 0.2 + 30.0], rtol=1e-15)
    assert spec.unknown.name == "tool_plate" and spec.h_true[0] == 1 / 31.5
    np.testing.assert_allclose(spec.bodies[3].axis, [0.0, 0.6, 0.8], rtol=0, atol=1e-16)   # "0 3 4" normalised
    assert spec.bodies[5].axis == (1.0, 0.0, 0.0)                                           # no <axis>: x
    limits = [(b.limits.lower, b.limits.upper, b.limits.rate, b.limits.acceleration, b.limits.effort)
              for b in spec.bodies[1:]]
    assert limits[1] == (-2.0, 2.2, 1.5, 2.0, 80.0)      # the URDF's range as it is, its velocity and effort
    assert limits[2] == (-3.0, 3.0, 2.0, 2.0, 40.0)      # continuous, overridden by [joints.joint3]
    data = tomllib.loads(ARM7.read_text())
    del data["joints"]
    assert model_data(data, ARM7)["bodies"][3]["limits"]["position"] == "unbounded"     # continuous
    data["joint_limits"]["position"] = 1.0                                              # ... or [joint_limits]'s
    assert [b["limits"]["position"] for b in model_data(data, ARM7)["bodies"][1:]] == [
        [-2.9, 2.9], [-2.0, 2.2], 1.0, [-2.5, 2.5], [-2.5, 2.5], [-2.5, 2.5], [-2.9, 2.9]]


def test_a_model_without_rotations_keeps_its_hash(paper_spec):
    """rpy = [0, 0, 0] given explicitly is the aligned frame: the same bodies, the same hash, no `rotation`."""
    data = tomllib.loads((MODELS_DIR / "paper6dof.toml").read_text())
    for body in data["bodies"][1:]:
        body["rpy"] = [0.0, 0.0, 0.0]
    spec = model_from_dict(data)
    assert spec.model_hash == paper_spec.model_hash
    assert all(b.rotation is None for b in spec.bodies)


def test_codegen_check_covers_a_urdf_model_outside_codegen_models(tmp_path, capsys):
    """`spacecl codegen --check` (no files) checks every generated folder, a URDF model's from its model file."""
    for path in (MODELS_DIR / "paper6dof.toml", ARM7):
        emit.write(load_model(path), emit.source_label(path), tmp_path)
    args = argparse.Namespace(models=[], out=tmp_path, check=True)
    assert command.run(args) == 0
    assert "arm7_sat: " in capsys.readouterr().out
    (tmp_path / "arm7_sat" / "arm7_sat.h").write_text("/* edited */\n")
    with pytest.raises(StaleGeneratedError, match=r"arm7_sat\.h: stale"):
        command.run(args)


def _package(folder: Path, name: str = "my_arm") -> Path:
    """A ROS package `name` in `folder`: package.xml and urdf/arm7.urdf (the test arm); returns its folder."""
    package = folder / name
    (package / "urdf").mkdir(parents=True)
    (package / "package.xml").write_text(f'<?xml version="1.0"?>\n<package format="3"><name>{name}</name></package>\n')
    (package / "urdf" / "arm7.urdf").write_bytes((ARM7.parent / "arm7.urdf").read_bytes())
    return package


def _package_model(folder: Path, urdf: str) -> Path:
    """tests/models/arm7_sat.toml in `folder`, naming `urdf` instead of its arm7.urdf."""
    text = ARM7.read_text()
    assert 'urdf = "arm7.urdf"\n' in text
    path = folder / "arm7_pkg.toml"
    path.write_text(text.replace('urdf = "arm7.urdf"\n', f'urdf = "{urdf}"\n'))
    return path


@pytest.fixture
def no_ros_paths(monkeypatch):
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    return monkeypatch


def test_a_package_url_is_found_on_ros_package_path(tmp_path, no_ros_paths):
    """`package://NAME/path` through ROS_PACKAGE_PATH: a folder NAME in an entry, a package below an entry (a
    workspace's src/), and the first entry that has it wins; the model is the one of the relative path."""
    expected = load_model(ARM7).model_hash
    model = _package_model(tmp_path, "package://my_arm/urdf/arm7.urdf")
    first, second = _package(tmp_path / "first"), _package(tmp_path / "ws" / "src" / "group")
    (second / "urdf" / "arm7.urdf").write_text("<robot name='other'/>")       # would fail if it were read
    no_ros_paths.setenv("ROS_PACKAGE_PATH", os.pathsep.join([str(tmp_path / "first"), str(tmp_path / "ws")]))
    assert load_model(model).model_hash == expected
    assert find_package("my_arm")[0] == first
    no_ros_paths.setenv("ROS_PACKAGE_PATH", os.pathsep.join([str(tmp_path / "empty"), str(tmp_path / "ws")]))
    assert find_package("my_arm")[0] == second                # crawled: ws/src/group/my_arm/package.xml
    (second / "urdf" / "arm7.urdf").write_bytes((ARM7.parent / "arm7.urdf").read_bytes())
    assert load_model(model).model_hash == expected
    no_ros_paths.setenv("ROS_PACKAGE_PATH", str(first))      # an entry that is the package itself
    assert find_package("my_arm")[0] == first


def test_a_package_url_is_found_in_the_share_folders(tmp_path, no_ros_paths):
    """Not on ROS_PACKAGE_PATH: <prefix>/share/NAME of sys.prefix, then of AMENT_PREFIX_PATH, then CMAKE_PREFIX_PATH."""
    model = _package_model(tmp_path, "package://my_arm/urdf/arm7.urdf")
    ament, cmake = _package(tmp_path / "ament" / "share"), _package(tmp_path / "cmake" / "share")
    no_ros_paths.setenv("CMAKE_PREFIX_PATH", str(tmp_path / "cmake"))
    assert find_package("my_arm")[0] == cmake
    no_ros_paths.setenv("AMENT_PREFIX_PATH", os.pathsep.join([str(tmp_path / "none"), str(tmp_path / "ament")]))
    assert find_package("my_arm")[0] == ament
    assert load_model(model).model_hash == load_model(ARM7).model_hash
    prefix = _package(tmp_path / "venv" / "share")
    no_ros_paths.setattr(sys, "prefix", str(tmp_path / "venv"))
    assert find_package("my_arm")[0] == prefix


def test_a_package_or_file_not_found_is_a_clear_error(tmp_path, no_ros_paths):
    """ModelError naming the model file, the key `urdf`, the package and every place searched, in order."""
    no_ros_paths.setenv("ROS_PACKAGE_PATH", str(tmp_path / "ros"))
    no_ros_paths.setenv("AMENT_PREFIX_PATH", str(tmp_path / "ament"))
    model = _package_model(tmp_path, "package://no_such_arm/urdf/arm7.urdf")
    with pytest.raises(ModelError) as err:
        load_model(model)
    message = str(err.value)
    assert message.startswith(f"{model}: urdf: package://no_such_arm/urdf/arm7.urdf: no package 'no_such_arm' found")
    places = [f"ROS_PACKAGE_PATH entry {tmp_path / 'ros'}", str(Path(sys.prefix) / "share" / "no_such_arm"),
              str(tmp_path / "ament" / "share" / "no_such_arm")]
    assert all(place in message for place in places), message
    assert [message.index(place) for place in places] == sorted(message.index(place) for place in places)
    _package(tmp_path / "ros")
    model = _package_model(tmp_path, "package://my_arm/urdf/missing.urdf")
    with pytest.raises(ModelError, match=rf"{model}: urdf: .*package 'my_arm' is {tmp_path / 'ros' / 'my_arm'}.*no "
                                         r"file urdf/missing\.urdf"):
        load_model(model)
    with pytest.raises(ModelError, match=r": urdf: 'package://my_arm': a package URL is package://NAME/path"):
        load_model(_package_model(tmp_path, "package://my_arm"))


def test_a_package_url_reaches_an_installed_wheels_share_folder(no_ros_paths):
    """example-robot-data (a test extra) installs its robots into <site-packages>/cmeel.prefix/share/: a model file
    names its URDFs as package://example-robot-data/robots/..."""
    relative = PUBLIC["ur5"][0]
    assert urdf_path(f"package://example-robot-data/robots/{relative}", Path("model.toml")) == robot_urdf(relative)


ARMS = {"kinova_jaco2": "kinova_sat", "panda": "panda_sat", "ur5": "ur5_sat"}


@pytest.mark.parametrize("scenario", sorted(ARMS))
def test_the_real_arm_scenarios_take_the_urdfs_limits_and_capture_inside_them(scenario):
    """scenarios/<arm>.toml on scenarios/models/<model>.toml (package:// URDFs of example-robot-data): the limits
    as the URDF has them, no override; the capture pose inside them (check_model refuses one outside)."""
    robot_urdf("panda_description/urdf/panda.urdf")          # skips without example-robot-data
    from spacecl.runtime.scenario import check_model, load_scenario
    from spacecl.paths import SCENARIOS_DIR
    spec = load_model(SCENARIOS_DIR / "models" / f"{ARMS[scenario]}.toml")
    limits = [b.limits for b in spec.bodies[1:]]
    if scenario == "panda":
        assert (limits[3].lower, limits[3].upper, limits[5].lower, limits[5].upper) == (-3.0718, -0.0698, -0.0175,
                                                                                        3.7525)
        assert [lim.effort for lim in limits] == [87.0] * 4 + [12.0] * 3
    if scenario == "kinova_jaco2":
        assert [np.isinf(lim.upper) for lim in limits] == [True, False, False, True, False, True]   # continuous
        assert (limits[1].lower, limits[1].upper) == (0.820304748437, 5.46288055874)
    check_model(load_scenario(SCENARIOS_DIR / f"{scenario}.toml"), spec, scenario)


@pytest.mark.parametrize("scenario", ["panda_excited", "ur5_excited"])
def test_the_designed_excitation_meets_the_real_arm_thresholds(scenario, tmp_path_factory):
    """scenarios/<arm>_excited.toml (`spacecl excite`, docs/excitation.md) on its model generated here: with the QP
    under the torque drive, encoder-only rates and nominal sensors, 200 s, seed 0, every true limit is held and every
    error is below 1 % from 20 s and below 1e-3 at 200 s. With the scenarios' own reference neither arm met both
    (1 % from 9.6 and 33.5 s, 1.4e-3 and 7.4e-4). Seeds 0-4 in docs/arms.md: the UR5's seed 2 reaches 1 % at
    21.4 s."""
    robot_urdf("panda_description/urdf/panda.urdf")          # skips without example-robot-data
    from spacecl.runtime.model import Model
    from spacecl.runtime.scenario import load_scenario
    from spacecl.runtime.simulation import simulate
    from spacecl.paths import SCENARIOS_DIR
    excited = load_scenario(SCENARIOS_DIR / f"{scenario}.toml")
    model_file = SCENARIOS_DIR / "models" / f"{excited.model}.toml"
    out = tmp_path_factory.mktemp("generated")
    emit.write(load_model(model_file), emit.source_label(model_file), out)
    s = simulate(Model.load(excited.model, generated_dir=out), excited).summary
    assert excited.drive == "torque" and excited.sensors.joint_rate_source == "encoders"
    assert excited.controller.prioritization == "qp" and excited.controller.fourier_sin is not None
    assert s["t_converge"] is not None and s["t_converge"] <= 20.0 and s["param_error_final_max"] < 1e-3
    for key in ("joint_limit_violation_max_rad", "joint_rate_violation_max", "joint_accel_violation_max",
                "joint_effort_violation_max_nm"):
        assert s[key] == 0.0, key


def test_a_heavier_target_than_the_prior_finishes_on_the_kinova_under_the_torque_drive(tmp_path_factory):
    """scenarios/kinova_jaco2.toml (a 4.8 kg arm, a 20 kg prior target) with the target at h0 / 1.5 (1.5 x the mass)
    and the estimate starting at h0: its first well-posed estimate, 1/m = 3.1 +- 13 for 0.033, made the torque
    drive's computed torques those of a 0.3 kg target and the run diverges at 6.14 s. The drive takes the prior
    mean until every h_sigma is within drive_confidence (1) of its scale: the run finishes (drive_confidence
    = 1e6, the estimate throughout, still diverges)."""
    robot_urdf("panda_description/urdf/panda.urdf")          # skips without example-robot-data
    from spacecl.runtime.excitation import target_at
    from spacecl.runtime.model import Model
    from spacecl.runtime.scenario import load_scenario
    from spacecl.runtime.simulation import simulate
    from spacecl.errors import SimulationDiverged
    from spacecl.paths import SCENARIOS_DIR
    scenario = load_scenario(SCENARIOS_DIR / "kinova_jaco2.toml")
    model_file = SCENARIOS_DIR / "models" / f"{scenario.model}.toml"
    out = tmp_path_factory.mktemp("generated")
    emit.write(load_model(model_file), emit.source_label(model_file), out)
    model = Model.load(scenario.model, generated_dir=out)
    heavier = target_at(scenario, model, 1 / 1.5).replace(duration=12.0)
    s = simulate(model, heavier).summary
    assert s["stopped"] is None and s["param_error_final_max"] < 1.0        # 0.24 at 12 s, 0.068 at 60 s
    with pytest.raises(SimulationDiverged):
        simulate(model, heavier.replace(drive_confidence=1e6))
