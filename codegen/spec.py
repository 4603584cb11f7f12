"""Model file (TOML) -> frozen, physically validated `ModelSpec`.

The file format follows docs/conventions.md: body 0 is the free-floating base, body i (1..n) hangs from
body i-1 by revolute joint i. Per body: `mass` (kg), `a` (joint i -> CoM i, frame i, m), `b` (CoM i ->
joint i+1, frame i, m), `inertia` (3x3, kg m^2, about the CoM, frame i) and, for links, `axis` (unit
vector in frame i), optional per-joint `limits` and an optional fixed rotation of joint i's frame in the parent's
frame at theta_i = 0 (`rpy`, URDF's Rz(yaw) Ry(pitch) Rx(roll), or `rotation`, the matrix itself): R_i = R_{i-1}
R_fixed,i Rot(axis_i, theta_i) (docs/conventions.md). The top level names the `unknown_body` whose
parameters h = [1/m, a_x, a_y, a_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz] are identified; the values in
the file are the truth h*.

The file's keys, their units, ranges and defaults are declared once, in the schema below (`ModelFile`,
`BodyFile`, `LimitsFile`; docs/inputs.md is generated from it). On top of it each body must be physically
plausible for a spacecraft (`body_problem`: its mass, an inertia scaled to the mass, joints near the CoM)
and the arm must have a length. Every refusal raises `ModelError` naming the file, the body and the field.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BeforeValidator, WithJsonSchema, model_validator

from spacecl.codegen.schema import FieldError, Identifier, Real, Text, key, table, validate, vector
from spacecl.errors import ModelError

PARAMETER_NAMES = ("inv_mass", "a_x", "a_y", "a_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz")
PARAMETER_UNITS = ("1/kg", "m", "m", "m", "kg m^2", "kg m^2", "kg m^2", "kg m^2", "kg m^2", "kg m^2")
# Upper-triangle order of the six inertia entries in h, as (row, column) of the tensor.
INERTIA_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

# Physical plausibility (docs/inputs.md states these rules).
MASS_RANGE = (1e-3, 1e6)            # kg: 1 g .. 1000 t (the ISS is 420 t)
DENSITY_RANGE = (1e-4, 1e5)         # kg/m^3: m / r_g^3 with r_g = sqrt(tr(I) / m) (a 5 kg, 20 m sail: 3e-3; a
                                    # solid sphere of osmium: 7e4)
COM_FACTOR, COM_MARGIN = 10.0, 1.0  # a joint lies on its body: within COM_FACTOR r_g + COM_MARGIN (m) of the CoM
MIN_ARM_LENGTH = 1e-3               # m: the links' sum of |a| + |b|; below it the joints coincide, move no mass
_AXIS_TOL = 1e-9          # |norm(axis) - 1|
_ROTATION_TOL = 1e-9      # |R^T R - E| entries of a `rotation`
_SYMMETRY_TOL = 1e-12     # relative to the largest entry
_EIGEN_TOL = 1e-12        # relative to the trace, for positive definiteness and the triangle inequality


@dataclass(frozen=True)
class JointLimits:
    """One joint's limits: lower <= theta <= upper (rad; -inf and inf for an unbounded, continuous joint),
    |dtheta| <= rate (rad/s), |ddtheta| <= acceleration (rad/s^2), |tau| <= effort (N m; inf: none given)."""

    lower: float
    upper: float
    rate: float
    acceleration: float
    effort: float = math.inf

    def to_dict(self) -> dict:
        """Plain JSON data: an infinite bound or effort is None (unbounded, no limit)."""
        return {name: (None if math.isinf(value) else value) for name, value in vars(self).items()}

    @staticmethod
    def from_file(limits: "LimitsFile") -> "JointLimits":
        lower, upper = position_range(limits.position)
        return JointLimits(lower, upper, limits.rate, limits.acceleration,
                           math.inf if limits.effort is None else limits.effort)


UNBOUNDED = "unbounded"     # the `position` of a joint without position limits (a continuous joint)
MAX_POSITION = 4 * math.pi  # rad: the largest |bound| a position range takes (two turns either way)


def position_range(position) -> tuple[float, float]:
    """(lower, upper) of a `position` key: p (|theta| <= p), [lower, upper], or "unbounded" (-inf, inf)."""
    if position == UNBOUNDED:
        return -math.inf, math.inf
    if isinstance(position, (int, float)):
        return -float(position), float(position)
    return float(position[0]), float(position[1])


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_position(value):
    """A `position` key: a number in (0, 2 pi], a range [lower, upper] with lower < upper, each within
    MAX_POSITION, or "unbounded"; as float, (float, float) or UNBOUNDED."""
    if value == UNBOUNDED:
        return value
    if _is_number(value):
        if not 0 < value <= 2 * math.pi:
            raise ValueError(f"a symmetric limit |theta| <= position must be in (0, 2 pi] rad, got {value}")
        return float(value)
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_number(v) for v in value):
        lower, upper = value
        if lower < upper and -MAX_POSITION <= lower and upper <= MAX_POSITION:
            return float(lower), float(upper)
        raise ValueError(f"a range [lower, upper] needs lower < upper, both within +-{MAX_POSITION:.4g} rad "
                         f"(two turns), got {list(value)}")
    raise ValueError(f'must be a number p (-p <= theta <= p), a range [lower, upper] of two numbers or '
                     f'"{UNBOUNDED}", got {value!r}')


Position = Annotated[Any, BeforeValidator(_check_position),
                     WithJsonSchema({"type": 'number, [lower, upper] or "unbounded"'})]
OptionalPosition = Annotated[Any, BeforeValidator(lambda v: None if v is None else _check_position(v)),
                             WithJsonSchema({"type": 'number, [lower, upper] or "unbounded"'})]  # an override


@dataclass(frozen=True)
class Body:
    """One rigid body; `axis` and `limits` are None for the base; `rotation` (R_fixed of the joint frame in the
    parent's frame, 3x3) is None when the joint frame is aligned with the parent's (always for the base)."""

    name: str
    mass: float
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], ...]
    axis: tuple[float, float, float] | None
    limits: JointLimits | None
    rotation: tuple[tuple[float, float, float], ...] | None = None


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
                out["limits"] = body.limits.to_dict()
            if body.rotation is not None:       # absent when aligned: the hash of such a model is unchanged
                out["rotation"] = [list(row) for row in body.rotation]
            return out
        return {"name": self.name, "description": self.description, "unknown_body": self.unknown.name,
                "bodies": [body_dict(b) for b in self.bodies]}

    @property
    def model_hash(self) -> str:
        """sha256 of the canonical JSON of `to_dict()` (comments and layout of the file do not count)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def rpy_matrix(rpy) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) of rpy = [roll, pitch, yaw] (rad): URDF's fixed-axis convention."""
    (cr, cp, cy), (sr, sp, sy) = np.cos(rpy), np.sin(rpy)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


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



