"""A run's raw logs and their series: the preallocated logs of a chunk of rows (RawLog), the Recorder that turns
each chunk into named series (the derived channels computed), feeds the summary's statistics and hands them to
its sink, and the progress bar; for the stepwise loop (runtime/simulation.py) and the C loop (runtime/engine.py)
alike."""

from __future__ import annotations

import numpy as np

from spacecl.runtime.controller import Command, attitude_error_deg
from spacecl.runtime.crlb import FisherInformation
from spacecl.runtime.estimates import EstimatorStep
from spacecl.runtime.model import Model
from spacecl.runtime.results import deferred_interrupts
from spacecl.runtime.run_summary import RunStatistics, momentum_of_states, parameter_scale
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.sensors import REJECTION_REASONS

def progress_bar(steps: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=steps, unit="step", unit_scale=True, desc="simulate", leave=False, disable=None)   # None: off unless a terminal


SCALARS = ("lambda_min", "p_used", "xi2", "sigma_min", "damped", "hbo_indefinite", "qp_slack", "qp_fallback",
            "qp_almost", "qp_bound_conflict", "non_finite", "controller_us", "estimator_us", "plant_us", "rejected",
            "outlier_distance", "projected", "well_posed", "regressor_residual")
RESIDUAL = SCALARS.index("regressor_residual")    # the last: filled after the run from the logged rows
REJECTED = {None: -1, **{reason: j for j, reason in enumerate(REJECTION_REASONS)}}    # the "rejected" channel
NO_UPDATE = (np.nan, np.nan, np.nan)    # a step without an update: its report's lambda_min, p_used, xi2
# One step's SCALARS up to the residual: the update's report (its first three fields), the command's (all but
# ddtheta), the three times, the screening, the consistency projection, well_posed.
assert EstimatorStep._fields[:3] == SCALARS[:3]
assert Command._fields[1:] == tuple(name.removeprefix("qp_") for name in SCALARS[3:SCALARS.index("controller_us")])


CHUNK_ROWS = 5000    # steps per chunk of a streamed run: about 12 MB of raw logs with the momentum form's rows


class Recorder:
    """A run's raw logs, a chunk of `capacity` rows at a time. `flush(rows)` turns the chunk's first `rows` rows
    into named series (the derived channels computed), feeds them to the summary's statistics (RunStatistics:
    every step counts, whatever the sink keeps), hands them to the sink (in memory, or a SeriesWriter) and starts
    the next chunk. With `x_true` (the truth in the form's unknowns) the chunk's regressor residual is computed."""

    def __init__(self, model: Model, scenario: Scenario, h_true: np.ndarray, q_d: np.ndarray, sink, capacity: int,
                 row_shape: tuple[int, int] | None = None, x_true: np.ndarray | None = None,
                 fisher: FisherInformation | None = None, torque: bool = False):
        self.model, self.h_true, self.q_d, self.dt = model, h_true, q_d, scenario.dt
        self.fisher = fisher
        self.torque = torque     # the torque drive: the log keeps the commanded and applied torques
        self.sink, self.capacity, self.row_shape, self.x_true = sink, capacity, row_shape, x_true
        self.stats = RunStatistics(model, scenario)
        self.start = 0           # the run's index of the chunk's first row
        self.log = RawLog(capacity, model.n, row_shape, torque)

    def flush(self, rows: int, last: bool = False) -> "RawLog":
        """Hand on the chunk's first `rows` rows; Ctrl-C and SIGTERM wait until it is done (a flush interrupted
        half way would count its rows twice, or write half a CSV chunk)."""
        with deferred_interrupts():
            if self.x_true is not None:
                self.log.regressor_residual(rows, self.x_true)
            chunk = self.log.series(self.model, rows, self.h_true, self.q_d, self.dt, self.start)
            self.stats.add(chunk)
            if self.fisher is not None:
                self.fisher.add(self.log.x[:rows], chunk["rejected"] == -1)
            del chunk["h_covariance"]          # the summary's (h_nees); 55 columns a row are not written
            self.sink.append(chunk, last)
            self.start += rows
            if not last:
                self.log = RawLog(self.capacity, self.model.n, self.row_shape, self.torque)
        return self.log


