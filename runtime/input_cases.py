"""Every bad input tried on the two input files, and how to run one: the table of docs/inputs.md and the cases
of tests/test_inputs.py (one list, so that the table cannot drift from what the loaders do).

A model case edits codegen/models/paper6dof.toml's data (`{"bodies[3].mass": 0.0}`; DELETE drops a key) or
gives a whole file (text or bytes); a scenario case is a scenario file's text (or bytes); a URDF case is the text
(or bytes) of the URDF that a model file naming it (URDF_MODEL, or the case's own `model` text) imports. `field`
is the key the message must name after the file ("" when the file itself is wrong).
"""

from __future__ import annotations

import copy
import math
import os
import re
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import model_from_dict
from spacecl.runtime.scenario import load_scenario
from spacecl.errors import InputWarning, ModelError, ScenarioError
from spacecl.paths import MODELS_DIR

DELETE = object()
DIRECTORY, MISSING, FIFO = "<a directory>", "<no such file>", "<a FIFO>"
MODEL_FILE = "paper6dof.toml"


@dataclass(frozen=True)
class Case:
    what: str
    kind: str                 # "model" or "scenario"
    given: dict | str | bytes  # model data edits, or the file's text or bytes (or DIRECTORY, MISSING, FIFO)
    field: str                # the key named after the file ("" for the file itself)
    file: str = ""            # the file the message names, when not the one given (a URDF case's model file)
    model: str = ""           # a URDF case's model file (default URDF_MODEL)


def _links(**values) -> dict:
    """The same edit on every link of paper6dof (bodies[1..6])."""
    return {f"bodies[{i}].{name}": value for i in range(1, 7) for name, value in values.items()}


_LINK6_INERTIA = [[13.98, -0.69, 0.13], [-0.69, 16.78, 0.51], [0.13, 0.51, 14.05]]
M, S, U = "model", "scenario", "urdf"
URDF_FILE, URDF_MODEL_FILE = "arm.urdf", "urdf_model.toml"
URDF_MODEL = f"""name = "urdf_case"
urdf = "{URDF_FILE}"
tip = "hand"
joint_limits = {{ acceleration = 2.0 }}
[base]
mass = 100.0
inertia = [[10.0, 0.0, 0.0], [0.0, 12.0, 0.0], [0.0, 0.0, 14.0]]
[target]
mass = 5.0
com = [0.0, 0.0, 0.1]
inertia = [[0.05, 0.0, 0.0], [0.0, 0.06, 0.0], [0.0, 0.0, 0.04]]
"""
_LINK = '<link name="{}"><inertial><mass value="2.0"/><inertia ixx="0.01" iyy="0.01" izz="0.01"/></inertial></link>'
_REVOLUTE = ('<joint name="{}" type="revolute"><parent link="{}"/><child link="{}"/><origin xyz="0 0 0.2"/>'
             '<axis xyz="0 0 1"/><limit lower="-2" upper="2" velocity="1"/></joint>')


def _urdf(*changes) -> str:
    """A valid two-joint URDF (base_link -j1- upper -j2- hand) with each (old, new) of `changes` applied."""
    text = "\n".join(['<?xml version="1.0"?>', '<robot name="arm">', *(_LINK.format(n) for n in
                      ("base_link", "upper", "hand")), _REVOLUTE.format("j1", "base_link", "upper"),
                      _REVOLUTE.format("j2", "upper", "hand"), "</robot>"])
    for old, new in changes:
        text = text.replace(old, new, 1)
    return text


