"""Scenario file (TOML) -> frozen, validated `Scenario`: what one simulation run does.

Every key has a default (the paper's setting, Section 5 and Eq. 35-37); a file only names what it changes, and
an empty file runs every default (with a warning). Each key is declared once below, with its type, unit, range,
default and meaning (codegen/schema.py; docs/inputs.md is generated from it); the gains that the generated
steps take have their defaults and units in codegen/layout.py. Refusals raise ScenarioError naming the file and
the key, e.g. `paper.toml: estimator.law: must be one of 'information', 'concurrent', 'gradient', got 'lifo'`,
however the scenario is made (a file, `Scenario(...)`, `Scenario.replace`, a section alone); a file's value
outside a key's usual range is warned about (InputWarning).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BeforeValidator, Field, model_validator

from spacecl.codegen.layout import (CAPACITY, CONCURRENT_PARAMETERS, CONTROLLER_PARAMETERS, ESTIMATOR_PARAMETERS,
                            DRIVE_CONFIDENCE, FOURIER_TERMS, Layout)
from spacecl.codegen.schema import (Bool, FieldError, Identifier, Int, Real, key, read_toml, table, unusual, validate,
                            vector)
from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import MASS_RANGE, ModelSpec, body_problem, inertia_from_parameters, inertia_problem
from spacecl.codegen.spec import parameters_from_body
from spacecl.errors import InputWarning, ScenarioError
from spacecl.paths import MODELS_DIR

MAX_DURATION = 1e6      # s (11.6 days); whether a run fits in memory is not checked here
MAX_STEPS = 10**8       # duration / dt
MAX_RATE = 10.0         # rad/s: a capture tumbling faster is not a post-capture state
FAULT_HOLD_MAX = 10.0   # s: a command held longer, with the joints unobserved, is no hold (1e6 s left them at 17 rad)
GAINS = (0.01, 1e3)     # 1/s, 1/s^2: the usual range of the controller's gains (the paper's: 5 and 10)
SIGMA_MAX = 1.0         # sensor 1-sigma, in its SI unit: beyond it a sensor measures nothing


def _layout(layout: Layout, name: str, cast=float, doc: str | None = None, **limits):
    """A key whose default and unit are the generated step's (codegen/layout.py), and its meaning unless `doc`."""
    entry = next(f for f in layout.fields if f.name == name)
    return key(cast(entry.default), "" if cast is bool else entry.unit, doc or entry.doc, **limits)


def _sigma(unit: str, doc: str):
    return key(None, unit, doc + " (none: the preset's)", ge=0, le=SIGMA_MAX)


Time = Annotated[Real, Field(ge=0)]
Harmonic = Annotated[Real, Field(gt=0, le=1e4)]


def _one_or_list(value):
    """A number stands for the same value at every joint: a list of one (broadcast by the run)."""
    return (value,) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


MAX_JOINT_ANGLE = 4 * math.pi    # rad: as codegen.spec.MAX_POSITION
Angles = Annotated[tuple[Annotated[Real, Field(ge=-MAX_JOINT_ANGLE, le=MAX_JOINT_ANGLE)], ...],
                   BeforeValidator(_one_or_list)]
Amplitudes = Annotated[tuple[Annotated[Real, Field(ge=0, le=2 * math.pi)], ...], BeforeValidator(_one_or_list)]
Harmonics = Annotated[tuple[Harmonic, ...], BeforeValidator(_one_or_list)]
Coefficients = Annotated[tuple[tuple[Annotated[Real, Field(ge=-2 * math.pi, le=2 * math.pi)], ...], ...],
                         Field(max_length=64)]     # one row per joint, of at most FOURIER_TERMS (checked by the run)


@table(ScenarioError, "truth")
class Truth:
    """[truth]: the true last-body parameters; a key left out takes the model file's value."""

    mass: Real | None = key(None, "kg", "m_n", ge=MASS_RANGE[0], le=MASS_RANGE[1])
    com: vector(3) | None = key(None, "m", "a_n: joint n -> CoM n, in frame n")
    inertia: vector(6) | None = key(None, "kg m^2", "xx, xy, xz, yy, yz, zz about the CoM, in frame n")

    @model_validator(mode="after")
    def _rigid(self):
        if self.inertia is not None:
            reason = inertia_problem(inertia_from_parameters(np.r_[0.0, 0.0, 0.0, 0.0, self.inertia]))
            if reason:
                raise FieldError(("inertia",), reason)
        return self


