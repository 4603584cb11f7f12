"""The C loop (embedded/loop.c): the whole closed loop in C, run by the default engine in its own process when
it covers the scenario (`simulate_in_process`), or as the C engines: an executable on the host ("c") or under
QEMU on the Cortex-M boards ("qemu-m7": mps2-an500, double; "qemu-m4f": mps2-an386, float).

Python reads the scenario and packs what the loop starts from exactly as the stepwise loop does (it builds the
run's Controller and GeneratedEstimator and takes their state and parameter vectors), and reads the loop's rows
back into the same SimulationResult, so `summary.json` is computed by the same code. In process, the loop is a
shared library (built once per structural variant into the model's cache folder, linked against the very library
the stepwise loop calls) whose data Python sets, run a piece of PIECE_ROWS rows at a time; the C engines write
the data into loop_data.h/.c, build an executable and read its rows from a file.

What the loop covers today: sensors with noise (any preset, tachometers or differenced encoders) but without
faults, either drive (joint accelerations, or the torque drive: the generated torque_drive's computed torque at
the last accepted sample, clipped at the effort limits, into plant_step_torque), the information law on the reduced form or concurrent learning and the
gradient law on the derivative form, the pseudoinverse priority and the generated bounded QP. The loop calls
the steps the stepwise loop calls (sensor_sample, estimator_step or concurrent_step, controller_step or
controller_qp_step, named in loop_data.h); the sensor errors are drawn here by the stepwise loop's SensorSuite,
from the scenario's seed, and handed to the loop a sample at a time, so every engine consumes the same noise
sequence. Anything else (Clarabel among it: it is Python) the default engine steps in Python, and the C engines
refuse naming the key (ScenarioError).

A run stops where the stepwise loop stops: at the first non-finite state or estimate (or, in double, a failed
estimator update), its rows up to there kept in the result that SimulationDiverged carries.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shlex
import struct
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from spacecl.runtime.estimates import GENERATED_STEPS, generated_pairs
from spacecl.runtime.generated_estimators import GeneratedConcurrent
from spacecl.runtime.library import COMPILE_FLAGS, compiler
from spacecl.runtime.model import Model
from spacecl.runtime.preflight import check_run
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.sensors import REJECTION_REASONS, SensorSuite
from spacecl.runtime.results import SimulationResult, deferred_interrupts
from spacecl.runtime import recording
from spacecl.runtime.recording import SCALARS, RawLog, progress_bar
from spacecl.runtime.run_start import RunStart, start_run
from spacecl.runtime.run_summary import EstimatorEnd, divergence, divergence_bound, make_result
from spacecl.errors import LibraryError, ScenarioError, SimulationDiverged, SimulationInterrupted
from spacecl.paths import CACHE_DIR, EMBEDDED_DIR, cache_lock

ENGINES = ("python", "c", "qemu-m7", "qemu-m4f")   # runtime/cli.py offers the same
BOARDS = {"qemu-m7": ("mps2-an500", "double"), "qemu-m4f": ("mps2-an386", "float")}
PIECE_ROWS = 1000       # rows of one in-process loop call (at most): Ctrl-C and the progress bar act between calls


def simulate_engine(model: Model, scenario: Scenario, engine: str, out: str | Path | None = None, every: int = 1,
                    csv: bool = False) -> SimulationResult:
    """Run `scenario` with the C loop of `engine` ("c", "qemu-m7", "qemu-m4f"); `out`, `every` and `csv` as for
    runtime.simulation.simulate: with `out` the loop's rows are read back a chunk at a time and streamed there."""
    if engine not in ENGINES[1:]:
        raise ScenarioError(f"engine {engine!r}: the C engines are {list(ENGINES[1:])}")
    why = not_covered(scenario)
    if why is not None:
        raise ScenarioError(f"--engine c/qemu: {why}")
    check_run(scenario, model.n, out, every)
    run = start_run(model, scenario, out, every, csv, rows=False)
    real = BOARDS[engine][1] if engine in BOARDS else "double"
    with tempfile.TemporaryDirectory(prefix="spacecl-loop-") as tmp:
        work = Path(tmp)
        encoder0 = _write_errors(work, run.sensors, scenario.steps, run.theta0, real)
        _write_data(work, model, real, scenario.steps, scenario.dt, run, encoder0)
        launch = _run_host if engine == "c" else lambda *args: _run_board(*args, *BOARDS[engine])
        chunks, wall = launch(work, model, run, recording.CHUNK_ROWS)
        reader = _Reader(model, scenario, run, stop_on_failure=real == "double")
        for rows in chunks:
            if not reader.take(rows):
                break
        if reader.seen != scenario.steps + 1 and reader.stopped is None:
            raise LibraryError(f"the C loop wrote {reader.seen} rows, expected {scenario.steps + 1}")
    return reader.result(wall, engine)


