"""The generated estimator step (codegen/estimation.py, run as C through runtime/generated_estimators.py) against the
numpy information law (runtime/numpy_laws.py InformationLaw + Identifier, the oracle): every step of recorded
closed-loop runs with nominal sensors, faults, outlier bursts, forgetting and no compensation; and the
consistency projection against the numpy one on non-physical estimates."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen import estimation
from spacecl.codegen.layout import RATE_WINDOW
from spacecl.runtime import simulation
from spacecl.runtime.estimates import consistent_parameters, unpack_symmetric
from spacecl.runtime.generated_estimators import GeneratedEstimator
from spacecl.runtime.numpy_laws import Identifier
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.sensors import Sample
from spacecl.runtime import run_start
from tests.reference import encoder_window

# The two solve the same normal equations by different factorizations: they differ by round-off times the
# condition number of the scaled normal matrix, up to 2e8 in the first samples; the weights depend on the
# estimate, so that difference stays in the accumulated sums: the bound is the largest condition number so far
# times the round-off (measured at most 0.11 of it).
ROUND_OFF = np.finfo(float).eps
# The outlier distance, in sigma: relative, and absolute for the noise-free run, where the residual is round-off
# against a floor of 1e-6 |b| and its distance (~1e-3 sigma) carries the estimate's round-off (a 8-sigma test).
DISTANCE_TOL, DISTANCE_ABS = 1e-6, 1e-3


class _Recorder(GeneratedEstimator):
    """The generated estimator, remembering what each screening was given and what the commit made."""

    log: list = []
    args: tuple = ()

    def __init__(self, *args):
        super().__init__(*args)
        _Recorder.args = args

    def screen(self, sample, accepted, usable):
        command = self._fn.inputs[5].copy()       # the last step's command, the encoder window's input
        out = super().screen(sample, accepted, usable)
        _Recorder.log.append([sample, usable, out, command])
        return out

    def commit(self, dnu=None):
        step = super().commit(dnu)
        _Recorder.log[-1] += [self.x.copy(), self.h_covariance.copy()]
        return step


def _recorded(model, scenario: Scenario, monkeypatch):
    _Recorder.log = []
    monkeypatch.setattr(run_start, "make_estimator", lambda *args: _Recorder(*args))
    result = simulation.simulate(model, scenario, stepwise=True)     # the loop that calls the patched estimator
    assert len(_Recorder.log) == scenario.steps + 1     # the initial state, then every step through the recorder
    return result, _Recorder.log


def _oracle() -> Identifier:
    """The numpy estimator, made with what the generated one was made with (with the encoder window: the
    covariances of the window's sample)."""
    args = _Recorder.args
    window = args[7] if len(args) > 7 else None
    if window is None:
        return Identifier(*args[:7])
    return Identifier(args[0], args[1], window[0], args[3], args[4], args[5], window[1])


class _Window:
    """The oracle's encoder window: the rows' sample from the last RATE_WINDOW consecutive usable samples and the
    commands between them (tests/reference/encoder_window.py), or the sample itself without a window."""

    def __init__(self, active: bool, dt: float):
        self.active, self.dt, self.samples, self.commands = active, dt, [], []

    def sample(self, sample, command):
        """The rows' sample with this one added, or None while the window is not full."""
        if not self.active:
            return sample
        self.samples.append(sample)
        self.commands.append(command)
        self.samples, self.commands = self.samples[-RATE_WINDOW:], self.commands[-RATE_WINDOW:]
        if len(self.samples) < RATE_WINDOW:
            return None
        qb, theta, nu = encoder_window.window_sample(self.samples, np.array(self.commands[1:]), self.dt)
        return Sample(sample.t, qb, theta, nu)

    def reject(self):
        """An unusable sample or an outlier row: the window empties."""
        self.samples, self.commands = [], []


SIGMA_TOL = 100 * ROUND_OFF     # relative, per unit of the condition number (the two invert M differently)
DIFFERENCE_TOL = 1e-8  # relative: the Jacobian by central differences (measured 1.1e-10)


def parameter_covariance(identifier: Identifier) -> np.ndarray:
    """h's covariance from the numpy law: the Jacobian of the form's to_h by central differences at the reported
    estimate (the prior mean before well posed), times M^-1 by numpy's inverse (the prior's before well posed)."""
    law, form = identifier.law, identifier.form
    x = law.x if law.well_posed else law.x0
    if law.well_posed:
        compensated = law.config.bias_compensation
        P = np.linalg.inv(law._prior_matrix + law.info - (law.bias if compensated else 0.0))
    else:
        P = np.diag(1.0 / law.prior)
    J = np.empty((10, 10))
    for j in range(10):
        step = 1e-5 * max(abs(x[j]), np.sqrt(P[j, j]) * 1e-3, 1e-9)
        up, down = x.copy(), x.copy()
        up[j] += step
        down[j] -= step
        J[:, j] = (form.to_h(up) - form.to_h(down)) / (2 * step)
    return J @ P[:10, :10] @ J.T


def _condition(law) -> float:
    """Condition number of the oracle's Jacobi-scaled normal matrix M."""
    compensated = law.config.bias_compensation and law.well_posed
    M = law._prior_matrix + law.info - (law.bias if compensated else 0.0)
    s = 1.0 / np.sqrt(M.diagonal())
    return float(np.linalg.cond(M * np.outer(s, s)))


BURST = [3.0 + 0.01 * k for k in range(15)]      # 15 consecutive outliers: 10 rejected, then alarms
DEFAULT = Scenario()       # nominal sensors, the information law on the reduced form
RUNS = {
    "nominal": DEFAULT.replace(duration=4.0),
    "high, faults": DEFAULT.replace(duration=5.0, sensors={"preset": "high"},
                                    faults={"dropout": [[1.0, 1.2]], "nan_at": [2.0], "outlier_at": [2.5] + BURST}),
    "forgetting": DEFAULT.replace(duration=4.0, sensors={"preset": "high"}, estimator={"forgetting_time": 1.0}),
    "no compensation": DEFAULT.replace(duration=3.0, estimator={"bias_compensation": False}),
    "noise-free": DEFAULT.replace(duration=3.0, sensors={"preset": "none"}),
    "differenced encoders": DEFAULT.replace(duration=3.0, sensors={"joint_rate_source": "encoders"}),
    "differenced encoders, high, faults": DEFAULT.replace(
        duration=4.0, sensors={"preset": "high", "joint_rate_source": "encoders"},
        faults={"dropout": [[1.0, 1.2]], "nan_at": [2.0], "outlier_at": [2.5]}),
}


@pytest.mark.parametrize("run", sorted(RUNS))
def test_every_step_of_a_recorded_run_equals_the_oracle(paper_model, monkeypatch, run):
    scenario = RUNS[run]
    result, log = _recorded(paper_model, scenario, monkeypatch)
    oracle = _oracle()
    scale = np.sqrt(1.0 / oracle.law.prior)               # the prior's 1-sigma per unknown
    counts = {"outlier": 0, "accepted": 0, "well_posed": 0}
    condition = 1.0
    window = _Window(scenario.sensors.joint_rate_source == "encoders", scenario.dt)
    sigma_checked = 0
    for step, (sample, usable, (outlier, distance), command, x, h_covariance) in enumerate(log):
        centre = window.sample(sample, command) if usable else window.reject()
        if usable and centre is None:       # the window is filling: no rows
            assert not outlier
        elif usable:
            rows = oracle.rows(centre)
            expected = oracle.outlier_distance(rows)
            assert np.isnan(distance) == np.isnan(expected)
            if not np.isnan(expected):
                assert abs(distance - expected) <= DISTANCE_TOL * expected + DISTANCE_ABS
            assert outlier == oracle.is_outlier(expected)
            if not outlier:
                oracle.update(rows)                  # (after a run longer than the burst: discounted first)
                counts["accepted"] += 1
            else:
                window.reject()
            counts["outlier"] += outlier
            counts["well_posed"] += oracle.law.well_posed
        condition = max(condition, _condition(oracle.law))
        error = (np.abs(x - oracle.law.x) / scale).max()
        assert error <= condition * ROUND_OFF, f"x differs by {error:.3g} prior sigmas"
        reported = oracle.law.x if oracle.law.well_posed else oracle.law.x0
        mu_free = reported[0] > 2.0 * oracle.form._mu_floor     # at its floor h has a kink: no central difference
        if (step < 150 or step % 50 == 0) and mu_free:   # the prior's, the first updates, then every half second
            expected = parameter_covariance(oracle)       # h_covariance, and h_sigma its diagonal's roots
            tol = max(SIGMA_TOL * condition, DIFFERENCE_TOL)
            sizes = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))     # |C_ij| <= sigma_i sigma_j
            ours = unpack_symmetric(h_covariance, 10)
            assert np.all(np.abs(ours - expected) <= 2 * tol * sizes), f"step {step}"
            np.testing.assert_allclose(np.sqrt(np.diag(ours)), np.sqrt(np.diag(expected)), rtol=tol)
            sigma_checked += 1
    assert counts["accepted"] > 100 and sigma_checked > 100
    if run == "high, faults":
        assert counts["outlier"] >= 11 and counts["well_posed"] > 0     # the single outlier and 10 of the burst
        assert result.summary["residual_alarms"] == oracle.residual_alarms >= 1    # each: the data discounted