# Sensor presets (1-sigma, SI units, one sample per step): what a post-capture GNC system measures.
SENSOR_PRESETS = {
    #            attitude gyro   gyro_bias encoder joint_rate base_position base_velocity base_velocity_tau
    "none":    (0.0,     0.0,   0.0,      0.0,    0.0,       0.0,          0.0,          1.0),
    "low":     (1e-5,    1e-5,  1e-7,     1e-5,   1e-5,      1e-3,         1e-4,         1.0),
    "nominal": (2e-5,    3e-5,  1e-6,     3e-5,   1e-4,      1e-3,         3e-4,         1.0),
    "high":    (5e-5,    1e-4,  5e-6,     1e-4,   1e-3,      1e-3,         1e-3,         1.0),
}
SENSOR_FIELDS = ("attitude", "gyro", "gyro_bias", "encoder", "joint_rate", "base_position", "base_velocity",
                 "base_velocity_tau")


@table(ScenarioError, "sensors")
class Sensors:
    """[sensors]: what the estimator and the controller see (runtime/sensors.py); a sigma left out takes the
    preset's value."""

    preset: Literal[tuple(SENSOR_PRESETS)] = key("nominal", "", "1-sigma levels of every sensor (README table)")
    attitude: Real | None = _sigma("rad", "star tracker, per axis (a small rotation in the base frame)")
    gyro: Real | None = _sigma("rad/s", "gyro, white, per axis, base frame")
    gyro_bias: Real | None = _sigma("rad/s", "gyro bias, constant per axis, drawn once per run")
    encoder: Real | None = _sigma("rad", "encoders, white")
    joint_rate: Real | None = _sigma("rad/s", "tachometers, white (joint_rate_source = \"tachometer\")")
    joint_rate_source: Literal["tachometer", "encoders"] = key(
        "tachometer", "", "joint rates from tachometers, or differenced from the encoders")
    base_position: Real | None = _sigma("m", "relative navigation's position, white, per axis")
    base_velocity: Real | None = _sigma("m/s", "relative navigation's velocity, first-order Gauss-Markov "
                                               "(stationary sigma), per axis")
    base_velocity_tau: Real | None = key(None, "s", "correlation time of the base-velocity error (none: the "
                                                    "preset's)", gt=0, le=MAX_DURATION)

    def sigma(self, name: str) -> float:
        """The value in force for one field: the override, else the preset's."""
        value = getattr(self, name)
        return SENSOR_PRESETS[self.preset][SENSOR_FIELDS.index(name)] if value is None else value

    @property
    def noise_free(self) -> bool:
        return all(self.sigma(name) == 0.0 for name in SENSOR_FIELDS if name != "base_velocity_tau")


@table(ScenarioError, "capture")
class Capture:
    """[capture]: the state the plant starts in, right after the capture (the desired base attitude is the
    initial one)."""

    base_angular_velocity: vector(3, ge=-MAX_RATE, le=MAX_RATE) = key((0.0, 0.0, 0.0), "rad/s",
                                                                      "base angular velocity, inertial frame")
    joint_rates: tuple[Annotated[Real, Field(ge=-MAX_RATE, le=MAX_RATE)], ...] | None = key(
        None, "rad/s", "one per joint (none: zeros)")
    linear_momentum: vector(3, ge=-1e6) = key((0.0, 0.0, 0.0), "N s",
                                                      "total linear momentum P (v_b is solved for it)")
    theta: tuple[Annotated[Real, Field(ge=-MAX_JOINT_ANGLE, le=MAX_JOINT_ANGLE)], ...] | None = key(
        None, "rad", "the joints at the capture, one per joint, inside the model's position limits (none: "
        "controller.theta_home)")