def simulate_in_process(model: Model, scenario: Scenario, progress: bool = False, out: str | Path | None = None,
                        every: int = 1, csv: bool = False) -> SimulationResult:
    """Run `scenario` (which the C loop must cover: `not_covered`) by the C loop in this process, PIECE_ROWS rows a
    call; the arguments, the result, SimulationDiverged and SimulationInterrupted as runtime.simulation.simulate's,
    every logged channel the same to the last bit but the per-step clocks (the C loop's own, around each call)."""
    why = not_covered(scenario)
    if why is not None:
        raise ScenarioError(f"the in-process C loop: {why}")
    check_run(scenario, model.n, out, every)
    run = start_run(model, scenario, out, every, csv, rows=True)
    loop = _LoopLibrary.load(model, _header(model, run))
    total, sensors = scenario.steps + 1, run.sensors
    reader = _Reader(model, scenario, run, stop_on_failure=True)
    buffer = np.empty((min(PIECE_ROWS, recording.CHUNK_ROWS, total), loop.row))     # no more than a chunk
    bar = progress_bar(scenario.steps, progress)

    def piece(errors: np.ndarray | None) -> None:
        """The next rows of the run, taken; `errors`: their sensor errors (drawn here when None)."""
        count = min(len(buffer), total - reader.seen)
        if errors is None and not sensors.exact:
            errors = sensors.errors(count)
        reader.take(buffer[:loop.rows(count, buffer, errors)])
        if bar is not None:
            bar.update(min(reader.seen, scenario.steps) - bar.n)

    with loop.lock:
        start = time.perf_counter()
        try:
            with deferred_interrupts():    # the start and the first piece: an interrupted run keeps its first rows
                errors = sensors.errors(len(buffer)) if not sensors.exact else None   # before encoder0 (its noise)
                loop.start(scenario, run, sensors.initial_encoder(run.theta0) if sensors.differenced
                           else np.zeros(model.n))
                piece(errors)
            while reader.seen < total and reader.stopped is None:
                with deferred_interrupts():       # Ctrl-C between two pieces: every row taken is complete
                    piece(None)
        except KeyboardInterrupt:
            if reader.seen == 0:               # not from a signal (those wait for the first piece): nothing to keep
                raise
            reader.end = loop.estimate()       # where the next row would start, as the stepwise loop's estimator
            result = reader.result(time.perf_counter() - start, "python", "interrupted")
            raise SimulationInterrupted(f"{scenario.model}: interrupted at t = {reader.seen * scenario.dt:.4g} s; "
                                        f"{reader.seen} rows kept", result) from None
        finally:
            if bar is not None:
                bar.close()
    return reader.result(time.perf_counter() - start, "python")


