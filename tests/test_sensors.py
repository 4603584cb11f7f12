"""The sensor models: presets as the issue lists them, noise statistics against the configured sigmas, the
error covariance the estimator weighs with against the empirical one, faults and screening."""

from __future__ import annotations

import numpy as np
import pytest

from spacecl.codegen.layout import FAULT_CODES, REJECTION_REASONS, vector
from spacecl.runtime import sensors
from spacecl.runtime.scenario import SENSOR_PRESETS, Faults, Sensors
from spacecl.runtime.sensors import Sample, Screen, SensorSuite, fault_parameters
from tests.reference.screening import outlier, screen
from tests.reference.sensors import product, rotation, sample as oracle_sample

N, DT = 6, 0.01
SAMPLES = 20000
STAT_TOL = 0.05          # relative error of a standard deviation estimated from SAMPLES draws (~0.5 % sd)


def state(rng):
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    return np.r_[rng.normal(size=3), quat], rng.uniform(-1, 1, N), rng.normal(scale=0.1, size=6 + N)


def errors(sample: Sample, qb, theta, nu) -> np.ndarray:
    """e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta) of a sample (dphi from q^* (x) q_m, base frame)."""
    conj = np.r_[qb[3], -qb[4:7]]
    turn = product(conj, sample.qb[3:7])
    dphi = 2.0 * turn[1:] * np.sign(turn[0])
    return np.concatenate([sample.qb[0:3] - qb[0:3], dphi, sample.theta - theta, sample.nu - nu])


def test_presets_are_the_issues_table():
    assert SENSOR_PRESETS["nominal"] == (2e-5, 3e-5, 1e-6, 3e-5, 1e-4, 1e-3, 3e-4, 1.0)
    assert SENSOR_PRESETS["high"] == (5e-5, 1e-4, 5e-6, 1e-4, 1e-3, 1e-3, 1e-3, 1.0)
    assert SENSOR_PRESETS["low"] == (1e-5, 1e-5, 1e-7, 1e-5, 1e-5, 1e-3, 1e-4, 1.0)
    assert all(v == 0 for v in SENSOR_PRESETS["none"][:7])
    s = Sensors(preset="nominal", gyro=7e-5)
    assert s.sigma("gyro") == 7e-5 and s.sigma("encoder") == 3e-5 and not s.noise_free
    assert Sensors(preset="none").noise_free


def test_noise_free_sensors_report_the_state(paper_model):
    rng = np.random.default_rng(1)
    qb, theta, nu = state(rng)
    sample = SensorSuite(paper_model, Sensors(preset="none"), Faults(), DT, rng, nu[6:]).measure(0.0, qb, theta, nu)
    np.testing.assert_array_equal(np.concatenate([sample.qb, sample.theta, sample.nu]),
                                  np.concatenate([qb, theta, nu]))        # to the last bit: the paper's runs


@pytest.mark.parametrize("source", ["tachometer", "encoders"])
def test_error_covariance_is_the_empirical_one(paper_model, source):
    """Sampling a fixed state many times: the covariance of e equals error_covariance() (per entry, relative
    to the diagonal), the gyro bias excepted (one draw per run: it shows as a constant offset)."""
    rng = np.random.default_rng(2)
    qb, theta, nu = state(rng)
    suite = SensorSuite(paper_model, Sensors(preset="high", joint_rate_source=source, base_velocity_tau=1e-3), Faults(), DT,
                        rng, np.zeros(N))
    e = np.array([errors(suite.measure(k * DT, qb, theta, nu), qb, theta, nu) for k in range(SAMPLES)])
    gyro = slice(9 + N, 12 + N)
    np.testing.assert_allclose(e[:, gyro].mean(axis=0), suite.gyro_bias @ rotation(qb[3:7]).T, atol=3e-6)
    empirical = np.cov(e[:, :], rowvar=False)
    expected = suite.error_covariance()
    expected[gyro, gyro] -= np.eye(3) * suite.config.sigma("gyro_bias") ** 2     # the bias is not a spread
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    relative = np.abs(empirical - expected) / scale
    assert relative.max() < 4 * STAT_TOL, np.unravel_index(relative.argmax(), relative.shape)
    if source == "encoders":   # the rate error is the differenced angle error: correlated with it
        assert expected[6, 12 + N] == pytest.approx(suite.s_enc ** 2 / DT)


