"""What a run starts from, the same for the stepwise loop (runtime/simulation.py) and the C loop
(runtime/engine.py): the state at the capture, the truth in the estimator form's unknowns and the accumulator of
the run's Cramer-Rao bound."""

from __future__ import annotations

import numpy as np

from spacecl.runtime.crlb import FisherInformation
from spacecl.runtime.estimator import prior_sigma
from spacecl.runtime.forms import ReducedForm
from spacecl.runtime.model import Model
from spacecl.runtime.plant import capture_velocity
from spacecl.runtime.scenario import Scenario, joint_poses
from spacecl.runtime.sensors import SensorSuite
from spacecl.errors import ScenarioError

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