@table(ScenarioError, "faults")
class Faults:
    """[faults]: injected sensor and actuator faults (times in s from the start of the run)."""

    nan_at: tuple[Time, ...] = key((), "s", "times of samples whose every channel is NaN")
    stale: tuple[vector(2), ...] = key((), "s", "[t0, t1) intervals: the sensors repeat the sample of t0")
    dropout: tuple[vector(2), ...] = key((), "s", "[t0, t1) intervals: no sample arrives")
    outlier_at: tuple[Time, ...] = key((), "s", "times of samples with outlier_size added to every channel")
    outlier_size: Real = key(0.05, "rad | rad/s | m | m/s", "outlier added to every channel (attitude: a "
                                                            "rotation about x)", ge=0)
    joint_lock: vector(2) | None = key(None, "1, s", "[joint (1..n), t]: that joint stops at t and stays locked")
    accel_limit: Real | None = key(None, "rad/s^2", "the actuators saturate the applied accelerations", gt=0)

    @model_validator(mode="after")
    def _times(self):
        for name in ("stale", "dropout"):
            for i, (t0, t1) in enumerate(getattr(self, name)):
                if not 0 <= t0 < t1:
                    raise FieldError((name, i), f"must be an interval [t0, t1] with 0 <= t0 < t1 (s), got {[t0, t1]}")
        if self.joint_lock is not None:
            joint, at = self.joint_lock
            if joint != int(joint) or joint < 1 or at < 0:
                raise FieldError(("joint_lock",), f"must be [joint (1..n), t (s, >= 0)], got {list(self.joint_lock)}")
        return self


@table(ScenarioError, "estimator")
class EstimatorConfig:
    """[estimator]: identification, the data form, the law and their options (runtime/estimator.py)."""

    form: Literal["reduced", "momentum", "derivative"] = key(
        "reduced", "", "the rows: reduced (no v_b, no accelerations), momentum (y = Phi h, Eq. 2) or derivative "
                       "(z = Psi h, Eq. 3: needs accelerations)")
    law: Literal["information", "concurrent", "gradient"] = key(
        "information", "", "weighted recursive LS (information), concurrent learning (Eq. 8) or the gradient "
                           "law (Eq. 7)")
    accelerations: Literal["differenced", "exact_plant"] = key(
        "differenced", "", "derivative form: differenced from the measured velocities, or the plant's own "
                           "(exact_plant: reproduces the paper only)")
    initial: Real = key(0.8, "1", "initial estimate = initial x truth, elementwise (h)", gt=0, le=10.0,
                        usual=(0.1, 2.0))
    prior_scale: Real = key(10.0, "1", "information law: prior 1-sigma = prior_scale x |initial estimate| (per "
                                       "parameter group)", gt=0)
    prior_momentum: Real = key(10.0, "N m s", "information law: prior 1-sigma of the unknown angular momentum L",
                               gt=0)
    bias_compensation: Bool = _layout(ESTIMATOR_PARAMETERS, "bias_compensation", bool,
                                      "information law: errors-in-variables compensation once well posed")
    forgetting_time: Real = key(0.0, "s", "information law: exponential forgetting (0: none)", ge=0,
                                le=MAX_DURATION)
    residual_floor: Real = _layout(ESTIMATOR_PARAMETERS, "residual_floor", gt=0, le=1.0)
    outlier_sigma: Real = _layout(ESTIMATOR_PARAMETERS, "outlier_sigma", gt=0)
    stack: Literal["fifo", "max_min_eig"] = key("fifo", "", "concurrent: history-stack rule when full")
    capacity: Int = key(int(CONCURRENT_PARAMETERS.default("capacity")), "points",
                        f"concurrent: history-stack size (the generated step has {CAPACITY} slots)", ge=1, le=1000)
    select: Literal["farthest", "recent"] = key(
        "farthest", "", "concurrent: which p points, the farthest (Eq. 13 distance) or the recent")
    gamma: Real = _layout(CONCURRENT_PARAMETERS, "gamma", gt=0)
    xi1: Real = _layout(CONCURRENT_PARAMETERS, "xi1", ge=0)
    xi2_threshold: Real = _layout(CONCURRENT_PARAMETERS, "xi2_threshold", ge=0)
    xi2_norm: Literal["absolute", "relative"] = key(
        "absolute", "", "xi2 = ||Psi h - z|| as Eq. (14) reads, or divided by ||z||")
    p_high: Int = _layout(CONCURRENT_PARAMETERS, "p_high", int, ge=1, le=1000)
    p_low: Int = _layout(CONCURRENT_PARAMETERS, "p_low", int, ge=1, le=1000)
    scaling: Bool = _layout(CONCURRENT_PARAMETERS, "scaling", bool, "concurrent: parameter scaling Eq. (15)-(18)")

    @model_validator(mode="after")
    def _consistent(self):
        if self.p_low > self.p_high:
            raise FieldError(("p_low",), f"must not exceed estimator.p_high ({self.p_low} > {self.p_high})")
        if self.accelerations == "exact_plant" and self.form != "derivative":
            raise FieldError(("accelerations",), f"only the derivative form uses accelerations (form = {self.form!r})")
        return self