class _Reader:
    """The loop's rows, a piece at a time, into the recorder as the stepwise loop logs them (`_fill`), where the
    run would stop included: at the first row whose state or estimate is not finite (the stepwise loop stops the
    step before, whose update made it) and, with `stop_on_failure`, after a failed estimator update (the stepwise
    loop raises in it). `result` makes the SimulationResult, raising SimulationDiverged if the run stopped."""

    def __init__(self, model: Model, scenario: Scenario, run: RunStart, stop_on_failure: bool):
        self.model, self.scenario, self.run, self.stop_on_failure = model, scenario, run, stop_on_failure
        self.seen = 0            # rows taken
        self.filled = 0          # rows of the recorder's current chunk
        self.stopped: str | None = None     # why the run stopped
        self.concurrent = _kind(run.estimator) == "concurrent"
        self.layout = _RowLayout(model, run, in_process=run.recorder.row_shape is not None)
        self.counted = {"failed": ("failed",), "alarm": ("alarm",), "outlier": ("outlier",),
                        "projected": ("projected", "updated" if self.concurrent else "accepted")}
        self.counts = dict.fromkeys(self.counted, 0)
        self.end: dict[str, np.ndarray] | None = None    # h_control and L after the last row taken's step

    def take(self, rows: np.ndarray) -> bool:
        """Take the next rows of the run; False once the run has stopped (the rows after the stop dropped)."""
        if not len(rows):
            return self.stopped is None
        kept = self._kept(rows)
        recorder, layout = self.run.recorder, self.layout
        failed = self.stopped == type(self.run.estimator).FAILURE
        ends = kept - 1 if failed or kept == len(rows) else kept
        self.end = {name: block[0].copy() for name, block in layout.split(rows[ends:ends + 1]).items()
                    if name in ("h_control", "L")}     # the next row's start (mid-run, an interrupt's is the C's)
        rows = rows[:kept]
        failed_row = rows[-1:] if failed else None
        while len(rows):
            if self.filled == recorder.capacity:     # a full chunk goes on when more rows come (`result`: the last)
                recorder.flush(self.filled)
                self.filled = 0
            part = rows[:recorder.capacity - self.filled]
            _fill(recorder.log, self.filled, part, layout, self.concurrent)
            fields = _fields(layout.split(part)["est"], layout.estimator_layout)
            for key, names in self.counted.items():
                self.counts[key] += _count(fields, *names)
            self.filled += len(part)
            self.seen += len(part)
            rows = rows[len(part):]
        if failed_row is not None:
            self._unlog_failed(failed_row)
        return self.stopped is None

    def _unlog_failed(self, row: np.ndarray) -> None:
        """The failed step's row as the stepwise loop leaves it, raising in the estimator's commit: its truth,
        estimate, sample and applied command logged, not the rest; the step's projection and alarm not counted."""
        log, at = self.run.recorder.log, self.filled - 1
        for channel in (log.ddtheta, log.dnu, log.d, log.h_sigma, log.L_sigma, log.h_covariance, log.scalars, log.A,
                        log.b):
            if channel is not None:
                channel[at] = np.nan
        fields = _fields(self.layout.split(row)["est"], self.layout.estimator_layout)
        for key in ("failed", "alarm", "projected"):
            self.counts[key] -= _count(fields, *self.counted[key])

    def _kept(self, rows: np.ndarray) -> int:
        """How many of the rows the run keeps (all of them, unless it stops among them: then `stopped` says why)."""
        n, blocks = self.model.n, self.layout.split(rows)
        bad = ~(np.isfinite(blocks["h"]).all(axis=1) & np.isfinite(blocks["x"][:, 7 + n:]).all(axis=1))
        bad[rows[:, 0] == 0] = False            # the initial state is the scenario's
        if self.stop_on_failure:
            failed = np.flatnonzero(_fields(blocks["est"], self.layout.estimator_layout)["failed"] > 0)
        else:
            failed = np.array([], dtype=int)
        h0 = self.scenario.estimator.initial * self.run.h_true
        away = np.abs(blocks["h"] - h0) > divergence_bound(self.scenario, h0)
        far = away.any(axis=1)
        bad |= far
        first_bad = int(np.argmax(bad)) if bad.any() else len(rows)
        if failed.size and failed[0] < first_bad:          # the step that failed is kept, as the stepwise loop's
            self.stopped = type(self.run.estimator).FAILURE
            return int(failed[0]) + 1
        if first_bad < len(rows):
            why = divergence(blocks["h"][first_bad], h0) if far[first_bad] else "non-finite state or estimate"
            self.stopped = f"{why} at t = {rows[first_bad, 0] * self.scenario.dt:.4g} s"
        return first_bad

    def result(self, wall: float, engine: str, stopped: str | None = None) -> SimulationResult:
        """The run's result; SimulationDiverged with it when the run stopped."""
        run, scenario = self.run, self.scenario
        run.recorder.flush(self.filled, last=True)
        end = EstimatorEnd(h_control=self.end["h_control"], L=None if run.estimator.L is None else self.end["L"],
                           projections=self.counts["projected"], residual_alarms=self.counts["alarm"])
        rejected = dict.fromkeys(REJECTION_REASONS, 0)
        rejected["outlier"] = self.counts["outlier"]
        result = make_result(self.model, scenario, run.h_true, run.recorder, run.recorder.sink.series(), wall, end,
                             rejected, run.L0, run.P0)
        result.summary["engine"] = engine
        result.summary["loop"] = "c"
        result.summary["stopped"] = "diverged" if self.stopped is not None else stopped
        if not self.stop_on_failure:           # dropped updates (single precision: expected)
            result.summary["estimator_failures"] = self.counts["failed"]
        if self.stopped is not None:
            raise SimulationDiverged(f"{scenario.model}: the run diverged ({self.stopped}); {self.seen} rows kept",
                                     result)
        return result


