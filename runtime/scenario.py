"""Scenario file (TOML) -> frozen, validated `Scenario`: what one simulation run does.

Every key has a default (the paper's setting, Section 5 and Eq. 35-37); a file only names what it changes.
Refusals raise ScenarioError naming the file and the key, e.g. `paper.toml: estimator.law: ...`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen.spec import check_inertia, check_mass, inertia_from_parameters, parameters_from_body, read_toml
from runtime.errors import ModelError, ScenarioError


@dataclass(frozen=True)
class Truth:
    """The true last-body parameters; None takes the model file's value."""

    mass: float | None = None                      # kg
    com: tuple[float, float, float] | None = None  # a_n, m, frame n
    inertia: tuple[float, ...] | None = None       # xx, xy, xz, yy, yz, zz, kg m^2, about the CoM


@dataclass(frozen=True)
class Measurement:
    """Gaussian noise (standard deviations) added to what the estimator and controller see."""

    state_noise: float = 0.0   # on qb (renormalized), theta, nu (SI units)
    accel_noise: float = 0.0   # on dnu (m/s^2, rad/s^2)


@dataclass(frozen=True)
class EstimatorConfig:
    """Concurrent learning, Eq. (8)-(18), and its open choices (see runtime/estimator.py)."""

    law: str = "concurrent"          # "concurrent" (Eq. 8) or "gradient" (Eq. 7, instantaneous data only)
    initial: float = 0.8             # initial estimate = initial * truth, elementwise
    stack: str = "fifo"              # "fifo" or "max_min_eig"
    capacity: int = 20               # history-stack size
    select: str = "farthest"         # which p points: "farthest" (largest Eq. 13 distance) or "recent"
    gamma: float = 1.0               # Gamma = gamma * E10 (Eq. 35)
    xi1: float = 0.01                # Eq. (13)
    xi2_threshold: float = 0.001     # Eq. (14): p = p_high if xi2 > threshold else p_low
    xi2_norm: str = "absolute"       # "absolute": ||Psi h - z|| as Eq. (14) reads; "relative": divided by ||z||
    p_high: int = 20
    p_low: int = 1
    scaling: bool = True             # parameter scaling Eq. (15)-(18)


@dataclass(frozen=True)
class ControllerConfig:
    """Adaptive reactionless control Eq. (19)-(33) with the gains of Eq. (35)-(37)."""

    prioritization: str = "pinv"     # "pinv" (Eq. 32-33) or "qp" (bounded QP, runtime/qp.py)
    joint_feedback: bool = True      # false: the null-space task is the reference acceleration alone (Figs. 9-10)
    k_o1: float = 5.0
    k_o2: float = 10.0
    k_theta1: float = 5.0
    k_theta2: float = 10.0
    xi3: float = 1e-5
    xi4: float = 0.1
    amplitude: float = math.pi / 4   # theta_i^d = amplitude sin(2 pi t / T_i) (rad)
    period: float = 100.0            # T_i = period / i (s)
    sigma_min: float = 1e-2          # Hbmo singular value below which the pseudoinverse is damped (kg m^2)
    inv_mass_floor: float = 1e-4     # 1/m used by the controller is at least this (1/kg)
    qp_slack_weight: float = 1e5     # weight of the L1 slack on the attitude task (units of 1/b)
    qp_max_iter: int = 50            # Clarabel iteration limit; beyond it the step falls back to "pinv"
    qp_braking: float = 0.5          # braking curve deceleration, as a fraction of the acceleration limit


