"""What the C loop (embedded/loop.c) is given: loop_data.h, the structural variant of a run (the model, the steps
called, the sizes; `loop_header`), the data arrays it starts from (`loop_arrays`), loop_data.c for an
executable (`write_data`), the sensor errors file (`write_errors`), and the layout of the rows it writes back
(`RowLayout`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spacecl.runtime.estimates import GENERATED_STEPS
from spacecl.runtime.model import Model
from spacecl.codegen.layout import FAULT_CODES, REJECTION_REASONS
from spacecl.runtime.sensors import SensorSuite, faulty
from spacecl.runtime import recording
from spacecl.runtime.run_start import RunStart
from spacecl.errors import LibraryError


def step_kind(estimator) -> str:
    """The generated step an estimator runs (GENERATED_STEPS): "concurrent" (concurrent_step) or "estimator"
    (estimator_step)."""
    return GENERATED_STEPS[(estimator.config.law, estimator.config.form)]


class RowLayout:
    """The blocks of one row of the loop after its step index, in embedded/loop.c's order (name -> columns); the
    in-process library's rows end with the step's clocks and the identification rows used (A column-major, b)."""

    def __init__(self, model: Model, run: RunStart, in_process: bool):
        controller, estimator = run.controller, run.estimator
        layouts, n, kind = model.manifest["layouts"], model.n, step_kind(estimator)
        self.torque = run.torque
        self.controller_layout, self.estimator_layout = layouts[controller.diagnostics], layouts[f"{kind}_diagnostics"]
        form = estimator.form
        self.used_shape = (form.row_count, form.size) if in_process else None
        blocks = [("x", 13 + 2 * n), ("meas", 13 + 2 * n), ("h", 10), ("L", 3), ("h_control", 10), ("ddtheta", n),
                  ("dnu", 6 + n), ("ctl", _size(self.controller_layout)), ("est", _size(self.estimator_layout)),
                  ("applied", n), ("rejected", 1)]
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


def write_errors(work: Path, sensors: SensorSuite, steps: int, theta0: np.ndarray, real: str) -> np.ndarray:
    """The sensor inputs of the run's steps + 1 samples (SensorSuite.loop_inputs: fault codes and errors), raw in the
    loop's precision, into loop_errors.bin (none when the loop reads none: exact sensors, no faults); returns the
    encoder reading before the first sample (what differenced rates need; zeros otherwise)."""
    if not sensors.loop_input_width:
        return np.zeros(sensors.n)
    with open(work / "loop_errors.bin", "wb") as f:      # a chunk at a time: the draws are the same
        chunk = recording.CHUNK_ROWS
        for start in range(0, steps + 1, chunk):
            sensors.loop_inputs(min(chunk, steps + 1 - start)).astype(
                np.float32 if real == "float" else np.float64).tofile(f)
    return sensors.initial_encoder(theta0) if sensors.differenced else np.zeros(sensors.n)


def loop_header(model: Model, run: RunStart, steps: int | None = None) -> tuple[str, int]:
    """loop_data.h of a run and the width of the loop's rows. With `steps` (an executable) its data are constants
    (`write_data`); without (the in-process library) they are variables the runtime sets, and the rows carry the
    identification rows used."""
    controller, estimator, sensors = run.controller, run.estimator, run.sensors
    name, kind = model.name, step_kind(estimator)
    layouts = model.manifest["layouts"]
    row = RowLayout(model, run, in_process=steps is None)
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
              f"#define LOOP_NOISE {int(not sensors.exact)}", f"#define LOOP_FAULTS {int(faulty(sensors.faults))}",
              f"#define LOOP_FAULT_DROPOUT {FAULT_CODES.index('dropout')}",
              f"#define LOOP_FAULT_STALE {FAULT_CODES.index('stale')}",
              f"#define LOOP_REASON_OUTLIER {REJECTION_REASONS.index('outlier')}",
              f"#define LOOP_SENSOR_ERRORS {_size(layouts['sensor_errors'])}", f"#define LOOP_ROW {row.width}"]
    const = "const " if steps is not None else ""
    if steps is None:
        header.append("extern long loop_steps;")
    else:
        header.append("extern const char loop_errors_path[];")
    header.append(f"extern {const}casadi_real loop_dt;")
    arrays = loop_arrays(run, np.zeros(model.n))        # their sizes: the values are the runtime's (`LoopLibrary.start`)
    header += [f"extern {const}casadi_real {key}[{len(value)}];" for key, value in arrays.items()]
    return "\n".join(header + ["#endif", ""]), row.width


def loop_arrays(run: RunStart, encoder0: np.ndarray) -> dict[str, np.ndarray]:
    """The loop's data arrays for a run (their sizes declared in loop_data.h: `loop_header`)."""
    estimator, controller = run.estimator, run.controller
    arrays = {"loop_h_true": run.h_true, "loop_qb0": run.qb0, "loop_theta0": run.theta0, "loop_nu0": run.nu0,
              "loop_est_state0": estimator._fn.inputs[0], "loop_est_p": estimator._fn.inputs[-1],
              "loop_ctl_state0": controller._step.inputs[0], "loop_ctl_p": controller._step.inputs[7],
              "loop_sensor_p": run.sensors.parameters, "loop_encoder0": encoder0,
              "loop_screen_p": run.sensors.screen_parameters, "loop_fault_p": run.sensors.fault_parameters}
    if run.torque:
        arrays["loop_effort"] = run.effort        # the torque drive's effort limits (inf: none)
        arrays["loop_drive_confidence"] = np.array([run.confidence])    # its drive_model's
    return arrays


def data_source(header: str) -> str:
    """loop_data.c of the in-process library: its variables, zero until the runtime sets them."""
    declared = [line.removeprefix("extern ") for line in header.splitlines() if line.startswith("extern ")]
    return "\n".join(['#include "loop_data.h"', *declared, ""])


def write_data(work: Path, model: Model, real: str, steps: int, dt: float, run: RunStart, encoder0: np.ndarray) -> None:
    """loop_data.h and loop_data.c of an executable: the run's data as constants."""
    header, _ = loop_header(model, run, steps)
    (work / "loop_data.h").write_text(header)
    path = str(work / "loop_errors.bin")
    if '"' in path or "\\" in path:
        raise LibraryError(f"the temporary folder {work} has a quote or a backslash in its name")
    body = ["#include <math.h>", '#include "loop_data.h"', f"const casadi_real loop_dt = {_literal(dt, real)};",
            f'const char loop_errors_path[] = "{path}";']
    for key, value in loop_arrays(run, encoder0).items():
        body.append(f"const casadi_real {key}[{len(value)}] = {{{', '.join(_literal(v, real) for v in value)}}};")
    (work / "loop_data.c").write_text("\n".join(body + [""]))

