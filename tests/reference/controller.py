"""The independent oracle of the generated controller step (codegen/control.py): the numpy/LAPACK controller
the runtime ran before the step was generated, kept as it was. Adaptive reactionless control with task
priority (Section 4 of the paper).

Attitude task, Eq. (19)-(28), with Hbo, Hbmo, cbo evaluated at the current estimate h_hat:
    delta_eps = eta_b eps_d - eta_d eps_b - eps_d x eps_b      (= -vec(q_b (x) q_d^*), inertial frame)
    eta_ref = K_o1 delta_eps,  deta_ref = K_o1 d(delta_eps)/dt + K_o2 (eta_ref - w_b)       (w_d = 0)
    s = eta_ref - w_b,  Lambda_1 = Hbo/2 + xi_4 E3,  Lambda_2 = sum_{zeta_i < 0} (xi_3 - zeta_i) mu_i mu_i^T
    ddtheta_att = -Hbmo^+ (Hbo deta_ref + cbo + Lambda_1 s + Lambda_2 ds)
Joint task, Eq. (30): ddtheta_bound = ddtheta_d + k_1 (dtheta_d - dtheta) + k_2 (theta_d - theta) with
theta_d,i = A sin(2 pi t / T_i), T_i = T / i; without joint feedback, ddtheta_bound = ddtheta_d (Figs. 9-10).
Priority, Eq. (32)-(33): ddtheta_c = ddtheta_att + (E - Hbmo^+ Hbmo) ddtheta_bound.

Safeguards (the paper leaves them open):
- ds uses the base angular acceleration of the previous step, differenced from the measured base rates (the
  current one depends on the command being computed; no accelerometer is assumed). It only acts where Hbo_hat
  is indefinite (Lambda_2 = 0 otherwise).
- Without a usable sample (dropout, stale, NaN, outlier) `hold` repeats the last command for `fault_hold` s,
  then brakes the joints to rest at `qp_braking` of their acceleration limit, dead-reckoning the joint rates
  from the commands (corrected by each usable sample's at dt / rate_time). With `hold_reactionless` that
  braking, along the rates' own direction within each joint's braking, is the joint task under the attitude task Hbmo ddtheta = -k_hold (Hbmo rates - m), m the base rows'
  momentum Hbo w_b + Hbmo dtheta averaged over the usable samples (momentum_time), Hbmo the last usable
  sample's, clipped at the acceleration limits: the base's rate goes into the arm instead of turning it.
- The controller evaluates the model at h_hat with 1/m clipped to at least `inv_mass_floor`: an estimate
  crossing 1/m = 0 would otherwise make Hbo_hat infinite.
- Hbmo^+ = Hbmo^T (Hbmo Hbmo^T + rho^2 E)^-1, with rho = 0 (the exact pseudoinverse) while the smallest
  singular value sigma_3 >= sigma_min, and rho^2 = (1 - (sigma_3/sigma_min)^2) sigma_min^2 below (variable
  damping): ||Hbmo^+|| stays below 1/sigma_min whatever the estimate, so the command cannot blow up.
"""

from __future__ import annotations


import math

import numpy as np
from scipy.linalg import lapack

from spacecl.runtime.controller import Command, joint_reference, qp_limits
from spacecl.runtime.model import Model
from spacecl.runtime.qp import BoundedQP
from spacecl.runtime.scenario import Scenario


def attitude_error(q, q_d) -> np.ndarray:
    """delta_eps = eta eps_d - eta_d eps - eps_d x eps (Eq. 19-20), = -vec(q (x) q_d^*)."""
    e0, e1, e2, e3 = q
    d0, d1, d2, d3 = q_d
    return np.array([e0 * d1 - d0 * e1 - (d2 * e3 - d3 * e2),
                     e0 * d2 - d0 * e2 - (d3 * e1 - d1 * e3),
                     e0 * d3 - d0 * e3 - (d1 * e2 - d2 * e1)])


def damped_pinv(A: np.ndarray, sigma_min: float) -> tuple[np.ndarray, float, bool]:
    """Hbmo^+ with variable damping below sigma_min (see the module docstring); returns (pinv, sigma_3, damped)."""
    AAt = A @ A.T
    eigenvalues = lapack.dsyev(AAt, compute_v=0)[0]
    sigma = math.sqrt(max(eigenvalues[0], 0.0))
    damped = sigma < sigma_min
    if damped:
        AAt = AAt + (1.0 - (sigma / sigma_min) ** 2) * sigma_min ** 2 * np.eye(AAt.shape[0])
    _, X, info = lapack.dposv(AAt, A)
    if info != 0:
        raise FloatingPointError(f"Hbmo Hbmo^T + rho^2 E is not positive definite (LAPACK dposv info {info})")
    return X.T, sigma, damped


