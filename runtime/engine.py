"""The C loop (embedded/loop.c): the whole closed loop in C, run by the default engine in its own process when
it covers the scenario (`simulate_in_process`), or as the C engines: an executable on the host ("c") or under
QEMU on the Cortex-M boards ("qemu-m7": mps2-an500, double; "qemu-m4f": mps2-an386, float).

Python reads the scenario and packs what the loop starts from exactly as the stepwise loop does (it builds the
run's Controller and GeneratedEstimator and takes their state and parameter vectors), and reads the loop's rows
back into the same SimulationResult, so `summary.json` is computed by the same code. In process, the loop is a
shared library (built once per structural variant into the model's cache folder, linked against the very library
the stepwise loop calls) whose data Python sets, run a piece of PIECE_ROWS rows at a time; the C engines write
the data into loop_data.h/.c, build an executable and read its rows from a file.

What the loop covers today: sensors with noise (any preset, tachometers or differenced encoders) and the `[faults]`
(the generated sensor_fault and actuator_faults inject them, sample_screen screens every sample), either drive (joint accelerations, or the torque drive: the generated torque_drive's computed torque at
the last accepted sample, clipped at the effort limits, into plant_step_torque), the information law on the reduced form or concurrent learning and the
gradient law on the derivative form, the pseudoinverse priority and the generated bounded QP. The loop calls
the steps the stepwise loop calls (sensor_sample, estimator_step or concurrent_step, controller_step or
controller_qp_step, named in loop_data.h); the sensor errors are drawn here by the stepwise loop's SensorSuite,
from the scenario's seed, and handed to the loop a sample at a time, so every engine consumes the same noise
sequence. Anything else (Clarabel among it: it is Python) the default engine steps in Python, and the C engines
refuse naming the key (ScenarioError).

A run stops where the stepwise loop stops: at the first non-finite state or estimate (or, in double, a failed
estimator update), its rows up to there kept in the result that SimulationDiverged carries.

This module runs a scenario by the C loop; what the loop is given is runtime/loop_data.py, the in-process library
runtime/loop_library.py, the executables on the host and the boards runtime/loop_executables.py, and the reading
of its rows back into the result runtime/loop_rows.py.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from spacecl.runtime.estimates import GENERATED_STEPS, generated_pairs
from spacecl.runtime.model import Model
from spacecl.runtime.preflight import check_run
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.results import SimulationResult, deferred_interrupts
from spacecl.runtime import recording
from spacecl.runtime.recording import progress_bar
from spacecl.runtime.run_start import start_run
from spacecl.errors import LibraryError, ScenarioError, SimulationInterrupted
from spacecl.runtime.loop_data import loop_header, write_data, write_errors
from spacecl.runtime.loop_executables import run_board, run_host
from spacecl.runtime.loop_library import LoopLibrary
from spacecl.runtime.loop_rows import Reader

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
        encoder0 = write_errors(work, run.sensors, scenario.steps, run.theta0, real)
        write_data(work, model, real, scenario.steps, scenario.dt, run, encoder0)
        launch = run_host if engine == "c" else lambda *args: run_board(*args, *BOARDS[engine])
        chunks, wall = launch(work, model, run, recording.CHUNK_ROWS)
        reader = Reader(model, scenario, run, stop_on_failure=real == "double")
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
    loop = LoopLibrary.load(model, loop_header(model, run))
    total, sensors = scenario.steps + 1, run.sensors
    reader = Reader(model, scenario, run, stop_on_failure=True)
    buffer = np.empty((min(PIECE_ROWS, recording.CHUNK_ROWS, total), loop.row))     # no more than a chunk
    bar = progress_bar(scenario.steps, progress)

    def piece(errors: np.ndarray | None) -> None:
        """The next rows of the run, taken; `errors`: their sensor errors (drawn here when None)."""
        count = min(len(buffer), total - reader.seen)
        if errors is None and sensors.loop_input_width:
            errors = sensors.loop_inputs(count)
        reader.take(buffer[:loop.rows(count, buffer, errors)])
        if bar is not None:
            bar.update(min(reader.seen, scenario.steps) - bar.n)

    with loop.lock:
        start = time.perf_counter()
        try:
            with deferred_interrupts():    # the start and the first piece: an interrupted run keeps its first rows
                errors = sensors.loop_inputs(len(buffer)) if sensors.loop_input_width else None   # before encoder0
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


def not_covered(scenario: Scenario) -> str | None:
    """What of the scenario the C loop does not run ("KEY: why"), or None when it runs all of it."""
    law = (scenario.estimator.law, scenario.estimator.form)
    if law not in GENERATED_STEPS:
        steps = "; ".join(generated_pairs(step) for step in dict.fromkeys(GENERATED_STEPS.values()))
        return f"estimator: the C loop runs {steps}, not {law[0]!r} on {law[1]!r}"
    controller = scenario.controller
    if controller.prioritization == "qp" and controller.qp_solver != "generated":
        return (f"controller.qp_solver: the C loop runs the generated QP (\"generated\"), not {controller.qp_solver!r} "
                "(Clarabel runs in Python: use the default engine)")
    return None

