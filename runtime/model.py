"""The immutable `Model` (manifest + compiled library) and the per-run `Workspace` of generated functions.

As in Pinocchio's model/data split: a Model is loaded once and never changes; every simulation run asks it
for a fresh `Workspace`, whose `CFunction`s own their buffers, so two runs never share state.

    model = Model.load("paper6dof")
    H, c = model.dynamics(qb, theta, nu, model.h_true)          # checked, returns copies
    ws = model.workspace()                                       # hot loop: write inputs, call, read outputs
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spacecl.errors import ModelError, StaleLibraryError
from spacecl.runtime.library import CFunction, load_library
from spacecl.paths import CACHE_DIR, GENERATED_DIR, MODELS_DIR, PACKAGE_ROOT, read_manifest, regenerate_command

QUATERNION_TOL = 1e-6   # |norm(q) - 1| accepted by the checked calls


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits (n,): lower <= theta <= upper (rad; -inf, inf: unbounded), |dtheta| <= rate (rad/s),
    |ddtheta| <= acceleration (rad/s^2), |tau| <= effort (N m; inf: none given)."""

    lower: np.ndarray
    upper: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray
    effort: np.ndarray

    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lower, upper, rate, acceleration): the limits of the QP's joint bounds (runtime.qp.BoundedQP)."""
        return self.lower, self.upper, self.rate, self.acceleration

    def to_dict(self) -> dict[str, list]:
        """The limits as the manifest and results hold them (None: unbounded, or no limit given)."""
        return {name: [float(v) if math.isfinite(v) else None for v in getattr(self, name)]
                for name in ("lower", "upper", "rate", "acceleration", "effort")}


class Workspace:
    """Fresh CFunction instances, one per generated function, as attributes named by their short name (each made on
    first use: a run uses a few of a workspace's functions)."""

    def __init__(self, lib, manifest: dict):
        self._lib = lib
        self._entries = {entry["short"]: entry for entry in manifest["functions"]}

    def __getattr__(self, name: str) -> CFunction:
        entries = self.__dict__.get("_entries", {})
        if name not in entries:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        fn = CFunction(self._lib, entries[name])
        setattr(self, name, fn)
        return fn


@dataclass(frozen=True)
class Model:
    """A loaded model: dimensions, truth, limits and the library. Build with `Model.load`."""

    name: str
    n: int
    h_true: np.ndarray
    parameter_names: tuple[str, ...]
    parameter_units: tuple[str, ...]
    limits: JointLimits
    folder: Path                         # generated/<model>/ it was loaded from
    library: Path                        # the compiled library (the same C a C-only loop links)
    manifest: dict = field(repr=False)
    _lib: object = field(repr=False)
    _checked: Workspace = field(repr=False)

    @staticmethod
    def load(name: str = "paper6dof", generated_dir: Path = GENERATED_DIR, build: bool = True,
             library: Path | None = None, cache_dir: Path = CACHE_DIR) -> "Model":
        """Load generated/<name>/, compiling it into the cache on first use (unless `build=False`)."""
        folder = Path(generated_dir) / name
        if not folder.is_dir():
            known = sorted(p.parent.name for p in Path(generated_dir).glob("*/manifest.json"))
            model = MODELS_DIR / f"{name}.toml"
            how = (f"run {regenerate_command(model.relative_to(PACKAGE_ROOT).as_posix(), folder)}" if model.is_file()
                   else f"nor a model file {model.relative_to(PACKAGE_ROOT)}: write one, then `spacecl codegen FILE`")
            raise ModelError(f"unknown model {name!r}: no folder {folder}; generated models: {known or 'none'} ({how})")
        _check_model_file(read_manifest(folder), folder)      # before a compile of a minute, not after it
        lib, manifest = load_library(folder, build=build, cache_dir=cache_dir, path=library)
        library = Path(lib._name)
        limits = manifest["joint_limits"]
        params = manifest["parameters"]
        h_true = _read_only(params["h_true"])
        limit_arrays = (_read_only([-math.inf if v is None else v for v in limits["lower"]]),
                        *(_read_only([math.inf if v is None else v for v in limits[k]])
                          for k in ("upper", "rate", "acceleration", "effort")))
        return Model(name=manifest["model"], n=manifest["dimensions"]["n"], h_true=h_true,
                     parameter_names=tuple(params["names"]), parameter_units=tuple(params["units"]),
                     limits=JointLimits(*limit_arrays), folder=folder, library=library,
                     manifest=manifest, _lib=lib, _checked=Workspace(lib, manifest))

    def workspace(self) -> Workspace:
        """New buffers for every generated function (one per simulation run)."""
        return Workspace(self._lib, self.manifest)

    @property
    def function_names(self) -> tuple[str, ...]:
        return tuple(entry["short"] for entry in self.manifest["functions"])

    def evaluate(self, function: str, *args):
        """Checked call of a generated function: shapes, finiteness, unit quaternion, 1/m > 0.

        Returns a namedtuple of copies named by the function's outputs (e.g. `.H`, `.c`).
        """
        fn = getattr(self._checked, function, None)
        if not isinstance(fn, CFunction):
            raise AttributeError(f"model {self.name} has no function {function!r}; known: {self.function_names}")
        fn.load(*args)   # shapes and finiteness; the physical checks follow, all before C runs
        for name, value in zip(fn.input_names, fn.inputs):
            if name == "qb":
                norm = float(np.linalg.norm(value[3:7]))
                if abs(norm - 1.0) > QUATERNION_TOL:
                    raise ModelError(f"{fn.name}: the quaternion qb[3:7] must be unit, got norm {norm:.9g}")
            elif name == "h" and not value[0] > 0.0:
                raise ModelError(f"{fn.name}: h[0] = 1/m must be positive, got {value[0]}")
        return _result_type(fn.name, fn.output_names)(*fn.run())

    def __getattr__(self, function: str):
        """model.dynamics(...), model.regressor(...), ...: checked calls by short name."""
        if function.startswith("_") or function not in self.function_names:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {function!r}")
        return lambda *args: self.evaluate(function, *args)


def _read_only(values) -> np.ndarray:
    array = np.array(values, dtype=float)
    array.setflags(write=False)
    return array


def _result_type(name: str, fields: tuple[str, ...]):
    """One namedtuple class per function, made on first use (making one costs ~50 us)."""
    key = (name, fields)
    if key not in _RESULT_TYPES:
        _RESULT_TYPES[key] = namedtuple(name, fields)
    return _RESULT_TYPES[key]


_RESULT_TYPES: dict = {}


_LOADED: dict[str, "Model"] = {}


def load_cached(name: str) -> "Model":
    """Model.load(name), once per process (a worker of a study or campaign pool runs many scenarios)."""
    if name not in _LOADED:
        _LOADED[name] = Model.load(name)
    return _LOADED[name]


def _check_model_file(manifest: dict, folder: Path) -> None:
    """Refuse a generated folder whose model file has changed since generation (when that file is here)."""
    source = PACKAGE_ROOT / manifest["source"]
    if not source.is_file():
        return
    from spacecl.codegen.model_file import load_model  # pure Python, no CasADi
    current = load_model(source).model_hash
    if current != manifest["model_hash"]:
        raise StaleLibraryError(f"generated/{manifest['model']} was generated from an older {manifest['source']}; "
                                f"run {regenerate_command(manifest['source'], folder)}")