def _three_rows(value):
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ValueError(f"must be a 3x3 matrix (three rows of three numbers), got {value!r}")
    return value


Matrix3 = Annotated[tuple[vector(3), vector(3), vector(3)], BeforeValidator(_three_rows)]


@table(ModelError)
class LimitsFile:
    """Joint limits ([joint_limits] for every joint, or a link's own `limits`)."""

    position: Position = key(..., "rad", 'lower <= theta <= upper: [lower, upper] (lower < upper, each within two '
                                         'turns), a number p for [-p, p] (0 < p <= 2 pi), or "unbounded"')
    rate: Real = key(..., "rad/s", "|dtheta| <= rate", gt=0, le=100.0)
    acceleration: Real = key(..., "rad/s^2", "|ddtheta| <= acceleration", gt=0, le=1e4)
    effort: Real | None = key(None, "N m", "|tau| <= effort, the joint torque (none: no limit)", gt=0, le=1e6)


@table(ModelError)
class BodyFile:
    """One [[bodies]] table: bodies[0] is the base, bodies[i] hangs from bodies[i-1] by revolute joint i."""

    name: Identifier = key(..., "", "the body's name (a C identifier, unique in the model)")
    mass: Real = key(..., "kg", "mass", ge=MASS_RANGE[0], le=MASS_RANGE[1])
    a: vector(3) | None = key(None, "m", "joint i -> CoM i, in frame i (links: required; the base: none)")
    b: vector(3) = key(..., "m", "CoM i -> joint i+1, in frame i (the last body's is unused)")
    inertia: Matrix3 = key(..., "kg m^2", "3x3 inertia tensor about the CoM, in frame i: symmetric, positive "
                                          "definite, triangle inequality")
    axis: vector(3) | None = key(None, "", "joint i's axis, a unit vector in frame i (links: required)")
    limits: LimitsFile | None = key(None, "", "joint i's own limits (else [joint_limits])")
    rpy: vector(3) | None = key(None, "rad", "joint i's frame in frame i-1 at theta_i = 0: R_fixed = Rz(yaw) "
                                             "Ry(pitch) Rx(roll) of [roll, pitch, yaw], as URDF (links only; "
                                             "default: aligned)")
    rotation: Matrix3 | None = key(None, "", "R_fixed as a matrix (its columns: joint i's axes in frame i-1), "
                                             "instead of rpy; orthonormal, det +1")

    @model_validator(mode="after")
    def _physical(self):
        problem = body_problem(self.mass, self.inertia, {"a": self.a or (0.0, 0.0, 0.0), "b": self.b})
        if problem:
            raise FieldError((problem[0],), problem[1])
        if self.axis is not None and abs(math.hypot(*self.axis) - 1.0) > _AXIS_TOL:
            raise FieldError(("axis",), f"must be a unit vector, got {list(self.axis)} "
                                        f"(norm {math.hypot(*self.axis):.12g})")
        if self.rpy is not None and self.rotation is not None:
            raise FieldError(("rotation",), "give rpy or rotation, not both")
        if self.rotation is not None and (np.abs(np.array(self.rotation).T @ self.rotation - np.eye(3)).max() >
                                          _ROTATION_TOL or np.linalg.det(self.rotation) < 0):
            raise FieldError(("rotation",), "must be a rotation (orthonormal, det +1), got "
                                            f"{[list(row) for row in self.rotation]}")
        return self

    @property
    def fixed_rotation(self) -> tuple[tuple[float, float, float], ...] | None:
        """R_fixed as nested tuples, or None when it is the identity (no key, rpy = 0)."""
        matrix = rpy_matrix(self.rpy) if self.rpy is not None else np.array(self.rotation or np.eye(3))
        return None if np.array_equal(matrix, np.eye(3)) else tuple(tuple(float(v) for v in row) for row in matrix)