def test_base_velocity_error_is_gauss_markov(paper_model):
    """Stationary sigma and lag-k correlation exp(-k dt / tau)."""
    rng = np.random.default_rng(3)
    qb, theta, nu = state(rng)
    tau = 0.2
    suite = SensorSuite(paper_model, Sensors(preset="nominal", base_velocity_tau=tau), Faults(), DT, rng, np.zeros(N))
    v = np.array([suite.measure(k * DT, qb, theta, nu).nu[0] - nu[0] for k in range(4 * SAMPLES)])
    assert v.std() == pytest.approx(3e-4, rel=0.1)
    lag = 10
    correlation = np.corrcoef(v[:-lag], v[lag:])[0, 1]
    assert correlation == pytest.approx(np.exp(-lag * DT / tau), abs=0.05)


def test_differenced_encoders_are_the_difference_of_the_readings(paper_model):
    rng = np.random.default_rng(4)
    qb, theta, nu = state(rng)
    suite = SensorSuite(paper_model, Sensors(preset="nominal", joint_rate_source="encoders"), Faults(), DT, rng, nu[6:])
    first = suite.measure(0.0, qb, theta, nu)
    second = suite.measure(DT, qb, theta + DT * nu[6:], nu)
    np.testing.assert_allclose(second.nu[6:], (second.theta - first.theta) / DT, rtol=1e-12)


def _generated_sample(model, qb, theta, nu, errors, encoder, p):
    fn = model.workspace().sensor_sample
    sample, encoder_next = fn(qb, theta, nu, errors, encoder, p)
    return sample, encoder_next


def _sensor_parameters(model, attitude_noise: bool, differenced: bool) -> np.ndarray:
    return vector(model.manifest["layouts"]["sensor_parameters"], {
        "dt": DT, "attitude_noise": float(attitude_noise), "differenced": float(differenced)})


@pytest.mark.parametrize("attitude_noise", [True, False])
@pytest.mark.parametrize("differenced", [True, False])
def test_the_generated_sample_is_the_oracles(paper_model, attitude_noise, differenced):
    """sensor_sample (codegen/measurement.py, the C that both engines run) equals the numpy measurement of
    tests/reference/sensors.py on random states and errors of every size, each option."""
    rng = np.random.default_rng(11)
    p = _sensor_parameters(paper_model, attitude_noise, differenced)
    for scale in (1e-6, 1e-3, 0.3):
        qb, theta, nu = state(rng)
        errors, encoder = scale * rng.normal(size=12 + 2 * N), theta + rng.normal(scale=0.01, size=N)
        got, reading = _generated_sample(paper_model, qb, theta, nu, errors, encoder, p)
        want, want_reading = oracle_sample(qb, theta, nu, errors, encoder, DT, attitude_noise, differenced)
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(reading, want_reading)


def test_attitude_noise_is_a_small_rotation_of_the_base_frame(paper_model):
    """q_m = q (x) (1, dphi/2): R(q_m) = R(q) (E + [dphi x]) to second order; the gyro's base-frame reading is kept,
    so the measured inertial rate turns with the measured frame."""
    quat = np.array([0.8, 0.2, -0.4, 0.4]) / np.linalg.norm([0.8, 0.2, -0.4, 0.4])
    phi = np.array([1e-4, -2e-4, 3e-4])
    qb, theta, nu = np.r_[0.0, 0.0, 0.0, quat], np.zeros(N), np.r_[0.0, 0.0, 0.0, 0.1, -0.2, 0.3, np.zeros(N)]
    errors = np.zeros(12 + 2 * N)
    errors[3:6] = phi
    sample, _ = _generated_sample(paper_model, qb, theta, nu, errors, theta, _sensor_parameters(paper_model, True, False))
    skew = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    turned = rotation(sample[3:7])
    np.testing.assert_allclose(turned, rotation(quat) @ (np.eye(3) + skew), atol=1e-7)   # second order: ~1e-7
    np.testing.assert_allclose(sample[10 + N:13 + N], turned @ rotation(quat).T @ nu[3:6], rtol=1e-14)


