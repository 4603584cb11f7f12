"""A URDF arm mounted on a spacecraft base -> the data of a model file (`[[bodies]]`), for `codegen.spec`.

A model file that names `urdf` (relative to the model file, or `package://NAME/path`: `urdf_path`) and `tip`
describes its arm by the URDF's chain from its root link to `tip`, mounted on the base (`[base]`, its `mount` the
URDF root's pose in the base frame) and holding the captured target (`[target]`, in the tip link's frame).
docs/conventions.md says how it maps:

* Body i (1..n) is what moves with the chain's i-th moving (revolute or continuous) joint: its child link, every
  link after it up to the next moving joint (fixed joints merged), and every link off the chain hanging from them.
  Its frame is the child link's frame (URDF: origin on the joint); the next joint's origin, expressed in it,
  gives b_i = origin - a_i and the next body's fixed `rotation`.
* Body 0 is the spacecraft together with the URDF root link and everything before the first moving joint; its
  frame has the spacecraft's axes and its origin at the composite CoM (so r0 and v_b refer to that point).
* Off the chain (fingers, flanges, sensors, and everything beyond the tip) links are merged rigidly with their
  joints at zero (any joint type, mimic included). The last body, with the target, carries h.

URDF rules: an origin is `xyz` and `rpy` with R = Rz(yaw) Ry(pitch) Rx(roll); an axis is in the joint frame,
default (1, 0, 0), normalised; an inertial origin places the CoM and rotates the inertia (I_link = R I R^T); a
link without <inertial> has no mass; numbers are literal (no xacro). Visuals, collisions, meshes, transmissions
and every other element are ignored. Limits are the URDF's: a revolute joint's position range [lower, upper]
as it is (a range need not contain theta = 0, nor be symmetric); a continuous joint is unbounded (no position
limit: the joint-limit task's reference moves about its theta_home = 0 unless given, and the QP bounds only its rate
and acceleration); rates are `velocity`, efforts `effort` (N m). The model file's `[joint_limits]` fills what the
URDF lacks (acceleration always; a continuous joint's position, which makes it bounded) and `[joints.<name>]`
overrides a joint.

The XML is read with the standard library's `xml.etree.ElementTree`: a URDF's kinematic and inertial subset is a
few elements, and a parser package would add dependencies (yourdfpy: lxml and trimesh; urdf-parser-py: lxml and
PyYAML, unmaintained since 2021) without sparing any of the rules above.
"""

from __future__ import annotations

import math
import os
import sys
import sysconfig
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import model_validator

from spacecl.codegen.schema import FieldError, Identifier, Real, Text, key, read_text, table, validate, vector
from spacecl.codegen.spec import MASS_RANGE, UNBOUNDED, Matrix3, OptionalPosition, body_problem, rpy_matrix
from spacecl.errors import ModelError

MAX_URDF_BYTES = 16 << 20          # a URDF with inline meshes can be large; its kinematics are a few kB
MOVING = ("revolute", "continuous")


@table(ModelError)
class PoseFile:
    """A frame's pose in a parent frame, as a URDF origin."""

    xyz: vector(3) = key((0.0, 0.0, 0.0), "m", "the frame's origin in the parent frame")
    rpy: vector(3) = key((0.0, 0.0, 0.0), "rad", "its axes: R = Rz(yaw) Ry(pitch) Rx(roll) of [roll, pitch, yaw]")


@table(ModelError)
class BaseFile:
    """[base]: the spacecraft, on which the URDF root link is mounted."""

    mass: Real = key(..., "kg", "the spacecraft's mass (the URDF's links before the first moving joint are added)",
                     ge=MASS_RANGE[0], le=MASS_RANGE[1])
    inertia: Matrix3 = key(..., "kg m^2", "3x3 inertia about the spacecraft's CoM, in the base frame")
    mount: PoseFile = key(PoseFile(), "", "the URDF root link's frame in the base frame, from the spacecraft's CoM")


@table(ModelError)
class TargetFile:
    """[target]: the captured object, rigidly held by the tip link."""

    mass: Real = key(..., "kg", "the target's mass", ge=MASS_RANGE[0], le=MASS_RANGE[1])
    com: vector(3) = key(..., "m", "the target's CoM in the tip link's frame")
    inertia: Matrix3 = key(..., "kg m^2", "3x3 inertia about the target's CoM, in the tip link's frame")