@table(ScenarioError, "controller")
class ControllerConfig:
    """[controller]: adaptive reactionless control Eq. (19)-(33) with the gains of Eq. (35)-(37)."""

    prioritization: Literal["pinv", "qp"] = key("pinv", "", "pseudoinverse (Eq. 32-33) or bounded QP (runtime/qp.py)")
    qp_solver: Literal["generated", "clarabel"] = key(
        "generated", "", "the QP by controller_qp_step (codegen/qp.py) or by Clarabel")
    joint_feedback: Bool = _layout(CONTROLLER_PARAMETERS, "joint_feedback", bool,
                                   "false: the null-space task is the reference acceleration alone (Figs. 9-10)")
    k_o1: Real = _layout(CONTROLLER_PARAMETERS, "k_o1", gt=0, usual=GAINS)
    k_o2: Real = _layout(CONTROLLER_PARAMETERS, "k_o2", gt=0, usual=GAINS)
    k_theta1: Real = _layout(CONTROLLER_PARAMETERS, "k_theta1", gt=0, usual=GAINS)
    k_theta2: Real = _layout(CONTROLLER_PARAMETERS, "k_theta2", gt=0, usual=GAINS)
    xi3: Real = _layout(CONTROLLER_PARAMETERS, "xi3", gt=0)
    xi4: Real = _layout(CONTROLLER_PARAMETERS, "xi4", gt=0)
    amplitude: Amplitudes | None = key(
        None, "rad", "A_i of the joint reference theta_d,i = theta_home,i + A_i sin(w_i t) (Eq. 30): one number for every joint or "
        "a list, one per joint; none: pi/4, less where a joint's limits need it (at most REFERENCE_SHARE = 0.8 of "
        "the room between theta_home and its nearer position limit, of its rate limit / w_i and of its "
        "acceleration limit / w_i^2)")
    theta_home: Angles | None = key(
        None, "rad", "the centre of the joint reference, one number for every joint or a list, inside the model's "
        "position limits; none: 0 for a joint whose limits are symmetric about 0 (or unbounded), else the middle "
        "of its range")
    home_time: Real | None = key(
        None, "s", "the reference blends from the capture pose to its sinusoids about theta_home over this time "
        "(a quintic, at rest at both ends); none: 0 when the capture pose is theta_home, else the shortest "
        "time whose reference keeps HOME_SHARE = 0.9 of each joint's rate and acceleration limits", ge=0,
        le=MAX_DURATION)
    bound_margin_sigma: Real = key(
        6.0, "sigma", "QP: its joint bounds lie this many sensor sigmas inside the limits (position: sigma_theta + "
        "dt sigma_dtheta, rate: sigma_dtheta, of the [sensors]), so that the true joints keep the limits the "
        "measured ones are held to (0 with noise-free sensors)", ge=0, le=100.0)
    period: Real = _layout(CONTROLLER_PARAMETERS, "period", gt=0, le=MAX_DURATION)
    harmonics: Harmonics | None = key(
        None, "1", "harmonic_i of w_i = 2 pi harmonic_i / period: one number for every joint or a list, one per "
        "joint; none: 1, 2, ..., n (the paper)")
    fourier_sin: Coefficients | None = key(
        None, "rad", "a_ik of the Fourier series added to the reference, sum_k a_ik sin(k w_0 t) + b_ik (cos(k w_0 t) - "
        f"1), w_0 = 2 pi / period: one list per joint of at most FOURIER_TERMS = {FOURIER_TERMS} numbers (k = 1, "
        "2, ...); none: zeros. Written by `spacecl excite` (docs/excitation.md)")
    fourier_cos: Coefficients | None = key(None, "rad", "b_ik of the same series, as fourier_sin")
    sigma_min: Real = _layout(CONTROLLER_PARAMETERS, "sigma_min", gt=0)
    inv_mass_floor: Real = _layout(CONTROLLER_PARAMETERS, "inv_mass_floor", gt=0, le=1.0 / MASS_RANGE[0])
    qp_slack_weight: Real = _layout(CONTROLLER_PARAMETERS, "qp_slack_weight", gt=0)
    qp_effort: Bool = _layout(CONTROLLER_PARAMETERS, "qp_effort", bool,
                              "QP: its bounds keep every joint torque at the estimate within the model's effort "
                              "limits (an inner box of the torque limits: codegen.qp.effort_bounds)")
    qp_max_iter: Int = key(50, "", "Clarabel's iteration limit; beyond it the step falls back to pinv", ge=1, le=10**4)
    qp_rel_tol: Real = _layout(CONTROLLER_PARAMETERS, "qp_rel_tol", gt=0, lt=1.0)
    qp_braking: Real = _layout(CONTROLLER_PARAMETERS, "braking", doc="braking deceleration, as a fraction of the "
                               "acceleration limit (fault braking; the QP's braking curve)", gt=0, le=1.0)
    fault_hold: Real = _layout(CONTROLLER_PARAMETERS, "fault_hold", ge=0, le=FAULT_HOLD_MAX, usual=(0.0, 1.0))
    hold_reactionless: Bool = _layout(CONTROLLER_PARAMETERS, "hold_reactionless", bool,
                                      "a hold's braking keeps the base still: the joints brake under the attitude "
                                      "task of the dead-reckoned rates and the base's momentum (false: each joint "
                                      "brakes on its own, open loop)")
    k_hold: Real = _layout(CONTROLLER_PARAMETERS, "k_hold", gt=0, le=1e3, usual=(0.5, 50.0))
    rate_time: Real = _layout(CONTROLLER_PARAMETERS, "rate_time", gt=0, le=100.0, usual=(0.01, 1.0))
    momentum_time: Real = _layout(CONTROLLER_PARAMETERS, "momentum_time", gt=0, le=1e4, usual=(0.1, 100.0))

    @model_validator(mode="after")
    def _effort(self):
        if self.qp_effort and (self.prioritization != "qp" or self.qp_solver != "generated"):
            raise FieldError(("qp_effort",), f"needs prioritization = \"qp\" and qp_solver = \"generated\" (got "
                                             f"{self.prioritization!r}, {self.qp_solver!r})")
        return self