class _LoopLibrary:
    """The C loop of one structural variant (the loop_data.h of `_header`: model, steps called, sizes) as a shared
    library in the model's cache folder, loaded once per process; `lock` serializes its runs (the loop's state is
    static)."""

    _loaded: dict[Path, "_LoopLibrary"] = {}
    _guard = threading.Lock()
    SOURCES = ("loop.c", "loop_library.c")

    def __init__(self, path: Path, row: int):
        self.lib, self.row, self.lock = ctypes.CDLL(str(path)), row, threading.Lock()
        self._rows = self.lib.spacecl_loop_rows
        self._rows.restype = ctypes.c_long
        self._rows.argtypes = (ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long)

    @classmethod
    def load(cls, model: Model, header: tuple[str, int]) -> "_LoopLibrary":
        text, row = header
        data = _data_source(text)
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
        for name, value in _arrays(run, encoder0).items():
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


def _kind(estimator) -> str:
    """The generated step an estimator runs: "concurrent" (concurrent_step) or "estimator" (estimator_step)."""
    return "concurrent" if isinstance(estimator, GeneratedConcurrent) else "estimator"


def not_covered(scenario: Scenario) -> str | None:
    """What of the scenario the C loop does not run ("KEY: why"), or None when it runs all of it."""
    if scenario.faults != type(scenario.faults)():
        return "faults: the C loop runs without faults"
    law = (scenario.estimator.law, scenario.estimator.form)
    if law not in GENERATED_STEPS:
        steps = "; ".join(generated_pairs(step) for step in dict.fromkeys(GENERATED_STEPS.values()))
        return f"estimator: the C loop runs {steps}, not {law[0]!r} on {law[1]!r}"
    controller = scenario.controller
    if controller.prioritization == "qp" and controller.qp_solver != "generated":
        return (f"controller.qp_solver: the C loop runs the generated QP (\"generated\"), not {controller.qp_solver!r} "
                "(Clarabel runs in Python: use the default engine)")
    return None


