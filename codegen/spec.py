"""Model file (TOML) -> frozen, physically validated `ModelSpec`.

The file format mirrors the shared MODEL.md: body 0 is the free-floating base, body i (1..n) hangs from
body i-1 by revolute joint i. Per body: `mass` (kg), `a` (joint i -> CoM i, frame i, m), `b` (CoM i ->
joint i+1, frame i, m), `inertia` (3x3, kg m^2, about the CoM, frame i) and, for links, `axis` (unit
vector in frame i) and optional per-joint `limits`. The top level names the `unknown_body` whose
parameters h = [1/m, a_x, a_y, a_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz] are identified; the values in
the file are the truth h*.

Every refusal raises `ModelError` naming the file, the body and the field.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spacecl.errors import ModelError

PARAMETER_NAMES = ("inv_mass", "a_x", "a_y", "a_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz")
PARAMETER_UNITS = ("1/kg", "m", "m", "m", "kg m^2", "kg m^2", "kg m^2", "kg m^2", "kg m^2", "kg m^2")
# Upper-triangle order of the six inertia entries in h, as (row, column) of the tensor.
INERTIA_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

_TOP_KEYS = {"name", "description", "unknown_body", "joint_limits", "bodies"}
_BODY_KEYS = {"name", "mass", "a", "b", "inertia", "axis", "limits"}
_LIMIT_KEYS = {"position", "rate", "acceleration"}
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_AXIS_TOL = 1e-9          # |norm(axis) - 1|
_SYMMETRY_TOL = 1e-12     # relative to the largest entry
_EIGEN_TOL = 1e-12        # relative to the trace, for positive definiteness and the triangle inequality


@dataclass(frozen=True)
class JointLimits:
    """Symmetric joint limits: |theta| <= position (rad), |dtheta| <= rate (rad/s), |ddtheta| <= acceleration (rad/s^2)."""

    position: float
    rate: float
    acceleration: float


@dataclass(frozen=True)
class Body:
    """One rigid body; `axis` and `limits` are None for the base."""

    name: str
    mass: float
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], ...]
    axis: tuple[float, float, float] | None
    limits: JointLimits | None


@dataclass(frozen=True)
class ModelSpec:
    """An immutable, validated model: bodies[0] is the base, bodies[n] carries the unknown parameters."""

    name: str
    description: str
    bodies: tuple[Body, ...]

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.bodies) - 1

    @property
    def unknown(self) -> Body:
        """The body whose parameters are identified (always the last one)."""
        return self.bodies[-1]

    @property
    def h_true(self) -> np.ndarray:
        """h* of the unknown body, shape (10,)."""
        body = self.unknown
        return parameters_from_body(body.mass, body.a, body.inertia)

    def to_dict(self) -> dict:
        """Plain data (the input of the model hash and of the manifest)."""
        def body_dict(body: Body) -> dict:
            out = {"name": body.name, "mass": body.mass, "a": list(body.a), "b": list(body.b),
                   "inertia": [list(row) for row in body.inertia]}
            if body.axis is not None:
                out["axis"] = list(body.axis)
                out["limits"] = vars(body.limits).copy()
            return out
        return {"name": self.name, "description": self.description, "unknown_body": self.unknown.name,
                "bodies": [body_dict(b) for b in self.bodies]}

    @property
    def model_hash(self) -> str:
        """sha256 of the canonical JSON of `to_dict()` (comments and layout of the file do not count)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def parameters_from_body(mass: float, com, inertia) -> np.ndarray:
    """h = [1/m, a (3), I_xx, I_xy, I_xz, I_yy, I_yz, I_zz] from a mass, a CoM offset and a 3x3 tensor."""
    inertia = np.asarray(inertia, dtype=float)
    return np.array([1.0 / mass, *com, *(inertia[r, c] for r, c in INERTIA_ENTRIES)], dtype=float)


def inertia_from_parameters(h) -> np.ndarray:
    """The symmetric 3x3 tensor held in h[4:10]."""
    tensor = np.zeros((3, 3))
    for value, (r, c) in zip(h[4:10], INERTIA_ENTRIES):
        tensor[r, c] = tensor[c, r] = value
    return tensor