@table(ScenarioError)
class Scenario:
    """The top level: the model, the run's length and step, the noise seed and the plant's input."""

    model: Identifier = key("paper6dof", "", "the model: codegen/models/<model>.toml, generated/<model>/")
    duration: Real = key(200.0, "s", f"simulated time: a whole number of steps dt, at most {MAX_STEPS:.0e} of "
                                     "them", gt=0, le=MAX_DURATION)
    dt: Real = _layout(CONTROLLER_PARAMETERS, "dt", doc="control and estimation step", ge=1e-4, le=1.0,
                       usual=(1e-3, 0.05))
    seed: Int = key(0, "", "seed of the sensor noise", ge=0)
    drive: Literal["acceleration", "torque"] = key(
        "acceleration", "", "plant input: ZOH joint accelerations, or the estimated model's torques for them "
        "clipped at the effort limits")
    drive_confidence: Real = key(
        DRIVE_CONFIDENCE, "1", "torque drive: its torques are the estimate's once every h_sigma is within this share "
        "of the parameter's identification_scale, the prior mean's before (codegen.identification.drive_model)",
        gt=0, le=1e6)
    truth: Truth = field(default_factory=Truth)
    sensors: Sensors = field(default_factory=Sensors)
    capture: Capture = field(default_factory=Capture)
    faults: Faults = field(default_factory=Faults)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    @model_validator(mode="after")
    def _consistent(self):
        steps = round(self.duration / self.dt)
        if steps < 1 or abs(steps * self.dt - self.duration) > 1e-9 * self.duration:
            raise FieldError(("duration",), f"must be a whole number (>= 1) of steps dt = {self.dt}, "
                                            f"got {self.duration}")
        if steps > MAX_STEPS:
            raise FieldError(("duration",), f"{steps:.3g} steps of dt = {self.dt} s: at most {MAX_STEPS:.0e}")
        for name in ("joint_lock", "accel_limit"):
            if getattr(self.faults, name) is not None and self.drive != "acceleration":
                raise FieldError(("faults", name), f"needs drive = \"acceleration\" (got {self.drive!r})")
        return self

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def replace(self, **changes) -> "Scenario":
        """A copy with top-level fields or sections changed: replace(estimator={"law": "gradient"})."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in changes.items():
            current = values.get(name)
            values[name] = {**dataclasses.asdict(current), **value} if isinstance(value, dict) and \
                dataclasses.is_dataclass(current) else value
        return Scenario(**values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_REMOVED = {"measurement": "the [measurement] table (state_noise, accel_noise) is gone: describe the sensors "
                          "in [sensors] (preset = \"none\" | \"low\" | \"nominal\" | \"high\", and per-sensor "
                          "sigmas attitude, gyro, gyro_bias, encoder, joint_rate, base_position, base_velocity)"}


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file, and check it against its model's file when codegen/models has it;
    warns (InputWarning) for an empty file and for values outside their key's usual range."""
    data = read_toml(path, ScenarioError, "scenario")
    scenario = scenario_from_dict(data, where=str(path))
    notes = [] if data else ["no keys (an empty file): every key takes its default (docs/inputs.md)"]
    for note in notes + unusual(scenario, Scenario):
        warnings.warn(InputWarning(f"{path}: {note}"), stacklevel=2)
    model_file = MODELS_DIR / f"{scenario.model}.toml"
    if model_file.is_file():
        check_model(scenario, load_model(model_file), where=str(path))
    return scenario


