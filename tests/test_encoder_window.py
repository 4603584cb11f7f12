"""Encoder-only arms (joint_rate_source = "encoders"): the estimator's encoder window (codegen/estimation.py
`window_sample`) against the numpy oracle (tests/reference/encoder_window.py), exact on commanded motion, the
covariance the runtime gives it (runtime/sensors.py `window_covariances`), and the closed-loop thresholds of the
default estimator (the same as with tachometers)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen.estimation import window_sample
from spacecl.codegen.layout import RATE_HALF, RATE_WINDOW
from spacecl.runtime.scenario import Faults, Scenario, Sensors
from spacecl.runtime.sensors import Sample, SensorSuite
from spacecl.runtime.simulation import simulate
from tests.reference import encoder_window

N, DT = 6, 0.01


def _generated(angles: np.ndarray, commands: np.ndarray, qb: np.ndarray, nu: np.ndarray, dt: float = DT):
    """window_sample on a window of RATE_WINDOW samples (angles (W, n), qb (W, 7), nu (W, 6 + n)) and the
    RATE_WINDOW - 1 commands between them, laid out as the estimator's state keeps them."""
    fn = window_sample("window", N)
    wt = angles[:-1].ravel()                          # oldest first, a sample's n angles together
    wu = commands[:-1].ravel()
    wq, wv = qb[RATE_HALF:-1].ravel(), nu[RATE_HALF:-1].ravel()
    out = fn(wt, wu, wq, wv, angles[-1], commands[-1], dt)
    return tuple(np.array(x).ravel() for x in out)


def _window(rng, motion: bool = True):
    """A random window: the joints driven by random commands held over each step (exact angles), plus random noise
    on the readings when `motion` is False."""
    commands = rng.normal(scale=2.0, size=(RATE_WINDOW - 1, N))
    angle0, rate0 = rng.normal(size=N), rng.normal(scale=0.5, size=N)
    angles, rates = [angle0], [rate0]
    for u in commands:
        angles.append(angles[-1] + DT * rates[-1] + 0.5 * DT * DT * u)
        rates.append(rates[-1] + DT * u)
    angles, rates = np.array(angles), np.array(rates)
    if not motion:
        angles = angles + rng.normal(scale=1e-3, size=angles.shape)
    qb = rng.normal(size=(RATE_WINDOW, 7))
    nu = rng.normal(size=(RATE_WINDOW, 6 + N))
    return angles, rates, commands, qb, nu