def read_toml(path: str | Path, error: type[Exception], kind: str) -> dict:
    """A TOML file as plain data; raises `error` naming the file when it is missing or not TOML."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such {kind} file") from None
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML: {err}") from None


def load_model(path: str | Path) -> ModelSpec:
    """Read and validate a model file; raises ModelError naming the file, body and field."""
    return model_from_dict(read_toml(path, ModelError, "model"), where=str(path))


def model_from_dict(data: dict, where: str = "<model>") -> ModelSpec:
    """Validate plain data with the layout of a model file (see the module docstring)."""
    _check_keys(data, _TOP_KEYS, where)
    for key in ("name", "unknown_body", "bodies"):
        if key not in data:
            raise ModelError(f"{where}: missing key '{key}'")
    name = _identifier(data["name"], f"{where}: name")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ModelError(f"{where}: description must be a string")
    default_limits = data.get("joint_limits")
    raw_bodies = data["bodies"]
    if not isinstance(raw_bodies, list) or len(raw_bodies) < 2:
        raise ModelError(f"{where}: bodies must list the base and at least one link ([[bodies]] tables)")
    bodies = tuple(_body(raw, i, default_limits, where) for i, raw in enumerate(raw_bodies))
    names = [b.name for b in bodies]
    if len(set(names)) != len(names):
        raise ModelError(f"{where}: body names must be unique, got {names}")
    if data["unknown_body"] != names[-1]:
        raise ModelError(
            f"{where}: unknown_body = {data['unknown_body']!r}, but only the last body ({names[-1]!r}) can carry "
            "the unknown parameters: a CoM change of an inner body would move every joint after it")
    return ModelSpec(name=name, description=description, bodies=bodies)


def check_inertia(inertia, where: str) -> tuple[tuple[float, float, float], ...]:
    """Refuse a tensor that is not 3x3, not symmetric, not positive definite, or breaks the triangle inequality."""
    tensor = _matrix(inertia, where)
    scale = max(np.abs(tensor).max(), 1e-300)
    if np.abs(tensor - tensor.T).max() > _SYMMETRY_TOL * scale:
        raise ModelError(f"{where}: not symmetric: {tensor.tolist()}")
    moments = np.linalg.eigvalsh(tensor)
    tol = _EIGEN_TOL * abs(np.trace(tensor))
    if moments[0] <= tol:
        raise ModelError(f"{where}: not positive definite (principal moments {moments.tolist()})")
    if moments[2] > moments[0] + moments[1] + tol:
        raise ModelError(
            f"{where}: breaks the triangle inequality: principal moments {moments.tolist()}, "
            f"largest {moments[2]:.6g} > sum of the other two {moments[0] + moments[1]:.6g}")
    return tuple(tuple(float(v) for v in row) for row in tensor)


def check_mass(mass, where: str) -> float:
    """A finite, positive mass in kg."""
    value = _number(mass, where)
    if not value > 0.0:
        raise ModelError(f"{where}: must be positive, got {value}")
    return value


def _body(raw, index: int, default_limits, where: str) -> Body:
    where = f"{where}: bodies[{index}]"
    if not isinstance(raw, dict):
        raise ModelError(f"{where}: must be a table")
    _check_keys(raw, _BODY_KEYS, where)
    if "name" not in raw:
        raise ModelError(f"{where}: missing key 'name'")
    name = _identifier(raw["name"], f"{where}.name")
    where = f"{where} ({name})"
    required = ("mass", "b", "inertia") if index == 0 else ("mass", "a", "b", "inertia", "axis")
    for key in required:
        if key not in raw:
            raise ModelError(f"{where}: missing key '{key}'")
    mass = check_mass(raw["mass"], f"{where}.mass")
    inertia = check_inertia(raw["inertia"], f"{where}.inertia")
    b = _vector(raw["b"], 3, f"{where}.b")
    if index == 0:
        for key in ("a", "axis", "limits"):
            if key in raw:
                raise ModelError(f"{where}: the base has no joint, so '{key}' does not apply (r_0 is its CoM)")
        return Body(name, mass, (0.0, 0.0, 0.0), b, inertia, None, None)
    a = _vector(raw["a"], 3, f"{where}.a")
    axis = _vector(raw["axis"], 3, f"{where}.axis")
    norm = math.sqrt(sum(v * v for v in axis))
    if abs(norm - 1.0) > _AXIS_TOL:
        raise ModelError(f"{where}.axis: must be a unit vector, got {list(axis)} (norm {norm:.12g})")
    limits = _limits(raw.get("limits", default_limits), f"{where}.limits")
    return Body(name, mass, a, b, inertia, axis, limits)


def _limits(raw, where: str) -> JointLimits:
    if raw is None:
        raise ModelError(f"{where}: no joint limits (give [joint_limits] or the body's own 'limits')")
    if not isinstance(raw, dict):
        raise ModelError(f"{where}: must be a table with keys {sorted(_LIMIT_KEYS)}")
    _check_keys(raw, _LIMIT_KEYS, where)
    values = {}
    for key in sorted(_LIMIT_KEYS):
        if key not in raw:
            raise ModelError(f"{where}: missing key '{key}'")
        values[key] = _number(raw[key], f"{where}.{key}")
        if not values[key] > 0.0:
            raise ModelError(f"{where}.{key}: must be positive, got {values[key]}")
    return JointLimits(**values)


def _check_keys(table: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ModelError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _identifier(value, where: str) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise ModelError(f"{where}: must be a C identifier (letters, digits, '_'), got {value!r}")
    return value


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ModelError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ModelError(f"{where}: must be finite, got {value}")
    return float(value)


def _vector(value, length: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise ModelError(f"{where}: must be a list of {length} numbers, got {value!r}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))


def _matrix(value, where: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ModelError(f"{where}: must be a 3x3 matrix (three rows of three numbers), got {value!r}")
    return np.array([_vector(row, 3, f"{where}[{i}]") for i, row in enumerate(value)])