def scenario_from_dict(data: dict, where: str = "<scenario>") -> Scenario:
    """Validate plain data with the layout of a scenario file."""
    for name in _REMOVED.keys() & (data if isinstance(data, dict) else {}):
        raise ScenarioError(f"{where}: {name}: {_REMOVED[name]}")
    return validate(Scenario, data, ScenarioError, where)


def check_model(scenario: Scenario, spec: ModelSpec, where: str = "scenario") -> None:
    """What depends on the model: one joint rate per joint, amplitudes and harmonics for every joint or one per
    joint, a capture pose and home inside the limits, a locked joint that exists, a plausible truth."""
    rates, lock = scenario.capture.joint_rates, scenario.faults.joint_lock
    if rates is not None and len(rates) != spec.n:
        raise ScenarioError(f"{where}: capture.joint_rates: model {spec.name} has {spec.n} joints, got {len(rates)} "
                            "rates")
    if lock is not None and lock[0] > spec.n:
        raise ScenarioError(f"{where}: faults.joint_lock: joint {int(lock[0])} does not exist (model {spec.name} "
                            f"has {spec.n})")
    limits = [body.limits for body in spec.bodies[1:]]
    joint_poses(scenario, np.array([lim.lower for lim in limits]), np.array([lim.upper for lim in limits]), where)
    for name in ("amplitude", "harmonics"):
        values = getattr(scenario.controller, name)
        if values is not None and not isinstance(values, (int, float)) and len(values) not in (1, spec.n):
            raise ScenarioError(f"{where}: controller.{name}: one number or {spec.n} (one per joint of model "
                                f"{spec.name}), got {len(values)}")
    for name in ("fourier_sin", "fourier_cos"):
        fourier_coefficients(getattr(scenario.controller, name), spec.n, name, where)
    truth_parameters(scenario, spec.h_true, where)


