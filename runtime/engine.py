"""The C engines: the whole closed loop in C (embedded/loop.c) on the host ("c") or under QEMU on the Cortex-M
boards ("qemu-m7": mps2-an500, double; "qemu-m4f": mps2-an386, float).

Python reads the scenario and packs what the loop starts from exactly as the default engine does (it builds
the run's Controller and GeneratedEstimator and takes their state and parameter vectors), writes it into
loop_data.h/.c, builds the loop (on the host against the very library the default engine loads), runs it
and reads its rows back into the same SimulationResult, so `summary.json` is computed by the same code.

What the loop covers today: sensors with noise (any preset, tachometers or differenced encoders) but without
faults, the acceleration drive, the information law on the reduced form or concurrent learning and the
gradient law on the derivative form, the pseudoinverse priority and the generated bounded QP. The loop calls
the steps the default engine calls (sensor_sample, estimator_step or concurrent_step, controller_step or
controller_qp_step, named in loop_data.h); the sensor errors are drawn here by the default engine's
SensorSuite, from the scenario's seed, and written to a file the loop reads a sample at a time, so both
engines consume the same noise sequence. Anything else (Clarabel among it: it is Python) is refused naming the
key (ScenarioError).
"""

from __future__ import annotations

import struct
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.controller import Controller
from runtime.estimator import GeneratedConcurrent, GeneratedEstimator
from runtime.library import COMPILE_FLAGS, compiler
from runtime.model import Model
from runtime.plant import momentum_about_com
from runtime.preflight import check_run
from runtime.scenario import Scenario, truth_parameters
from runtime.sensors import REJECTION_REASONS, SensorSuite
from runtime.results import MemorySink, SeriesWriter, SimulationResult
from runtime.simulation import CHUNK_ROWS, SCALARS, EstimatorEnd, RawLog, Recorder, initial_velocity, make_result
from spacecl.errors import LibraryError, ScenarioError, SimulationDiverged
from spacecl.paths import EMBEDDED_DIR

ENGINES = ("python", "c", "qemu-m7", "qemu-m4f")   # runtime/cli.py offers the same
BOARDS = {"qemu-m7": ("mps2-an500", "double"), "qemu-m4f": ("mps2-an386", "float")}
LOOP_SOURCES = ("loop.c",)


def simulate_engine(model: Model, scenario: Scenario, engine: str, out: str | Path | None = None, every: int = 1,
                    csv: bool = True) -> SimulationResult:
    """Run `scenario` with the C loop of `engine` ("c", "qemu-m7", "qemu-m4f"); `out`, `every` and `csv` as for
    runtime.simulation.simulate: with `out` the loop's rows are read back a chunk at a time and streamed there."""
    if engine not in ENGINES[1:]:
        raise ScenarioError(f"engine {engine!r}: the C engines are {list(ENGINES[1:])}")
    _check_supported(scenario)
    check_run(scenario, model.n, out, every)
    n, dt, steps = model.n, scenario.dt, scenario.steps
    h_true = truth_parameters(scenario, model.h_true)
    nu0 = initial_velocity(model, scenario, h_true)
    qb0, theta0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), np.zeros(n)
    sensors = SensorSuite(model, scenario.sensors, scenario.faults, dt, np.random.default_rng(scenario.seed),
                          nu0[6:].copy())     # as the default engine makes it: the same draws
    controller = Controller(model, scenario.controller, qb0[3:7].copy(), dt)
    estimator = _estimator(model, scenario, h_true, sensors)
    real = BOARDS[engine][1] if engine in BOARDS else "double"
    sink = MemorySink() if out is None else SeriesWriter(out, model.parameter_names, every, csv, steps + 1)
    recorder = Recorder(model, scenario, h_true, qb0[3:7], sink, steps + 1 if out is None else CHUNK_ROWS)
    with tempfile.TemporaryDirectory(prefix="spacecl-loop-") as tmp:
        work = Path(tmp)
        encoder0 = _write_errors(work, sensors, steps, theta0, real)
        _write_data(work, model, real, steps, dt, h_true, qb0, theta0, nu0, controller, estimator, sensors, encoder0)
        run = _run_host if engine == "c" else lambda *args: _run_board(*args, *BOARDS[engine])
        chunks, wall = run(work, model, controller, estimator, recorder.capacity)
        counts = _read(chunks, recorder, model, steps, controller, estimator)
    failures = counts["failed"]
    if failures and real == "double":
        raise SimulationDiverged(f"{engine}: the estimator's update lost positive definiteness ({failures} updates)")
    P0, L0 = momentum_about_com(model, h_true, qb0, theta0, nu0)
    end = EstimatorEnd(h_control=counts["h_control"], L=None if estimator.L is None else counts["L"],
                       projections=counts["projected"], residual_alarms=counts["alarm"])
    rejected = dict.fromkeys(REJECTION_REASONS, 0)
    rejected["outlier"] = counts["outlier"]
    result = make_result(model, scenario, h_true, recorder, sink.series(), wall, end, rejected, L0, P0)
    result.summary["engine"] = engine
    result.summary["stopped"] = None
    result.summary["estimator_failures"] = failures     # dropped updates (single precision: expected)
    return result