def test_faults_dropout_stale_nan_outlier(paper_model):
    rng = np.random.default_rng(5)
    qb, theta, nu = state(rng)
    faults = Faults(nan_at=(0.05,), stale=((0.10, 0.13),), dropout=((0.20, 0.22),), outlier_at=(0.30,),
                    outlier_size=0.5)
    suite = SensorSuite(paper_model, Sensors(preset="none"), faults, DT, rng, nu[6:])
    out = {round(k * DT, 2): suite.measure(k * DT, qb, theta, nu) for k in range(35)}
    assert np.isnan(out[0.05].qb).all() and np.isfinite(out[0.06].qb).all()

    def same(a, b):
        return a.t == b.t and all(np.array_equal(x, y) for x, y in zip(a[1:], b[1:]))
    assert same(out[0.10], out[0.09]) and same(out[0.12], out[0.09]) and out[0.13].t == pytest.approx(0.13)
    assert out[0.12].t == pytest.approx(0.09)
    assert out[0.20] is None and out[0.21] is None and out[0.22] is not None
    np.testing.assert_allclose(out[0.30].theta, theta + 0.5)
    np.testing.assert_allclose(out[0.30].nu, nu + 0.5)
    vector = np.r_[qb, theta, nu]            # the generated outlier against the numpy oracle's
    np.testing.assert_allclose(np.r_[out[0.30].qb, out[0.30].theta, out[0.30].nu], outlier(vector, 0.5),
                               rtol=0, atol=1e-15)


class _BothScreens:
    """The generated sample_screen (runtime.sensors.Screen) and the oracle on the same sample; asserts they agree
    and returns the verdict."""

    def __init__(self, model):
        self.model = model

    def __call__(self, sample, last, noisy):
        expected = screen(sample, last, noisy)
        suite = type("Sensors", (), {"screen_parameters": vector(
            self.model.manifest["layouts"]["screen_parameters"], {"noisy": float(noisy)})})
        generated = Screen(self.model, suite)
        if last is not None:
            generated.reason(last.t, last)
            generated.accept(last)
        assert generated.reason(1.0, sample) == expected, (sample, last, noisy)
        return expected


def test_screen_names_the_reason(paper_model):
    screen = _BothScreens(paper_model)
    qb = np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    good = Sample(1.0, qb, np.zeros(N), np.zeros(6 + N))
    before = Sample(0.99, qb, np.ones(N), np.zeros(6 + N))
    assert screen(good, before, True) is None and screen(good, None, True) is None
    assert screen(None, before, True) == "dropout"
    assert screen(good._replace(theta=np.r_[np.nan, np.zeros(N - 1)]), before, True) == "non_finite"
    assert screen(good._replace(nu=np.r_[np.inf, np.zeros(5 + N)]), before, True) == "non_finite"
    assert screen(good._replace(qb=np.zeros(7)), before, True) == "quaternion"
    assert screen(good._replace(qb=np.r_[0.0, 0.0, 0.0, 1.01, 0.0, 0.0, 0.0]), before, True) == "quaternion"
    assert screen(good, good, True) == "stale" and screen(good, before._replace(t=1.5), True) == "stale"
    frozen = good._replace(t=1.01)           # new time stamp, the same readings: a frozen sensor
    assert screen(frozen, good, True) == "stale" and screen(frozen, good, False) is None   # noise-free: legal