@dataclass(frozen=True)
class Scenario:
    model: str = "paper6dof"
    duration: float = 200.0          # s
    dt: float = 0.01                 # s, control and estimation step
    seed: int = 0
    drive: str = "acceleration"      # plant input: "acceleration" (ZOH joint accelerations) or "torque"
    truth: Truth = field(default_factory=Truth)
    measurement: Measurement = field(default_factory=Measurement)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self):
        _validate(self)

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def replace(self, **changes) -> "Scenario":
        """A copy with top-level fields or sections changed: replace(estimator={"law": "gradient"})."""
        values = {}
        for key, value in changes.items():
            current = getattr(self, key)
            values[key] = dataclasses.replace(current, **value) if isinstance(value, dict) else value
        return dataclasses.replace(self, **values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_CHOICES = {
    "drive": ("acceleration", "torque"),
    "estimator.law": ("concurrent", "gradient"),
    "estimator.stack": ("fifo", "max_min_eig"),
    "estimator.select": ("farthest", "recent"),
    "estimator.xi2_norm": ("relative", "absolute"),
    "controller.prioritization": ("pinv", "qp"),
}
_POSITIVE = {"duration", "dt", "estimator.capacity", "estimator.gamma", "estimator.p_high", "estimator.p_low",
             "controller.k_o1", "controller.k_o2", "controller.k_theta1", "controller.k_theta2", "controller.xi3",
             "controller.xi4", "controller.period", "controller.sigma_min", "controller.inv_mass_floor",
             "controller.qp_slack_weight", "controller.qp_max_iter", "controller.qp_braking",
             "truth.mass"}
_AT_MOST_ONE = {"controller.qp_braking"}    # a fraction of the acceleration limit
_NON_NEGATIVE = {"seed", "estimator.xi1", "estimator.xi2_threshold", "measurement.state_noise", "measurement.accel_noise",
                 "controller.amplitude", "estimator.initial"}
_LENGTHS = {"truth.com": 3, "truth.inertia": 6}


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    return scenario_from_dict(read_toml(path, ScenarioError, "scenario"), where=str(path))


def scenario_from_dict(data: dict, where: str = "<scenario>") -> Scenario:
    """Validate plain data with the layout of a scenario file."""
    return _build(Scenario, data, where, prefix="")


def _build(cls, data: dict, where: str, prefix: str):
    if not isinstance(data, dict):
        raise ScenarioError(f"{where}: {prefix.rstrip('.') or 'scenario'} must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ScenarioError(f"{where}: unknown key(s) {[prefix + k for k in unknown]}; "
                            f"allowed in {prefix.rstrip('.') or 'the top level'}: {sorted(fields)}")
    values = {}
    for name, value in data.items():
        key = prefix + name
        default = fields[name].default if fields[name].default is not dataclasses.MISSING \
            else fields[name].default_factory()
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, where, prefix=f"{key}.")
        else:
            values[name] = _value(key, value, default, where)
    return cls(**values)


def _value(key: str, value, default, where: str):
    if key in _LENGTHS:
        if not isinstance(value, list) or len(value) != _LENGTHS[key] or not all(_is_number(v) for v in value):
            raise ScenarioError(f"{where}: {key}: must be a list of {_LENGTHS[key]} numbers, got {value!r}")
        return tuple(float(v) for v in value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: {key}: must be true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str) or (key in _CHOICES and value not in _CHOICES[key]):
            choices = f"one of {list(_CHOICES[key])}" if key in _CHOICES else "a string"
            raise ScenarioError(f"{where}: {key}: must be {choices}, got {value!r}")
        return value
    if isinstance(default, int) or key in ("seed",):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: {key}: must be an integer, got {value!r}")
        _check_sign(key, value, where)
        return value
    if not _is_number(value) or not math.isfinite(value):
        raise ScenarioError(f"{where}: {key}: must be a finite number, got {value!r}")
    _check_sign(key, value, where)
    return float(value)


def _check_sign(key: str, value, where: str) -> None:
    if key in _POSITIVE and not value > 0:
        raise ScenarioError(f"{where}: {key}: must be positive, got {value}")
    if key in _AT_MOST_ONE and value > 1:
        raise ScenarioError(f"{where}: {key}: must be at most 1, got {value}")
    if key in _NON_NEGATIVE and not value >= 0:
        raise ScenarioError(f"{where}: {key}: must not be negative, got {value}")


def _validate(scenario: Scenario, where: str = "scenario") -> None:
    """Every field's type, choice and sign (however the Scenario was made), and the checks across fields."""
    for f in dataclasses.fields(scenario):
        value = getattr(scenario, f.name)
        if dataclasses.is_dataclass(value):
            for g in dataclasses.fields(value):
                item = getattr(value, g.name)
                if item is not None:
                    _value(f"{f.name}.{g.name}", list(item) if isinstance(item, tuple) else item, g.default, where)
        else:
            _value(f.name, value, f.default, where)
    steps = round(scenario.duration / scenario.dt)
    if steps < 1 or abs(steps * scenario.dt - scenario.duration) > 1e-9 * scenario.duration:
        raise ScenarioError(f"{where}: duration: must be a whole number (>= 1) of steps dt = {scenario.dt}, "
                            f"got {scenario.duration}")
    if scenario.estimator.p_low > scenario.estimator.p_high:
        raise ScenarioError(f"{where}: estimator.p_low: must not exceed estimator.p_high "
                            f"({scenario.estimator.p_low} > {scenario.estimator.p_high})")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def truth_parameters(scenario: Scenario, h_model) -> np.ndarray:
    """h* of the run: the model file's values with the scenario's [truth] overrides, physically checked."""
    truth = scenario.truth
    try:
        mass = check_mass(truth.mass, "truth.mass") if truth.mass is not None else 1.0 / h_model[0]
        com = truth.com if truth.com is not None else tuple(h_model[1:4])
        entries = truth.inertia if truth.inertia is not None else tuple(h_model[4:10])
        inertia = check_inertia(inertia_from_parameters(np.r_[0, 0, 0, 0, entries]).tolist(), "truth.inertia")
    except ModelError as err:
        raise ScenarioError(str(err)) from None
    return parameters_from_body(mass, com, inertia)