def fourier_coefficients(rows, n: int, name: str, where: str = "scenario") -> np.ndarray:
    """A Fourier coefficient key ([controller] fourier_sin or fourier_cos) as n x FOURIER_TERMS, rows padded with
    zeros; zeros for none; ScenarioError for another count of rows or a row of more than FOURIER_TERMS."""
    out = np.zeros((n, FOURIER_TERMS))
    if rows is None:
        return out
    if len(rows) != n:
        raise ScenarioError(f"{where}: controller.{name}: one list per joint of the model ({n}), got {len(rows)}")
    for i, row in enumerate(rows):
        if len(row) > FOURIER_TERMS:
            raise ScenarioError(f"{where}: controller.{name}: joint {i + 1} has {len(row)} coefficients, at most "
                                f"FOURIER_TERMS = {FOURIER_TERMS}")
        out[i, :len(row)] = row
    return out


def joint_poses(scenario: Scenario, lower: np.ndarray, upper: np.ndarray, where: str = "scenario"
                ) -> tuple[np.ndarray, np.ndarray]:
    """(theta_home, theta_capture) of the run for a model with these position limits: the given ones, checked
    (one per joint, inside [lower, upper]: ScenarioError naming the joint), or the defaults (ControllerConfig,
    Capture)."""
    n = len(lower)
    home_given, capture = scenario.controller.theta_home, scenario.capture.theta
    if home_given is None:
        bounded = np.isfinite(lower) & np.isfinite(upper)
        middle = 0.5 * np.where(bounded, lower, 0.0) + 0.5 * np.where(bounded, upper, 0.0)
        home = np.where((lower == -upper) | ~bounded, 0.0, middle)
    else:
        if len(home_given) not in (1, n):
            raise ScenarioError(f"{where}: controller.theta_home: one number or {n} (one per joint), got "
                                f"{len(home_given)}")
        home = np.broadcast_to(np.asarray(home_given, dtype=float), n).copy()
    if capture is not None and len(capture) != n:
        raise ScenarioError(f"{where}: capture.theta: the model has {n} joints, got {len(capture)} angles")
    pose = home.copy() if capture is None else np.array(capture, dtype=float)
    for name, values in (("controller.theta_home", home), ("capture.theta", pose)):
        outside = np.flatnonzero((values < lower) | (values > upper))
        if outside.size:
            i = int(outside[0])
            raise ScenarioError(f"{where}: {name}[{i}]: joint {i + 1} at {values[i]:.6g} rad is outside its position "
                                f"limits [{lower[i]:.6g}, {upper[i]:.6g}] rad")
    return home, pose


def truth_parameters(scenario: Scenario, h_model, where: str = "scenario") -> np.ndarray:
    """h* of the run: the model file's values with the scenario's [truth] overrides, physically checked (the
    rules of the model's bodies, codegen.spec.body_problem)."""
    truth = scenario.truth
    mass = truth.mass if truth.mass is not None else 1.0 / h_model[0]
    com = truth.com if truth.com is not None else tuple(h_model[1:4])
    entries = truth.inertia if truth.inertia is not None else tuple(h_model[4:10])
    inertia = inertia_from_parameters(np.r_[0.0, 0.0, 0.0, 0.0, entries])
    problem = body_problem(mass, inertia, {"com": com})
    if problem:
        given = [name for name in ("mass", "com", "inertia") if getattr(truth, name) is not None]
        rest = [name for name in ("mass", "com", "inertia") if name not in given]
        name = problem[0] if problem[0] in given or not given else given[0]
        note = f" ({', '.join(rest)} from the model file)" if given and rest else ""
        raise ScenarioError(f"{where}: truth.{name}: {problem[1]}{note}")
    return parameters_from_body(mass, com, inertia)