def test_a_fault_does_not_shift_the_noise_sequence(paper_model):
    """The noise is drawn every step, so the samples after a dropout equal those of a run without it."""
    rng_a, rng_b = np.random.default_rng(6), np.random.default_rng(6)
    qb, theta, nu = state(np.random.default_rng(7))
    a = SensorSuite(paper_model, Sensors(), Faults(dropout=((0.02, 0.05),)), DT, rng_a, nu[6:])
    b = SensorSuite(paper_model, Sensors(), Faults(), DT, rng_b, nu[6:])
    for k in range(8):
        sa, sb = a.measure(k * DT, qb, theta, nu), b.measure(k * DT, qb, theta, nu)
    np.testing.assert_array_equal(sa.nu, sb.nu)


@pytest.mark.parametrize("source", ["tachometer", "encoders"])
def test_the_noise_drawn_in_blocks_is_that_of_one_draw_per_sample(paper_model, monkeypatch, source):
    """Samples along a moving state equal, to the last bit, those drawn one sample at a time (NOISE_BLOCK = 1: one
    row per sample, the reading before the first sample right after the first row), across block boundaries."""
    qb, theta, nu = state(np.random.default_rng(8))
    runs, count = [], 2 * sensors.NOISE_BLOCK + 3
    for block in (1, 7, sensors.NOISE_BLOCK):
        monkeypatch.setattr(sensors, "NOISE_BLOCK", block)
        suite = SensorSuite(paper_model, Sensors(preset="high", joint_rate_source=source), Faults(), DT,
                            np.random.default_rng(9), nu[6:])
        rows = np.empty((count, 13 + 2 * N))
        for k in range(count):
            suite.measure(k * DT, qb, theta + k * DT * nu[6:], nu, out=rows[k])
        runs.append(rows)
    np.testing.assert_array_equal(runs[1], runs[0])
    np.testing.assert_array_equal(runs[2], runs[0])


def test_the_sample_is_written_into_the_row_it_is_given(paper_model):
    """measure(..., out): out holds the sample (qb, theta, nu) and the sample's arrays are views of it; a dropout
    leaves NaN and returns None; a stale sample repeats the last one in the new row."""
    rng = np.random.default_rng(10)
    qb, theta, nu = state(rng)
    suite = SensorSuite(paper_model, Sensors(), Faults(stale=((0.02, 0.03),), dropout=((0.03, 0.04),)), DT, rng, nu[6:])
    rows = np.zeros((4, 13 + 2 * N))
    samples = [suite.measure(k * DT, qb, theta, nu, out=rows[k]) for k in range(4)]
    first = samples[0]
    assert np.shares_memory(first.qb, rows[0]) and np.shares_memory(first.nu, rows[0])
    np.testing.assert_array_equal(rows[0], np.concatenate([first.qb, first.theta, first.nu]))
    assert samples[2].t == samples[1].t and np.array_equal(rows[2], rows[1])      # stale: its time stamp too
    assert np.shares_memory(samples[2].nu, rows[2])
    assert samples[3] is None and np.isnan(rows[3]).all()                     # dropout


@pytest.mark.parametrize("where", [0, 3, 5, 7, 13, 24])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e300, -2e30])
def test_the_generated_screen_refuses_what_is_not_a_reading(paper_model, where, value):
    """NaN, +-inf or a value beyond max_reading (1e30) in any channel (a quaternion's included, where NaN passes
    every norm comparison) is non_finite, as in the oracle; so is a time stamp that is not finite."""
    screen = _BothScreens(paper_model)
    qb = np.r_[0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]
    values = np.r_[qb, np.zeros(N), np.zeros(6 + N)]
    values[where] = value
    sample = Sample(1.0, values[:7], values[7:7 + N], values[7 + N:])
    assert screen(sample, None, True) == "non_finite"
    assert screen(Sample(value, qb, np.zeros(N), np.zeros(6 + N)), None, True) == "non_finite"


def _screened(screen, **changes):
    """screen() of a sample one step after an accepted one, with `changes` (a time stamp, or an entry of qb /
    theta / nu set: (index, value)), from noisy sensors."""
    rng = np.random.default_rng(3)
    qb, theta, nu = state(rng)
    last = Sample(1.0, qb, theta, nu)
    new = {"t": 1.01, "qb": qb.copy(), "theta": theta + 1e-4, "nu": nu + 1e-4}
    for name, change in changes.items():
        if name == "t":
            new["t"] = change
        else:
            new[name][change[0]] = change[1]
    return screen(Sample(**new), last, noisy=True)