def _read(chunks, recorder: Recorder, model: Model, steps: int, controller: Controller, estimator) -> dict:
    """Pass the loop's rows, chunk by chunk, through the recorder as the default engine's logs (`_fill`); the
    counts the summary needs of the estimator's diagnostics, the last h_control and L."""
    counted = {"failed": ("failed",), "alarm": ("alarm",), "outlier": ("outlier",),
               "projected": ("projected", "updated" if _kind(estimator) == "concurrent" else "accepted")}
    counts, seen, last = dict.fromkeys(counted, 0), 0, None
    for rows in chunks:
        seen += len(rows)
        if seen > steps + 1:
            break
        _fill(recorder.log, model, rows, controller, estimator)
        recorder.flush(len(rows), last=seen == steps + 1)
        for key, names in counted.items():
            counts[key] += _count(rows, model, controller, estimator, *names)
        last = _split(rows[-1:], model, controller, estimator)
    if seen != steps + 1:
        raise LibraryError(f"the C loop wrote {seen if seen <= steps + 1 else 'more than ' + str(steps + 1)} rows, "
                           f"expected {steps + 1}")
    return {**counts, "h_control": last["h_control"][0].copy(), "L": last["L"][0].copy()}


def _estimator(model: Model, scenario: Scenario, h_true: np.ndarray, sensors: SensorSuite):
    """The run's generated estimator, made as the default engine makes it (weighted by the sensors' covariance)."""
    config = scenario.estimator
    h0, floor = config.initial * h_true, scenario.controller.inv_mass_floor
    cls = GeneratedConcurrent if config.form == "derivative" else GeneratedEstimator
    return cls(model, config, sensors.error_covariance(), h0, scenario.dt, floor, sensors.weight_covariance())


def _kind(estimator) -> str:
    """The generated step an estimator runs: "concurrent" (concurrent_step) or "estimator" (estimator_step)."""
    return "concurrent" if isinstance(estimator, GeneratedConcurrent) else "estimator"


def _check_supported(scenario: Scenario) -> None:
    where = "--engine c/qemu"
    if scenario.faults != type(scenario.faults)():
        raise ScenarioError(f"{where}: faults: the C loop runs without faults")
    if scenario.drive != "acceleration":
        raise ScenarioError(f"{where}: drive: the C loop drives the joints by acceleration")
    law = (scenario.estimator.law, scenario.estimator.form)
    if law not in (("information", "reduced"), ("concurrent", "derivative"), ("gradient", "derivative")):
        raise ScenarioError(f"{where}: estimator: the C loop runs the information law on the reduced form or "
                            f"concurrent learning and the gradient law on the derivative form, not {law[0]!r} on "
                            f"{law[1]!r}")
    controller = scenario.controller
    if controller.prioritization == "qp" and controller.qp_solver != "generated":
        raise ScenarioError(f"{where}: controller.qp_solver: the C loop runs the generated QP (\"generated\"), not "
                            f"{controller.qp_solver!r} (Clarabel runs in Python: use the default engine)")


def _layout(model: Model, controller: Controller, estimator) -> dict[str, int]:
    """Sizes of the loop's vectors and of one output row (embedded/loop.c writes the same)."""
    layouts, kind = model.manifest["layouts"], _kind(estimator)
    sizes = {name: sum(f["size"] for f in layouts[name]) for name in layouts}
    sizes["est_state"], sizes["est_diag"] = sizes[f"{kind}_state"], sizes[f"{kind}_diagnostics"]
    sizes["row"] = 1 + sum(size for _, size in _row_blocks(model, controller, estimator))
    return sizes


