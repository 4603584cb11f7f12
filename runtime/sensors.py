"""What the spacecraft measures: per-sensor noise models, the error covariance the estimator weights with,
and injected faults.

One sample per control step, in SI units (scenario `[sensors]`, presets in runtime/scenario.py):
- star tracker: q_m = q (x) (1, dphi/2), normalized, dphi ~ N(0, sigma_att^2 E3) in the base frame;
- gyro: omega_m = R0^T w_b + b_g + n_g in the base frame, b_g ~ N(0, sigma_bias^2) drawn once per run; the
  runtime gets w_b,m = R0,m omega_m in the inertial frame, as the on-board software would compute it;
- encoders: theta_m = theta + n_e;
- joint rates: a tachometer, dtheta_m = dtheta + n_r; or differenced encoders, (theta_m,k - theta_m,k-1) / dt
  (before the first sample the joints moved at the capture rates);
- relative navigation: r0,m = r0 + n_p and v_b,m = v_b + b_v, b_v a first-order Gauss-Markov process with
  correlation time tau and stationary sigma_v: b_v,k+1 = phi b_v,k + sqrt(1 - phi^2) sigma_v w_k, phi = e^(-dt/tau).

No acceleration is measured. The measurement error vector of one sample, in the order the generated
sensitivities use, is e = (dr0 (3), dphi (3), dtheta (n), dv_b (3), dw_b (3), ddtheta (n)).

Faults (scenario `[faults]`): a NaN sample, stale samples (the sensors repeat an old sample and its time
stamp), dropouts (no sample: `None`) and outliers (outlier_size added to every channel), made by the generated
sensor_fault (codegen/screening.py), which the C loop runs too. `Screen` is the generated sample_screen: the
checks a sample passes before the steps use it (tests/reference/screening.py is its oracle).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from spacecl.codegen.layout import FAULT_CODES, REJECTION_REASONS, rate_window, vector
from spacecl.runtime.scenario import Faults, Sensors

NOT_REPEATED = (FAULT_CODES.index("dropout"), FAULT_CODES.index("stale"))   # samples a stale one never repeats
NOISE_BLOCK = 1000       # samples whose noise is drawn at once (the same sequence as one draw per sample)


class Sample(NamedTuple):
    """One measurement: time stamp (s) and the measured qb (7), theta (n), nu (6 + n) in the model's coordinates."""

    t: float
    qb: np.ndarray
    theta: np.ndarray
    nu: np.ndarray


