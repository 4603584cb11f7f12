"""generated/<model>/ -> a compiled shared library in a cache, loaded with ctypes, wrapped per function.

The cache key is the sha256 of the generated sources and the compile command, so a regenerated model is
rebuilt on first use and an old build is never picked up. Loading refuses with `StaleLibraryError` or
`LibraryError` (naming the file, the function or the key, and the command that fixes it) a manifest that fails its
schema (spacecl/manifest_schema.py), sources that differ from the sha256 in the manifest, a library whose
`<model>_model_hash()` differs from the manifest's, a function whose ports, shapes or work sizes differ from the
manifest's entry, and a manifest whose other sections differ from the digest the library carries
(`<model>_manifest_digest()`). The model file the manifest names (when it is there) must still have that hash.

Each `CFunction` owns preallocated input, output and work buffers. `__call__` checks shapes and
finiteness before anything reaches C; `call_unchecked()` is the hot-loop path that evaluates whatever the
runtime wrote into `inputs` and leaves the results in `outputs` (views, column-major). The ports of each
direction share one buffer in their order, so `input_span` / `output_span` give consecutive ports (a state
qb, theta, nu) as one flat view.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import functools
import hashlib
import math
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from spacecl import manifest_schema
from spacecl.errors import LibraryError, NonFiniteError, ShapeError, StaleLibraryError
from spacecl.paths import CACHE_DIR, c_sources, cache_lock, read_manifest, regenerate_command
# -march=native (x86-64): the library is built on the machine that runs it, and the step functions took
# 0.79-0.94x the time of plain -O2 (AMD EPYC, 15 interleaved rounds, paired medians: the README's speed notes). -mno-fma with it: GCC 12's SLP
# vectorizer emits fused vfmaddsub instructions even under -ffp-contract=off, and a fused multiply-add rounds
# once where the C rounds twice; without FMA the bits are those of plain -O2, -O0 and the Cortex-M7 build (the
# bitwise board tests of tests/test_engine.py and tests/test_embedded.py found and pin this). Other hosts build
# plain -O2. -ffp-contract=off keeps the compiler from contracting a * b + c itself. The warning flags are the
# strict ones of the generated README without -Werror: a newer compiler's new warning must not stop a user's
# run, but the compiler's output is kept in build.log beside the library (the tests require it empty).
_NATIVE = ("-march=native", "-mno-fma") if platform.machine().lower() in ("x86_64", "amd64") else ()
COMPILE_FLAGS = ("-std=c99", "-O2", *_NATIVE, "-ffp-contract=off", "-Wall", "-Wextra", "-pedantic",
                 "-fPIC", "-shared")
BUILD_LOG = "build.log"


def compiler() -> str:
    """The C compiler: $CC, else cc."""
    return os.environ.get("CC", "cc")


def library_path(folder: Path, manifest: dict, cache_dir: Path = CACHE_DIR) -> Path:
    """Where the library built from these exact sources and flags lives in the cache."""
    digest = hashlib.sha256()
    for name in sorted(manifest["files"]):
        digest.update(manifest["files"][name].encode())
    digest.update(" ".join((compiler(),) + COMPILE_FLAGS).encode())
    digest.update(_cpu_signature().encode())   # -march=native: a build is only valid on this CPU
    return Path(cache_dir) / f"{manifest['model']}-{digest.hexdigest()[:16]}" / f"lib{manifest['model']}.so"


def _cpu_signature() -> str:
    """The CPU model and feature flags (Linux), or the machine type elsewhere."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.machine()
    wanted = [line for line in lines if line.startswith(("model name", "flags"))]
    return "\n".join(sorted(set(wanted))) or platform.machine()


