"""The C loop's rows back into a run's result: `Reader` takes them a piece at a time into the recorder as the
stepwise loop logs them (`fill_log`), stops where the stepwise loop stops, and makes the SimulationResult;
`row_chunks` reads an executable's rows from its file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spacecl.runtime.model import Model
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.sensors import REJECTION_REASONS
from spacecl.runtime.results import SimulationResult
from spacecl.runtime.recording import SCALARS, RawLog
from spacecl.runtime.run_start import RunStart
from spacecl.runtime.run_summary import EstimatorEnd, divergence, make_result
from spacecl.errors import LibraryError, SimulationDiverged
from spacecl.runtime.loop_data import RowLayout, step_kind


class Reader:
    """The loop's rows, a piece at a time, into the recorder as the stepwise loop logs them (`fill_log`), where the
    run would stop included: at the first row whose state or estimate is not finite (the stepwise loop stops the
    step before, whose update made it) and, with `stop_on_failure`, after a failed estimator update (the stepwise
    loop raises in it). `result` makes the SimulationResult, raising SimulationDiverged if the run stopped."""

    def __init__(self, model: Model, scenario: Scenario, run: RunStart, stop_on_failure: bool):
        self.model, self.scenario, self.run, self.stop_on_failure = model, scenario, run, stop_on_failure
        self.seen = 0            # rows taken
        self.filled = 0          # rows of the recorder's current chunk
        self.stopped: str | None = None     # why the run stopped
        self.concurrent = step_kind(run.estimator) == "concurrent"
        self.layout = RowLayout(model, run, in_process=run.recorder.row_shape is not None)
        self.rejected = dict.fromkeys(REJECTION_REASONS, 0)     # steps whose sample the screen or the outlier test refused
        self.counted = {"failed": ("failed",), "alarm": ("alarm",),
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
            fill_log(recorder.log, self.filled, part, layout, self.concurrent)
            blocks = layout.split(part)
            fields = diagnostic_fields(blocks["est"], layout.estimator_layout)
            for key, names in self.counted.items():
                self.counts[key] += count_flags(fields, *names)
            for j, reason in enumerate(REJECTION_REASONS):
                self.rejected[reason] += int(np.sum(blocks["rejected"] == j))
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
        fields = diagnostic_fields(self.layout.split(row)["est"], self.layout.estimator_layout)
        for key in ("failed", "alarm", "projected"):
            self.counts[key] -= count_flags(fields, *self.counted[key])

    def _kept(self, rows: np.ndarray) -> int:
        """How many of the rows the run keeps (all of them, unless it stops among them: then `stopped` says why)."""
        n, blocks = self.model.n, self.layout.split(rows)
        bad = ~(np.isfinite(blocks["h"]).all(axis=1) & np.isfinite(blocks["x"][:, 7 + n:]).all(axis=1))
        bad[rows[:, 0] == 0] = False            # the initial state is the scenario's
        if self.stop_on_failure:
            failed = np.flatnonzero(diagnostic_fields(blocks["est"], self.layout.estimator_layout)["failed"] > 0)
        else:
            failed = np.array([], dtype=int)
        h0 = self.run.h0
        away = np.abs(blocks["h"] - h0) > self.run.far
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
        result = make_result(self.model, scenario, run.h_true, run.recorder, run.recorder.sink.series(), wall, end,
                             self.rejected, run.L0, run.P0)
        result.summary["engine"] = engine
        result.summary["loop"] = "c"
        result.summary["stopped"] = "diverged" if self.stopped is not None else stopped
        if not self.stop_on_failure:           # dropped updates (single precision: expected)
            result.summary["estimator_failures"] = self.counts["failed"]
        if self.stopped is not None:
            raise SimulationDiverged(f"{scenario.model}: the run diverged ({self.stopped}); {self.seen} rows kept",
                                     result)
        return result


def row_chunks(path: Path, width: int, chunk: int):
    """The rows of a file of doubles, `chunk` rows at a time."""
    with path.open("rb") as f:
        while (rows := np.fromfile(f, dtype=np.float64, count=chunk * width)).size:
            if rows.size % width:
                raise LibraryError(f"{path}: a partial row at its end ({rows.size % width} of {width} values)")
            yield rows.reshape(-1, width)


def fill_log(log: RawLog, at: int, rows: np.ndarray, layout: RowLayout, concurrent: bool) -> None:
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
    c = diagnostic_fields(blocks["ctl"], layout.controller_layout)
    e = diagnostic_fields(blocks["est"], layout.estimator_layout)
    log.applied[at:] = blocks["applied"]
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
    else:
        accepted = e["accepted"] > 0
        d[accepted] = 1.0
        for name in ("h_sigma", "L_sigma", "h_covariance"):     # none on the last row
            getattr(log, name)[at:] = np.where(np.isnan(c["damped"])[:, None], np.nan, e[name])
        estimated = {"lambda_min": np.full(k, np.nan), "p_used": np.where(accepted, 0.0, np.nan),
                     "xi2": np.where(accepted, e["xi2"], np.nan), "outlier_distance": e["distance"],
                     "projected": e["projected"], "well_posed": np.where(accepted, e["well_posed"], np.nan)}
    values = {"sigma_min": c["sigma_min"], "damped": c["damped"], "hbo_indefinite": c["hbo_indefinite"],
              "non_finite": c["non_finite"],
              "qp_slack": c.get("qp_slack", zero), "qp_fallback": c.get("qp_fallback", zero), "qp_almost": zero,
              "qp_bound_conflict": c.get("qp_bound_conflict", zero), "rejected": zero + blocks["rejected"][:, 0],
              **estimated}
    for j, name in enumerate(SCALARS):
        if name in values:
            log.scalars[at:, j] = values[name]


def diagnostic_fields(block: np.ndarray, layout: list[dict]) -> dict[str, np.ndarray]:
    """A vector's columns of the rows by field name (a one-entry field as a column of values)."""
    return {f["name"]: block[:, f["offset"]] if f["size"] == 1 else block[:, f["offset"]:f["offset"] + f["size"]]
            for f in layout}


def count_flags(fields: dict[str, np.ndarray], *names: str) -> int:
    """Rows whose estimator diagnostics `names` are all set (0 when the step has no such field)."""
    if any(name not in fields for name in names):
        return 0
    return int(np.sum(np.all([fields[name] > 0 for name in names], axis=0)))