class ReactionlessController:
    """Per-run controller state: the desired attitude and the last measured base angular acceleration."""

    def __init__(self, model: Model, scenario: Scenario, q_desired: np.ndarray, steps: int):
        config, dt = scenario.controller, scenario.dt
        self.config, self.n = config, model.n
        self.q_d = np.array(q_desired, dtype=float)
        self._attitude = model.workspace().attitude_dynamics
        self._dw_prev = np.zeros(3)
        self._w_prev, self._t_prev = None, None
        self.dt = dt
        self._last = np.zeros(model.n)          # last command, and the joint rates dead-reckoned from it
        self._rates = np.zeros(model.n)
        self._held = 0.0
        self._brake = config.qp_braking * model.limits.acceleration
        self._limits = model.limits
        self._momentum, self._sample = None, None       # the averaged base momentum, the last usable sample
        self._K1, self._K2 = config.k_o1, config.k_o2
        self._qp = BoundedQP(model.n, qp_limits(model, scenario), dt, config.qp_slack_weight, config.qp_max_iter,
                             config.qp_braking) \
            if config.prioritization == "qp" else None
        self.joints = joint_reference(model, scenario)     # the run's choice (tested apart)
        theta_d, dtheta_d, ddtheta_d = self.reference(np.arange(steps + 1) * dt)   # on the run's time grid
        # Eq. (30) split into what depends on time only and the feedback: bound = feedforward - k1 dtheta - k2 theta
        self._feedforward = ddtheta_d + (config.k_theta1 * dtheta_d + config.k_theta2 * theta_d
                                         if config.joint_feedback else 0.0)

    def reference(self, t) -> np.ndarray:
        """theta_d, dtheta_d, ddtheta_d of Eq. (30) at the time(s) t, stacked on the first axis: about theta_home,
        from the capture pose over home_time (the product rule on home + (capture - home) beta + (1 - beta) A sin,
        beta = 1 - 10 x^3 + 15 x^4 - 6 x^5, x = t / home_time)."""
        ref = self.joints
        A, w = ref.amplitude, 2 * np.pi * ref.harmonic / self.config.period      # 2 pi / T_i
        phase = np.multiply.outer(t, w)
        s = np.stack([A * np.sin(phase), A * w * np.cos(phase), -A * w * w * np.sin(phase)])
        for k in range(ref.fourier_sin.shape[1]):       # the Fourier series, each harmonic's sin and cos directly
            a, b, wk = ref.fourier_sin[:, k], ref.fourier_cos[:, k], 2 * np.pi * (k + 1) / self.config.period
            x = np.multiply.outer(t, np.full(len(a), wk))
            s = s + np.stack([a * np.sin(x) + b * (np.cos(x) - 1), wk * (a * np.cos(x) - b * np.sin(x)),
                              -wk * wk * (a * np.sin(x) + b * np.cos(x))])
        beta = np.zeros((3, np.size(t), 1))
        if ref.home_time > 0:
            x = np.clip(np.reshape(t, (-1, 1)) / ref.home_time, 0.0, 1.0)
            T = ref.home_time
            beta = np.stack([1 - 10 * x**3 + 15 * x**4 - 6 * x**5, (-30 * x**2 + 60 * x**3 - 30 * x**4) / T,
                             (-60 * x + 180 * x**2 - 120 * x**3) / T**2])
        beta = beta.reshape((3,) + np.shape(phase)[:-1] + (1,))
        d = ref.capture - ref.home
        return np.stack([ref.home + d * beta[0] + (1 - beta[0]) * s[0],
                         d * beta[1] + (1 - beta[0]) * s[1] - beta[1] * s[0],
                         d * beta[2] + (1 - beta[0]) * s[2] - 2 * beta[1] * s[1] - beta[2] * s[0]])

    def attitude_terms(self, qb, theta, nu, h_hat) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hbo, Hbmo, cbo (Eq. 24) at the estimate, with 1/m clipped to the floor."""
        fn = self._attitude
        fn.inputs[0][:] = qb
        fn.inputs[1][:] = theta
        fn.inputs[2][:] = nu
        fn.inputs[3][:] = h_hat
        fn.inputs[3][0] = max(h_hat[0], self.config.inv_mass_floor)
        fn.call_unchecked()
        return fn.outputs

    def reference_velocity(self, q, w) -> tuple[np.ndarray, np.ndarray]:
        """(deta_ref, s) of Eq. (19)-(20) with w_d = 0: eta_ref = K_o1 delta_eps, s = eta_ref - w.

        delta_eps is linear in q, so its rate is delta_eps of dq = 1/2 (0, w) (x) q. Plain floats: this runs
        every step, and numpy's per-call cost dominates 3-vectors.
        """
        K1, K2 = self._K1, self._K2
        q0, q1, q2, q3 = q
        w1, w2, w3 = w
        dq = (-0.5 * (w1 * q1 + w2 * q2 + w3 * q3), 0.5 * (q0 * w1 + w2 * q3 - w3 * q2),
              0.5 * (q0 * w2 + w3 * q1 - w1 * q3), 0.5 * (q0 * w3 + w1 * q2 - w2 * q1))
        e = attitude_error(q, self.q_d)
        de = attitude_error(dq, self.q_d)
        eta = K1 * e
        s = eta - w
        return K1 * de + K2 * s, s

    def attitude_task(self, qb, theta, nu, h_hat) -> tuple[np.ndarray, np.ndarray, bool]:
        """(Hbmo_hat, b, Hbo_hat indefinite) of the attitude task Hbmo_hat ddtheta = b,
        b = -(Hbo deta + cbo + Lambda_1 s + Lambda_2 ds) (Eq. 28)."""
        cfg = self.config
        Hbo, Hbmo, cbo = self.attitude_terms(qb, theta, nu, h_hat)
        deta_ref, s = self.reference_velocity(qb[3:7], nu[3:6])
        b = Hbo @ (deta_ref + 0.5 * s) + cbo + cfg.xi4 * s      # Lambda_1 = Hbo/2 + xi_4 E3
        indefinite = lapack.dpotrf(Hbo)[1] != 0                  # Cholesky fails <=> Hbo_hat not positive definite
        if indefinite:
            zeta, mu, _ = lapack.dsyev(Hbo)
            m = mu[:, zeta < 0.0]
            b = b + m @ ((cfg.xi3 - zeta[zeta < 0.0]) * (m.T @ (deta_ref - self._dw_prev)))   # Lambda_2 ds
        return Hbmo, -b, indefinite

    def joint_task(self, k: int, theta, dtheta) -> np.ndarray:
        """ddtheta_bound of Eq. (30) at step k, or the reference acceleration alone without joint feedback."""
        cfg = self.config
        if not cfg.joint_feedback:
            return self._feedforward[k]
        return self._feedforward[k] - (cfg.k_theta1 * dtheta + cfg.k_theta2 * theta)

    def command(self, k: int, qb, theta, nu, h_hat) -> Command:
        """ddtheta_c at step k of the run (Eq. 32-33 or the bounded QP), remembered for `hold`."""
        cmd = self._command(k, qb, theta, nu, h_hat)
        Hbo, Hbmo, _ = (a.copy() for a in self.attitude_terms(qb, theta, nu, h_hat))
        self._sample = (qb.copy(), theta.copy(), nu.copy())
        momentum = Hbo @ nu[3:6] + Hbmo @ nu[6:]
        if self._momentum is None:                       # the first usable sample
            self._momentum, rates = momentum, nu[6:].copy()
        else:
            self._momentum = self._momentum + self.dt / self.config.momentum_time * (momentum - self._momentum)
            rates = self._rates + min(self.dt / self.config.rate_time, 1.0) * (nu[6:] - self._rates)
        self._last[:] = cmd.ddtheta
        self._rates[:] = rates + self.dt * cmd.ddtheta
        self._held = 0.0
        return cmd

    def hold(self, h_hat) -> Command:
        """The command of a step without a usable sample (module docstring), Hbmo at the last usable sample and
        this step's estimate h_hat."""
        self._held += self.dt
        if self._held > self.config.fault_hold:
            braking = np.clip(-self._rates / self.dt, -self._brake, self._brake)
            if self.config.hold_reactionless and self._sample is not None:
                A = self.attitude_terms(*self._sample, h_hat)[1].copy()
                pinv, _, _ = damped_pinv(A, self.config.sigma_min)
                task = -self.config.k_hold * (A @ self._rates - self._momentum)
                limit = self._limits.acceleration
                along = -self._rates / max(self.dt, float(np.max(np.abs(self._rates) / self._brake)))
                braking = np.clip(along + pinv @ (task - A @ along), -limit, limit)
            self._last[:] = braking
        self._rates += self.dt * self._last
        return Command(self._last.copy(), math.nan, False, False, 0.0, False, False, False)

    def _command(self, k: int, qb, theta, nu, h_hat) -> Command:
        """ddtheta_c at step k of the run: Eq. (32)-(33), or the bounded QP (falling back to Eq. 32)."""
        Hbmo, b, indefinite = self.attitude_task(qb, theta, nu, h_hat)
        bound = self.joint_task(k, theta, nu[6:])
        fallback = False
        if self._qp is not None:
            step = self._qp.solve(Hbmo, b, bound, theta, nu[6:])
            if step is not None:
                return Command(step.ddtheta, math.nan, False, indefinite, step.slack, False, step.almost,
                               step.bound_conflict)
            fallback = True
        pinv, sigma, damped = damped_pinv(Hbmo, self.config.sigma_min)
        ddtheta = bound + pinv @ (b - Hbmo @ bound)       # = ddtheta_att + (E - Hbmo^+ Hbmo) ddtheta_bound
        return Command(ddtheta, sigma, damped, indefinite, 0.0, fallback, False, False)

    def observe(self, t: float, w_b: np.ndarray) -> None:
        """Keep the base angular acceleration differenced from two accepted samples, for the next step's ds."""
        if self._w_prev is not None and t > self._t_prev:
            self._dw_prev[:] = (w_b - self._w_prev) / (t - self._t_prev)
        self._w_prev, self._t_prev = w_b.copy(), t