def test_projection_equals_the_numpy_projection():
    """1/m floor and the eigenvalue clip of tr(I)/2 E - I, on consistent and on non-physical estimates."""
    h = ca.SX.sym("h", 10)
    projected = ca.Function("p", [h], list(estimation.consistent_parameters(h, 1e-4, 1e-6)))
    rng = np.random.default_rng(80)
    truth = np.r_[1 / 50.0, 0.1, -0.2, 0.3, 10.0, 0.5, -0.3, 12.0, 0.2, 9.0]
    cases = [truth, truth * [-1, 1, 1, 1, 1, 1, 1, 1, 1, 1], truth * [1, 1, 1, 1, 1, 1, 1, 1, 1, -1],
             np.r_[0.02, 0, 0, 0, 1.0, 0, 0, 1.0, 0, 5.0]]             # violates the triangle inequality
    cases += [truth + rng.normal(scale=4.0, size=10) * [0, 0, 0, 0, 1, 1, 1, 1, 1, 1] for _ in range(30)]
    kinds = set()
    for case in cases:
        ours, flag = projected(case)
        expected, expected_flag = consistent_parameters(case, 1e-4)
        np.testing.assert_allclose(np.array(ours).ravel(), expected, rtol=1e-10, atol=1e-12)
        assert bool(flag) == expected_flag
        kinds.add(expected_flag)
    assert kinds == {True, False}
