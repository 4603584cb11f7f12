"""`spacecl campaign`: Monte Carlo runs of one base scenario over drawn targets, initial guesses, sensor presets
and capture rates, crossed with factors (prioritization, QP solver, stack rule, estimator form and law).

This module holds the campaign file: its schema (`CampaignFile` and its tables), `load_campaign`, and the
`Campaign` it gives, with each run's draw and scenario. Run i's draw comes from (campaign seed, i) alone: numpy
SeedSequence(seed, spawn_key=(i, k)), stream k (noise seed, target, ...) of the i-th child of the campaign's
sequence. Every combination of factor levels of run i shares that draw (target, initial guess, sensors, capture
rate and noise seed), so comparisons between levels are paired. The runs themselves: `runtime/campaign.py`; their
statistics and the report: `runtime/campaign_report.py`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import model_validator

from spacecl.codegen.schema import FieldError, Int, Real, Text, key, read_toml, table, validate, vector
from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import MASS_RANGE, body_problem
from spacecl.runtime.scenario import (MAX_RATE, SENSOR_PRESETS, ControllerConfig, EstimatorConfig, Scenario, check_model,
                              load_scenario, scenario_from_dict)
from spacecl.errors import ScenarioError
from spacecl.paths import MODELS_DIR

MAX_RUNS = 10**6
_LEVELS = {name: cls.__pydantic_fields__[name].annotation for cls, names in
           ((ControllerConfig, ("prioritization", "qp_solver")), (EstimatorConfig, ("stack", "form", "law")))
           for name in names}
STREAMS = ("noise", "target", "initial", "sensors", "base_rate", "linear_momentum")   # a draw's streams, in order
MAX_MOMENTUM = 1e3      # N s: the largest linear momentum a campaign draws (a scenario takes up to 1e6)
FACTOR_KEYS = {"prioritization": "controller", "qp_solver": "controller", "stack": "estimator",
               "form": "estimator", "law": "estimator"}    # factor -> its scenario section


def _ordered(loc: tuple, pair) -> None:
    """Refuse a [low, high] range with low > high."""
    if pair is not None and pair[0] > pair[1]:
        raise FieldError(loc, f"must be [low, high] with low <= high, got {list(pair)}")


@table(ScenarioError, "targets")
class Targets:
    """[targets]: the captured body of each run (the scenario's truth), drawn once per run index."""

    mass: vector(2, ge=MASS_RANGE[0], le=MASS_RANGE[1]) = key(..., "kg", "[low, high]: mass, uniform")
    com_low: vector(3) = key(..., "m", "lower corner of the box the CoM a_n (joint n -> CoM, frame n) is uniform in")
    com_high: vector(3) = key(..., "m", "upper corner of that box")
    principal_moments: vector(2, gt=0) = key(
        ..., "kg m^2", "[low, high]: principal moments about the CoM, each uniform, the three redrawn until they "
                       "satisfy the triangle inequality; principal axes: a uniformly random rotation")

    @model_validator(mode="after")
    def _consistent(self):
        _ordered(("mass",), self.mass)
        _ordered(("principal_moments",), self.principal_moments)
        if any(low > high for low, high in zip(self.com_low, self.com_high)):
            raise FieldError(("com_high",), f"must be >= com_low in every axis, got {list(self.com_high)}")
        corner = [max(abs(a), abs(b)) for a, b in zip(self.com_low, self.com_high)]
        for mass, moment in ((self.mass[1], self.principal_moments[0]), (self.mass[0], self.principal_moments[1])):
            problem = body_problem(mass, np.eye(3) * moment, {"com": corner})   # the extreme bodies of the ranges
            if problem:
                name = "com_high" if problem[0] == "com" else "principal_moments"
                raise FieldError((name,), f"the range allows a body that is not physical ({mass:g} kg, moments "
                                          f"{moment:g} kg m^2, CoM {corner} m): {problem[1]}")
        return self


@table(ScenarioError, "draws")
class Draws:
    """[draws]: what else each run draws (a key left out keeps the base scenario's value)."""

    initial: vector(2, gt=0, le=10.0) | None = key(None, "1", "[low, high]: initial estimate factor, uniform")
    sensors: tuple[Literal[tuple(SENSOR_PRESETS)], ...] | None = key(
        None, "", "sensor presets, one chosen uniformly per run")
    base_rate: vector(2, ge=0, le=MAX_RATE) | None = key(
        None, "rad/s", "[low, high]: capture base angular rate, magnitude uniform, direction uniform on the sphere")
    linear_momentum: vector(2, ge=0, le=MAX_MOMENTUM) | None = key(
        None, "N s", "[low, high]: capture linear momentum P, magnitude uniform, direction uniform on the sphere")

    @model_validator(mode="after")
    def _consistent(self):
        _ordered(("initial",), self.initial)
        _ordered(("base_rate",), self.base_rate)
        _ordered(("linear_momentum",), self.linear_momentum)
        if self.sensors is not None and not self.sensors:
            raise FieldError(("sensors",), "must name at least one preset")
        return self


@table(ScenarioError, "factors")
class Factors:
    """[factors]: levels crossed with every draw (each run index runs once per combination)."""

    prioritization: tuple[_LEVELS["prioritization"], ...] = key((), "", "controller.prioritization levels")
    qp_solver: tuple[_LEVELS["qp_solver"], ...] = key((), "", "controller.qp_solver levels")
    stack: tuple[_LEVELS["stack"], ...] = key((), "", "estimator.stack levels")
    form: tuple[_LEVELS["form"], ...] = key((), "", "estimator.form levels")
    law: tuple[_LEVELS["law"], ...] = key((), "", "estimator.law levels")

    @model_validator(mode="after")
    def _unique(self):
        for name in FACTOR_KEYS:
            levels = getattr(self, name)
            if len(set(levels)) != len(levels):
                raise FieldError((name,), f"repeats a level: {list(levels)}")
        return self


@table(ScenarioError)
class CampaignFile:
    """The top level of a campaign file."""

    base: Text | dict[str, Any] = key(..., "", "the base scenario: a file (relative to the campaign file) or an "
                                               "inline table of scenario keys")
    runs: Int = key(..., "", "draws (run indices 0 .. runs-1); each runs once per combination of factor levels",
                    ge=1, le=MAX_RUNS)
    seed: Int = key(0, "", "campaign seed: run i draws from the children of SeedSequence(seed, spawn_key=(i,))",
                    ge=0)
    duration: Real | None = key(None, "s", "every run's duration (none: the base scenario's)", gt=0)
    attitude_bound_deg: Real = key(0.05, "deg", "success: base attitude max after 10 s below this", gt=0)
    worst: Int = key(5, "", "worst runs listed per cell in the report", ge=0, le=1000)
    targets: Targets | None = None
    draws: Draws = field(default_factory=Draws)
    factors: Factors = field(default_factory=Factors)


@dataclass(frozen=True)
class Draw:
    """What run i draws: the target (mass kg, CoM m, principal moments kg m^2, inertia entries xx, xy, xz, yy,
    yz, zz kg m^2), the initial estimate factor, the sensor preset, the capture base rate (rad/s, inertial) and
    the sensor-noise seed; None keeps the base scenario's value."""

    index: int
    seed: int
    mass: float | None = None
    com: tuple | None = None
    moments: tuple | None = None
    inertia: tuple | None = None
    initial: float | None = None
    sensors: str | None = None
    base_rate: tuple | None = None
    linear_momentum: tuple | None = None


@dataclass(frozen=True)
class Campaign:
    """A validated campaign: its file's content and the base scenario (with the campaign's duration)."""

    spec: CampaignFile
    base: Scenario
    source: str = "<campaign>"

    @property
    def factors(self) -> dict[str, tuple]:
        """The crossed factors in declaration order, name -> levels."""
        return {name: getattr(self.spec.factors, name) for name in FACTOR_KEYS if getattr(self.spec.factors, name)}

    def cells(self) -> list[tuple]:
        """Every combination of factor levels (one empty tuple when nothing is crossed)."""
        return list(itertools.product(*self.factors.values()))

    def runs(self) -> list[tuple[int, tuple]]:
        """Every (index, levels) of the campaign."""
        return [(i, levels) for i in range(self.spec.runs) for levels in self.cells()]

    def draw(self, index: int) -> Draw:
        """Run `index`'s draw, from (campaign seed, index) alone: each quantity from its own stream, the child
        STREAMS.index(name) of the index's child of the campaign seed (a table added to the file leaves the
        other quantities' draws as they were)."""
        def rng(name: str) -> np.random.Generator:
            return np.random.default_rng(np.random.SeedSequence(self.spec.seed, spawn_key=(index, STREAMS.index(name))))
        values: dict = {"index": index, "seed": int(rng("noise").integers(2**31))}
        targets, draws = self.spec.targets, self.spec.draws
        if targets is not None:
            target = rng("target")
            values["mass"] = float(target.uniform(*targets.mass))
            values["com"] = tuple(float(v) for v in target.uniform(targets.com_low, targets.com_high))
            values["moments"], values["inertia"] = draw_inertia(target, targets.principal_moments)
        if draws.initial is not None:
            values["initial"] = float(rng("initial").uniform(*draws.initial))
        if draws.sensors is not None:
            values["sensors"] = draws.sensors[int(rng("sensors").integers(len(draws.sensors)))]
        if draws.base_rate is not None:
            rate = rng("base_rate")
            values["base_rate"] = tuple(float(v) for v in rate.uniform(*draws.base_rate) * _unit_vector(rate))
        if draws.linear_momentum is not None:
            momentum = rng("linear_momentum")
            values["linear_momentum"] = tuple(float(v) for v in
                                              momentum.uniform(*draws.linear_momentum) * _unit_vector(momentum))
        return Draw(**values)

    def scenario(self, index: int, levels: tuple) -> Scenario:
        """The full scenario of run (index, levels)."""
        d = self.draw(index)
        changes: dict = {"seed": d.seed, "controller": {}, "estimator": {}}
        if d.mass is not None:
            changes["truth"] = {"mass": d.mass, "com": d.com, "inertia": d.inertia}
        if d.initial is not None:
            changes["estimator"]["initial"] = d.initial
        if d.sensors is not None:
            changes["sensors"] = {"preset": d.sensors}
        capture = {key: value for key, value in (("base_angular_velocity", d.base_rate),
                                                  ("linear_momentum", d.linear_momentum)) if value is not None}
        if capture:
            changes["capture"] = capture
        for (name, _), level in zip(self.factors.items(), levels):
            changes[FACTOR_KEYS[name]][name] = level
        return self.base.replace(**changes)

    def to_dict(self) -> dict:
        """The campaign as plain data, with the base scenario resolved (what a resumed campaign must match)."""
        return {**dataclasses.asdict(self.spec), "base": self.base.to_dict()}


def run_name(index: int, levels: tuple) -> str:
    """The run's file name: 0007-qp (index, then the factor levels)."""
    return "-".join((f"{index:04d}", *levels))


def draw_inertia(rng: np.random.Generator, moments_range) -> tuple[tuple, tuple]:
    """Principal moments uniform in `moments_range`, redrawn until they satisfy the triangle inequality, on
    uniformly random principal axes: (sorted moments, inertia entries xx, xy, xz, yy, yz, zz)."""
    while True:
        moments = np.sort(rng.uniform(*moments_range, size=3))
        if moments[2] < moments[0] + moments[1]:
            break
    rotation = _rotation(rng)
    tensor = rotation @ np.diag(moments) @ rotation.T
    tensor = (tensor + tensor.T) / 2
    return tuple(float(v) for v in moments), tuple(float(tensor[r, c]) for r, c in
                                                   ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation: a normalized Gaussian quaternion."""
    w, x, y, z = rng.standard_normal(4)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def load_campaign(path: str | Path, runs: int | None = None, duration: float | None = None) -> Campaign:
    """Read and validate a campaign file (ScenarioError naming the file and the key); `runs` and `duration`
    override the file's."""
    path = Path(path)
    data = read_toml(path, ScenarioError, "campaign")
    data = {**data, **({"runs": runs} if runs is not None else {}),
            **({"duration": duration} if duration is not None else {})}
    spec = validate(CampaignFile, data, ScenarioError, str(path))
    if isinstance(spec.base, str):
        base = load_scenario(path.parent / spec.base)
    else:
        base = scenario_from_dict(spec.base, where=f"{path}: base")
        if (MODELS_DIR / f"{base.model}.toml").is_file():
            check_model(base, load_model(MODELS_DIR / f"{base.model}.toml"), where=f"{path}: base")
    if spec.duration is not None:
        try:
            base = base.replace(duration=spec.duration)
        except ScenarioError as err:
            raise ScenarioError(f"{path}: duration: {err}") from None
    return Campaign(spec, base, str(path))