@table(ModelError)
class LimitsOverride:
    """Joint limits that replace or complete the URDF's (any subset of the keys)."""

    position: OptionalPosition = key(None, "rad", 'lower <= theta <= upper: [lower, upper], a number p for [-p, p], '
                                                 'or "unbounded" (the URDF\'s lower and upper)')
    rate: Real | None = key(None, "rad/s", "|dtheta| <= rate (the URDF's velocity)", gt=0, le=100.0)
    acceleration: Real | None = key(None, "rad/s^2", "|ddtheta| <= acceleration (not in a URDF)", gt=0, le=1e4)
    effort: Real | None = key(None, "N m", "|tau| <= effort (the URDF's effort)", gt=0, le=1e6)


@table(ModelError)
class UrdfModelFile:
    """A model file whose arm is a URDF chain (instead of [[bodies]])."""

    name: Identifier = key(..., "", "the model's name (a C identifier: generated/<name>/ and its C symbols)")
    description: Text = key("", "", "free text (in the manifest and the generated README)")
    urdf: Text = key(..., "", "the URDF file, relative to this file, or `package://NAME/path` inside an installed "
                              "package (ROS_PACKAGE_PATH, then the share folders: docs/conventions.md)")
    tip: Text = key(..., "", "the URDF link that holds the target: the arm is the chain from the URDF root to it")
    base: BaseFile = key(..., "", "the spacecraft")
    target: TargetFile = key(..., "", "the captured object")
    joint_limits: LimitsOverride = key(LimitsOverride(), "", "what every joint takes where the URDF has no value "
                                                            "(acceleration: always)")
    joints: dict[str, LimitsOverride] = key({}, "", "per moving joint of the chain, by its URDF name: limits that "
                                                    "override the URDF's")

    @model_validator(mode="after")
    def _target(self):
        problem = body_problem(self.target.mass, self.target.inertia, {})
        if problem:
            raise FieldError(("target", problem[0]), problem[1])
        return self