class SensorSuite:
    """Per-run sensor state (gyro bias, Gauss-Markov velocity error, last encoder reading, faults). The sample of a
    state and its errors is the model's generated `sensor_sample` (codegen/measurement.py), which the C loop runs
    too; the errors are drawn here."""

    def __init__(self, model, config: Sensors, faults: Faults, dt: float, rng: np.random.Generator,
                 initial_joint_rates: np.ndarray):
        n = model.n
        self.config, self.faults, self.n, self.dt, self.rng = config, faults, n, dt, rng
        sigma = config.sigma
        self.s_att, self.s_gyro, self.s_enc = sigma("attitude"), sigma("gyro"), sigma("encoder")
        self.s_rate, self.s_pos, self.s_vel = sigma("joint_rate"), sigma("base_position"), sigma("base_velocity")
        self.differenced = config.joint_rate_source == "encoders"
        self.gyro_bias = rng.normal(scale=sigma("gyro_bias"), size=3)
        self._phi = math.exp(-dt / sigma("base_velocity_tau"))
        self._gm_gain = math.sqrt(1.0 - self._phi ** 2) * self.s_vel
        self._velocity_error = rng.normal(scale=self.s_vel, size=3)
        self._previous_encoder = None
        self._initial_rates = np.asarray(initial_joint_rates, dtype=float)
        self.exact = config.noise_free and not self.differenced     # the sample is the state, nothing drawn
        self._faulty = faulty(faults)
        self._previous_t, self._previous = None, None       # the last sample produced (what a stale one repeats)
        self._loop_row, self._loop_previous = 0, False       # loop_inputs's next sample, and whether one was produced
        self._fault = model.workspace().sensor_fault
        self.fault_parameters = self._fault.inputs[6]
        self.fault_parameters[:] = fault_parameters(model, faults, dt)
        self.screen_parameters = vector(model.manifest["layouts"]["screen_parameters"],
                                        {"noisy": float(not config.noise_free)})
        self._table, self._row, self._blocks = np.empty((0, 12 + 2 * n)), 0, 0
        self._encoder_noise = None
        self._fn = model.workspace().sensor_sample
        self.parameters = vector(model.manifest["layouts"]["sensor_parameters"], {
            "dt": dt, "attitude_noise": float(self.s_att > 0), "differenced": float(self.differenced)})
        self._fn.inputs[5][:] = self.parameters

    def error_covariance(self) -> np.ndarray:
        """Covariance (12 + 2n square) of one sample's error e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta).

        The gyro entry holds the white noise and the bias variance (the bias is one draw per run); with
        differenced encoders the rate error is (n_e,k - n_e,k-1) / dt, correlated with the angle error.
        """
        n = self.n
        var = np.concatenate([np.full(3, self.s_pos ** 2), np.full(3, self.s_att ** 2), np.full(n, self.s_enc ** 2),
                              np.full(3, self.s_vel ** 2),
                              np.full(3, self.s_gyro ** 2 + self.config.sigma("gyro_bias") ** 2),
                              np.full(n, 2 * self.s_enc ** 2 / self.dt ** 2 if self.differenced else self.s_rate ** 2)])
        cov = np.diag(var)
        if self.differenced:
            angles, rates = np.arange(6, 6 + n), np.arange(12 + n, 12 + 2 * n)
            cov[angles, rates] = cov[rates, angles] = self.s_enc ** 2 / self.dt
        return cov

    def weight_covariance(self) -> np.ndarray:
        """error_covariance() with the Gauss-Markov velocity error at its long-run variance sigma_v^2 (1 + phi) /
        (1 - phi), phi = exp(-dt / tau): the information n consecutive samples carry about a constant (what the
        estimator's weights need; one sample's spread is error_covariance())."""
        cov = self.error_covariance()
        velocity = np.arange(6 + self.n, 9 + self.n)
        cov[velocity, velocity] *= (1.0 + self._phi) / (1.0 - self._phi)
        return cov

    def window_covariances(self) -> tuple[np.ndarray, np.ndarray] | None:
        """With differenced encoders, (error covariance, weight covariance) of the sample the estimator builds its
        rows from (codegen/estimation.py `window_sample`: the centre of a window of encoder readings and commanded
        accelerations); None with tachometers (the rows are at the sample).

        That sample's base channels are the centre sample's; its joint angle and rate are the window's fit,
        sum_j a_j theta_m,(c+j) and sum_j b_j theta_m,(c+j) / dt less the commanded accelerations' part
        (codegen/layout.py `rate_window`): error_covariance() and weight_covariance() with the angle variance
        sigma_e^2 |a|^2, the rate variance sigma_e^2 |b|^2 / dt^2 and no angle-rate cross term (a^T b = 0).
        """
        if not self.differenced:
            return None
        n = self.n
        a, b, _, _ = rate_window()
        angles, rates = np.arange(6, 6 + n), np.arange(12 + n, 12 + 2 * n)
        out = []
        for cov in (self.error_covariance(), self.weight_covariance()):
            cov[angles, rates] = cov[rates, angles] = 0.0
            cov[angles, angles] = self.s_enc ** 2 * float(a @ a)
            cov[rates, rates] = self.s_enc ** 2 * float(b @ b) / self.dt ** 2
            out.append(cov)
        return out[0], out[1]

    def measure(self, t: float, qb: np.ndarray, theta: np.ndarray, nu: np.ndarray,
                out: np.ndarray | None = None) -> Sample | None:
        """The sample of time t of the true state (qb, theta, nu), faults applied; None for a dropout.

        `out` (13 + 2n; a new array when None) receives the sample as (qb, theta, nu), NaN for a dropout, and the
        sample's arrays are views of it: give a fresh row per call (the simulation gives its log's row).
        """
        n = self.n
        if out is None:
            out = np.empty(13 + 2 * n)
        self._noisy(qb, theta, nu, out)     # drawn every step, so a fault does not shift the noise
        code = fault_code(self.faults, t, self.dt, self._previous_t is not None) if self._faulty else 0
        if code:
            fn = self._fault
            inputs = fn.inputs
            inputs[0][0], inputs[1][:], inputs[5][0] = t, out, code
            if self._previous_t is not None:
                inputs[2][0], inputs[3][:], inputs[4][0] = self._previous_t, self._previous, 1.0
            fn.call_unchecked()
            t_out, out[:] = float(fn.outputs[0][0]), fn.outputs[1]
            if code == FAULT_CODES.index("dropout"):
                return None
            if code == FAULT_CODES.index("stale"):
                return Sample(t_out, out[0:7], out[7:7 + n], out[7 + n:])
        if self._faulty:          # the sample a stale one repeats (codes not in NOT_REPEATED; a copy: `out` is a
            # row of the caller's log)
            self._previous_t, self._previous = t, out.copy()
        return Sample(t, out[0:7], out[7:7 + n], out[7 + n:])

    @property
    def loop_input_width(self) -> int:
        """Values the C loop reads per sample (`loop_inputs`): the fault code with faults, the errors unless exact."""
        return int(self._faulty) + (0 if self.exact else 12 + 2 * self.n)

    def loop_inputs(self, count: int) -> np.ndarray:
        """What the C loop reads for its next `count` samples, one row each: with faults their FAULT_CODES code
        (`fault_code`, the one measure() would take), then, unless the sensors are exact, their errors (`errors`)."""
        parts = []
        if self._faulty:
            codes = np.empty((count, 1))
            for i in range(count):
                t = self._loop_row * self.dt
                codes[i] = fault_code(self.faults, t, self.dt, self._loop_previous)
                self._loop_previous |= codes[i, 0] not in NOT_REPEATED
                self._loop_row += 1
            parts.append(codes)
        if not self.exact:
            parts.append(self.errors(count))
        return np.hstack(parts) if parts else np.empty((count, 0))

    def errors(self, count: int) -> np.ndarray:
        """The errors of the next `count` samples (rows laid out as manifest.layouts.sensor_errors), the ones measure()
        would use: what the C loop is given so that both engines consume the same noise sequence."""
        parts = []
        while count > 0:
            if self._row == len(self._table):
                self._refill()
            take = min(count, len(self._table) - self._row)
            parts.append(self._table[self._row:self._row + take])
            self._row, count = self._row + take, count - take
        return np.concatenate(parts) if parts else np.empty((0, 12 + 2 * self.n))

    def initial_encoder(self, theta: np.ndarray) -> np.ndarray:
        """The encoder reading before the first sample (the joints moved at the capture rates), which differenced
        rates need; call it after the first sample's errors are drawn (its noise is drawn with them)."""
        return theta - self.dt * self._initial_rates + self._encoder_noise

    def _noisy(self, qb, theta, nu, out: np.ndarray) -> None:
        """The measured (qb, theta, nu) of the true state into out: the generated sensor_sample on the next sample's
        errors (`_refill`)."""
        n = self.n
        if self.exact:     # noise-free sensors report the state to the last bit
            out[0:7], out[7:7 + n], out[7 + n:] = qb, theta, nu
            return
        if self._row == len(self._table):
            self._refill()
        fn = self._fn
        qb_in, theta_in, nu_in, errors_in, encoder_in, _ = fn.inputs
        qb_in[:], theta_in[:], nu_in[:] = qb, theta, nu
        errors_in[:] = self._table[self._row]
        self._row += 1
        if self.differenced:
            if self._previous_encoder is None:
                self._previous_encoder = self.initial_encoder(theta)
            encoder_in[:] = self._previous_encoder
        fn.call_unchecked()
        sample, encoder_next = fn.outputs
        out[:] = sample
        if self.differenced:
            self._previous_encoder = encoder_next.copy()

    def _refill(self) -> None:
        """The errors of the next NOISE_BLOCK samples, one row per sample laid out as manifest.layouts.sensor_errors
        (the Gauss-Markov recursion and the gyro bias applied). One standard-normal row of 12 + 2n per sample (r0,
        dphi, theta, rates, gyro, Gauss-Markov) in the order of one draw per sample; with differenced encoders the
        reading before the first sample (n) follows the first sample's row."""
        n, size = self.n, NOISE_BLOCK
        width = 12 + 2 * n
        extra = n if self.differenced and self._blocks == 0 else 0
        flat = self.rng.standard_normal(size * width + extra)
        if extra:
            self._encoder_noise = self.s_enc * flat[width:width + n]
            flat = np.concatenate([flat[:width], flat[width + n:]])
        w = flat.reshape(size, width)
        table = np.zeros((size, width))
        table[:, 0:3] = self.s_pos * w[:, 0:3]
        table[:, 3:6] = self.s_att * w[:, 3:6]
        table[:, 6:6 + n] = self.s_enc * w[:, 6:6 + n]
        phi, gain, velocity = self._phi, self._gm_gain, self._velocity_error.tolist()
        errors = []
        for drive in w[:, 9 + 2 * n:].tolist():   # Gauss-Markov: this sample's error, then the update
            errors.append(velocity)
            velocity = [phi * v + gain * d for v, d in zip(velocity, drive)]
        self._velocity_error = np.array(velocity)
        table[:, 6 + n:9 + n] = errors
        table[:, 9 + n:12 + n] = self.gyro_bias + self.s_gyro * w[:, 6 + 2 * n:9 + 2 * n]
        if not self.differenced:
            table[:, 12 + n:] = self.s_rate * w[:, 6 + n:6 + 2 * n]
        self._table, self._row, self._blocks = table, 0, self._blocks + 1