def test_window_sample_equals_the_numpy_oracle():
    """Noisy readings and random commands: the generated window's sample is the oracle's (another derivation: the
    double integrator run from the centre and numpy's least squares)."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        angles, _, commands, qb, nu = _window(rng, motion=False)
        samples = [Sample(0.0, q, a, v) for q, a, v in zip(qb, angles, nu)]
        expected = encoder_window.window_sample(samples, commands, DT)
        ours = _generated(angles, commands, qb, nu)
        np.testing.assert_array_equal(ours[0], expected[0])         # the centre sample's qb
        np.testing.assert_allclose(ours[1], expected[1], rtol=0, atol=1e-13)
        np.testing.assert_array_equal(ours[2][0:6], expected[2][0:6])
        np.testing.assert_allclose(ours[2][6:], expected[2][6:], rtol=0, atol=1e-10)


def test_window_is_exact_on_commanded_motion():
    """Joints that realise the commanded accelerations (the acceleration drive): the window gives the centre's true
    angles and rates (to round-off), where differencing has an O(dt) lag and a central difference O(dt^2)."""
    rng = np.random.default_rng(6)
    for _ in range(10):
        angles, rates, commands, qb, nu = _window(rng)
        ours = _generated(angles, commands, qb, nu)
        np.testing.assert_allclose(ours[1], angles[RATE_HALF], rtol=0, atol=1e-14)
        np.testing.assert_allclose(ours[2][6:], rates[RATE_HALF], rtol=0, atol=1e-11)
        oracle = encoder_window.window_fit(angles, commands, DT)
        np.testing.assert_allclose(oracle[1], rates[RATE_HALF], rtol=0, atol=1e-11)
        lag = (angles[RATE_HALF] - angles[RATE_HALF - 1]) / DT - rates[RATE_HALF]
        assert np.abs(lag).max() > 1e-3          # what the rows at the sample used: off by dt/2 the acceleration


@pytest.mark.parametrize("preset", ["nominal", "high"])
def test_window_covariances_are_those_of_the_fit(paper_model, preset):
    """The covariance the runtime gives the estimator with differenced encoders: the window's outputs are linear in
    the readings, so their covariance is sigma_e^2 J J^T (J the generated function's Jacobian): the angle and rate
    variances, no angle-rate cross term; the other channels those of one sample."""
    rng = np.random.default_rng(0)
    suite = SensorSuite(paper_model, Sensors(preset=preset, joint_rate_source="encoders"), Faults(), DT, rng, np.zeros(N))
    covariance, weight = suite.window_covariances()
    fn = window_sample("window", N)
    wt, theta = ca.SX.sym("wt", (RATE_WINDOW - 1) * N), ca.SX.sym("theta", N)
    wu, wq, wv = np.zeros((RATE_WINDOW - 2) * N), np.zeros(RATE_HALF * 7), np.zeros(RATE_HALF * (6 + N))
    _, angle, nu = fn(wt, wu, wq, wv, theta, np.zeros(N), DT)
    readings = ca.vertcat(wt, theta)
    J = np.array(ca.Function("J", [readings], [ca.jacobian(ca.vertcat(angle, nu[6:]), readings)])(np.zeros(readings.numel())))
    fit = suite.s_enc ** 2 * J @ J.T                  # (angles, rates) of the window's sample
    angles, rates = np.arange(6, 6 + N), np.arange(12 + N, 12 + 2 * N)
    joint = np.r_[angles, rates]
    for cov, one in ((covariance, suite.error_covariance()), (weight, suite.weight_covariance())):
        np.testing.assert_allclose(cov[np.ix_(joint, joint)], fit, rtol=1e-9, atol=1e-9 * fit.max())
        rest = np.setdiff1d(np.arange(len(cov)), joint)
        np.testing.assert_array_equal(cov[np.ix_(rest, rest)], one[np.ix_(rest, rest)])
        np.testing.assert_array_equal(cov[np.ix_(rest, joint)], 0.0)
    assert np.allclose(np.diag(fit)[N:], suite.s_enc ** 2 / (DT ** 2 * 770))     # 21 samples: sum j^2 = 770
    assert suite.window_covariances() is not None
    tachometers = SensorSuite(paper_model, Sensors(preset=preset), Faults(), DT, rng, np.zeros(N))
    assert tachometers.window_covariances() is None


# The thresholds for encoder-only rates (those of the tachometers): the largest error at 200 s and the time
# from which every error stays below 1 %. 200 s runs of the C loop take 0.3-0.6 s each.
THRESHOLDS = {"nominal": (1e-3, 20.0), "high": (1e-2, 60.0)}


@pytest.mark.parametrize("prioritization", ["pinv", "qp"])
@pytest.mark.parametrize("preset", sorted(THRESHOLDS))
def test_encoder_only_rates_meet_the_tachometer_thresholds(paper_model, preset, prioritization):
    """The default estimator with joint_rate_source = "encoders", 200 s, two seeds: below the bound at 200 s and
    within 1 % from 20 s (nominal) or 60 s (high)."""
    final, t_1pct = THRESHOLDS[preset]
    for seed in (0, 1):
        scenario = Scenario(duration=200.0, seed=seed).replace(
            sensors={"preset": preset, "joint_rate_source": "encoders"}, controller={"prioritization": prioritization})
        summary = simulate(paper_model, scenario).summary
        assert summary["stopped"] is None and summary["loop"] == "c"
        assert summary["param_error_final_max"] < final, (seed, summary["param_error_final_max"])
        assert summary["t_converge"] is not None and summary["t_converge"] <= t_1pct, (seed, summary["t_converge"])