@table(ModelError)
class ModelFile:
    """A model file: the base and the links of the arm; the last body's values are the truth h*."""

    name: Identifier = key(..., "", "the model's name (a C identifier: generated/<name>/ and its C symbols)")
    description: Text = key("", "", "free text (in the manifest and the generated README)")
    unknown_body: Identifier = key(..., "", "the body whose parameters h are identified: the last one")
    joint_limits: LimitsFile | None = key(None, "", "the limits of every joint without its own `limits`")
    bodies: list[BodyFile] = key(..., "", "the base, then the links outwards ([[bodies]] tables)")

    @model_validator(mode="after")
    def _chain(self):
        bodies = self.bodies
        if len(bodies) < 2:
            raise FieldError(("bodies",), "must list the base and at least one link ([[bodies]] tables)")
        for name in ("a", "axis", "limits", "rpy", "rotation"):
            if getattr(bodies[0], name) is not None:
                raise FieldError(("bodies", 0, name), f"the base has no joint, so '{name}' does not apply "
                                                      "(r_0 is its CoM)")
        for i, body in enumerate(bodies[1:], 1):
            for name in ("a", "axis"):
                if getattr(body, name) is None:
                    raise FieldError(("bodies", i, name), "missing key (every link has one)")
            if body.limits is None and self.joint_limits is None:
                raise FieldError(("bodies", i, "limits"), "no joint limits (give [joint_limits] or the body's own "
                                                          "'limits')")
        names = [b.name for b in bodies]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise FieldError(("bodies", i, "name"), f"{name!r} is bodies[{names.index(name)}]'s name too: "
                                                        "body names must be unique")
        if self.unknown_body != names[-1]:
            raise FieldError(("unknown_body",), f"{self.unknown_body!r}, but only the last body ({names[-1]!r}) can "
                             "carry the unknown parameters: a CoM change of an inner body would move every joint "
                             "after it")
        length = sum(math.hypot(*b.a) + math.hypot(*b.b) for b in bodies[1:])
        if length < MIN_ARM_LENGTH:
            raise FieldError(("bodies",), f"the arm has no length (the links' sum of |a| + |b| is {length:.3g} m, "
                             f"under {MIN_ARM_LENGTH:g} m): its joints coincide, so moving them moves no mass")
        return self