class _RowLayout:
    """The blocks of one row of the loop after its step index, in embedded/loop.c's order (name -> columns); the
    in-process library's rows end with the step's clocks and the identification rows used (A column-major, b)."""

    def __init__(self, model: Model, run: RunStart, in_process: bool):
        controller, estimator = run.controller, run.estimator
        layouts, n, kind = model.manifest["layouts"], model.n, _kind(estimator)
        self.torque = run.torque
        self.controller_layout, self.estimator_layout = layouts[controller.diagnostics], layouts[f"{kind}_diagnostics"]
        form = estimator.form
        self.used_shape = (form.row_count, form.size) if in_process else None
        blocks = [("x", 13 + 2 * n), ("meas", 13 + 2 * n), ("h", 10), ("L", 3), ("h_control", 10), ("ddtheta", n),
                  ("dnu", 6 + n), ("ctl", _size(self.controller_layout)), ("est", _size(self.estimator_layout))]
        if run.torque:
            blocks += [("tau_cmd", n), ("tau_applied", n)]
        if in_process:
            blocks += [("clocks", 3), ("A", form.row_count * form.size), ("b", form.row_count)]
        self.blocks, at = {}, 1
        for name, size in blocks:
            self.blocks[name], at = slice(at, at + size), at + size
        self.width = at

    def split(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The rows' blocks by name (views)."""
        return {name: rows[:, columns] for name, columns in self.blocks.items()}


def _size(layout: list[dict]) -> int:
    return sum(f["size"] for f in layout)


def _literal(value: float, real: str) -> str:
    if np.isinf(value):           # an effort without a limit (math.h's constants: C has no inf literal)
        return ("-" if value < 0 else "") + ("HUGE_VALF" if real == "float" else "HUGE_VAL")
    if real == "float":
        return f"{np.float32(value)!r}".replace("np.float32(", "").rstrip(")") + "f"
    return repr(float(value))


def _write_errors(work: Path, sensors: SensorSuite, steps: int, theta0: np.ndarray, real: str) -> np.ndarray:
    """The sensor errors of the run's steps + 1 samples, raw in the loop's precision, into loop_errors.bin (none
    when the sensors report the state exactly); returns the encoder reading before the first sample (what
    differenced rates need; zeros otherwise)."""
    if sensors.exact:
        return np.zeros(sensors.n)
    with open(work / "loop_errors.bin", "wb") as f:      # a chunk at a time: the draws are the same
        chunk = recording.CHUNK_ROWS
        for start in range(0, steps + 1, chunk):
            sensors.errors(min(chunk, steps + 1 - start)).astype(
                np.float32 if real == "float" else np.float64).tofile(f)
    return sensors.initial_encoder(theta0) if sensors.differenced else np.zeros(sensors.n)


def _header(model: Model, run: RunStart, steps: int | None = None) -> tuple[str, int]:
    """loop_data.h of a run and the width of the loop's rows. With `steps` (an executable) its data are constants
    (`_write_data`); without (the in-process library) they are variables the runtime sets, and the rows carry the
    identification rows used."""
    controller, estimator, sensors = run.controller, run.estimator, run.sensors
    name, kind = model.name, _kind(estimator)
    layouts = model.manifest["layouts"]
    row = _RowLayout(model, run, in_process=steps is None)
    diag = {f["name"]: f["offset"] for f in layouts[f"{kind}_diagnostics"]}
    used = diag["updated" if kind == "concurrent" else "accepted"]
    rows_a, rows_b = (row.blocks["A"].stop - row.blocks["A"].start, row.used_shape[0]) if steps is None else (0, 0)
    header = ["#ifndef LOOP_DATA_H", "#define LOOP_DATA_H", f'#include "{name}.h"', f"#define LOOP_MODEL {name}",
              f"#define LOOP_CONTROLLER {controller.function}", f"#define LOOP_N {model.n}",
              f"#define LOOP_STEPS {steps}L" if steps is not None else "#define LOOP_STEPS loop_steps",
              f"#define LOOP_ESTIMATOR {kind}_step", f"#define LOOP_CONCURRENT {int(kind == 'concurrent')}",
              f"#define LOOP_EST_STATE {_size(layouts[f'{kind}_state'])}",
              f"#define LOOP_EST_DIAG {_size(row.estimator_layout)}",
              f"#define LOOP_CTL_STATE {_size(layouts['controller_state'])}",
              f"#define LOOP_CTL_DIAG {_size(row.controller_layout)}",
              f"#define LOOP_EST_OUTLIER {diag.get('outlier', -1)}", f"#define LOOP_EST_USED {used}",
              f"#define LOOP_EST_SIGMA {diag.get('h_sigma', -1)}",
              f"#define LOOP_USED_ROWS {rows_a + rows_b}", f"#define LOOP_ROWS_B {rows_b}",
              f"#define LOOP_CLOCKS {int(steps is None)}", f"#define LOOP_TORQUE {int(run.torque)}",
              f"#define LOOP_NOISE {int(not sensors.exact)}",
              f"#define LOOP_SENSOR_ERRORS {_size(layouts['sensor_errors'])}", f"#define LOOP_ROW {row.width}"]
    const = "const " if steps is not None else ""
    if steps is None:
        header.append("extern long loop_steps;")
    else:
        header.append("extern const char loop_errors_path[];")
    header.append(f"extern {const}casadi_real loop_dt;")
    arrays = _arrays(run, np.zeros(model.n))        # their sizes: the values are the runtime's (`_LoopLibrary.start`)
    header += [f"extern {const}casadi_real {key}[{len(value)}];" for key, value in arrays.items()]
    return "\n".join(header + ["#endif", ""]), row.width


def _arrays(run: RunStart, encoder0: np.ndarray) -> dict[str, np.ndarray]:
    """The loop's data arrays for a run (their sizes declared in loop_data.h: `_header`)."""
    estimator, controller = run.estimator, run.controller
    arrays = {"loop_h_true": run.h_true, "loop_qb0": run.qb0, "loop_theta0": run.theta0, "loop_nu0": run.nu0,
              "loop_est_state0": estimator._fn.inputs[0], "loop_est_p": estimator._fn.inputs[-1],
              "loop_ctl_state0": controller._step.inputs[0], "loop_ctl_p": controller._step.inputs[7],
              "loop_sensor_p": run.sensors.parameters, "loop_encoder0": encoder0}
    if run.torque:
        arrays["loop_effort"] = run.effort        # the torque drive's effort limits (inf: none)
        arrays["loop_drive_confidence"] = np.array([run.confidence])    # its drive_model's
    return arrays


def _data_source(header: str) -> str:
    """loop_data.c of the in-process library: its variables, zero until the runtime sets them."""
    declared = [line.removeprefix("extern ") for line in header.splitlines() if line.startswith("extern ")]
    return "\n".join(['#include "loop_data.h"', *declared, ""])


def _write_data(work: Path, model: Model, real: str, steps: int, dt: float, run: RunStart, encoder0: np.ndarray) -> None:
    """loop_data.h and loop_data.c of an executable: the run's data as constants."""
    header, _ = _header(model, run, steps)
    (work / "loop_data.h").write_text(header)
    path = str(work / "loop_errors.bin")
    if '"' in path or "\\" in path:
        raise LibraryError(f"the temporary folder {work} has a quote or a backslash in its name")
    body = ["#include <math.h>", '#include "loop_data.h"', f"const casadi_real loop_dt = {_literal(dt, real)};",
            f'const char loop_errors_path[] = "{path}";']
    for key, value in _arrays(run, encoder0).items():
        body.append(f"const casadi_real {key}[{len(value)}] = {{{', '.join(_literal(v, real) for v in value)}}};")
    (work / "loop_data.c").write_text("\n".join(body + [""]))


def _run_host(work: Path, model: Model, run: RunStart, chunk: int):
    """Build the loop against the cached library the default engine runs, run it; its rows (an iterator of
    arrays of `chunk` rows, read from its file) and the run's wall time (the executable's, the build not
    included)."""
    lib = model.library
    exe = work / "loop"
    flags = [f for f in COMPILE_FLAGS if f not in ("-fPIC", "-shared")]
    cmd = [compiler(), *flags, "-I", str(lib.parent), "-I", str(work), "-I", str(model.folder),
           str(EMBEDDED_DIR / "loop.c"), str(EMBEDDED_DIR / "loop_host.c"), str(work / "loop_data.c"), str(lib),
           f"-Wl,-rpath,{lib.parent}", "-lm", "-o", str(exe)]
    _check(subprocess.run(cmd, capture_output=True, text=True), "build the C loop")
    rows = work / "loop_rows.bin"
    start = time.perf_counter()
    with rows.open("wb") as out:      # a file, not a pipe: reading a pipe's 20 MB while it runs cost 0.17 s of 0.6
        ran = subprocess.run([str(exe)], stdout=out, stderr=subprocess.PIPE)
    wall = time.perf_counter() - start
    if ran.returncode != 0:
        why = " (it ran out of sensor errors: loop_errors.bin is shorter than the run)" if ran.returncode == 3 else ""
        raise LibraryError(f"the C loop exited with {ran.returncode}{why}: {ran.stderr.decode()[-2000:]}")
    return _row_chunks(rows, _RowLayout(model, run, in_process=False).width, chunk), wall


def _row_chunks(path: Path, width: int, chunk: int):
    """The rows of a file of doubles, `chunk` rows at a time."""
    with path.open("rb") as f:
        while (rows := np.fromfile(f, dtype=np.float64, count=chunk * width)).size:
            if rows.size % width:
                raise LibraryError(f"{path}: a partial row at its end ({rows.size % width} of {width} values)")
            yield rows.reshape(-1, width)


def _run_board(work: Path, model: Model, run: RunStart, chunk: int, board_name: str,
               real: str):
    """Cross-build the loop for a board and precision, run it under QEMU; its rows (as doubles, in chunks of
    `chunk` rows of QEMU's output, which is read whole: a board's run is short) and QEMU's wall time (the build
    not included)."""
    from spacecl.codegen import cross
    board = cross.BOARDS[board_name]
    src = cross.source_folder(model.name, real, model.folder.parent)
    objects = [cross.model_object(model.name, real, board, model.folder.parent),
               cross.compile_object(EMBEDDED_DIR / "loop.c", board, work / "loop.o", include=(src, work)),
               cross.compile_object(EMBEDDED_DIR / "loop_target.c", board, work / "loop_target.o",
                                    include=(src, work, EMBEDDED_DIR)),
               cross.compile_object(work / "loop_data.c", board, work / "loop_data.o", include=(src, work)),
               cross.compile_object(EMBEDDED_DIR / "startup.c", board, work / "startup.o", include=(EMBEDDED_DIR,)),
               cross.compile_object(EMBEDDED_DIR / "semihost.c", board, work / "semihost.o")]
    elf = work / "loop.elf"
    cross.link(objects, board, elf)
    start = time.perf_counter()
    output = cross.run(elf, board, timeout=3600.0)
    wall = time.perf_counter() - start
    fmt, width = ("<f", 4) if real == "float" else ("<d", 8)
    rows = [[struct.unpack(fmt, int(word, 16).to_bytes(width, "little"))[0] for word in line.split()]
            for line in output.splitlines() if line and line != "END" and all(c in "0123456789abcdef " for c in line)]
    rows = np.array(rows, dtype=float)
    return (rows[i:i + chunk] for i in range(0, len(rows), chunk)), wall


def _check(result: subprocess.CompletedProcess, what: str) -> None:
    if result.returncode != 0:
        raise LibraryError(f"could not {what}:\n{result.stderr[-3000:]}")


def _fill(log: RawLog, at: int, rows: np.ndarray, layout: _RowLayout, concurrent: bool) -> None:
    """Rows at .. at + len(rows) - 1 of `log` filled as the stepwise loop fills them, from the loop's rows."""
    k = len(rows)
    log = log.view(at + k)
    blocks = layout.split(rows)
    for name in ("x", "meas", "h", "L", "ddtheta", "dnu"):
        getattr(log, name)[at:] = blocks[name]
    if layout.used_shape is not None:              # each A column-major, as RawLog keeps it
        rows_count, size = layout.used_shape
        log.A[at:] = blocks["A"].reshape(k, size, rows_count).transpose(0, 2, 1)
        log.b[at:] = blocks["b"]
        for j, name in enumerate(("controller_us", "estimator_us", "plant_us")):
            log.scalars[at:, SCALARS.index(name)] = blocks["clocks"][:, j]
    c = _fields(blocks["ctl"], layout.controller_layout)
    e = _fields(blocks["est"], layout.estimator_layout)
    log.applied[at:] = log.ddtheta[at:]            # no actuator faults
    if layout.torque:
        log.tau_cmd[at:], log.tau_applied[at:] = blocks["tau_cmd"], blocks["tau_applied"]
    zero = np.where(np.isnan(c["damped"]), np.nan, 0.0)      # NaN on the final row, as the stepwise loop logs
    d = log.d[at:]
    if concurrent:      # what GeneratedConcurrent's report gives the stepwise loop's log
        updated = e["updated"] > 0
        d[updated] = e["d"][updated]
        estimated = {"lambda_min": np.where(updated, e["lambda_min"], np.nan),
                     "p_used": np.where(updated, e["p_used"], np.nan), "xi2": np.where(updated, e["xi2"], np.nan),
                     "outlier_distance": np.full(k, np.nan),        # no outlier test on this form
                     "projected": np.where(np.isnan(c["damped"]), np.nan, e["projected"]),
                     "well_posed": np.where(updated, 1.0, np.nan)}
        rejected = -1.0
    else:
        accepted = e["accepted"] > 0
        rejected = np.where(e["outlier"] > 0, REJECTION_REASONS.index("outlier"), -1.0)
        d[accepted] = 1.0
        for name in ("h_sigma", "L_sigma", "h_covariance"):     # none on the last row
            getattr(log, name)[at:] = np.where(np.isnan(c["damped"])[:, None], np.nan, e[name])
        estimated = {"lambda_min": np.full(k, np.nan), "p_used": np.where(accepted, 0.0, np.nan),
                     "xi2": np.where(accepted, e["xi2"], np.nan), "outlier_distance": e["distance"],
                     "projected": e["projected"], "well_posed": np.where(accepted, e["well_posed"], np.nan)}
    values = {"sigma_min": c["sigma_min"], "damped": c["damped"], "hbo_indefinite": c["hbo_indefinite"],
              "non_finite": c["non_finite"],
              "qp_slack": c.get("qp_slack", zero), "qp_fallback": c.get("qp_fallback", zero), "qp_almost": zero,
              "qp_bound_conflict": c.get("qp_bound_conflict", zero), "rejected": zero + rejected, **estimated}
    for j, name in enumerate(SCALARS):
        if name in values:
            log.scalars[at:, j] = values[name]


def _fields(block: np.ndarray, layout: list[dict]) -> dict[str, np.ndarray]:
    """A vector's columns of the rows by field name (a one-entry field as a column of values)."""
    return {f["name"]: block[:, f["offset"]] if f["size"] == 1 else block[:, f["offset"]:f["offset"] + f["size"]]
            for f in layout}


def _count(fields: dict[str, np.ndarray], *names: str) -> int:
    """Rows whose estimator diagnostics `names` are all set (0 when the step has no such field)."""
    if any(name not in fields for name in names):
        return 0
    return int(np.sum(np.all([fields[name] > 0 for name in names], axis=0)))