def _row_blocks(model: Model, controller: Controller, estimator) -> list[tuple[str, int]]:
    """The blocks of an output row after its step index, in embedded/loop.c's order: (name, size)."""
    layouts, n = model.manifest["layouts"], model.n
    return [("x", 13 + 2 * n), ("meas", 13 + 2 * n), ("h", 10), ("L", 3), ("h_control", 10), ("ddtheta", n),
            ("dnu", 6 + n), ("ctl", sum(f["size"] for f in layouts[controller.diagnostics])),
            ("est", sum(f["size"] for f in layouts[_kind(estimator) + "_diagnostics"]))]


def _split(rows: np.ndarray, model: Model, controller: Controller, estimator) -> dict[str, np.ndarray]:
    """The rows' blocks by name (`_row_blocks`)."""
    blocks, at = {}, 1
    for name, size in _row_blocks(model, controller, estimator):
        blocks[name], at = rows[:, at:at + size], at + size
    return blocks


def _literal(value: float, real: str) -> str:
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
        for start in range(0, steps + 1, CHUNK_ROWS):
            sensors.errors(min(CHUNK_ROWS, steps + 1 - start)).astype(
                np.float32 if real == "float" else np.float64).tofile(f)
    return sensors.initial_encoder(theta0) if sensors.differenced else np.zeros(sensors.n)


def _write_data(work: Path, model: Model, real: str, steps: int, dt: float, h_true, qb0, theta0, nu0,
                controller: Controller, estimator, sensors: SensorSuite, encoder0: np.ndarray) -> None:
    sizes, name, kind = _layout(model, controller, estimator), model.name, _kind(estimator)
    diag = {f["name"]: f["offset"] for f in model.manifest["layouts"][f"{kind}_diagnostics"]}
    header = ["#ifndef LOOP_DATA_H", "#define LOOP_DATA_H", f'#include "{name}.h"', f"#define LOOP_MODEL {name}",
              f"#define LOOP_CONTROLLER {controller.function}",
              f"#define LOOP_N {model.n}", f"#define LOOP_STEPS {steps}L",
              f"#define LOOP_ESTIMATOR {kind}_step", f"#define LOOP_CONCURRENT {int(kind == 'concurrent')}",
              f"#define LOOP_EST_STATE {sizes['est_state']}", f"#define LOOP_EST_DIAG {sizes['est_diag']}",
              f"#define LOOP_CTL_STATE {sizes['controller_state']}",
              f"#define LOOP_CTL_DIAG {sizes[controller.diagnostics]}",
              f"#define LOOP_EST_OUTLIER {diag.get('outlier', -1)}",
              f"#define LOOP_NOISE {int(not sensors.exact)}", f"#define LOOP_SENSOR_ERRORS {sizes['sensor_errors']}",
              f"#define LOOP_ROW {sizes['row']}"]
    arrays = {"loop_h_true": h_true, "loop_qb0": qb0, "loop_theta0": theta0, "loop_nu0": nu0,
              "loop_est_state0": estimator._fn.inputs[0], "loop_est_p": estimator._fn.inputs[-1],
              "loop_ctl_state0": controller._step.inputs[0], "loop_ctl_p": controller._step.inputs[7],
              "loop_sensor_p": sensors.parameters, "loop_encoder0": encoder0}
    header += ["extern const casadi_real loop_dt;", "extern const char loop_errors_path[];"]
    header += [f"extern const casadi_real {key}[{len(value)}];" for key, value in arrays.items()]
    (work / "loop_data.h").write_text("\n".join(header + ["#endif", ""]))
    path = str(work / "loop_errors.bin")
    if '"' in path or "\\" in path:
        raise LibraryError(f"the temporary folder {work} has a quote or a backslash in its name")
    body = ['#include "loop_data.h"', f"const casadi_real loop_dt = {_literal(dt, real)};",
            f'const char loop_errors_path[] = "{path}";']
    for key, value in arrays.items():
        body.append(f"const casadi_real {key}[{len(value)}] = {{{', '.join(_literal(v, real) for v in value)}}};")
    (work / "loop_data.c").write_text("\n".join(body + [""]))


def _run_host(work: Path, model: Model, controller: Controller, estimator, chunk: int):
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
        run = subprocess.run([str(exe)], stdout=out, stderr=subprocess.PIPE)
    wall = time.perf_counter() - start
    if run.returncode != 0:
        why = " (it ran out of sensor errors: loop_errors.bin is shorter than the run)" if run.returncode == 3 else ""
        raise LibraryError(f"the C loop exited with {run.returncode}{why}: {run.stderr.decode()[-2000:]}")
    return _row_chunks(rows, _layout(model, controller, estimator)["row"], chunk), wall


