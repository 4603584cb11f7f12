"""What a run starts from, made once for the stepwise loop (runtime/simulation.py) and the C loop
(runtime/engine.py) alike (`start_run`): the truth, the state at the capture, the sensors with the run's draws,
the controller, the estimator, the momentum at the capture and the recorder of the logs; and the pieces of it, the
state at the capture, the truth in the estimator form's unknowns and the accumulator of the run's Cramer-Rao
bound."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from spacecl.runtime import recording
from spacecl.runtime.controller import Controller
from spacecl.runtime.crlb import FisherInformation
from spacecl.runtime.estimates import prior_sigma
from spacecl.runtime.estimator import make_estimator
from spacecl.runtime.forms import ReducedForm
from spacecl.runtime.model import Model
from spacecl.runtime.plant import capture_velocity, momentum_about_com
from spacecl.runtime.results import MemorySink, SeriesWriter
from spacecl.runtime.run_summary import divergence_bound
from spacecl.runtime.scenario import Scenario, joint_poses, truth_parameters
from spacecl.runtime.sensors import SensorSuite
from spacecl.errors import ScenarioError


class RunStart(NamedTuple):
    """What a run starts from: made by `start_run`, the same for either loop."""

    h_true: np.ndarray
    qb0: np.ndarray
    theta0: np.ndarray
    nu0: np.ndarray
    sensors: SensorSuite
    controller: Controller
    estimator: object        # runtime/estimator.py make_estimator: a generated step, or the numpy laws
    recorder: recording.Recorder
    P0: np.ndarray
    L0: np.ndarray
    torque: bool            # the torque drive
    effort: np.ndarray      # its effort limits (inf: none), the model's
    confidence: float       # its drive_model's confidence (scenario.drive_confidence)
    h0: np.ndarray          # the initial estimate, the prior mean
    far: np.ndarray         # run_summary.divergence_bound at h0: an estimate beyond it has diverged


def start_run(model: Model, scenario: Scenario, out, every: int, csv: bool, rows: bool) -> RunStart:
    """The run's objects and its recorder (in memory, or streaming to `out`, every every-th row, with `csv` the
    CSV). The sensors draw from `scenario.seed` in the order of the run's samples, whichever loop steps it. With
    `rows` the recorder keeps the identification rows for the regressor residual (the C executable keeps none)."""
    dt, steps = scenario.dt, scenario.steps
    h_true = truth_parameters(scenario, model.h_true)
    qb0, theta0, nu0 = initial_state(model, scenario, h_true)
    sensors = SensorSuite(model, scenario.sensors, scenario.faults, dt, np.random.default_rng(scenario.seed),
                          nu0[6:].copy())
    controller = Controller(model, scenario, qb0[3:7].copy())
    h0 = scenario.estimator.initial * h_true
    estimator = make_estimator(model, scenario.estimator, sensors.error_covariance(),
                               h0, dt, scenario.controller.inv_mass_floor,
                               sensors.weight_covariance(), sensors.window_covariances())
    P0, L0 = momentum_about_com(model, h_true, qb0, theta0, nu0)
    sink = MemorySink() if out is None else SeriesWriter(out, model.parameter_names, every, csv, steps + 1)
    form = estimator.form
    recorder = recording.Recorder(model, scenario, h_true, controller.q_d, sink,
                        steps + 1 if out is None else recording.CHUNK_ROWS,
                        (form.row_count, form.size) if rows else None,
                        truth_in_form(form, h_true, L0) if rows else None,
                        fisher_information(model, scenario, sensors, h_true, L0), torque=scenario.drive == "torque")
    return RunStart(h_true, qb0, theta0, nu0, sensors, controller, estimator, recorder, P0, L0,
                    scenario.drive == "torque", np.array(model.limits.effort), scenario.drive_confidence,
                    h0, divergence_bound(scenario, h0))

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