def build_library(folder: Path, cache_dir: Path = CACHE_DIR) -> Path:
    """Compile the translation units of generated/<model>/ into the cache (atomic rename); returns the library path.

    Each unit (the manifest's double-precision sources) is compiled to an object with COMPILE_FLAGS but `-shared`,
    as many at once as the machine has cores, the largest first; the objects are then linked into one library
    (the same flags). Processes that build the same library at once (a process pool, parallel tests) wait for the
    first one instead of compiling it again: the cache folder holds a lock file while a build runs."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    check_sources(folder, manifest)
    target = library_path(folder, manifest, cache_dir)
    target.parent.mkdir(parents=True, exist_ok=True)
    with cache_lock(target.parent):
        if target.is_file():
            return target
        if sys.stderr.isatty():      # the first build of a model version sits silent otherwise
            print(f"spacecl: compiling {manifest['model']} into {target.parent} (once per model version, up to "
                  "half a minute)", file=sys.stderr)
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            out = Path(tmp) / target.name
            sources = c_sources(manifest)
            objects = {name: Path(tmp) / f"{Path(name).stem}.o" for name in sources}
            flags = [flag for flag in COMPILE_FLAGS if flag != "-shared"]
            compiles = [[compiler(), *flags, "-c", str(folder / name), "-o", str(objects[name])]
                        for name in sorted(sources, key=lambda name: -(folder / name).stat().st_size)]
            with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
                results = list(pool.map(lambda cmd: _compile(cmd, manifest["model"]), compiles))
            link = [compiler(), *COMPILE_FLAGS, "-o", str(out), *(str(objects[name]) for name in sources), "-lm"]
            results.append(_compile(link, manifest["model"]))
            (target.parent / BUILD_LOG).write_text("".join(f"{shlex.join(cmd)}\n{result.stderr}"
                                                           for cmd, result in zip(compiles + [link], results)))
            os.replace(out, target)
    return target


def _compile(cmd: list[str], model: str) -> subprocess.CompletedProcess:
    """Run a compiler command; LibraryError with its stderr when it fails."""
    try:
        result = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError:
        raise LibraryError(f"no C compiler {cmd[0]!r} found; install gcc or set $CC") from None
    if result.returncode != 0:
        raise LibraryError(f"compiling {model} failed: {shlex.join(cmd)}\n{result.stderr}")
    return result


def check_sources(folder: Path, manifest: dict) -> None:
    """Refuse generated sources that differ from the sha256 recorded in their manifest."""
    for name, expected in sorted(manifest["files"].items()):
        path = Path(folder) / name
        fix = f"run {regenerate_command(manifest['source'], folder)} to regenerate {manifest['model']}"
        if not path.is_file():
            raise StaleLibraryError(f"{path}: missing; {fix}")
        if hashlib.sha256(path.read_bytes()).hexdigest() != expected:
            raise StaleLibraryError(f"{path}: does not match its manifest (edited by hand?); {fix}")


def load_library(folder: Path, build: bool = True, cache_dir: Path = CACHE_DIR,
                 path: Path | None = None) -> tuple[ctypes.CDLL, dict]:
    """Load the compiled library of a generated folder (building it first when `build`); returns (lib, manifest).

    `path` loads a library built elsewhere instead of the cached one; it is checked all the same.
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    check_sources(folder, manifest)
    model = manifest["model"]
    if path is None:
        path = library_path(folder, manifest, cache_dir)
        if not path.is_file():
            if not build:
                raise LibraryError(f"{model}: no compiled library at {path}; run `spacecl build {model}`")
            path = build_library(folder, cache_dir)
    elif not Path(path).is_file():
        raise LibraryError(f"{path}: no such library; run `spacecl build {model}`")
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as err:
        raise LibraryError(f"{path}: cannot be loaded ({err}); run `spacecl build {model}`") from None
    _check_library_hash(lib, manifest, path)
    for entry in manifest["functions"]:
        _check_signature(lib, entry, path)
    _check_manifest_digest(lib, manifest, folder, path)
    return lib, manifest


_CASADI_INT = ctypes.c_longlong       # casadi_int of the generated C (`long long int`)