_J2 = '<joint name="j2" type="revolute">'
_UPPER = _LINK.format("upper")
CASES = [
    # the model file: masses
    Case("zero mass", M, {"bodies[3].mass": 0.0}, "bodies[3] (link3).mass"),
    Case("negative mass", M, {"bodies[0].mass": -400.0}, "bodies[0] (base).mass"),
    Case("mass 1e-300 kg", M, {"bodies[6].mass": 1e-300}, "bodies[6] (link6).mass"),
    Case("mass 1e300 kg", M, {"bodies[6].mass": 1e300}, "bodies[6] (link6).mass"),
    Case("mass 2^63 - 1 kg", M, {"bodies[0].mass": 2**63 - 1}, "bodies[0] (base).mass"),
    Case("mass 0.1 g (a link)", M, {"bodies[5].mass": 1e-4}, "bodies[5] (link5).mass"),
    Case("mass a string", M, {"bodies[2].mass": "ten"}, "bodies[2] (link2).mass"),
    Case("mass a boolean", M, {"bodies[2].mass": True}, "bodies[2] (link2).mass"),
    Case("mass NaN", M, {"bodies[1].mass": math.nan}, "bodies[1] (link1).mass"),
    Case("mass inf", M, {"bodies[1].mass": math.inf}, "bodies[1] (link1).mass"),
    Case("mass missing", M, {"bodies[4].mass": DELETE}, "bodies[4] (link4).mass"),
    Case("mass 1 t on a link with its 0.5 kg m^2 inertia", M, {"bodies[4].mass": 1000.0}, "bodies[4] (link4).inertia"),
    # inertias
    Case("asymmetric inertia", M, {"bodies[2].inertia": [[0.278, 0, 0.263], [0, 1.811, 0], [0.2, 0, 1.69]]},
         "bodies[2] (link2).inertia"),
    Case("indefinite inertia", M, {"bodies[1].inertia": [[0.5, 0, 0], [0, -0.5, 0], [0, 0, 0.2]]},
         "bodies[1] (link1).inertia"),
    Case("triangle inequality broken", M, {"bodies[6].inertia": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 2.5]]},
         "bodies[6] (link6).inertia"),
    Case("inertia all zero", M, {"bodies[3].inertia": [[0, 0, 0], [0, 0, 0], [0, 0, 0]]}, "bodies[3] (link3).inertia"),
    Case("inertia at 1e-300", M, {"bodies[6].inertia": [[1e-300, 0, 0], [0, 1e-300, 0], [0, 0, 1e-300]]},
         "bodies[6] (link6).inertia"),
    Case("inertia at 1e300", M, {"bodies[6].inertia": [[1e300, 0, 0], [0, 1e300, 0], [0, 0, 1e300]]},
         "bodies[6] (link6).inertia"),
    Case("inertia in g mm^2 (x 1e9)", M, {"bodies[5].inertia": [[3.3e8, 0, 0], [0, 1.72e8, 0], [0, 0, 2.6e8]]},
         "bodies[5] (link5).inertia"),
    Case("inertia with two rows", M, {"bodies[4].inertia": [[0.5, 0, 0], [0, 0.5, 0]]}, "bodies[4] (link4).inertia"),
    Case("inertia row of two", M, {"bodies[4].inertia": [[0.5, 0, 0], [0, 0.5], [0, 0, 0.21]]},
         "bodies[4] (link4).inertia[1]"),
    Case("inertia as 6 numbers", M, {"bodies[4].inertia": [0.5, 0, 0, 0.5, 0, 0.21]}, "bodies[4] (link4).inertia"),
    Case("inertia entry NaN", M, {"bodies[3].inertia": [[0.42, 0, 0], [0, math.nan, 0], [0, 0, 0.15]]},
         "bodies[3] (link3).inertia[1][1]"),
    Case("inertia missing", M, {"bodies[3].inertia": DELETE}, "bodies[3] (link3).inertia"),
    # geometry
    Case("non-unit axis", M, {"bodies[5].axis": [1.0, 0.1, 0.0]}, "bodies[5] (link5).axis"),
    Case("zero axis", M, {"bodies[5].axis": [0.0, 0.0, 0.0]}, "bodies[5] (link5).axis"),
    Case("axis a string", M, {"bodies[5].axis": "x"}, "bodies[5] (link5).axis"),
    Case("a of two numbers", M, {"bodies[2].a": [0.27, 0.0]}, "bodies[2] (link2).a"),
    Case("b of four numbers", M, {"bodies[0].b": [0.3, 0.0, 0.4, 0.0]}, "bodies[0] (base).b"),
    Case("b with NaN", M, {"bodies[1].b": [0.0, math.nan, 0.15]}, "bodies[1] (link1).b[1]"),
    Case("b with a string", M, {"bodies[1].b": [0.0, "0", 0.15]}, "bodies[1] (link1).b[1]"),
    Case("CoM at 1e200 m", M, {"bodies[6].a": [1e200, 0.0, 0.0]}, "bodies[6] (link6).a"),
    Case("CoM 100 m from its joint", M, {"bodies[6].a": [100.0, 0.0, 0.0]}, "bodies[6] (link6).a"),
    Case("next joint 50 m from the base's CoM", M, {"bodies[0].b": [50.0, 0.0, 0.0]}, "bodies[0] (base).b"),
    Case("every a = b = 0 (no arm)", M, {"bodies[0].b": [0.0] * 3, **_links(a=[0.0] * 3, b=[0.0] * 3)}, "bodies"),
    Case("rpy of two numbers", M, {"bodies[3].rpy": [0.1, 0.2]}, "bodies[3] (link3).rpy"),
    Case("rpy with inf", M, {"bodies[3].rpy": [math.inf, 0, 0]}, "bodies[3] (link3).rpy[0]"),
    Case("rotation not orthonormal", M, {"bodies[2].rotation": [[1, 0, 0], [0, 1, 0.1], [0, 0, 1]]},
         "bodies[2] (link2).rotation"),
    Case("rotation a reflection (det -1)", M, {"bodies[2].rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]},
         "bodies[2] (link2).rotation"),
    Case("rpy and rotation both", M, {"bodies[2].rpy": [0, 0, 0.1], "bodies[2].rotation": [[1, 0, 0], [0, 1, 0],
                                                                                         [0, 0, 1]]},
         "bodies[2] (link2).rotation"),
    Case("rpy on the base", M, {"bodies[0].rpy": [0.0, 0.0, 0.5]}, "bodies[0] (base).rpy"),
    # keys and structure
    Case("unknown body key", M, {"bodies[1].colour": "red"}, "bodies[1] (link1).colour"),
    Case("unknown top-level key", M, {"gravity": 9.81}, "gravity"),
    Case("unknown limit key", M, {"joint_limits.jerk": 1.0}, "joint_limits.jerk"),
    Case("[joint_limits].rate negative", M, {"joint_limits.rate": -0.5}, "joint_limits.rate"),
    Case("[joint_limits].rate zero", M, {"joint_limits.rate": 0.0}, "joint_limits.rate"),
    Case("[joint_limits].position 100 rad", M, {"joint_limits.position": 100.0}, "joint_limits.position"),
    Case("[joint_limits].position range reversed", M, {"joint_limits.position": [1.0, -1.0]},
         "joint_limits.position"),
    Case("[joint_limits].position of three numbers", M, {"joint_limits.position": [-1.0, 0.0, 1.0]},
         "joint_limits.position"),
    Case("[joint_limits].position a word", M, {"joint_limits.position": "free"}, "joint_limits.position"),
    Case("a link's effort negative", M,
         {"bodies[2].limits": {"position": 1.0, "rate": 0.5, "acceleration": 2.0, "effort": -3.0}},
         "bodies[2] (link2).limits.effort"),
    Case("[joint_limits] without acceleration", M, {"joint_limits.acceleration": DELETE},
         "joint_limits.acceleration"),
    Case("a link's own rate limit negative", M,
         {"bodies[2].limits": {"position": 1.0, "rate": -1.0, "acceleration": 2.0}}, "bodies[2] (link2).limits.rate"),
    Case("no joint limits anywhere", M, {"joint_limits": DELETE}, "bodies[1] (link1).limits"),
    Case("joint_limits not a table", M, {"joint_limits": 0.5}, "joint_limits"),
    Case("link without axis", M, {"bodies[2].axis": DELETE}, "bodies[2] (link2).axis"),
    Case("link without a", M, {"bodies[2].a": DELETE}, "bodies[2] (link2).a"),
    Case("body without name", M, {"bodies[2].name": DELETE}, "bodies[2].name"),
    Case("axis on the base", M, {"bodies[0].axis": [0.0, 0.0, 1.0]}, "bodies[0] (base).axis"),
    Case("a on the base", M, {"bodies[0].a": [0.0, 0.0, 0.1]}, "bodies[0] (base).a"),
    Case("unknown body not the last", M, {"unknown_body": "link3"}, "unknown_body"),
    Case("unknown_body missing", M, {"unknown_body": DELETE}, "unknown_body"),
    Case("two bodies named link1", M, {"bodies[2].name": "link1"}, "bodies[2] (link1).name"),
    Case("model name not a C identifier", M, {"name": "paper-6dof"}, "name"),
    Case("model name a number", M, {"name": 42}, "name"),
    Case("model name not ASCII", M, {"name": "mod\u00e8le"}, "name"),
    Case("body name a list", M, {"bodies[1].name": ["link1"]}, "bodies[1].name"),
    Case("mass beyond a float (10^400)", M, {"bodies[1].mass": 10**400}, "bodies[1] (link1).mass"),
    Case("description a number", M, {"description": 3}, "description"),
    Case("no links", M, {"bodies": [{"name": "base", "mass": 400.0, "b": [0.3, 0, 0.4],
                                     "inertia": [[30.0, 0, 0], [0, 28.0, 0], [0, 0, 32.0]]}]}, "bodies"),
    Case("bodies empty", M, {"bodies": []}, "bodies"),
    Case("bodies a table", M, {"bodies": {"name": "base"}}, "bodies"),
    Case("a body not a table", M, {"bodies[3]": 7}, "bodies[3]"),
    # the model file itself
    Case("no such file", M, MISSING, ""),
    Case("a directory", M, DIRECTORY, ""),
    Case("a FIFO (a read would block)", M, FIFO, ""),
    Case("a binary file (PNG)", M, b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR", ""),
    Case("not UTF-8 (Latin-1 text)", M, "name = \"mod\xe8le\"\n".encode("latin-1"), ""),
    Case("not TOML", M, "name = paper6dof\n[[bodies]\n", ""),
    Case("empty file", M, "", "name"),
    Case("2 MB file", M, "# padding\n" * 200_000, ""),

    # the scenario file: the step, the length, the seed
    Case("dt = 0", S, "dt = 0.0", "dt"),
    Case("dt negative", S, "dt = -0.01", "dt"),
    Case("dt = 1e-9 s", S, "dt = 1e-9\nduration = 1.0", "dt"),
    Case("dt = 10 s", S, "dt = 10.0\nduration = 200.0", "dt"),
    Case("dt = 0.5 s (legal, unusual)", S, "dt = 0.5", "dt"),
    Case("dt a string", S, 'dt = "0.01"', "dt"),
    Case("dt an inline table", S, "dt = { value = 0.01 }", "dt"),
    Case("duration = 1e7 s", S, "duration = 1e7", "duration"),
    Case("duration negative", S, "duration = -5.0", "duration"),
    Case("duration NaN", S, "duration = nan", "duration"),
    Case("duration not a whole number of steps", S, "duration = 1.005", "duration"),
    Case("duration under one step", S, "duration = 0.004", "duration"),
    Case("duration a string", S, 'duration = "long"', "duration"),
    Case("1e8 steps and more", S, "duration = 1e6\ndt = 0.001", "duration"),
    Case("seed 1.5", S, "seed = 1.5", "seed"),
    Case("seed negative", S, "seed = -1", "seed"),
    Case("drive unknown", S, 'drive = "force"', "drive"),
    Case("model not a C identifier", S, 'model = "paper-6dof"', "model"),
    Case("unknown top-level key", S, "colour = 1", "colour"),
    Case("removed [measurement] table", S, "[measurement]\nstate_noise = 1e-4", "measurement"),
    # [estimator]
    Case("law misspelt", S, '[estimator]\nlaw = "lifo"', "estimator.law"),
    Case("law in capitals", S, '[estimator]\nlaw = "Concurrent"', "estimator.law"),
    Case("form unknown", S, '[estimator]\nform = "integral"', "estimator.form"),
    Case("exact_plant accelerations without the derivative form", S, '[estimator]\naccelerations = "exact_plant"',
         "estimator.accelerations"),
    Case("stack unknown", S, '[estimator]\nstack = "lifo"', "estimator.stack"),
    Case("capacity = 1e9", S, "[estimator]\ncapacity = 1000000000", "estimator.capacity"),
    Case("capacity 0", S, "[estimator]\ncapacity = 0", "estimator.capacity"),
    Case("capacity 2.5", S, "[estimator]\ncapacity = 2.5", "estimator.capacity"),
    Case("initial = 5 (legal, unusual)", S, "[estimator]\ninitial = 5.0", "estimator.initial"),
    Case("initial = 0", S, "[estimator]\ninitial = 0.0", "estimator.initial"),
    Case("initial = 100", S, "[estimator]\ninitial = 100.0", "estimator.initial"),
    Case("initial a percentage string", S, '[estimator]\ninitial = "80%"', "estimator.initial"),
    Case("initial a date", S, "[estimator]\ninitial = 1979-05-27", "estimator.initial"),
    Case("outlier_sigma 0", S, "[estimator]\noutlier_sigma = 0", "estimator.outlier_sigma"),
    Case("forgetting_time negative", S, "[estimator]\nforgetting_time = -1.0", "estimator.forgetting_time"),
    Case("p_low above p_high", S, "[estimator]\np_low = 30", "estimator.p_low"),
    Case("bias_compensation 1", S, "[estimator]\nbias_compensation = 1", "estimator.bias_compensation"),
    Case("unknown estimator key", S, "[estimator]\nrate = 1", "estimator.rate"),
    Case("estimator not a table", S, "estimator = 3", "estimator"),
    Case("[[estimator]] (an array of tables)", S, '[[estimator]]\nlaw = "concurrent"', "estimator"),
    # [sensors]
    Case("preset unknown", S, '[sensors]\npreset = "perfect"', "sensors.preset"),
    Case("gyro sigma negative", S, "[sensors]\ngyro = -1e-5", "sensors.gyro"),
    Case("attitude sigma 5 rad", S, "[sensors]\nattitude = 5.0", "sensors.attitude"),
    Case("joint_rate_source unknown", S, '[sensors]\njoint_rate_source = "gps"', "sensors.joint_rate_source"),
    Case("base_velocity_tau 0", S, "[sensors]\nbase_velocity_tau = 0.0", "sensors.base_velocity_tau"),
    Case("unknown sensor", S, "[sensors]\nmagnetometer = 1.0", "sensors.magnetometer"),
    Case("sensors a list", S, "sensors = [1, 2]", "sensors"),
    # [capture]
    Case("base_angular_velocity of two numbers", S, "[capture]\nbase_angular_velocity = [0.1, 0.0]",
         "capture.base_angular_velocity"),
    Case("base_angular_velocity 100 rad/s", S, "[capture]\nbase_angular_velocity = [100.0, 0.0, 0.0]",
         "capture.base_angular_velocity[0]"),
    Case("linear_momentum with NaN", S, "[capture]\nlinear_momentum = [0.0, nan, 0.0]", "capture.linear_momentum[1]"),
    Case("joint_rates a string", S, '[capture]\njoint_rates = "fast"', "capture.joint_rates"),
    Case("joint_rates of two (six joints)", S, "[capture]\njoint_rates = [0.1, 0.2]", "capture.joint_rates"),
    Case("theta outside joint 2's limits", S, "[capture]\ntheta = [0.0, 1.5, 0.0, 0.0, 0.0, 0.0]", "capture.theta[1]"),
    Case("theta of two (six joints)", S, "[capture]\ntheta = [0.1, 0.2]", "capture.theta"),
    Case("theta_home outside the limits", S, "[controller]\ntheta_home = 1.2", "controller.theta_home[0]"),
    Case("home_time negative", S, "[controller]\nhome_time = -1.0", "controller.home_time"),
    Case("bound_margin_sigma negative", S, "[controller]\nbound_margin_sigma = -1.0", "controller.bound_margin_sigma"),
    # [faults]
    Case("stale interval backwards", S, "[faults]\nstale = [[5.0, 2.0]]", "faults.stale[0]"),
    Case("dropout not a list of intervals", S, "[faults]\ndropout = [3.0, 4.0]", "faults.dropout[0]"),
    Case("nan_at negative", S, "[faults]\nnan_at = [-1.0]", "faults.nan_at[0]"),
    Case("outlier_at a string", S, '[faults]\noutlier_at = ["a"]', "faults.outlier_at[0]"),
    Case("joint_lock joint 0", S, "[faults]\njoint_lock = [0, 5.0]", "faults.joint_lock"),
    Case("joint_lock joint 2.5", S, "[faults]\njoint_lock = [2.5, 5.0]", "faults.joint_lock"),
    Case("joint_lock joint 9 (six joints)", S, "[faults]\njoint_lock = [9, 5.0]", "faults.joint_lock"),
    Case("accel_limit 0", S, "[faults]\naccel_limit = 0.0", "faults.accel_limit"),
    Case("accel_limit inf", S, "[faults]\naccel_limit = inf", "faults.accel_limit"),
    Case("accel_limit with the torque drive", S, 'drive = "torque"\n[faults]\naccel_limit = 1.0',
         "faults.accel_limit"),
    # [controller]
    Case("joint_feedback a string", S, '[controller]\njoint_feedback = "yes"', "controller.joint_feedback"),
    Case("prioritization unknown", S, '[controller]\nprioritization = "magic"', "controller.prioritization"),
    Case("qp_solver unknown", S, '[controller]\nqp_solver = "osqp"', "controller.qp_solver"),
    Case("qp_rel_tol 0", S, "[controller]\nqp_rel_tol = 0.0", "controller.qp_rel_tol"),
    Case("qp_braking 1.5", S, "[controller]\nqp_braking = 1.5", "controller.qp_braking"),
    Case("qp_max_iter 0", S, "[controller]\nqp_max_iter = 0", "controller.qp_max_iter"),
    Case("k_o1 negative", S, "[controller]\nk_o1 = -5.0", "controller.k_o1"),
    Case("k_theta2 = 1e8 (legal, unusual: it diverges)", S, "[controller]\nk_theta2 = 1e8", "controller.k_theta2"),
    Case("amplitude 10 rad", S, "[controller]\namplitude = 10.0", "controller.amplitude"),
    # [truth]
    Case("truth.com of two numbers", S, "[truth]\ncom = [0.1, 0.2]", "truth.com"),
    Case("truth.inertia of three numbers", S, "[truth]\ninertia = [1, 2, 3]", "truth.inertia"),
    Case("truth.mass negative", S, "[truth]\nmass = -30.0", "truth.mass"),
    Case("truth.mass a boolean", S, "[truth]\nmass = true", "truth.mass"),
    Case("truth.mass = 1e-9 kg", S, "[truth]\nmass = 1e-9", "truth.mass"),
    Case("truth.mass = 1e-300 kg", S, "[truth]\nmass = 1e-300", "truth.mass"),
    Case("truth.mass = 1e300 kg", S, "[truth]\nmass = 1e300", "truth.mass"),
    Case("truth.mass 1 g with the model's inertia", S, "[truth]\nmass = 1e-3", "truth.mass"),
    Case("truth.mass 1000 t with the model's inertia", S, "[truth]\nmass = 1e6", "truth.mass"),
    Case("truth.com = [100, 0, 0]", S, "[truth]\ncom = [100.0, 0.0, 0.0]", "truth.com"),
    Case("truth.com NaN", S, "[truth]\ncom = [nan, 0.0, 0.0]", "truth.com[0]"),
    Case("truth.com at 1e200 m", S, "[truth]\ncom = [1e200, 0.0, 0.0]", "truth.com"),
    Case("truth.inertia at 1e-300", S, "[truth]\ninertia = [1e-300, 0, 0, 1e-300, 0, 1e-300]", "truth.inertia"),
    Case("truth.inertia breaks the triangle inequality", S, "[truth]\ninertia = [1.0, 0, 0, 1.0, 0, 5.0]",
         "truth.inertia"),
    Case("truth.inertia indefinite", S, "[truth]\ninertia = [1.0, 0, 0, -1.0, 0, 1.0]", "truth.inertia"),
    Case("truth.inertia of a 30 kg body with 300 kg", S,
         "[truth]\nmass = 300.0\ninertia = [1e-3, 0, 0, 1e-3, 0, 1e-3]", "truth.inertia"),
    Case("unknown truth key", S, "[truth]\nvolume = 1.0", "truth.volume"),
    # the scenario file itself
    Case("empty file (legal: every default)", S, "", ""),
    Case("comments only (legal: every default)", S, "# nothing here\n", ""),
    Case("no such file", S, MISSING, ""),
    Case("a directory", S, DIRECTORY, ""),
    Case("a FIFO (a read would block)", S, FIFO, ""),
    Case("arrays nested 1000 deep", S, "[a]\nx = " + "[" * 1000 + "]" * 1000, ""),
    Case("a seed of 5001 digits", S, "seed = " + "9" * 5001, ""),
    Case("a UTF-8 byte order mark (legal: skipped, warned)", S, b"\xef\xbb\xbfduration = 1.0\n", ""),
    Case("fault_hold = 1e6 s", S, "[controller]\nfault_hold = 1e6", "controller.fault_hold"),
    Case("fault_hold = 2 s (legal, unusual)", S, "[controller]\nfault_hold = 2.0", "controller.fault_hold"),
    Case("amplitude: 2 numbers for 6 joints", S, "[controller]\namplitude = [0.1, 0.2]", "controller.amplitude"),
    Case("harmonics: 2 numbers for 6 joints", S, "[controller]\nharmonics = [1, 2]", "controller.harmonics"),
    Case("a binary file (gzip)", S, b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\x03", ""),
    Case("not UTF-8 (Latin-1 text)", S, "# caf\xe9\ndt = 0.01\n".encode("latin-1"), ""),
    Case("not TOML", S, "duration = [\n", ""),
    Case("2 MB file", S, "# padding\n" * 200_000, ""),
    # a model file naming a URDF: the URDF file, its chain, the limits
    Case("no such URDF file", U, MISSING, ""),
    Case("the URDF a FIFO", U, FIFO, ""),
    Case("a binary URDF file (gzip)", U, b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\x03", ""),
    Case("URDF not XML", U, '<robot name="arm"><link name="a">', ""),
    Case("URDF of another format (SDF)", U, '<sdf version="1.6"><model name="arm"/></sdf>', ""),
    Case("tip not a link of the URDF", U, _urdf(), "tip", file=URDF_MODEL_FILE,
         model=URDF_MODEL.replace('tip = "hand"', 'tip = "gripper"')),
    Case("prismatic joint on the chain", U, _urdf((_J2, '<joint name="j2" type="prismatic">')), "joint 'j2'"),
    Case("mimic joint on the chain", U, _urdf(("</joint>\n</robot>", '<mimic joint="j1"/></joint>\n</robot>')),
         "joint 'j2'"),
    Case("a xacro expression, not a number", U, _urdf(('<origin xyz="0 0 0.2"/>', '<origin xyz="0 0 ${l}"/>')),
         "joint 'j1'"),
    Case("zero joint axis", U, _urdf(('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>')), "joint 'j1'"),
    Case("joint range reversed", U, _urdf(('lower="-2" upper="2"', 'lower="2" upper="-2"')), "joint 'j1'"),
    Case("no acceleration limit (a URDF has none)", U, _urdf(), "joint 'j1'", model=URDF_MODEL.replace(
        "joint_limits = { acceleration = 2.0 }\n", "")),
    Case("a joint override naming no joint of the chain", U, _urdf(), "joints.elbow", file=URDF_MODEL_FILE,
         model=URDF_MODEL + "[joints.elbow]\nposition = 1.0\n"),
    Case("a joint's child link not defined", U, _urdf((_UPPER, "")), "joint 'j1'"),
    Case("two root links", U, _urdf(("</robot>", _LINK.format("spare") + "</robot>")), ""),
    Case("a link child of two joints", U, _urdf(("</robot>", _REVOLUTE.format("j3", "base_link", "hand") +
                                                  "</robot>")), "joint 'j3'"),
    Case("a kinematic loop", U, _urdf(("</robot>", _LINK.format("a") + _LINK.format("b") + _REVOLUTE.format(
        "ab", "a", "b") + _REVOLUTE.format("ba", "b", "a") + "</robot>")), "joint 'ba'"),
    Case("a joint without a type", U, _urdf(('name="j1" type="revolute"', 'name="j1"')), "joint 'j1'"),
    Case("a massless moving link (no <inertial>)", U, _urdf((_UPPER, '<link name="upper"/>')),
         "bodies[1] (upper).mass", file=f"{URDF_MODEL_FILE} (bodies made from {URDF_FILE})"),
]


def run(case: Case, folder: Path) -> tuple[str, str]:
    """(outcome, message) of one case: "refused" (the error's message), "warned" (the warnings) or "accepted"
    (""); files are written into `folder`, whose path is left out of the message."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", InputWarning)
        try:
            _load(case, folder)
        except (ModelError, ScenarioError) as err:
            return "refused", str(err).replace(f"{folder}/", "")
    notes = [str(w.message).replace(f"{folder}/", "") for w in caught if issubclass(w.category, InputWarning)]
    return ("warned", "\n".join(notes)) if notes else ("accepted", "")


def file_name(case: Case) -> str:
    """The file a case's message must name."""
    if case.kind == U:
        return case.file or URDF_FILE
    return MODEL_FILE if isinstance(case.given, dict) else f"{case.kind}.toml"


def _load(case: Case, folder: Path) -> None:
    if isinstance(case.given, dict):
        model_from_dict(edited(tomllib.loads((MODELS_DIR / MODEL_FILE).read_text()), case.given), where=MODEL_FILE)
        return
    if case.kind == U:
        (folder / URDF_MODEL_FILE).write_text(case.model or URDF_MODEL)
    path = folder / (URDF_FILE if case.kind == U else file_name(case))
    if case.given == DIRECTORY:
        path.mkdir()
    elif case.given == FIFO:
        os.mkfifo(path)
    elif case.given != MISSING:
        path.write_bytes(case.given if isinstance(case.given, bytes) else case.given.encode())
    if case.kind == U:
        path = folder / URDF_MODEL_FILE
    (load_scenario if case.kind == S else load_model)(path)


def edited(data: dict, edits: dict) -> dict:
    """A copy of `data` with each `path = value` of `edits` applied (path: `bodies[3].mass`, `joint_limits`)."""
    data = copy.deepcopy(data)
    for path, value in edits.items():
        parts = [int(p) if p.isdigit() else p for p in re.findall(r"[^.\[\]]+", path)]
        parent = data
        for part in parts[:-1]:
            parent = parent[part]
        if value is DELETE:
            del parent[parts[-1]]
        else:
            parent[parts[-1]] = value
    return data