@pytest.mark.parametrize("changes, reason", [
    ({}, None),
    ({"t": 1.0}, "stale"),                       # the last sample's time stamp, new readings
    ({"t": 0.99}, "stale"),                      # older
    ({"qb": (4, float("nan"))}, "non_finite"),   # NaN in the quaternion only: NaN passes every norm comparison
    ({"qb": (3, float("inf"))}, "non_finite"),
    ({"qb": (0, float("nan"))}, "non_finite"),
    ({"theta": (2, float("nan"))}, "non_finite"),
    ({"nu": (7, float("-inf"))}, "non_finite"),
    ({"qb": (3, 0.0)}, "quaternion"),            # norm 1 - qb[3]^2 away from 1
])
def test_each_rejection_reason_of_one_sample(paper_model, changes, reason):
    assert _screened(_BothScreens(paper_model), **changes) == reason


def test_a_zero_or_doubled_quaternion_is_refused(paper_model):
    screen = _BothScreens(paper_model)
    rng = np.random.default_rng(4)
    qb, theta, nu = state(rng)
    for quat in (np.zeros(4), 2.0 * qb[3:7], qb[3:7] * (1 + 2e-3)):
        assert screen(Sample(1.0, np.r_[qb[:3], quat], theta, nu), None, noisy=True) == "quaternion"
    assert screen(Sample(1.0, np.r_[qb[:3], qb[3:7] * (1 + 5e-4)], theta, nu), None, noisy=True) is None


def test_the_actuator_faults_saturate_and_lock(paper_model):
    """actuator_faults: the command clipped at accel_limit (a NaN stays NaN), the locked joint's acceleration
    -dtheta / dt from half a step before lock_time, the other joints untouched."""
    fn = paper_model.workspace().actuator_faults
    p = fault_parameters(paper_model, Faults(accel_limit=0.3, joint_lock=(2.0, 1.0)), DT)
    command, dtheta = np.array([0.5, -0.7, 0.1, np.nan, -0.2, 0.31]), np.linspace(-0.2, 0.3, N)

    def applied(t, parameters):           # unchecked: a NaN command is an input here
        for buffer, value in zip(fn.inputs, ([t], command, dtheta, parameters)):
            buffer[:] = value
        fn.call_unchecked()
        return fn.outputs[0].copy()
    np.testing.assert_array_equal(applied(0.99, p), [0.3, -0.3, 0.1, np.nan, -0.2, 0.3])
    np.testing.assert_array_equal(applied(0.995, p), [0.3, -dtheta[1] / DT, 0.1, np.nan, -0.2, 0.3])
    np.testing.assert_array_equal(applied(5.0, fault_parameters(paper_model, Faults(), DT)), command)


def test_a_sample_with_one_channel_changed_is_not_frozen(paper_model):
    """The frozen-sensor test compares every joint channel: one of them moved by 1e-6 makes a new reading."""
    screen = _BothScreens(paper_model)
    qb = np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    last = Sample(0.99, qb, np.full(N, 0.1), np.full(6 + N, 0.2))
    for i in range(7, 13 + 2 * N):
        values = np.r_[last.qb, last.theta, last.nu]
        values[i] += 1e-6
        assert screen(Sample(1.0, values[:7], values[7:7 + N], values[7 + N:]), last, True) is None, i
    assert screen(last._replace(t=1.0), last, True) == "stale"


def test_the_codes_results_hold_do_not_move():
    """Saved results keep the screen's verdicts and the fault codes as numbers (the "rejected" series, the C
    loop's input): their order is part of the format."""
    assert REJECTION_REASONS == ("dropout", "non_finite", "quaternion", "stale", "outlier")
    assert FAULT_CODES == ("none", "dropout", "stale", "nan", "outlier")