def _check_signature(lib: ctypes.CDLL, entry: dict, path: Path) -> None:
    """Refuse (LibraryError, naming the function) a manifest entry the compiled function does not agree with: its
    port counts and dense shapes (CasADi's `_n_in`/`_n_out`/`_sparsity_in`/`_sparsity_out`) and work sizes no
    smaller than the function's own `_work` (the runtime allocates the manifest's: a smaller one would let the C
    write past its buffers)."""
    name = entry["name"]
    try:
        where = f"{path}: {name}"
        for kind, ports in (("in", entry["inputs"]), ("out", entry["outputs"])):
            count = getattr(lib, f"{name}_n_{kind}")
            count.restype, count.argtypes = _CASADI_INT, []
            if count() != len(ports):
                raise LibraryError(f"{where}: the manifest lists {len(ports)} {kind}puts, the library has {count()}")
            sparsity = getattr(lib, f"{name}_sparsity_{kind}")
            sparsity.restype, sparsity.argtypes = ctypes.POINTER(_CASADI_INT), [_CASADI_INT]
            for i, port in enumerate(ports):
                s = sparsity(i)
                shape = port["shape"]
                if [s[0], s[1]] != shape[:2] or s[2] != 1:      # s[2] == 1: CasADi's mark of a dense pattern
                    raise LibraryError(f"{where}: {kind}put {port['name']!r} is {s[0]}x{s[1]}"
                                       f"{'' if s[2] == 1 else ' (sparse)'} in the library, {shape[0]}x{shape[1]} "
                                       "dense in the manifest")
        work = getattr(lib, f"{name}_work")
        work.restype = ctypes.c_int
        sizes = [_CASADI_INT() for _ in range(4)]
        work(*map(ctypes.byref, sizes))
        needed = dict(zip(("sz_arg", "sz_res", "sz_iw", "sz_w"), (size.value for size in sizes)))
    except AttributeError as err:
        raise LibraryError(f"{path}: {name}: not in the library ({err}); run `spacecl build`") from None
    short = {key: value for key, value in needed.items() if not entry["work"].get(key, -1) >= value}
    if short:
        raise LibraryError(f"{path}: {name}: the manifest's work sizes {entry['work']} are smaller than the "
                           f"library's {needed} ({', '.join(short)}); regenerate the folder with `spacecl codegen`")


def _check_library_hash(lib: ctypes.CDLL, manifest: dict, path: Path) -> None:
    model = manifest["model"]
    try:
        fn = getattr(lib, f"{model}_model_hash")
    except AttributeError:
        raise StaleLibraryError(f"{path}: has no {model}_model_hash(); it was not built from generated/{model}; "
                                f"run `spacecl build {model}`") from None
    fn.restype, fn.argtypes = ctypes.c_char_p, []
    built = fn().decode()
    if built != manifest["model_hash"]:
        raise StaleLibraryError(f"{path}: built for model hash {built[:12]}..., but generated/{model} has "
                                f"{manifest['model_hash'][:12]}...; run `spacecl build {model}`")


def _check_manifest_digest(lib: ctypes.CDLL, manifest: dict, folder: Path, path: Path) -> None:
    """Refuse a manifest whose sections (h_true, layouts, limits, ...) differ from the ones the library was generated
    with (`<model>_manifest_digest()`, spacecl/manifest_schema.py), naming the keys that differ."""
    model = manifest["model"]
    fix = f"run {regenerate_command(manifest['source'], folder)}"
    try:
        fn = getattr(lib, f"{model}_manifest_digest")
        fn.restype, fn.argtypes = ctypes.c_char_p, []
        built = manifest_schema.parse_digest_text(fn().decode("ascii", errors="replace"))
    except (AttributeError, ValueError) as err:
        raise StaleLibraryError(f"{path}: no manifest digest ({err}); {fix}") from None
    own = manifest_schema.section_digests(manifest)
    edited = sorted(key for key in set(built) | set(own) if built.get(key) != own.get(key))
    if edited:
        raise StaleLibraryError(f"{folder / 'manifest.json'}: {', '.join(edited)} differ from what the library was "
                                f"generated with (edited by hand?); {fix}")