def faulty(faults: Faults) -> bool:
    """The scenario injects faults: sensor faults (dropout, stale, nan_at, outlier_at) or actuator faults
    (accel_limit, joint_lock); the C loop then reads a fault code per sample and applies actuator_faults."""
    return bool(faults.dropout or faults.stale or faults.nan_at or faults.outlier_at
                or faults.accel_limit is not None or faults.joint_lock is not None)


def fault_code(faults: Faults, t: float, dt: float, has_previous: bool) -> int:
    """The FAULT_CODES code of the sample of time t: dropout, then stale (when a sample was produced before),
    then nan, then outlier, else none."""
    if _within(t, faults.dropout, dt):
        return FAULT_CODES.index("dropout")
    if _within(t, faults.stale, dt) and has_previous:
        return FAULT_CODES.index("stale")
    if _at(t, faults.nan_at, dt):
        return FAULT_CODES.index("nan")
    if _at(t, faults.outlier_at, dt):
        return FAULT_CODES.index("outlier")
    return 0


def fault_parameters(model, faults: Faults, dt: float) -> np.ndarray:
    """The generated sensor_fault's and actuator_faults' fault_p of a scenario's faults (inf: no limit, no lock)."""
    lock = np.zeros(model.n)
    if faults.joint_lock is not None:
        lock[int(faults.joint_lock[0]) - 1] = 1.0
    return vector(model.manifest["layouts"]["fault_parameters"], {
        "outlier_size": faults.outlier_size, "lock": lock, "dt": dt,
        "accel_limit": math.inf if faults.accel_limit is None else faults.accel_limit,
        "lock_time": math.inf if faults.joint_lock is None else faults.joint_lock[1]})


