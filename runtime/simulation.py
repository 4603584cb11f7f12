"""One closed-loop run: plant -> sensors -> screening -> controller and estimator -> plant, and its result.

Step k (t_k = k dt): the sensors sample x_k (runtime/sensors.py, faults applied); the sample is screened
(the generated sample_screen: dropout, NaN, quaternion, stale time stamp; then the estimator's outlier test); the controller computes
ddtheta_k from the sample and the consistent estimate h_k (Eq. 32 or the QP), or holds without a usable
sample; the actuators apply it (saturation and joint lock faults); the plant advances to x_{k+1}; the
estimator turns the accepted sample into rows and updates h_k -> h_{k+1} (with `exact_plant` accelerations,
the plant's dnu_k too). Row k of the result holds the true x_k, the measured x_k, h_k and what step k
produced; the last row (t = duration) holds the final state and estimate and NaN for the per-step channels.
A run that diverges (SimulationDiverged) or is interrupted (Ctrl-C: SimulationInterrupted) hands on what it
logged, with summary["stopped"] = "diverged" or "interrupted" (None for a complete run).

This module's loop steps the run in Python, one generated call per step and part. When the scenario is one the
C loop covers (the generated estimators and QP; either drive; faults or not), `simulate` hands the same run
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

import numpy as np

from spacecl.runtime.model import Model
from spacecl.runtime.plant import Plant
from spacecl.runtime.preflight import check_run
from spacecl.runtime.recording import NO_UPDATE, REJECTED, progress_bar
from spacecl.runtime.results import SimulationResult
from spacecl.runtime.run_start import start_run
from spacecl.runtime.run_summary import divergence, estimator_end, make_result
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.sensors import REJECTION_REASONS, Screen, fault_parameters
from spacecl.errors import ScenarioError, SimulationDiverged, SimulationInterrupted


def simulate(model: Model, scenario: Scenario, progress: bool = False, out: str | Path | None = None,
             every: int = 1, csv: bool = False, stepwise: bool = False) -> SimulationResult:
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
    from spacecl.runtime import engine      # engine builds on this module's logs and results
    if not stepwise and engine.not_covered(scenario) is None:
        return engine.simulate_in_process(model, scenario, progress, out, every, csv)
    check_run(scenario, model.n, out, every)
    dt, steps = scenario.dt, scenario.steps
    run = start_run(model, scenario, out, every, csv, rows=True)
    h_true, sensors, controller, estimator, recorder = run.h_true, run.sensors, run.controller, run.estimator, \
        run.recorder
    plant = Plant(model, h_true, dt, scenario.drive, qb0=run.qb0, theta0=run.theta0, nu0=run.nu0)
    h0, far = run.h0, run.far       # divergence(): checked each step
    P0, L0 = run.P0, run.L0
    drive = _Drive(model, scenario, estimator.h_control)
    actuators = _Actuators(model, scenario)
    screen = Screen(model, sensors)
    sink = recorder.sink
    log, j = recorder.log, 0      # row j of the current chunk is step k
    bar = progress_bar(steps, progress)
    clock = time.perf_counter
    t0 = clock()
    k = 0
    accepted = None           # the last accepted sample
    rejected = dict.fromkeys(REJECTION_REASONS, 0)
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
            reason = screen.reason(t, sample)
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
                screen.accept(sample)
            log.ddtheta[j], log.dnu[j] = cmd.ddtheta, dnu
            if info is None:
                update = NO_UPDATE
            else:
                log.d[j] = info.d[:10]
                update = info[:3]
            log.per_step[j] = (*update, *cmd[1:], c2 - c1, c1 - c0 + c4 - c3, c3 - c2, REJECTED[reason], distance,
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


class _Actuators:
    """What the joints do with a command: the generated actuator_faults (codegen/screening.py: saturation and joint
    lock), which the C loop runs too; without those faults, the command itself."""

    def __init__(self, model: Model, scenario: Scenario):
        faults = scenario.faults
        self.active = faults.accel_limit is not None or faults.joint_lock is not None
        if faults.joint_lock is not None and int(faults.joint_lock[0]) > model.n:
            raise ScenarioError(f"faults.joint_lock: joint {int(faults.joint_lock[0])} does not exist (the model has "
                                f"{model.n})")
        self._fn = model.workspace().actuator_faults
        self._fn.inputs[3][:] = fault_parameters(model, faults, scenario.dt)

    def apply(self, t: float, command: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
        if not self.active:
            return command
        inputs = self._fn.inputs
        inputs[0][0], inputs[1][:], inputs[2][:] = t, command, dtheta
        self._fn.call_unchecked()
        return self._fn.outputs[0].copy()


class _Drive:
    """The torque drive (embedded/loop.c does the same): the generated drive_model's choice between the estimate
    and the prior mean (the estimator's h_control before any data), then torque_drive's computed torque for the
    commanded accelerations at the last accepted sample, clipped at the effort limits."""

    def __init__(self, model: Model, scenario: Scenario, h_prior: np.ndarray):
        workspace = model.workspace()
        self.choice, self.torque = workspace.drive_model, workspace.torque_drive
        self.choice.inputs[2][:] = h_prior
        self.choice.inputs[3][:] = scenario.drive_confidence
        self.torque.inputs[5][:] = model.limits.effort

    def torques(self, sample, ddtheta, estimator, tau_cmd: np.ndarray, tau_applied: np.ndarray) -> np.ndarray:
        """tau_applied (returned) and tau_cmd for ddtheta with the estimator's h_control and h_sigma; zero torques
        before any sample was accepted."""
        if sample is None:
            tau_cmd[:] = 0.0
            tau_applied[:] = 0.0
            return tau_applied
        self.choice.inputs[0][:] = estimator.h_control
        self.choice.inputs[1][:] = estimator.h_sigma
        self.choice.call_unchecked()
        h_drive = self.choice.outputs[0]
        for buffer, value in zip(self.torque.inputs, (sample.qb, sample.theta, sample.nu, ddtheta, h_drive)):
            buffer[:] = value
        self.torque.call_unchecked()
        tau_cmd[:] = self.torque.outputs[0]
        tau_applied[:] = self.torque.outputs[1]
        return tau_applied