class CFunction:
    """One generated function with its own preallocated buffers (one instance per user of it)."""

    def __init__(self, lib: ctypes.CDLL, entry: dict):
        self.name = entry["name"]
        self.input_names = tuple(p["name"] for p in entry["inputs"])
        self.output_names = tuple(p["name"] for p in entry["outputs"])
        self.input_shapes = tuple(_shape(p) for p in entry["inputs"])
        self.output_shapes = tuple(_shape(p) for p in entry["outputs"])
        # column-major like the C reads them (a matrix input, e.g. Hbmo, is copied in transposed otherwise), the
        # ports of each direction one after the other in one buffer, so that consecutive ports are one `span`
        self._input_block, self.inputs = _packed(self.input_shapes)
        self._output_block, self.outputs = _packed(self.output_shapes)
        work = entry["work"]
        self._arg = (ctypes.c_void_p * work["sz_arg"])(*(a.ctypes.data for a in self.inputs))
        self._res = (ctypes.c_void_p * work["sz_res"])(*(a.ctypes.data for a in self.outputs))
        self._iw = np.zeros(max(work["sz_iw"], 1), dtype=np.int64)
        self._w = np.zeros(max(work["sz_w"], 1))
        fn = getattr(lib, self.name)
        fn.restype = ctypes.c_int   # no argtypes: the prebuilt c_void_p/c_int objects pass without conversion
        self._call = functools.partial(fn, ctypes.c_void_p(ctypes.addressof(self._arg)),
                                       ctypes.c_void_p(ctypes.addressof(self._res)),
                                       ctypes.c_void_p(self._iw.ctypes.data), ctypes.c_void_p(self._w.ctypes.data),
                                       ctypes.c_int(0))
        # The hot-loop path: evaluate on the current `inputs`, results in `outputs`; no checks, no method frame.
        self.call_unchecked = self._call

    def input_span(self, first: str, last: str) -> np.ndarray:
        """The inputs `first` .. `last` (consecutive ports) as one flat view, e.g. a state qb, theta, nu."""
        return self._span(self._input_block, self.input_names, self.input_shapes, first, last)

    def output_span(self, first: str, last: str) -> np.ndarray:
        """The outputs `first` .. `last` (consecutive ports) as one flat view, overwritten by every call."""
        return self._span(self._output_block, self.output_names, self.output_shapes, first, last)

    def _span(self, block, names, shapes, first: str, last: str) -> np.ndarray:
        i, j = names.index(first), names.index(last)
        if j < i:
            raise ValueError(f"{self.name}: port {last!r} comes before {first!r}")
        start = sum(math.prod(shape) for shape in shapes[:i])
        return block[start:start + sum(math.prod(shape) for shape in shapes[i:j + 1])]

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        """Checked evaluation: each argument must have its input's shape (a column may be given flat) and be finite."""
        self.load(*args)
        return self.run()

    def load(self, *args) -> None:
        """Check the arguments and copy them into `inputs`; nothing reaches C."""
        if len(args) != len(self.inputs):
            raise ShapeError(f"{self.name}: takes {len(self.inputs)} arguments {self.input_names}, got {len(args)}")
        for name, shape, buffer, value in zip(self.input_names, self.input_shapes, self.inputs, args):
            buffer[...] = self._checked(name, shape, value)

    def run(self) -> tuple[np.ndarray, ...]:
        """Evaluate on `inputs` and return copies of the outputs."""
        if self._call() != 0:
            raise LibraryError(f"{self.name}: the generated function returned an error")
        return tuple(out.copy() for out in self.outputs)

    def _checked(self, name: str, shape: tuple[int, ...], value) -> np.ndarray:
        array = np.asarray(value, dtype=float)
        if array.shape != shape and not (len(shape) == 1 and array.shape == shape + (1,)):
            raise ShapeError(f"{self.name}: argument '{name}' must have shape {shape}, got {array.shape}")
        array = array.reshape(shape)
        ok = np.isfinite(array) | (array == math.inf) if name in UNBOUNDED_INPUTS else np.isfinite(array)
        if not ok.all():
            bad = np.flatnonzero(~ok)
            raise NonFiniteError(f"{self.name}: argument '{name}' has a non-finite entry at index {bad[0]} "
                                 f"({array.flat[bad[0]]})")
        return array


UNBOUNDED_INPUTS = ("effort", "fault_p")    # inputs that take +inf (no limit): effort limits, accel_limit, lock_time


def _packed(shapes: tuple[tuple[int, ...], ...]) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """One zeroed buffer and, for each shape, a column-major view of the next part of it."""
    sizes = [math.prod(shape) for shape in shapes]
    block = np.zeros(sum(sizes))
    views, start = [], 0
    for shape, size in zip(shapes, sizes):
        views.append(block[start:start + size].reshape(shape, order="F"))
        start += size
    return block, tuple(views)


def _shape(port: dict) -> tuple[int, ...]:
    rows, cols = port["shape"]
    return (rows,) if cols == 1 else (rows, cols)