@dataclass(frozen=True)
class MassProperties:
    """A rigid body's mass (kg), CoM (m) and inertia about the CoM (kg m^2), in some frame."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray

    @staticmethod
    def none() -> "MassProperties":
        return MassProperties(0.0, np.zeros(3), np.zeros((3, 3)))

    def moved(self, pose: np.ndarray) -> "MassProperties":
        """The same body in the parent frame of `pose` (4x4): com -> R com + t, I -> R I R^T."""
        R = pose[:3, :3]
        inertia = R @ self.inertia @ R.T
        return MassProperties(self.mass, R @ self.com + pose[:3, 3], (inertia + inertia.T) / 2)

    def __add__(self, other: "MassProperties") -> "MassProperties":
        """Two bodies rigidly joined: total mass, common CoM, inertia about it (parallel axes, |d|^2 E - d d^T)."""
        mass = self.mass + other.mass
        if mass == 0.0:
            return MassProperties.none()
        com = (self.mass * self.com + other.mass * other.com) / mass
        inertia = self.inertia + other.inertia
        for part in (self, other):
            d = part.com - com
            inertia = inertia + part.mass * (d @ d * np.eye(3) - np.outer(d, d))
        return MassProperties(mass, com, inertia)


@dataclass(frozen=True)
class Joint:
    """A URDF joint: its origin (4x4, the joint frame in the parent link's frame), unit axis and limits."""

    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float | None
    upper: float | None
    velocity: float | None
    effort: float | None
    mimic: bool


@dataclass(frozen=True)
class Urdf:
    """The kinematic and inertial content of a URDF file."""

    path: Path
    links: dict[str, MassProperties]
    joints: tuple[Joint, ...]

    def root(self) -> str:
        """The one link that is no joint's child."""
        children = {j.child for j in self.joints}
        roots = [name for name in self.links if name not in children]
        if len(roots) != 1:
            what = "several root links " + ", ".join(roots) if roots else "no root link (the joints form a loop)"
            raise ModelError(f"{self.path}: {what}: a URDF is a tree")
        return roots[0]

    def chain(self, tip: str, where: str) -> list[Joint]:
        """The joints from the root to `tip`, in order."""
        if tip not in self.links:
            raise ModelError(f"{where}: tip: no link {tip!r} in {self.path.name} (links: {', '.join(self.links)})")
        parents = {j.child: j for j in self.joints}
        path, link = [], tip
        while link in parents:
            path.append(parents[link])
            link = parents[link].parent
        return path[::-1]


def model_data(data: dict, path: Path) -> dict:
    """The model-file data (`[[bodies]]` layout, codegen.spec.ModelFile) of a model file that names a URDF."""
    spec = validate(UrdfModelFile, data, ModelError, str(path))
    urdf = read_urdf(urdf_path(spec.urdf, path))
    chain = urdf.chain(spec.tip, str(path))
    moving = [j for j in chain if j.kind in MOVING]
    for joint in chain:
        if joint.kind not in MOVING + ("fixed",) or joint.mimic:
            what = "a mimic joint" if joint.mimic else f"a {joint.kind} joint"
            raise ModelError(f"{urdf.path}: joint {joint.name!r}: {what} on the chain from {chain[0].parent!r} to "
                             f"{spec.tip!r}; only revolute, continuous and fixed joints can be on it (prismatic and "
                             "mimic joints only off the chain, where they are held at zero)")
    if not moving:
        raise ModelError(f"{path}: tip: no revolute or continuous joint between {urdf.root()!r} and {spec.tip!r}")
    unknown = set(spec.joints) - {j.name for j in moving}
    if unknown:
        raise ModelError(f"{path}: joints.{sorted(unknown)[0]}: not a moving joint of the chain (those are: "
                         f"{', '.join(j.name for j in moving)})")
    ends = [urdf.root()] + [j.child for j in moving]
    stops = {j.name for j in moving}
    segments = [_segment(urdf, link, stops) for link in ends]
    mount = _pose(spec.base.mount.xyz, spec.base.mount.rpy)
    spacecraft = MassProperties(spec.base.mass, np.zeros(3), np.array(spec.base.inertia))
    base = spacecraft + segments[0][0].moved(mount)
    bodies = [{"name": "base", "mass": base.mass, "inertia": _rows(base.inertia)}]
    place = mount - np.block([[np.zeros((3, 3)), base.com[:, None]], [np.zeros((1, 4))]])  # frames from the CoM
    target = MassProperties(spec.target.mass, np.array(spec.target.com), np.array(spec.target.inertia))
    for i, joint in enumerate(moving):
        mass, poses = segments[i + 1]
        if i == len(moving) - 1:
            mass = mass + target.moved(poses[spec.tip])
        origin = place @ segments[i][1][joint.parent] @ joint.origin   # joint i+1's frame in body i's frame
        bodies[-1]["b"] = list(origin[:3, 3] - np.array(bodies[-1].get("a", (0.0, 0.0, 0.0))))
        bodies.append({"name": _identifier(joint.child), "mass": mass.mass, "a": list(mass.com),
                       "inertia": _rows(mass.inertia), "axis": list(joint.axis),
                       "limits": _limits(joint, spec, urdf.path), **_rotation(origin)})
        place = np.eye(4)
    bodies[-1]["b"] = [0.0, 0.0, 0.0]
    return {"name": spec.name, "description": spec.description, "unknown_body": bodies[-1]["name"],
            "bodies": bodies}


PACKAGE_SCHEME = "package://"


def urdf_path(reference: str, model_file: Path) -> Path:
    """The file a model file's `urdf` names: a path relative to the model file, or `package://NAME/path`, the file
    `path` inside the package NAME where `find_package` finds it. ModelError names the model file, the key and, for a
    package or file not found, every place searched."""
    if not reference.startswith(PACKAGE_SCHEME):
        return Path(model_file).parent / reference
    name, _, inside = reference[len(PACKAGE_SCHEME):].partition("/")
    where = f"{model_file}: urdf"
    if not name or not inside.strip("/"):
        raise ModelError(f"{where}: {reference!r}: a package URL is package://NAME/path/to/file.urdf")
    folder, searched = find_package(name)
    if folder is None:
        raise ModelError(f"{where}: {reference}: no package {name!r} found; searched, in this order: "
                         f"{'; '.join(searched)}")
    path = folder / inside
    if not path.is_file():
        raise ModelError(f"{where}: {reference}: package {name!r} is {folder} (searched: {'; '.join(searched)}), "
                         f"and it has no file {inside}")
    return path


def find_package(name: str) -> tuple[Path | None, list[str]]:
    """(the folder of package `name`, or None; the places searched, in order) as a ROS user expects them: each
    folder F of ROS_PACKAGE_PATH in turn (F itself when it is the package, i.e. named NAME with a package.xml; F/NAME;
    else a folder NAME holding package.xml anywhere under F, in sorted order, not descending into other packages or
    hidden folders, as rospack crawls), then the installed share folders: <sys.prefix>/share/NAME, the
    <site-packages>/cmeel.prefix/share/NAME of pip-installed ROS-style packages (example-robot-data), and
    <prefix>/share/NAME of each prefix of AMENT_PREFIX_PATH, then CMAKE_PREFIX_PATH."""
    searched = []
    roots = [Path(entry) for entry in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if entry]
    if not roots:
        searched.append("ROS_PACKAGE_PATH (not set)")
    for root in roots:
        searched.append(f"ROS_PACKAGE_PATH entry {root} (and the packages below it)")
        if root.name == name and (root / "package.xml").is_file():
            return root, searched
        if (root / name).is_dir():
            return root / name, searched
        found = _crawl(root, name)
        if found is not None:
            return found, searched
    prefixes = [Path(sys.prefix)]
    prefixes += [Path(site) / "cmeel.prefix" for site in dict.fromkeys(sysconfig.get_paths()[key]
                                                                       for key in ("purelib", "platlib"))]
    for variable in ("AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        prefixes += [Path(entry) for entry in os.environ.get(variable, "").split(os.pathsep) if entry]
    for prefix in dict.fromkeys(prefixes):
        share = prefix / "share" / name
        searched.append(str(share))
        if share.is_dir():
            return share, searched
    return None, searched


def _crawl(root: Path, name: str) -> Path | None:
    """The first folder `name` holding a package.xml below root (breadth first, sorted), or None; package folders
    and hidden folders are not entered."""
    level = [root]
    while level:
        below = []
        for folder in level:
            try:
                children = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
            except OSError:
                continue
            for child in children:
                if (child / "package.xml").is_file():
                    if child.name == name:
                        return child
                else:
                    below.append(child)
        level = below
    return None


def _segment(urdf: Urdf, link: str, stops: set[str]) -> tuple[MassProperties, dict[str, np.ndarray]]:
    """The links rigidly attached to `link` (every joint but those in `stops` held at zero): their mass in
    `link`'s frame, and every such link's pose in it."""
    poses, mass, todo = {link: np.eye(4)}, MassProperties.none(), [link]
    while todo:
        current = todo.pop()
        mass = mass + urdf.links[current].moved(poses[current])
        for joint in urdf.joints:
            if joint.parent == current and joint.name not in stops:
                poses[joint.child] = poses[current] @ joint.origin
                todo.append(joint.child)
    return mass, poses


def _limits(joint: Joint, spec: UrdfModelFile, path: Path) -> dict:
    """position, rate, acceleration, effort of a moving joint (a model file's `limits`): [joints.<name>], else the
    URDF, else [joint_limits]; a continuous joint's position, else "unbounded"; no effort: none."""
    own = spec.joints.get(joint.name, LimitsOverride())
    urdf = {"position": _position(joint, path) if joint.kind == "revolute" and own.position is None else None,
            "rate": joint.velocity or None, "effort": joint.effort or None}
    sources = (vars(own), urdf, vars(spec.joint_limits),
               {"position": UNBOUNDED if joint.kind == "continuous" else None})
    out = {}
    for name in ("position", "rate", "acceleration", "effort"):
        out[name] = next((source[name] for source in sources if source.get(name) is not None), None)
        if out[name] is None and name != "effort":
            raise ModelError(f"{path}: joint {joint.name!r}: no {name} limit (give joint_limits.{name} or "
                             f"joints.{joint.name}.{name} in the model file)")
    return {name: value for name, value in out.items() if value is not None}


def _position(joint: Joint, path: Path) -> list[float]:
    """A revolute joint's URDF range [lower, upper], as it is."""
    if joint.lower is None or joint.upper is None or not joint.lower < joint.upper:
        raise ModelError(f"{path}: joint {joint.name!r}: its range [{joint.lower}, {joint.upper}] rad is not a "
                         f"range lower < upper; give joints.{joint.name}.position in the model file")
    return [joint.lower, joint.upper]


def _rotation(pose: np.ndarray) -> dict:
    """The `rotation` key of a body whose joint frame is `pose` in its parent's frame (none when aligned)."""
    R = pose[:3, :3]
    return {} if np.array_equal(R, np.eye(3)) else {"rotation": _rows(R)}


def _rows(matrix: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in matrix]


def _identifier(name: str) -> str:
    """A URDF link name as a C identifier (other characters -> '_')."""
    out = "".join(c if c.isascii() and (c.isalnum() or c == "_") else "_" for c in name)
    return out if out and not out[0].isdigit() else f"_{out}"


def _pose(xyz, rpy) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rpy_matrix(rpy), xyz
    return pose


def read_urdf(path: Path) -> Urdf:
    """The links' mass properties and the joints of a URDF file; ModelError naming the file and the element."""
    text = read_text(path, ModelError, "URDF", "XML", MAX_URDF_BYTES)
    try:
        robot = ElementTree.fromstring(text)
    except ElementTree.ParseError as err:
        raise ModelError(f"{path}: not valid XML: {err}") from None
    if robot.tag != "robot":
        raise ModelError(f"{path}: the root element is <{robot.tag}>, not <robot>: not a URDF")
    links = {}
    for element in robot.findall("link"):
        name = _name(element, path)
        if name in links:
            raise ModelError(f"{path}: link {name!r} is defined twice")
        links[name] = _inertial(element.find("inertial"), f"{path}: link {name!r}")
    joints = tuple(_joint(element, links, path) for element in robot.findall("joint"))
    if not links:
        raise ModelError(f"{path}: no <link>: not a URDF robot")
    _check_tree(joints, path)
    return Urdf(path, links, joints)


def _check_tree(joints: tuple[Joint, ...], path: Path) -> None:
    """Unique joint names, one parent joint per link and no loop (walking up from any link ends)."""
    parents, names = {}, set()
    for joint in joints:
        if joint.name in names:
            raise ModelError(f"{path}: joint {joint.name!r} is defined twice")
        if joint.child in parents:
            raise ModelError(f"{path}: joint {joint.name!r}: link {joint.child!r} is already the child of joint "
                             f"{parents[joint.child].name!r}: a URDF is a tree")
        names.add(joint.name)
        parents[joint.child] = joint
    for link in parents:
        seen = {link}
        while link in parents:
            joint = parents[link]
            link = joint.parent
            if link in seen:
                raise ModelError(f"{path}: joint {joint.name!r}: closes a loop: a URDF is a tree")
            seen.add(link)


def _inertial(element, where: str) -> MassProperties:
    """<inertial>: mass, CoM and inertia in the link frame (the origin's rpy rotates the tensor); none: no mass."""
    if element is None:
        return MassProperties.none()
    mass_element = element.find("mass")
    if mass_element is None:
        raise ModelError(f"{where}: <inertial> without <mass>")
    mass = _numbers(mass_element, "value", 1, None, where)[0]
    if mass < 0.0:
        raise ModelError(f"{where}: <mass value> = {mass:g} kg: must not be negative")
    entries = element.find("inertia")
    names = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    xx, xy, xz, yy, yz, zz = (_numbers(entries, n, 1, (0.0,), where)[0] for n in names) if entries is not None \
        else (0.0,) * 6
    frame = _origin(element.find("origin"), where)
    return MassProperties(mass, np.zeros(3), np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])).moved(frame)