class RawLog:
    """Preallocated raw logs; the per-step channels start as NaN so that the final row stays NaN. With `row_shape`
    (rows, unknowns of the form) it keeps each step's identification rows A x = b (NaN: no rows that step); with
    `torque` (the torque drive) the commanded and the applied joint torques."""

    def __init__(self, rows: int, n: int, row_shape: tuple[int, int] | None = None, torque: bool = False):
        self.x = np.zeros((rows, 13 + 2 * n))       # (qb, theta, nu)
        self.meas = np.full((rows, 13 + 2 * n), np.nan)   # the measured (qb, theta, nu); NaN: no sample
        self.h = np.zeros((rows, 10))
        self.L = np.full((rows, 3), np.nan)
        self.applied = np.full((rows, n), np.nan)
        self.ddtheta = np.full((rows, n), np.nan)
        self.dnu = np.full((rows, 6 + n), np.nan)
        self.d = np.full((rows, 10), np.nan)
        self.h_sigma = np.full((rows, 10), np.nan)     # after the row's step: the next row's h
        self.L_sigma = np.full((rows, 3), np.nan)      # and L
        self.h_covariance = np.full((rows, 55), np.nan)   # h's, packed (the summary's h_nees; not written)
        self.scalars = np.full((rows, len(SCALARS)), np.nan)
        self.per_step = self.scalars[:, :RESIDUAL]      # what the loop writes each step (a view)
        self.tau_cmd = self.tau_applied = None
        if torque:
            self.tau_cmd, self.tau_applied = np.full((rows, n), np.nan), np.full((rows, n), np.nan)
        self.A = self.b = None
        if row_shape is not None:     # each A column-major, as the generated steps give it
            self.A = np.full((rows, row_shape[1], row_shape[0]), np.nan).transpose(0, 2, 1)
            self.b = np.full((rows, row_shape[0]), np.nan)

    def view(self, rows: int) -> "RawLog":
        """The first `rows` rows of this log, as views (writing them writes this log)."""
        view = object.__new__(RawLog)
        for name, value in vars(self).items():
            setattr(view, name, None if value is None else value[:rows])
        return view

    def regressor_residual(self, rows: int, x_true: np.ndarray) -> None:
        """The regressor_residual channel of the first `rows` rows: ||A x* - b|| / ||b|| of the identification rows
        each step used (x* the truth in the form's unknowns), NaN where it used none; every step's product and dot
        is the BLAS call one step would make."""
        A, b = self.A[:rows], self.b[:rows]
        residual = A @ x_true - b
        self.scalars[:rows, RESIDUAL] = np.sqrt(_dots(residual) / np.maximum(_dots(b), 1e-300))

    def series(self, model: Model, rows: int, h_true: np.ndarray, q_d: np.ndarray, dt: float, start: int = 0) -> dict:
        """The named time series of the first `rows` rows (the run's rows start.. start + rows - 1), with the
        derived channels computed at once."""
        n = model.n
        x = self.x[:rows]
        qb, nu = x[:, 0:7], x[:, 7 + n:]
        meas = self.meas[:rows]
        series = {
            "t": np.arange(start, start + rows) * dt, "h": self.h[:rows], "h_bar": self.h[:rows] / self.d[:rows],
            "d": self.d[:rows], "h_sigma": self.h_sigma[:rows], "L_sigma": self.L_sigma[:rows],
            "h_covariance": self.h_covariance[:rows],
            "param_error": np.abs(self.h[:rows] - h_true) / parameter_scale(h_true),
            "attitude_deg": attitude_error_deg(qb[:, 3:7], q_d), "qb": qb, "theta": x[:, 7:7 + n], "dtheta": nu[:, 6:],
            "ddtheta_cmd": self.ddtheta[:rows], "ddtheta_applied": self.applied[:rows], "dw_b": self.dnu[:rows, 3:6],
            "momentum": momentum_of_states(model, x, h_true), "L_estimate": self.L[:rows],
            "measured_qb": meas[:, 0:7], "measured_theta": meas[:, 7:7 + n], "measured_nu": meas[:, 7 + n:],
        }
        if self.tau_cmd is not None:
            series["tau_cmd"], series["tau_applied"] = self.tau_cmd[:rows], self.tau_applied[:rows]
        for j, name in enumerate(SCALARS):
            series[name] = self.scalars[:rows, j] * (1e6 if name.endswith("_us") else 1.0)
        return series


def _dots(rows: np.ndarray) -> np.ndarray:
    """v . v of every row v."""
    return (rows[:, None, :] @ rows[:, :, None])[:, 0, 0]
