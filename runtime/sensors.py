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
stamp), dropouts (no sample: `None`) and outliers (outlier_size added to every channel).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from runtime.scenario import Faults, Sensors


class Sample(NamedTuple):
    """One measurement: time stamp (s) and the measured qb (7), theta (n), nu (6 + n) in the model's coordinates."""

    t: float
    qb: np.ndarray
    theta: np.ndarray
    nu: np.ndarray


def quaternion_multiply(p, q) -> np.ndarray:
    """p (x) q for scalar-first quaternions (plain floats: numpy's per-call cost dominates 4-vectors)."""
    p0, p1, p2, p3 = p
    q0, q1, q2, q3 = q
    return np.array([p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3, p0 * q1 + q0 * p1 + p2 * q3 - p3 * q2,
                     p0 * q2 + q0 * p2 + p3 * q1 - p1 * q3, p0 * q3 + q0 * p3 + p1 * q2 - p2 * q1])


def rotation(quat) -> np.ndarray:
    """R0 of a unit quaternion (MODEL.md): (eta^2 - eps.eps) E + 2 eps eps^T + 2 eta [eps x]."""
    e0, e1, e2, e3 = quat
    d = e0 * e0 - e1 * e1 - e2 * e2 - e3 * e3
    return np.array([[d + 2 * e1 * e1, 2 * (e1 * e2 - e0 * e3), 2 * (e1 * e3 + e0 * e2)],
                     [2 * (e1 * e2 + e0 * e3), d + 2 * e2 * e2, 2 * (e2 * e3 - e0 * e1)],
                     [2 * (e1 * e3 - e0 * e2), 2 * (e2 * e3 + e0 * e1), d + 2 * e3 * e3]])


def small_rotation(quat, phi) -> np.ndarray:
    """quat (x) (1, phi/2), normalized: quat turned by the small rotation phi of its own (base) frame."""
    turned = quaternion_multiply(quat, (1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]))
    return turned / math.sqrt(turned @ turned)


class SensorSuite:
    """Per-run sensor state (gyro bias, Gauss-Markov velocity error, last encoder reading, faults)."""

    def __init__(self, config: Sensors, faults: Faults, n: int, dt: float, rng: np.random.Generator,
                 initial_joint_rates: np.ndarray):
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
        self._last: Sample | None = None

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

    def measure(self, t: float, qb: np.ndarray, theta: np.ndarray, nu: np.ndarray) -> Sample | None:
        """The sample of time t of the true state (qb, theta, nu), faults applied; None for a dropout."""
        sample = self._noisy(t, qb, theta, nu)     # drawn every step, so a fault does not shift the noise
        faults = self.faults
        if _within(t, faults.dropout, self.dt):
            return None
        if _within(t, faults.stale, self.dt) and self._last is not None:
            return self._last
        if _at(t, faults.nan_at, self.dt):
            sample = Sample(t, np.full(7, np.nan), np.full(self.n, np.nan), np.full(6 + self.n, np.nan))
        elif _at(t, faults.outlier_at, self.dt):
            sample = self._outlier(sample)
        self._last = sample
        return sample

    def _noisy(self, t: float, qb, theta, nu) -> Sample:
        """The state with one standard-normal draw per step: (r0, dphi, theta, rates, gyro, Gauss-Markov)."""
        n = self.n
        w = self.rng.standard_normal(12 + 2 * n)
        quat, R = qb[3:7], rotation(qb[3:7])
        omega_error = self.gyro_bias + self.s_gyro * w[6 + 2 * n:9 + 2 * n]
        if self.s_att:
            quat_m = small_rotation(quat, self.s_att * w[3:6])
            w_m = rotation(quat_m) @ (R.T @ nu[3:6] + omega_error)
        else:   # exact: noise-free sensors report the state to the last bit
            quat_m, w_m = quat.copy(), nu[3:6] + R @ omega_error
        theta_m = theta + self.s_enc * w[6:6 + n]
        if self.differenced:
            if self._previous_encoder is None:   # the joints moved at the capture rates before the first sample
                self._previous_encoder = theta - self.dt * self._initial_rates + \
                    self.s_enc * self.rng.standard_normal(n)
            rate_m = (theta_m - self._previous_encoder) / self.dt
            self._previous_encoder = theta_m
        else:
            rate_m = nu[6:] + self.s_rate * w[6 + n:6 + 2 * n]
        v_m = nu[0:3] + self._velocity_error
        self._velocity_error = self._phi * self._velocity_error + self._gm_gain * w[9 + 2 * n:]
        return Sample(t, np.concatenate([qb[0:3] + self.s_pos * w[0:3], quat_m]), theta_m,
                      np.concatenate([v_m, w_m, rate_m]))

    def _outlier(self, sample: Sample) -> Sample:
        size = self.faults.outlier_size
        qb = sample.qb.copy()
        qb[0:3] += size
        qb[3:7] = small_rotation(qb[3:7], np.array([size, 0.0, 0.0]))
        return Sample(sample.t, qb, sample.theta + size, sample.nu + size)


def _within(t: float, intervals, dt: float) -> bool:
    """t in some [t0, t1) (to half a step)."""
    return any(t0 - 0.5 * dt <= t < t1 - 0.5 * dt for t0, t1 in intervals)


def _at(t: float, times, dt: float) -> bool:
    """t is the step nearest to one of `times`."""
    return any(abs(t - at) < 0.5 * dt for at in times)


QUATERNION_TOL = 1e-3      # |norm(q) - 1| of a sample's quaternion beyond which the sample is refused
REJECTION_REASONS = ("dropout", "non_finite", "quaternion", "stale", "outlier")


def screen(sample: Sample | None, last: Sample | None, noisy: bool) -> str | None:
    """Why a sample cannot be used (a REJECTION_REASONS entry), or None: no sample, a NaN or infinite channel,
    a quaternion that is not unit (zero included), a time stamp not newer than the last accepted sample's, or
    (with noisy sensors, which never repeat a reading) the very same readings again: a frozen sensor. The
    outlier test needs the estimator (runtime/estimator.py)."""
    if sample is None:
        return "dropout"
    if not (np.isfinite(sample.qb).all() and np.isfinite(sample.theta).all() and np.isfinite(sample.nu).all()):
        return "non_finite"
    if abs(float(np.linalg.norm(sample.qb[3:7])) - 1.0) > QUATERNION_TOL:
        return "quaternion"
    if last is not None and (not sample.t > last.t or noisy and np.array_equal(sample.nu, last.nu)
                             and np.array_equal(sample.theta, last.theta)):
        return "stale"
    return None
