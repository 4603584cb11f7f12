"""The C loop as a shared library in this process (the default engine): built once per structural variant into
the model's cache folder, linked against the library the stepwise loop calls, loaded once per process; its data
set from Python and its rows written into a buffer, a piece at a time."""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shlex
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np

from spacecl.runtime.library import COMPILE_FLAGS, compiler
from spacecl.runtime.model import Model
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.run_start import RunStart
from spacecl.errors import LibraryError
from spacecl.paths import CACHE_DIR, EMBEDDED_DIR, cache_lock
from spacecl.runtime.loop_data import data_source, loop_arrays


class LoopLibrary:
    """The C loop of one structural variant (the loop_data.h of `loop_header`: model, steps called, sizes) as a shared
    library in the model's cache folder, loaded once per process; `lock` serializes its runs (the loop's state is
    static)."""

    _loaded: dict[Path, "LoopLibrary"] = {}
    _guard = threading.Lock()
    SOURCES = ("loop.c", "loop_library.c")

    def __init__(self, path: Path, row: int):
        self.lib, self.row, self.lock = ctypes.CDLL(str(path)), row, threading.Lock()
        self._rows = self.lib.spacecl_loop_rows
        self._rows.restype = ctypes.c_long
        self._rows.argtypes = (ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long)

    @classmethod
    def load(cls, model: Model, header: tuple[str, int]) -> "LoopLibrary":
        text, row = header
        data = data_source(text)
        flags = (*COMPILE_FLAGS, "-Wl,-Bsymbolic", "-DLOOP_LIBRARY")
        files = json.dumps(model.manifest["files"], sort_keys=True)     # the generated C (its sizes) it links to
        digest = hashlib.sha256("\0".join([text, data, compiler(), *flags, str(model.library), files]).encode())
        for name in cls.SOURCES:
            digest.update((EMBEDDED_DIR / name).read_bytes())
        folder = model.library.parent if os.access(model.library.parent, os.W_OK) else CACHE_DIR / "loops"
        path = folder / f"loop-{digest.hexdigest()[:16]}.so"
        with cls._guard:
            if path not in cls._loaded:
                if not path.is_file():
                    _build_loop_library(path, model, text, data, flags, cls.SOURCES)
                cls._loaded[path] = cls(path, row)
            return cls._loaded[path]

    def start(self, scenario: Scenario, run: RunStart, encoder0: np.ndarray) -> None:
        """Set the run's data and its state before row 0."""
        ctypes.c_long.in_dll(self.lib, "loop_steps").value = scenario.steps
        ctypes.c_double.in_dll(self.lib, "loop_dt").value = scenario.dt
        for name, value in loop_arrays(run, encoder0).items():
            target = np.ctypeslib.as_array((ctypes.c_double * len(value)).in_dll(self.lib, name))
            target[:] = value
        self.lib.loop_begin()

    def estimate(self) -> dict[str, np.ndarray]:
        """The estimate the loop's next row starts with: h_control and L."""
        out = np.empty(13)
        self.lib.loop_estimate(out.ctypes.data_as(ctypes.c_void_p))
        return {"h_control": out[:10], "L": out[10:]}

    def rows(self, count: int, out: np.ndarray, errors: np.ndarray | None) -> int:
        """The run's next `count` rows (the run has that many left) into out[:count]; how many were written."""
        if out.shape[1] != self.row or not out.flags.c_contiguous or len(out) < count:
            raise ValueError(f"the loop's row buffer must be C-contiguous, {count} x {self.row}")
        errors = None if errors is None else np.ascontiguousarray(errors, dtype=np.float64)
        written = self._rows(count, out.ctypes.data, None if errors is None else errors.ctypes.data,
                             0 if errors is None else errors.size)
        if written < 0:
            raise LibraryError("the in-process C loop ran out of sensor errors")
        if written != count:        # its state is not this run's (another run started it over?)
            raise LibraryError(f"the in-process C loop wrote {written} rows where the run has {count} more")
        return written


def _build_loop_library(path: Path, model: Model, header: str, data: str, flags: tuple, sources: tuple) -> None:
    with cache_lock(path.parent):
        if path.is_file():
            return
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            work = Path(tmp)
            (work / "loop_data.h").write_text(header)
            (work / "loop_data.c").write_text(data)
            lib = model.library
            out = work / path.name
            cmd = [compiler(), *flags, "-I", str(work), "-I", str(model.folder),
                   *(str(EMBEDDED_DIR / name) for name in sources), str(work / "loop_data.c"), str(lib),
                   f"-Wl,-rpath,{lib.parent}", "-lm", "-o", str(out)]
            result = subprocess.run(cmd, capture_output=True, text=True)
            if result.returncode != 0:
                raise LibraryError(f"could not build the in-process C loop: {shlex.join(cmd)}\n{result.stderr[-3000:]}")
            path.with_suffix(".log").write_text(f"{shlex.join(cmd)}\n{result.stderr}")    # as the model's build.log
            out.replace(path)

