"""One closed-loop run: plant -> sensors -> screening -> controller and estimator -> plant, and its result.

Step k (t_k = k dt): the sensors sample x_k (runtime/sensors.py, faults applied); the sample is screened
(dropout, NaN, quaternion, stale time stamp, then the estimator's outlier test); the controller computes
ddtheta_k from the sample and the consistent estimate h_k (Eq. 32 or the QP), or holds without a usable
sample; the actuators apply it (saturation and joint lock faults); the plant advances to x_{k+1}; the
estimator turns the accepted sample into rows and updates h_k -> h_{k+1} (with `exact_plant` accelerations,
the plant's dnu_k too). Row k of the result holds the true x_k, the measured x_k, h_k and what step k
produced; the last row (t = duration) holds the final state and estimate and NaN for the per-step channels.
A run that diverges (SimulationDiverged) or is interrupted (Ctrl-C: SimulationInterrupted) hands on what it
logged, with summary["stopped"] = "diverged" or "interrupted" (None for a complete run).

This module's loop steps the run in Python, one generated call per step and part. When the scenario is one the
C loop covers (no faults, the generated estimators and QP; either drive), `simulate` hands the same run
to that loop instead, in this process (runtime/engine.py): the same calls in the same order, made from C, the
rows read back a piece at a time into the same Recorder; `stepwise=True` keeps this module's loop.

The loop logs into a `Recorder`, a chunk of rows at a time: each full chunk becomes named series (the derived
channels computed), feeds the summary's statistics and goes to its sink, memory or a result folder
(runtime/results.py), so a run streamed to disk needs memory independent of its duration. `SimulationResult`
(runtime/results.py) is the only thing the run hands on: named series with units, the summary, save and load.
Plotting takes a result (runtime/report.py); nothing here imports matplotlib.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from codegen.layout import COM_SCALE_FLOOR
from runtime.controller import Command, Controller, attitude_error_deg
from spacecl.errors import ScenarioError, SimulationDiverged, SimulationInterrupted
from runtime.crlb import FisherInformation
from runtime.estimator import EstimatorStep, make_estimator, prior_sigma, unpack_symmetric
from runtime.forms import ReducedForm
from runtime.model import Model
from runtime.plant import Plant, capture_velocity, momentum_about_com
from runtime.preflight import check_run
from runtime.results import MemorySink, SeriesWriter, SimulationResult, deferred_interrupts
from runtime.scenario import SENSOR_FIELDS, Scenario, joint_poses, truth_parameters
from runtime.sensors import REJECTION_REASONS, SensorSuite, screen

ATTITUDE_THRESHOLD_DEG = 2e-4     # the paper's "less than 0.0002 deg most of the time"
# "outside a limit": the true joint beyond it by more, whatever the sensors (the QP's bounds lie bound_margin_sigma
# sigmas of the measurement inside the limits, so that the true joints keep them)
LIMIT_TOL = {"position": 1e-4, "rate": 1e-6, "acceleration": 1e-6}


def simulate(model: Model, scenario: Scenario, progress: bool = False, out: str | Path | None = None,
             every: int = 1, csv: bool = True, stepwise: bool = False) -> SimulationResult:
    """Run `scenario` on `model`; raises SimulationDiverged (with the partial result) on a non-finite state.

    Without `out` the series stay in memory. With `out` they stream into that result folder (runtime/results.py)
    in chunks of CHUNK_ROWS steps, every every-th row and the last (and series.csv with `csv`), so the run's
    memory does not grow with its duration; the summary is computed from every step all the same.

    A scenario the C loop covers (runtime/engine.py, `not_covered`) runs by that loop in this process, unless
    `stepwise`: the same generated steps, called by C instead of one at a time from this module's loop, so every
    logged channel is the same to the last bit but the per-step clocks (controller_us, estimator_us, plant_us: the
    C loop's time the generated calls alone). summary["loop"] says which loop ran ("c" or "python")."""
    if scenario.model != model.name:
        raise ScenarioError(f"scenario is for model {scenario.model!r}, but model {model.name!r} was given")
    from runtime import engine      # engine builds on this module's logs and results
    if not stepwise and engine.not_covered(scenario) is None:
        return engine.simulate_in_process(model, scenario, progress, out, every, csv)
    check_run(scenario, model.n, out, every)
    n, dt, steps = model.n, scenario.dt, scenario.steps
    h_true = truth_parameters(scenario, model.h_true)
    rng = np.random.default_rng(scenario.seed)
    qb0, theta0, nu0 = initial_state(model, scenario, h_true)
    plant = Plant(model, h_true, dt, scenario.drive, qb0=qb0, theta0=theta0, nu0=nu0)
    sensors = SensorSuite(model, scenario.sensors, scenario.faults, dt, rng, plant.nu[6:].copy())
    controller = Controller(model, scenario, plant.qb[3:7].copy())
    h0 = scenario.estimator.initial * h_true
    far = divergence_bound(scenario, h0)       # divergence(): checked each step
    estimator = make_estimator(model, scenario.estimator, sensors.error_covariance(),
                               h0, dt, scenario.controller.inv_mass_floor,
                               sensors.weight_covariance(), sensors.window_covariances())
    form = estimator.form
    P0, L0 = momentum_about_com(model, h_true, plant.qb, plant.theta, plant.nu)
    x_true = truth_in_form(form, h_true, L0)
    drive = _Drive(model, scenario, estimator.h_control)
    actuators = _Actuators(scenario, n, dt)
    sink = MemorySink() if out is None else SeriesWriter(out, model.parameter_names, every, csv, steps + 1)
    recorder = Recorder(model, scenario, h_true, controller.q_d, sink, steps + 1 if out is None else CHUNK_ROWS,
                        (form.row_count, form.size), x_true,
                        fisher_information(model, scenario, sensors, h_true, L0), torque=scenario.drive == "torque")
    log, j = recorder.log, 0      # row j of the current chunk is step k
    bar = progress_bar(steps, progress)
    clock = time.perf_counter
    t0 = clock()
    k = 0
    accepted = None           # the last accepted sample
    rejected = dict.fromkeys(REJECTION_REASONS, 0)
    noisy = not scenario.sensors.noise_free
    torque = scenario.drive == "torque"
    state = plant.state       # (qb, theta, nu), a view of the plant's C inputs
    qb, theta, nu, dtheta = plant.qb, plant.theta, plant.nu, plant.nu[6:]     # views of the same
    measure = sensors.measure

    def finish(rows: int, stopped: str | None = None) -> SimulationResult:
        recorder.flush(rows - recorder.start, last=True)
        result = make_result(model, scenario, h_true, recorder, sink.series(), clock() - t0,
                             estimator_end(estimator), rejected, L0, P0)
        result.summary.update(engine="python", loop="python", stopped=stopped)
        return result

    try:
        for k in range(steps + 1):
            if j == recorder.capacity:
                log, j = recorder.flush(j), 0
            t = k * dt
            log.x[j] = state      # the truth
            log.h[j] = estimator.h
            if estimator.L is not None:
                log.L[j] = estimator.L
            sample = measure(t, qb, theta, nu, out=log.meas[j])
            if k == steps:
                break
            reason = screen(sample, accepted, noisy)
            c0 = clock()
            outlier, distance = estimator.screen(sample, accepted, reason is None)
            if outlier:
                reason = "outlier"
            c1 = clock()
            cmd = controller.step(t, sample if reason is None else None, estimator.h_control)
            estimator.issued(cmd.ddtheta)
            if reason is not None:
                rejected[reason] += 1
            c2 = clock()
            u = log.applied[j] = actuators.apply(t, cmd.ddtheta, dtheta)
            if torque:
                last = sample if reason is None else accepted
                u = drive.torques(last, u, estimator, log.tau_cmd[j], log.tau_applied[j])
            dnu = plant.step(u)
            c3 = clock()
            info = estimator.commit(dnu)
            c4 = clock()
            log.h_sigma[j], log.L_sigma[j] = estimator.h_sigma, estimator.L_sigma
            log.h_covariance[j] = estimator.h_covariance
            rows = estimator.rows_used
            if rows is not None:      # kept for the regressor residual, computed per chunk
                log.A[j], log.b[j] = rows.A, rows.b
            if reason is None:
                accepted = sample
            log.ddtheta[j], log.dnu[j] = cmd.ddtheta, dnu
            if info is None:
                update = _NO_UPDATE
            else:
                log.d[j] = info.d[:10]
                update = info[:3]
            log.per_step[j] = (*update, *cmd[1:], c2 - c1, c1 - c0 + c4 - c3, c3 - c2, _REJECTED[reason], distance,
                               estimator.projected, math.nan if info is None else info.well_posed)
            j += 1
            if not math.isfinite(sum(estimator.h.tolist()) + sum(nu.tolist())):   # a NaN anywhere reaches nu
                raise FloatingPointError(f"non-finite state or estimate at t = {(k + 1) * dt:.4g} s")
            if (np.abs(estimator.h - h0) > far).any():
                raise FloatingPointError(f"{divergence(estimator.h, h0)} at t = {(k + 1) * dt:.4g} s")
            if bar is not None and k % 100 == 0:
                bar.update(min(100, steps - k))
    except (FloatingPointError, np.linalg.LinAlgError) as err:
        result = finish(k + 1, "diverged")
        raise SimulationDiverged(f"{scenario.model}: the run diverged ({err}); {k + 1} rows kept", result) from None
    except KeyboardInterrupt:     # the steps before k are complete; step k may be half done
        result = finish(max(k, 1), "interrupted")
        raise SimulationInterrupted(f"{scenario.model}: interrupted at t = {k * dt:.4g} s; {max(k, 1)} rows kept",
                                    result) from None
    finally:
        if bar is not None:
            bar.close()
    return finish(steps + 1)


def fisher_information(model: Model, scenario: Scenario, sensors: SensorSuite, h_true: np.ndarray,
                       L0: np.ndarray) -> FisherInformation | None:
    """The accumulator of the run's Cramer-Rao bound (runtime/crlb.py): the reduced rows at the true states, with
    the information law's prior; None for the other forms (the summary's h_crlb_sigma is then null). The rows'
    errors are those of the sample they are built from: with differenced encoders the encoder window's
    (SensorSuite.window_covariances: one sample's differenced rates have 2 / |b|^2 = 1540 times its rate variance)."""
    if scenario.estimator.form != "reduced":
        return None
    form = ReducedForm(model)
    x0 = form.from_h(scenario.estimator.initial * h_true)
    window = sensors.window_covariances()
    covariance = sensors.error_covariance() if window is None else window[0]
    return FisherInformation(model, truth_in_form(form, h_true, L0), covariance,
                             scenario.estimator.residual_floor, 1.0 / prior_sigma(form, x0, scenario.estimator) ** 2)


def truth_in_form(form, h_true: np.ndarray, L0: np.ndarray) -> np.ndarray:
    """The truth in the form's unknowns: h* and the form's constants (L about the system CoM)."""
    x_true = form.from_h(h_true)
    x_true[10:] = L0[:len(x_true) - 10]
    return x_true


def initial_state(model: Model, scenario: Scenario, h_true: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                 np.ndarray]:
    """(qb, theta, nu) at the capture: the base at the origin with the identity attitude, the joints at the
    capture pose (`[capture] theta`, checked against the limits), the scenario's base and joint rates, v_b solved
    for the linear momentum."""
    capture = scenario.capture
    rates = np.zeros(model.n) if capture.joint_rates is None else np.array(capture.joint_rates)
    if rates.shape != (model.n,):
        raise ScenarioError(f"capture.joint_rates: model {model.name} has {model.n} joints, got {len(rates)} rates")
    qb = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    _, theta = joint_poses(scenario, model.limits.lower, model.limits.upper)
    nu = capture_velocity(model, h_true, qb, theta, np.array(capture.base_angular_velocity), rates,
                          capture.linear_momentum)
    return qb, theta, nu


class _Actuators:
    """What the joints do with a command: the saturation and joint-lock faults (acceleration drive)."""

    def __init__(self, scenario: Scenario, n: int, dt: float):
        faults = scenario.faults
        self.dt, self.limit = dt, faults.accel_limit
        self.lock = None if faults.joint_lock is None else (int(faults.joint_lock[0]) - 1, faults.joint_lock[1])
        if self.lock is not None and self.lock[0] >= n:
            raise ScenarioError(f"faults.joint_lock: joint {self.lock[0] + 1} does not exist (the model has {n})")

    def apply(self, t: float, command: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
        u = command if self.limit is None else np.clip(command, -self.limit, self.limit)
        if self.lock is not None and t >= self.lock[1] - 0.5 * self.dt:
            u = u.copy()
            u[self.lock[0]] = -dtheta[self.lock[0]] / self.dt     # RK4 with u held: the rate is exactly 0 after the step
        return u


class _Drive:
    """The torque drive (embedded/loop.c does the same): the generated drive_model's choice between the estimate
    and the prior mean (the estimator's h_control before any data), then torque_drive's computed torque for the
    commanded accelerations at the last accepted sample, clipped at the effort limits."""

    def __init__(self, model: Model, scenario: Scenario, h_prior: np.ndarray):
        workspace = model.workspace()
        self.model, self.torque = workspace.drive_model, workspace.torque_drive
        self.model.inputs[2][:] = h_prior
        self.model.inputs[3][:] = scenario.drive_confidence
        self.torque.inputs[5][:] = model.limits.effort

    def torques(self, sample, ddtheta, estimator, tau_cmd: np.ndarray, tau_applied: np.ndarray) -> np.ndarray:
        """tau_applied (returned) and tau_cmd for ddtheta with the estimator's h_control and h_sigma; zero torques
        before any sample was accepted."""
        if sample is None:
            tau_cmd[:] = 0.0
            tau_applied[:] = 0.0
            return tau_applied
        self.model.inputs[0][:] = estimator.h_control
        self.model.inputs[1][:] = estimator.h_sigma
        self.model.call_unchecked()
        for buffer, value in zip(self.torque.inputs, (sample.qb, sample.theta, sample.nu, ddtheta, self.model.outputs[0])):
            buffer[:] = value
        self.torque.call_unchecked()
        tau_cmd[:] = self.torque.outputs[0]
        tau_applied[:] = self.torque.outputs[1]
        return tau_applied


def progress_bar(steps: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=steps, unit="step", unit_scale=True, desc="simulate", leave=False, disable=None)   # None: off unless a terminal


SCALARS = ("lambda_min", "p_used", "xi2", "sigma_min", "damped", "hbo_indefinite", "qp_slack", "qp_fallback",
            "qp_almost", "qp_bound_conflict", "non_finite", "controller_us", "estimator_us", "plant_us", "rejected",
            "outlier_distance", "projected", "well_posed", "regressor_residual")
_RESIDUAL = SCALARS.index("regressor_residual")    # the last: filled after the run from the logged rows
_REJECTED = {None: -1, **{reason: j for j, reason in enumerate(REJECTION_REASONS)}}    # the "rejected" channel
_NO_UPDATE = (np.nan, np.nan, np.nan)    # a step without an update: its report's lambda_min, p_used, xi2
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
        self.per_step = self.scalars[:, :_RESIDUAL]      # what the loop writes each step (a view)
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
        self.scalars[:rows, _RESIDUAL] = np.sqrt(_dots(residual) / np.maximum(_dots(b), 1e-300))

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
            "momentum": _momentum(model, x, h_true), "L_estimate": self.L[:rows],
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


def _momentum(model: Model, x: np.ndarray, h_true: np.ndarray) -> np.ndarray:
    """(P, L) of every logged state with the true parameters (the momentum monitor)."""
    fn = model.workspace().momentum
    out = np.empty((len(x), 6))
    fn.inputs[3][:] = h_true
    state, momentum, call = fn.input_span("qb", "nu"), fn.output_span("P", "L"), fn.call_unchecked
    for k, row in enumerate(x):
        state[:] = row
        call()
        out[k] = momentum
    return out


def parameter_scale(h_true: np.ndarray) -> np.ndarray:
    """Per-parameter error scale: |1/m*|, |a*| for the CoM entries (at least COM_SCALE_FLOOR), trace(I*)/3 for
    the inertia entries."""
    trace = h_true[4] + h_true[7] + h_true[9]
    return np.array([abs(h_true[0])] + [max(np.linalg.norm(h_true[1:4]), COM_SCALE_FLOOR)] * 3 + [trace / 3] * 6)


DIVERGED_SCALES = 1e3      # an estimate this many scales of the initial guess away from it has diverged


def divergence_bound(scenario: Scenario, h0: np.ndarray) -> np.ndarray:
    """How far from the initial guess h0 each parameter of a law without a covariance (concurrent, gradient) may
    go before the run stops as diverged: DIVERGED_SCALES times parameter_scale(h0). The information law's
    estimate is the least-squares solution of its data and the prior, not a dynamical law that can run away: no
    bound (inf); an early outlier's pull on it is undone by the restart of codegen/estimation.py, step 2."""
    if scenario.estimator.law == "information":
        return np.full(10, np.inf)
    return DIVERGED_SCALES * np.abs(parameter_scale(h0))


def divergence(h: np.ndarray, h0: np.ndarray) -> str | None:
    """Why the estimate h (rows of them) has diverged, or None: some parameter is DIVERGED_SCALES times the
    initial guess's scale (parameter_scale(h0)) away from the guess h0 (the gradient law on the reduced form
    reached 3.8e15 in 200 s; the paper's runs stay within a few scales)."""
    away = np.abs(np.atleast_2d(h) - h0) / np.abs(parameter_scale(h0))
    beyond = np.argwhere(away > DIVERGED_SCALES)
    if not beyond.size:
        return None
    row, j = beyond[0]
    return f"the estimate diverged: parameter {j} at {np.atleast_2d(h)[row, j]:.3g}, {away[row, j]:.3g} scales " \
           f"of the initial guess away from it"


def nees(h: np.ndarray, h_true: np.ndarray, packed: np.ndarray) -> float | None:
    """The normalized estimation error squared (h - h*)^T C^-1 (h - h*) of the estimate against its covariance C
    (packed); chi-square with 10 degrees of freedom for a consistent estimator. None without a covariance or with a
    singular one."""
    if not np.all(np.isfinite(packed)):
        return None
    error = h - h_true
    try:
        return float(error @ np.linalg.solve(unpack_symmetric(packed, 10), error))
    except np.linalg.LinAlgError:          # a covariance that round-off made singular (noise-free data)
        return None


IDENTIFIED_SHARE = 0.01     # identified: every parameter's 1-sigma within this share of its scale


def identification_verdict(h: np.ndarray, h_sigma: np.ndarray) -> dict:
    """h_sigma, its share of each parameter's scale (the scales of parameter_scale at the estimate h, which a
    mission has: |1/m|, |a| for the CoM entries, |tr(I)|/3 for the inertia), and `identified`: every share within
    IDENTIFIED_SHARE (false when the law gives no covariance)."""
    scale = np.abs(parameter_scale(h))
    share = h_sigma / scale
    return {"h_sigma": [None if not math.isfinite(v) else float(v) for v in h_sigma],
            "h_sigma_relative": [None if not math.isfinite(v) else float(v) for v in share],
            "identification_scale": scale.tolist(),
            "identified": bool(np.all(share <= IDENTIFIED_SHARE))}


class EstimatorEnd(NamedTuple):
    """What the summary reads of an estimator at the end of a run."""

    h_control: np.ndarray          # the consistent estimate the controller used last
    L: np.ndarray | None           # the estimated angular momentum (None: the form has none)
    projections: int               # updates whose h needed the consistency projection
    residual_alarms: int           # samples used although beyond the outlier test (bursts)


def estimator_end(estimator) -> EstimatorEnd:
    return EstimatorEnd(estimator.h_control, estimator.L, int(estimator.projections), int(estimator.residual_alarms))


def make_result(model: Model, scenario: Scenario, h_true, recorder: Recorder, series, wall: float,
                estimator: EstimatorEnd, rejected: dict, L0: np.ndarray, P0: np.ndarray) -> SimulationResult:
    """The SimulationResult of a run whose rows have all passed through `recorder` (this module's loop or a C
    engine's), its series kept by the recorder's sink."""
    limits = model.limits.to_dict()
    summary = recorder.stats.summary(wall)
    summary["h_nees"] = nees(np.array(summary["h_final"]), h_true, recorder.stats.sigma["h_covariance"])
    summary["h_crlb_sigma"] = None if recorder.fisher is None else recorder.fisher.h_sigma()
    summary.update(_identification_summary(series, model, scenario, estimator, rejected, L0, P0, recorder.sink.every))
    return SimulationResult(series, summary, scenario.to_dict(), h_true, model.parameter_names, limits)


def _identification_summary(series, model: Model, scenario: Scenario, estimator: EstimatorEnd, rejected: dict,
                            L0: np.ndarray, P0: np.ndarray, every: int) -> dict:
    """Sensors, screening, the momentum constants and the linear-momentum residual test."""
    sensors = scenario.sensors
    L_est = estimator.L
    P_est, P_sigma = _linear_momentum_test(series, model, scenario, estimator.h_control, every)
    return {
        "estimator": {"form": scenario.estimator.form, "law": scenario.estimator.law,
                      "accelerations": scenario.estimator.accelerations if scenario.estimator.form == "derivative"
                      else "none"},
        "sensors": {"preset": sensors.preset, "noise_free": sensors.noise_free,
                    "joint_rate_source": sensors.joint_rate_source,
                    **{name: sensors.sigma(name) for name in SENSOR_FIELDS}},
        "samples_rejected": int(sum(rejected.values())),
        "samples_rejected_by_reason": rejected,
        "projections": int(estimator.projections),
        "residual_alarms": int(estimator.residual_alarms),
        "L_true": L0.tolist(),
        "L_estimate": None if L_est is None else L_est.tolist(),
        "L_error": None if L_est is None else float(np.linalg.norm(L_est - L0)),
        "P_true": P0.tolist(),
        "P_estimate": P_est.tolist(),
        "P_estimate_sigma": P_sigma,
        "linear_momentum_detected": bool(np.any(np.abs(P_est) > 3.0 * P_sigma)),
    }


def _linear_momentum_test(series, model: Model, scenario: Scenario, h_hat: np.ndarray,
                          every: int) -> tuple[np.ndarray, float]:
    """P from the measured states of the second half of the run at the final estimate (Eq. 1), averaged over the
    kept rows (every every-th step), and its 1-sigma: the base-velocity error (Gauss-Markov, sigma_v, tau) averaged over the window,
    times the total mass, plus 1e-6 N s for round-off. The identification forms assume P = 0 (the reduced one
    holds for any P); this says whether it was."""
    t_end = max(chunk["t"][-1] for chunk in series.chunks(["t"]) if len(chunk["t"]))
    total, count = np.zeros(3), 0
    for chunk in series.chunks(["t", "measured_qb", "measured_theta", "measured_nu"]):
        measured = np.hstack([chunk["measured_qb"], chunk["measured_theta"], chunk["measured_nu"]])
        ok = np.isfinite(measured).all(axis=1) & (chunk["t"] >= t_end / 2)
        total += _momentum(model, measured[ok], h_hat)[:, :3].sum(axis=0)
        count += int(ok.sum())
    count = max(count, 1)
    mass = 1.0 / h_hat[0] + model.manifest["parameters"]["known_mass"]
    window = max(min(count * every, t_end / 2 / scenario.dt + 1) * scenario.dt, scenario.dt)   # <= the half run
    sensors = scenario.sensors
    sigma_v = sensors.sigma("base_velocity") * math.sqrt(min(1.0, 2.0 * sensors.sigma("base_velocity_tau") / window))
    return total / count, mass * sigma_v + 1e-6


def position_excess(theta: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """How far each joint angle lies beyond [lower, upper] (0 inside; NaN stays NaN)."""
    return np.maximum(np.maximum(theta - upper, lower - theta), 0.0)


class RunStatistics:
    """The run's summary statistics, gathered a chunk of rows at a time (`add`), so that a streamed run needs no
    row kept but the columns of its three quantiles (attitude median, controller median and p99: 16 bytes a
    step). `summary(wall)` gives what the rows say."""

    THRESHOLDS = {"t_converge": 0.01, "t_converge_5pct": 0.05, "t_converge_01pct": 0.001}
    COUNTS = {"pinv_damped_steps": "damped", "qp_fallbacks": "qp_fallback", "qp_almost_solved_steps": "qp_almost",
              "qp_bound_conflict_steps": "qp_bound_conflict", "hbo_indefinite_steps": "hbo_indefinite",
              "non_finite_commands": "non_finite"}

    def __init__(self, model: Model, scenario: Scenario):
        lim = model.limits
        self.limits = (lim.lower, lim.upper, lim.rate, lim.acceleration)
        self.effort, self.torque = lim.effort, False    # torque: the rows carry the torque drive's torques
        self.tol, self.dt = dict(LIMIT_TOL), scenario.dt
        self.rows = 0
        self.last_above = dict.fromkeys(self.THRESHOLDS, -1)   # the last row with an error above the threshold
        self.last = None                                       # the last row's (param_error, h)
        self.sigma = {"h_sigma": np.full(10, math.nan), "L_sigma": np.full(3, math.nan),    # NaN: no covariance
                      "h_covariance": np.full(55, math.nan)}
        self.maxima = {}                                       # name -> running maximum (NaN ignored)
        self.sums = dict.fromkeys(list(self.COUNTS) + ["outside_position", "outside_rate", "outside_accel", "below",
                                                       "steps", "plant", "estimator", "controller", "clipped"], 0.0)
        self.momentum0 = None
        self.attitude, self.controller_us = [], []

    def _max(self, name: str, values: np.ndarray, nan: bool = False) -> None:
        """Running maximum of the finite `values` (none: the entry stays absent); with `nan`, a NaN among them
        makes it NaN for good (a state that went NaN has no maximum)."""
        if nan and np.isnan(values).any():
            self.maxima[name] = math.nan
            return
        finite = values[np.isfinite(values)]
        if finite.size:
            self.maxima[name] = max(self.maxima.get(name, -math.inf), float(finite.max()))

    def add(self, s: dict) -> None:
        rows = len(s["t"])
        if rows == 0:
            return
        err, att, step = s["param_error"], s["attitude_deg"], ~np.isnan(s["damped"])    # the rows of a step
        worst = err.max(axis=1)
        for name, threshold in self.THRESHOLDS.items():
            above = np.flatnonzero(~(worst < threshold))       # a NaN error counts as not converged
            if above.size:
                self.last_above[name] = self.rows + int(above[-1])
        self.last = (err[-1], s["h"][-1])
        for name in ("h_sigma", "L_sigma", "h_covariance"):       # (rows read back from a result: no covariance)
            if name not in s:
                continue
            known = np.flatnonzero(np.isfinite(s[name]).all(axis=1))
            if known.size:
                self.sigma[name] = s[name][known[-1]]      # of the estimate after the last step: h_final's
        lower, upper, rate, accel = self.limits
        cmd = s["ddtheta_cmd"][step]
        self._max("attitude", att, nan=True)
        self._max("attitude_after_10s", att[s["t"] >= 10.0], nan=True)
        theta_abs = np.abs(s["theta"]).max(axis=0)             # NaN for a joint that went NaN, as np.max gives
        self.maxima["theta_abs"] = np.maximum(self.maxima.get("theta_abs", theta_abs), theta_abs)
        self.maxima["theta_min"] = np.minimum(self.maxima.get("theta_min", np.inf), s["theta"].min(axis=0))
        self.maxima["theta_max"] = np.maximum(self.maxima.get("theta_max", -np.inf), s["theta"].max(axis=0))
        excess = {"position": position_excess(s["theta"], lower, upper),
                  "rate": np.maximum(np.abs(s["dtheta"]) - rate, 0.0), "accel": np.maximum(np.abs(cmd) - accel, 0.0)}
        for name, values in excess.items():
            self._max(f"excess_{name}", values.ravel())
        sample = np.isfinite(s["measured_theta"]).all(axis=1)      # the samples that came (a dropout: NaN)
        self._max("measured_excess_position", position_excess(s["measured_theta"][sample], lower, upper).ravel())
        self._max("measured_excess_rate", np.maximum(np.abs(s["measured_nu"][sample, 6:]) - rate, 0.0).ravel())
        self._max("minus_lambda_min", -s["lambda_min"])
        self._max("regressor_residual", s["regressor_residual"])
        self._max("qp_slack", s["qp_slack"])
        if self.momentum0 is None:
            self.momentum0 = s["momentum"][0]
        self._max("momentum_drift", np.abs(s["momentum"] - self.momentum0).ravel(), nan=True)
        if "tau_cmd" in s:
            self._add_torques(s["tau_cmd"][step])
        sums = self.sums
        for key, name in self.COUNTS.items():
            sums[key] += float(np.nansum(s[name]))
        for name, key in (("position", "position"), ("rate", "rate"), ("accel", "acceleration")):
            sums[f"outside_{name}"] += int(np.sum((excess[name] > self.tol[key]).any(axis=1)))
        sums["below"] += int(np.sum(att < ATTITUDE_THRESHOLD_DEG))
        sums["steps"] += int(step.sum())
        for name in ("plant", "estimator", "controller"):
            sums[name] += float(np.nansum(s[f"{name}_us"]))
        self.attitude.append(np.array(att))
        timed = s["controller_us"][step]
        self.controller_us.append(timed[~np.isnan(timed)])        # the C executables have no clock: none
        self.rows += rows

    def _add_torques(self, tau: np.ndarray) -> None:
        """The torque drive's commanded torques of the chunk's steps: per-joint maxima of |tau_cmd|, the largest
        excess over the effort limits, the steps clipped (some |tau_cmd_i| > effort_i: its applied torque differs)."""
        self.torque = True
        if not len(tau):
            return
        magnitude = np.abs(tau)
        peak = magnitude.max(axis=0)          # NaN for a joint whose torque went NaN
        self.maxima["torque"] = np.maximum(self.maxima.get("torque", peak), peak)
        self._max("excess_effort", np.maximum(magnitude - self.effort, 0.0).ravel())
        self.sums["clipped"] += int(np.sum((magnitude > self.effort).any(axis=1)))

    def torque_summary(self) -> dict:
        """The torque drive's figures (none under the acceleration drive)."""
        if not self.torque:
            return {}
        m = self.maxima
        return {"joint_torque_max_nm": np.asarray(m.get("torque", np.full(len(self.effort), math.nan))).tolist(),
                "joint_effort_violation_max_nm": m.get("excess_effort", 0.0),
                "joint_effort_clipped_s": self.sums["clipped"] * self.dt}

    def _time_within(self, name: str) -> float | None:
        """The first time after which every parameter error stays below the threshold (None if it never does)."""
        last = self.last_above[name]
        return 0.0 if last < 0 else None if last == self.rows - 1 else (last + 1) * self.dt

    def summary(self, wall: float) -> dict:
        if self.rows == 0:
            raise ValueError("RunStatistics.summary: no rows were added")
        m, sums, dt = self.maxima, self.sums, self.dt
        err, h = self.last
        att, cus = np.concatenate(self.attitude), np.concatenate(self.controller_us)
        self.attitude, self.controller_us = [att], [cus]   # the chunks' copies freed (the quantiles reorder these)
        steps = bool(sums["steps"])
        return {
            **{name: self._time_within(name) for name in self.THRESHOLDS},
            "param_error_final": err.tolist(),
            "param_error_final_max": float(err.max()),
            "h_final": h.tolist(),
            **identification_verdict(h, self.sigma["h_sigma"]),
            "L_sigma": [None if not math.isfinite(v) else float(v) for v in self.sigma["L_sigma"]],
            "base_attitude_max_deg": m.get("attitude", math.nan),
            "base_attitude_max_after_10s_deg": m.get("attitude_after_10s"),
            "base_attitude_median_deg": float(np.median(att, overwrite_input=True)),   # att is our copy
            "base_attitude_frac_below_2e-4deg": sums["below"] / self.rows,
            "joint_abs_max_rad": np.asarray(m["theta_abs"]).tolist(),
            "joint_min_rad": np.asarray(m["theta_min"]).tolist(),
            "joint_max_rad": np.asarray(m["theta_max"]).tolist(),
            "joint_limit_violation_max_rad": m.get("excess_position", 0.0),
            "joint_rate_violation_max": m.get("excess_rate", 0.0),
            "joint_limit_violation_measured_max_rad": m.get("measured_excess_position", 0.0),
            "joint_rate_violation_measured_max": m.get("measured_excess_rate", 0.0),
            "joint_accel_violation_max": m.get("excess_accel", 0.0),
            "joint_time_outside_position_s": sums["outside_position"] * dt,
            "joint_time_outside_rate_s": sums["outside_rate"] * dt,
            "joint_time_outside_accel_s": sums["outside_accel"] * dt,
            **self.torque_summary(),
            "limit_tolerance": self.tol,
            "lambda_min_theta_min": -m["minus_lambda_min"] if "minus_lambda_min" in m else None,
            "momentum_drift_max": m.get("momentum_drift", math.nan),
            "regressor_residual_max": m.get("regressor_residual"),
            **{key: int(sums[key]) for key in self.COUNTS},
            "qp_slack_max": m.get("qp_slack", math.nan) if steps else None,
            "controller_step_us_median": float(np.median(cus, overwrite_input=True)) if cus.size else None,
            "controller_step_us_p99": float(np.percentile(cus, 99, overwrite_input=True)) if cus.size else None,
            "time_share": {name: {"total_s": sums[name] / 1e6} for name in ("plant", "estimator", "controller")},
            "steps": int(sums["steps"]),
            "wall_time_s": wall,
        }