def _joint(element, links: dict, path: Path) -> Joint:
    name = _name(element, path, "joint")
    where = f"{path}: joint {name!r}"
    ends = []
    for end in ("parent", "child"):
        item = element.find(end)
        link = item.get("link") if item is not None else None
        if link not in links:
            raise ModelError(f"{where}: <{end} link> {'missing' if link is None else repr(link) + ' is no link'}")
        ends.append(link)
    axis = np.array(_numbers(element.find("axis"), "xyz", 3, (1.0, 0.0, 0.0), where))
    norm = float(np.linalg.norm(axis))
    kind = element.get("type")
    if not kind:
        raise ModelError(f"{where}: no type")
    if norm == 0.0 and kind in MOVING:
        raise ModelError(f"{where}: <axis xyz> is zero")
    limit = element.find("limit")
    values = {k: (_numbers(limit, k, 1, (None,), where)[0] if limit is not None else None)
              for k in ("lower", "upper", "velocity", "effort")}
    return Joint(name, kind, *ends, _origin(element.find("origin"), where), axis / (norm or 1.0), values["lower"],
                 values["upper"], values["velocity"], values["effort"], element.find("mimic") is not None)


def _origin(element, where: str) -> np.ndarray:
    """An <origin xyz rpy> as a 4x4 pose (absent: the identity)."""
    return _pose(_numbers(element, "xyz", 3, (0.0, 0.0, 0.0), where),
                 _numbers(element, "rpy", 3, (0.0, 0.0, 0.0), where))


def _numbers(element, attribute: str, count: int, default, where: str) -> tuple:
    """`count` literal finite numbers of an attribute (`default` when it or the element is absent)."""
    text = element.get(attribute) if element is not None else None
    if text is None:
        if default is None:
            raise ModelError(f"{where}: <{element.tag}> without its {attribute!r} attribute")
        return default
    try:
        values = tuple(float(v) for v in text.split())
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ModelError(f"{where}: <{element.tag} {attribute}=\"{text}\">: must be {count} finite number"
                         f"{'s' if count > 1 else ''}")
    return values


def _name(element, path: Path, kind: str = "link") -> str:
    name = element.get("name")
    if not name:
        raise ModelError(f"{path}: a <{kind}> without a name")
    return name
