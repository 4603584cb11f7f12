"""Shared fixtures: model specs, their symbolic models, compiled runtime models and random states."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from spacecl.codegen import emit
from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import ModelSpec, model_from_dict
from spacecl.codegen.symbolic import SymbolicModel, build
from spacecl.runtime.model import Model
from spacecl.runtime.scenario import load_scenario
from spacecl.runtime import loop_library
from spacecl import paths

TESTS = Path(__file__).resolve().parent
# The paper's run: noise-free sensors, exact plant accelerations, derivative form, concurrent learning (FIFO)
PAPER = load_scenario(paths.SCENARIOS_DIR / "paper_80pct.toml")
PAPER_TOML = paths.MODELS_DIR / "paper6dof.toml"
ARM3_TOML = TESTS / "models" / "arm3.toml"


@pytest.fixture(scope="session")
def paper_spec() -> ModelSpec:
    return load_model(PAPER_TOML)


@pytest.fixture(scope="session")
def arm3_spec() -> ModelSpec:
    return load_model(ARM3_TOML)


@pytest.fixture(scope="session", params=["paper6dof", "arm3"])
def any_spec(request, paper_spec, arm3_spec) -> ModelSpec:
    """Every test using this runs on the paper model and on the 3-joint arm (the builder is general in n)."""
    return {"paper6dof": paper_spec, "arm3": arm3_spec}[request.param]


_SYMBOLIC: dict[str, SymbolicModel] = {}


def symbolic_model(spec: ModelSpec) -> SymbolicModel:
    """The CasADi model of a spec, built once per session."""
    if spec.name not in _SYMBOLIC:
        _SYMBOLIC[spec.name] = build(spec)
    return _SYMBOLIC[spec.name]


@pytest.fixture(scope="session")
def paper_model() -> Model:
    """The committed generated/paper6dof, compiled into a per-session cache."""
    return Model.load("paper6dof")


@pytest.fixture(scope="session")
def arm3_generated(tmp_path_factory) -> Path:
    """generated/ for the 3-joint arm, written to a temporary folder."""
    out = tmp_path_factory.mktemp("generated")
    emit.write(load_model(ARM3_TOML), emit.source_label(ARM3_TOML), out)
    return out


@pytest.fixture(scope="session")
def arm3_model(arm3_generated) -> Model:
    return Model.load("arm3", generated_dir=arm3_generated)


def runtime_model(spec: ModelSpec, request) -> Model:
    """The compiled runtime model of `spec` (paper6dof or arm3)."""
    return request.getfixturevalue("paper_model" if spec.name == "paper6dof" else "arm3_model")


def random_state(rng: np.random.Generator, n: int, zero_momentum_mass_matrix=None):
    """(qb, theta, nu): a random pose with a unit quaternion, r0 away from the origin, moderate rates.

    With `zero_momentum_mass_matrix` (a function (qb, theta) -> H) the base velocity is shifted so that
    the total linear momentum P = H[0:3] nu is zero, as the identification model requires.
    """
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    qb = np.concatenate([rng.normal(scale=0.5, size=3), quat])
    theta = rng.uniform(-1.0, 1.0, size=n)
    nu = rng.normal(scale=0.3, size=6 + n)
    if zero_momentum_mass_matrix is not None:
        H = zero_momentum_mass_matrix(qb, theta)
        nu[0:3] -= H[0:3] @ nu / H[0, 0]
    return qb, theta, nu


def chain_dict(spec: ModelSpec) -> dict:
    """A spec as the plain chain dict the independent references take."""
    bodies = spec.bodies
    chain = {"mass": np.array([b.mass for b in bodies]), "a": np.array([b.a for b in bodies]),
             "b": np.array([b.b if i < spec.n else (0.0, 0.0, 0.0) for i, b in enumerate(bodies)]),
             "inertia": np.array([b.inertia for b in bodies]), "axis": np.array([b.axis for b in bodies[1:]])}
    if any(b.rotation is not None for b in bodies):
        chain["rotation"] = np.array([np.eye(3) if b.rotation is None else b.rotation for b in bodies[1:]])
    return chain


def spec_from_chain(chain: dict, name: str, limits=(1.0, 1.0, 1.0)) -> ModelSpec:
    """A ModelSpec from a plain chain dict (the last body carries the unknown parameters)."""
    bodies = []
    for i, mass in enumerate(chain["mass"]):
        body = {"name": f"body{i}", "mass": float(mass), "b": [float(v) for v in chain["b"][i]],
                "inertia": np.asarray(chain["inertia"][i], dtype=float).tolist()}
        if i > 0:
            body.update(a=[float(v) for v in chain["a"][i]], axis=[float(v) for v in chain["axis"][i - 1]])
        bodies.append(body)
    return model_from_dict({"name": name, "unknown_body": f"body{len(bodies) - 1}", "bodies": bodies,
                            "joint_limits": dict(zip(("position", "rate", "acceleration"), limits))})


def relative_error(ours: np.ndarray, theirs: np.ndarray) -> float:
    """Normwise relative error; NaN entries (a step's "not defined yet" outputs) must be NaN in both, else inf."""
    ours, theirs = np.asarray(ours, dtype=float), np.asarray(theirs, dtype=float)
    nan = np.isnan(theirs)
    if not np.array_equal(nan, np.isnan(ours)):
        return math.inf
    ours, theirs = ours[~nan], theirs[~nan]
    return float(np.linalg.norm(ours - theirs) / max(np.linalg.norm(theirs), 1e-300))


def interrupt_plant(monkeypatch, after: int) -> dict:
    """Ctrl-C (KeyboardInterrupt) in the plant's step after `after` steps; the returned counter can be reset
    (`calls["n"] = 0`) to interrupt a second run."""
    from spacecl.runtime import plant
    step, calls = plant.Plant.step, {"n": 0}

    def interrupted(self, u):
        calls["n"] += 1
        if calls["n"] > after:
            raise KeyboardInterrupt
        return step(self, u)
    monkeypatch.setattr(plant.Plant, "step", interrupted)
    return calls


def interrupt_loop(monkeypatch, after: int) -> dict:
    """Ctrl-C (KeyboardInterrupt) between two calls of the in-process C loop, after `after` rows (its pieces made
    `after` rows long); the returned counter can be reset (`calls["n"] = 0`) to interrupt a second run."""
    from spacecl.runtime import engine
    rows, calls = loop_library.LoopLibrary.rows, {"n": 0}

    def interrupted(self, count, out, errors):
        calls["n"] += 1
        if calls["n"] > 1:
            raise KeyboardInterrupt
        return rows(self, count, out, errors)
    monkeypatch.setattr(engine, "PIECE_ROWS", after)
    monkeypatch.setattr(loop_library.LoopLibrary, "rows", interrupted)
    return calls


CLOCKS = ("controller_us", "estimator_us", "plant_us")      # each loop's own clock
TIMING = ("controller_step_us_median", "controller_step_us_p99", "time_share", "wall_time_s", "engine", "loop")


def assert_same_run(ours, theirs, not_logged=CLOCKS, not_summarized=()) -> None:
    """Two results of one run by two loops: every series channel but `not_logged` equal to the last bit, and every
    summary entry but the timings and `not_summarized` (NaN equal to NaN: compared as JSON)."""
    assert ours.series.keys() == theirs.series.keys()
    for name in theirs.series:
        if name not in not_logged:
            assert np.array_equal(ours.series[name], theirs.series[name], equal_nan=True), name
    keys = (set(ours.summary) | set(theirs.summary)) - set(TIMING) - set(not_summarized)
    for key in sorted(keys):
        assert json.dumps(ours.summary.get(key, "absent"), sort_keys=True) == json.dumps(
            theirs.summary.get(key, "absent"), sort_keys=True), key


def with_limits(model: Model, lower, upper) -> Model:
    """The model with other position limits (the controller takes them as parameters: no new library)."""
    import dataclasses
    from spacecl.runtime.model import JointLimits
    lim = model.limits
    return dataclasses.replace(model, limits=JointLimits(np.asarray(lower, float), np.asarray(upper, float),
                                                         lim.rate, lim.acceleration, lim.effort))