def model_from_dict(data: dict, where: str = "<model>") -> ModelSpec:
    """Validate plain data with the layout of a model file (the schema `ModelFile`)."""
    spec = validate(ModelFile, data, ModelError, where)
    bodies = []
    for i, body in enumerate(spec.bodies):
        limits = (body.limits or spec.joint_limits) if i else None
        bodies.append(Body(body.name, body.mass, body.a or (0.0, 0.0, 0.0), body.b, body.inertia, body.axis,
                           limits and JointLimits.from_file(limits),
                           body.fixed_rotation))
    return ModelSpec(name=spec.name, description=spec.description, bodies=tuple(bodies))


def body_problem(mass: float, inertia, offsets: dict) -> tuple[str, str] | None:
    """The first reason a body (of a model, or a scenario's truth) is not physical, as (key, reason): its inertia
    (`inertia_problem`); its mass against its size, m / r_g^3 outside DENSITY_RANGE, with r_g = sqrt(tr(I) / m)
    the radius of gyration; or a joint (`offsets`: name -> vector between it and the CoM) farther from the CoM
    than COM_FACTOR r_g + COM_MARGIN."""
    tensor = np.asarray(inertia, dtype=float)
    reason = inertia_problem(tensor)
    if reason:
        return "inertia", reason
    gyration = math.sqrt(np.trace(tensor) / mass)
    log_density = 2.5 * math.log10(mass) - 1.5 * math.log10(np.trace(tensor))    # m / r_g^3 without overflow
    if not math.log10(DENSITY_RANGE[0]) <= log_density <= math.log10(DENSITY_RANGE[1]):
        return "inertia", (f"not scaled to the mass: m / r_g^3 = 10^{log_density:.1f} kg/m^3 (radius of gyration r_g = "
                           f"sqrt(tr(I) / m) = {gyration:.3g} m for {mass:g} kg), outside {DENSITY_RANGE[0]:g} .. "
                           f"{DENSITY_RANGE[1]:g} kg/m^3 (kg m^2 about the CoM?)")
    bound = COM_FACTOR * gyration + COM_MARGIN
    for name, offset in offsets.items():
        distance = math.hypot(*offset)
        if distance > bound:
            return name, (f"|{name}| = {distance:.3g} m: a joint that far from the CoM is not on a body whose "
                          f"radius of gyration is {gyration:.3g} m (at most {COM_FACTOR:g} r_g + {COM_MARGIN:g} m "
                          f"= {bound:.3g} m)")
    return None


def inertia_problem(tensor: np.ndarray) -> str | None:
    """Why a 3x3 tensor is not a rigid body's inertia (not symmetric, not positive definite, or breaking the
    triangle inequality), or None."""
    scale = max(np.abs(tensor).max(), 1e-300)
    if np.abs(tensor - tensor.T).max() > _SYMMETRY_TOL * scale:
        return f"not symmetric: {tensor.tolist()}"
    moments = np.linalg.eigvalsh(tensor)
    tol = _EIGEN_TOL * abs(np.trace(tensor))
    if moments[0] <= tol:
        return f"not positive definite (principal moments {moments.tolist()})"
    if moments[2] > moments[0] + moments[1] + tol:
        return (f"breaks the triangle inequality: principal moments {moments.tolist()}, largest {moments[2]:.6g} > "
                f"sum of the other two {moments[0] + moments[1]:.6g}")
    return None


def check_inertia(inertia, where: str) -> tuple[tuple[float, float, float], ...]:
    """A rigid body's inertia tensor as nested tuples; ModelError (naming `where`) for any other 3x3 tensor."""
    tensor = np.asarray(inertia, dtype=float)
    reason = "must be a finite 3x3 matrix" if tensor.shape != (3, 3) or not np.isfinite(tensor).all() \
        else inertia_problem(tensor)
    if reason:
        raise ModelError(f"{where}: {reason}")
    return tuple(tuple(float(v) for v in row) for row in tensor)