def _row_chunks(path: Path, width: int, chunk: int):
    """The rows of a file of doubles, `chunk` rows at a time."""
    with path.open("rb") as f:
        while (rows := np.fromfile(f, dtype=np.float64, count=chunk * width)).size:
            if rows.size % width:
                raise LibraryError(f"{path}: a partial row at its end ({rows.size % width} of {width} values)")
            yield rows.reshape(-1, width)


def _run_board(work: Path, model: Model, controller: Controller, estimator, chunk: int, board_name: str,
               real: str):
    """Cross-build the loop for a board and precision, run it under QEMU; its rows (as doubles, in chunks of
    `chunk` rows of QEMU's output, which is read whole: a board's run is short) and QEMU's wall time (the build
    not included)."""
    from codegen import cross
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


def _fill(log: RawLog, model: Model, rows: np.ndarray, controller: Controller, estimator) -> None:
    """The first len(rows) rows of `log` filled as the default engine fills them, from the loop's rows
    (embedded/loop.c's row layout)."""
    layouts, k = model.manifest["layouts"], len(rows)
    log = log.view(k)
    blocks = _split(rows, model, controller, estimator)
    for name in ("x", "meas", "h", "L", "ddtheta", "dnu"):
        getattr(log, name)[:] = blocks[name]
    c = _fields(blocks["ctl"], layouts[controller.diagnostics])
    e = _fields(blocks["est"], layouts[_kind(estimator) + "_diagnostics"])
    log.applied[:] = log.ddtheta              # no actuator faults
    zero = np.where(np.isnan(c["damped"]), np.nan, 0.0)      # NaN on the final row, as the default engine logs
    if _kind(estimator) == "concurrent":      # what GeneratedConcurrent's report gives the default engine's log
        updated = e["updated"] > 0
        log.d[updated] = e["d"][updated]
        estimated = {"lambda_min": np.where(updated, e["lambda_min"], np.nan),
                     "p_used": np.where(updated, e["p_used"], np.nan), "xi2": np.where(updated, e["xi2"], np.nan),
                     "outlier_distance": np.full(k, np.nan),        # no outlier test on this form
                     "projected": np.where(np.isnan(c["damped"]), np.nan, e["projected"]),
                     "well_posed": np.where(updated, 1.0, np.nan)}
        rejected = -1.0
    else:
        accepted = e["accepted"] > 0
        rejected = np.where(e["outlier"] > 0, REJECTION_REASONS.index("outlier"), -1.0)
        log.d[accepted] = 1.0
        estimated = {"lambda_min": np.full(k, np.nan), "p_used": np.where(accepted, 0.0, np.nan),
                     "xi2": np.where(accepted, e["xi2"], np.nan), "outlier_distance": e["distance"],
                     "projected": e["projected"], "well_posed": np.where(accepted, e["well_posed"], np.nan)}
    values = {"sigma_min": c["sigma_min"], "damped": c["damped"], "hbo_indefinite": c["hbo_indefinite"],
              "non_finite": c["non_finite"],
              "qp_slack": c.get("qp_slack", zero), "qp_fallback": c.get("qp_fallback", zero), "qp_almost": zero,
              "qp_bound_conflict": c.get("qp_bound_conflict", zero), "rejected": zero + rejected, **estimated}
    for j, name in enumerate(SCALARS):
        if name in values:
            log.scalars[:, j] = values[name]


def _fields(block: np.ndarray, layout: list[dict]) -> dict[str, np.ndarray]:
    """A vector's columns of the rows by field name (a one-entry field as a column of values)."""
    return {f["name"]: block[:, f["offset"]] if f["size"] == 1 else block[:, f["offset"]:f["offset"] + f["size"]]
            for f in layout}


def _count(rows: np.ndarray, model: Model, controller: Controller, estimator, *names: str) -> int:
    """Steps whose estimator diagnostics `names` are all set (0 when the step has no such field)."""
    layout = model.manifest["layouts"][_kind(estimator) + "_diagnostics"]
    fields = _fields(_split(rows, model, controller, estimator)["est"], layout)
    if any(name not in fields for name in names):
        return 0
    return int(np.sum(np.all([fields[name] > 0 for name in names], axis=0)))