def _within(t: float, intervals, dt: float) -> bool:
    """t in some [t0, t1) (to half a step)."""
    return any(t0 - 0.5 * dt <= t < t1 - 0.5 * dt for t0, t1 in intervals)


def _at(t: float, times, dt: float) -> bool:
    """t is the step nearest to one of `times`."""
    return any(abs(t - at) < 0.5 * dt for at in times)


class Screen:
    """The generated sample_screen (codegen/screening.py) of a run: the verdict on each sample against the last
    accepted one (`accept`), with the sensors' screen_parameters."""

    def __init__(self, model, sensors: SensorSuite):
        self._fn = model.workspace().sample_screen
        self._fn.inputs[6][:] = sensors.screen_parameters

    def reason(self, t: float, sample: Sample | None) -> str | None:
        """Why the sample of step time t (None: a dropout) cannot be used, a REJECTION_REASONS entry, or None."""
        inputs = self._fn.inputs
        inputs[2][0] = sample is not None
        if sample is not None:
            inputs[0][0] = sample.t
            inputs[1][:7], inputs[1][7:7 + len(sample.theta)], inputs[1][7 + len(sample.theta):] = \
                sample.qb, sample.theta, sample.nu
        self._fn.call_unchecked()
        code = self._fn.outputs[0][0]
        return None if code < 0 else REJECTION_REASONS[int(code)]

    def accept(self, sample: Sample) -> None:
        """The sample was used: the next ones are screened against it."""
        inputs = self._fn.inputs
        inputs[3][0], inputs[5][0] = sample.t, 1.0
        inputs[4][:] = inputs[1]
