"""The identification laws in numpy, on the rows A x = b of a data form (runtime/forms.py): what the runtime runs for
the (law, form) pairs without a generated step (runtime/estimates.py GENERATED_STEPS), and the oracle of those with
one.

- "information" (the default): weighted recursive least squares, the limit of an unbounded history stack;
  see `InformationLaw`.
- "concurrent": the paper's concurrent learning, Eq. (8)-(18), on any form (below, with (z, Psi) = (b, A)).
- "gradient": Eq. (7), the same step with no past points.
`Identifier` ties a form and a law into the per-run estimator the simulation drives; `consistent_parameters`
is what the controller is given (1/m >= floor, an inertia that a rigid body can have).

Concurrent learning of h (Section 3 of the paper), and the gradient-law baseline.

Data. Each step brings z (6) and Psi (6x10) with z = Psi h* (Eq. 6). Following Eq. (15), a data point is
normalized by its own ||z||: W = Psi / ||z||, zbar = z / ||z||. The scaling Eq. (16) takes
d_j = 1 / ||W[:, j]|| from the *current* W (1 where a column vanishes), D = diag(d), hbar = D^-1 h, so
every point k enters with Psibar_k = W_k D (Eq. 17).

Law. Eq. (8)-(9) on the scaled model, with Gamma = gamma E:
    dhbar/dt = -gamma (Thetabar hbar - bbar),  Thetabar = D (W^T W + sum_k W_k^T W_k) D (Condition 1),
    bbar = D (W^T zbar + sum_k W_k^T zbar_k),  and dh/dt = D dhbar/dt (Eq. 18).
With the data frozen over a step this is a linear ODE, integrated exactly through the eigendecomposition
Thetabar = V diag(lambda) V^T: c = V^T hbar, c <- exp(-gamma lambda dt) c + (1 - exp(-gamma lambda dt)) /
lambda (V^T bbar). That step is unconditionally stable: with the D(t) scaling lambda reaches 1e5-1e7 when a
column of Psi nearly vanishes, and explicit Euler at dt = 0.01 s diverges. lambda_min(Thetabar) is logged.
The gradient law Eq. (7) is the same step with no past points.

Open choices of the paper, each a scenario option ([estimator] in runtime/scenario.py):
- Recording: the current point enters the history stack when Eq. (13) holds against the most recently
  recorded point, ||Psi - Psi_last||_F / ||Psi||_F > xi1 (the Frobenius norm: the l2 norm of the entries).
- Stack: `capacity` points. "fifo" overwrites the oldest. "max_min_eig" (after Chowdhary's
  singular-value-maximizing stacks) keeps the new point in place of the stored one whose replacement
  gives the largest lambda_min of the stack's Thetabar (scaled with the current D), and drops it when no
  replacement beats the current stack.
- Used points: p = p_high if xi2 > xi2_threshold else p_low (Eq. 14), among the stored points that satisfy
  Eq. (13) against the current Psi; "farthest" takes the p with the largest Eq. (13) distance, "recent"
  the p recorded last.
- xi2 (Eq. 14) is "relative", ||Psi h - z|| / ||z|| = ||Psibar hbar - zbar|| (the scaled residual), or
  "absolute", ||Psi h - z||.
- A step with ||z|| below Z_FLOOR brings no instantaneous data (its normalization is undefined); the
  stored points still act.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

from spacecl.runtime.estimates import (ALARM_DISCOUNT, OUTLIER_BURST, WELL_POSED_RATIO, Z_FLOOR, EstimatorStep,
                                       consistent_parameters, pack_symmetric, prior_sigma)
from spacecl.runtime.forms import ReducedForm, Rows, make_form
from spacecl.runtime.model import Model
from spacecl.runtime.scenario import EstimatorConfig


class HistoryStack:
    """Bounded store of past data points: W_k (6x10), zbar_k (6), their Gram terms and raw Psi_k."""

    def __init__(self, capacity: int, rule: str, size: int = 10, rows: int = 6):
        self.capacity, self.rule = capacity, rule
        self.last_selected = np.zeros(0, dtype=np.int64)  # slots used by the last past_terms
        self.gram = np.zeros((capacity, size, size))     # W_k^T W_k
        self.rhs = np.zeros((capacity, size))            # W_k^T zbar_k
        self.psi = np.zeros((capacity, rows * size))     # raw Psi_k, flattened, for Eq. (13)
        self.order = np.zeros(capacity, dtype=np.int64)   # recording counter of each slot
        self.total_gram, self.total_rhs = np.zeros((size, size)), np.zeros(size)   # sums over the stored points
        self.size = 0
        self._count = 0
        self._last = None                            # raw Psi of the most recent recording

    def offer(self, W: np.ndarray, zbar: np.ndarray, psi: np.ndarray, d: np.ndarray, xi1: float) -> bool:
        """Record the point if Eq. (13) holds against the last recording; returns whether it was stored."""
        if self._last is not None:
            change = psi - self._last
            if np.vdot(change, change) <= xi1 * xi1 * np.vdot(psi, psi):
                return False
        gram, rhs = W.T @ W, W.T @ zbar
        if self.size < self.capacity:
            slot = self.size
            self.size += 1
        elif self.rule == "fifo":
            slot = int(np.argmin(self.order))
        else:
            slot = self._replacement(gram, d)
            if slot < 0:
                return False
        self.gram[slot], self.rhs[slot], self.psi[slot] = gram, rhs, psi.ravel()
        self.total_gram = self.gram[:self.size].sum(axis=0)     # summed afresh: no drift from running updates
        self.total_rhs = self.rhs[:self.size].sum(axis=0)
        self._count += 1
        self.order[slot] = self._count
        self._last = psi.copy()
        return True

    def _replacement(self, gram: np.ndarray, d: np.ndarray) -> int:
        """The slot whose replacement by `gram` maximizes lambda_min of the scaled stack, or -1 if none helps."""
        scale = np.outer(d, d)
        total = self.total_gram
        candidates = (total - self.gram + gram) * scale          # (capacity, 10, 10)
        best = np.linalg.eigvalsh(candidates)[:, 0]      # batched: one call for every candidate stack
        current = lapack.dsyev(total * scale, compute_v=0)[0][0]
        slot = int(np.argmax(best))
        return slot if best[slot] > current else -1

    def past_terms(self, psi: np.ndarray, p: int, xi1: float, how: str) -> tuple[np.ndarray, np.ndarray, int]:
        """(sum W_k^T W_k, sum W_k^T zbar_k, count) over up to p stored points satisfying Eq. (13) against Psi.

        The sums are read-only views when every stored point qualifies (the usual case).
        """
        change = self.psi[:self.size] - psi.ravel()
        distance2 = np.einsum("ij,ij->i", change, change)
        eligible = distance2 > xi1 * xi1 * np.vdot(psi, psi)
        count = int(eligible.sum())
        self.last_selected = np.flatnonzero(eligible)
        if count == self.size and count <= p:
            return self.total_gram, self.total_rhs, count
        if count <= p:   # all but a few (the points recorded nearest to now): subtract those from the totals
            out = np.flatnonzero(~eligible)
            return self.total_gram - self.gram[out].sum(axis=0), self.total_rhs - self.rhs[out].sum(axis=0), count
        key = np.where(eligible, distance2 if how == "farthest" else self.order[:self.size], -1.0)
        if p == 1:
            best = int(np.argmax(key))
            self.last_selected = np.array([best])
            return self.gram[best], self.rhs[best], 1
        chosen = np.argpartition(-key, p - 1)[:p]
        self.last_selected = np.sort(chosen)
        return self.gram[chosen].sum(axis=0), self.rhs[chosen].sum(axis=0), p


class ConcurrentLaw:
    """Per-run concurrent-learning state (Eq. 8, or Eq. 7 without a stack): the estimate x and the stack."""

    stack_class = HistoryStack

    def __init__(self, config: EstimatorConfig, x0: np.ndarray, dt: float, rows: int):
        self.config, self.dt = config, dt
        self.x = np.array(x0, dtype=float)
        self.stack = (self.stack_class(config.capacity, config.stack, len(x0), rows)
                      if config.law == "concurrent" else None)

    def update(self, rows: Rows) -> EstimatorStep:
        """One exact step of Eq. (8) (or Eq. 7) over dt with the data (z, Psi) = (b, A) of this instant."""
        cfg, Psi, z = self.config, rows.A, rows.b
        size = Psi.shape[1]
        norm_z = math.sqrt(z @ z)
        has_data = norm_z > Z_FLOOR
        inv_z = 1.0 / norm_z if has_data else 0.0     # no data: W = 0, zbar = 0
        W, zbar = Psi * inv_z, z * inv_z
        if cfg.scaling:
            columns = np.sqrt(np.einsum("ij,ij->j", W, W))
            d = 1.0 / np.where(columns > 0.0, columns, 1.0)
        else:
            d = np.ones(size)
        r = Psi @ self.x - z
        xi2 = math.sqrt(r @ r) * (inv_z if cfg.xi2_norm == "relative" and has_data else 1.0)
        gram, rhs = W.T @ W, W.T @ zbar
        used = 0
        if self.stack is not None:
            if self.stack.size:
                p = cfg.p_high if xi2 > cfg.xi2_threshold else cfg.p_low
                past_gram, past_rhs, used = self.stack.past_terms(Psi, p, cfg.xi1, cfg.select)
                gram += past_gram
                rhs += past_rhs
            if has_data:
                self.stack.offer(W, zbar, Psi, d, cfg.xi1)
        lam0 = self.integrate(gram, rhs, d)
        return EstimatorStep(lambda_min=max(lam0, 0.0), p_used=used, xi2=xi2, d=d, well_posed=True)

    def integrate(self, gram: np.ndarray, rhs: np.ndarray, d: np.ndarray) -> float:
        """x over one step of Eq. (8) with this step's Theta_w (`gram`), its right-hand side and D, exactly;
        returns lambda_min(Thetabar)."""
        lam, V, info = lapack.dsyev(gram * (d[:, None] * d))     # Thetabar = D Theta_w D
        if info != 0:
            raise FloatingPointError(f"eigendecomposition of Thetabar failed (LAPACK dsyev info {info})")
        # exact step: c <- e^{-rate} c + (1 - e^{-rate}) / lambda V^T bbar, rate = gamma dt lambda; the gain
        # -expm1(-rate) gamma dt / rate tends to gamma dt as lambda -> 0 (lambda below 0 is round-off on a PSD matrix)
        gdt = self.config.gamma * self.dt
        rate = np.maximum(lam * gdt, 1e-300)
        em = np.expm1(-rate)
        c = (V.T @ (self.x / d)) * (1.0 + em) - (em * gdt / rate) * (V.T @ (d * rhs))
        self.x = d * (V @ c)
        return float(lam[0])

    def outlier_distance(self, rows: Rows) -> float:
        """No residual model: the paper's law screens no outliers (NaN)."""
        return math.nan


class InformationLaw:
    """Weighted recursive least squares with a prior, errors-in-variables compensation and optional forgetting.

    The estimate minimizes (x - x0)^T Lambda0 (x - x0) + sum_k f^(t - t_k) r_k^T S_k^-1 r_k, r_k = A_k x - b_k,
    with Lambda0 = diag(1/sigma0^2) a weak prior on the initial guess and f = exp(-dt / forgetting_time)
    (1 without forgetting). S_k is the residual covariance the sensors cause, to first order at the current
    estimate: S_k = G Sigma_e G^T + floor^2, G[:, j] = dA_j x - db_j (d/de_j of the residual), Sigma_e the
    sensor error covariance (runtime/sensors.py) and floor = residual_floor (1 + |b|) per row (model and
    integration error; it keeps noise-free weights finite). The weights use S_w, the same with Sigma_w, in
    which a time-correlated error (the Gauss-Markov base velocity) counts with its long-run variance
    sigma^2 (1 + phi) / (1 - phi): samples 1 s apart in error are not 100 independent measurements, and
    weighting them as such makes the estimate overconfident. Accumulated: Info = sum A^T S_w^-1 A,
    rhs = sum A^T S_w^-1 b.

    Errors in variables: A itself is measured, so E[A^T W A] = A0^T W A0 + E[dA^T W dA] and the plain
    solution is biased towards zero. With Sigma_e = C C^T, B = sum_l (dA C_l)^T W (dA C_l) and beta =
    sum_l (dA C_l)^T W (db C_l) are those expectations (dA C_l = sum_j C[j, l] dA_j); once the data are well posed (Info - 2 B outweighs
    WELL_POSED_RATIO Lambda0 in every direction, so the compensated matrix keeps at least half of the
    information) the normal equations become (Lambda0 + Info - B) x = Lambda0 x0 + rhs - beta. Before that,
    plain weighted LS. Forms without a sensitivity (derivative) get the floor as their weights and no
    compensation.
    """

    def __init__(self, config: EstimatorConfig, x0: np.ndarray, prior_sigma: np.ndarray, covariance: np.ndarray,
                 dt: float, weight_covariance: np.ndarray | None = None):
        self.config = config
        size = len(x0)
        self.x0, self.x = np.array(x0, dtype=float), np.array(x0, dtype=float)
        self.prior = 1.0 / np.asarray(prior_sigma, dtype=float) ** 2
        self.info, self.rhs = np.zeros((size, size)), np.zeros(size)
        self.bias, self.bias_rhs = np.zeros((size, size)), np.zeros(size)
        self._ones = np.ones(size)
        self._covariance = np.asarray(covariance, dtype=float)
        self._weight_covariance = self._covariance if weight_covariance is None else np.asarray(weight_covariance)
        values, vectors = np.linalg.eigh(covariance)
        keep = values > 0.0
        self._CT = (vectors[:, keep] * np.sqrt(values[keep])).T   # Sigma_e = C C^T, only the noisy directions
        self._prior_matrix = np.diag(self.prior)
        self._well_posed_floor = np.diag(WELL_POSED_RATIO * self.prior)
        self.decay = math.exp(-dt / config.forgetting_time) if config.forgetting_time > 0 else 1.0
        self.well_posed = False
        self._chol = None           # Cholesky factor of the scaled normal matrix, and its scaling
        self._scale = None
        self._sample = None         # (rows, S, C^T dA, C^T db) of the last sample weighed

    def _weigh(self, rows: Rows):
        """(S, S_w, C^T dA (m, rows, p), C^T db (m, rows)) of one sample at the current estimate, once per
        sample: S the residual covariance, S_w the one the weights use (time-correlated errors inflated)."""
        if self._sample is not None and self._sample[0] is rows:
            return self._sample[1:]
        noisy = rows.dA is not None and self._CT.shape[0]
        floor = self.config.residual_floor
        S = residual_covariance(rows, self.x if noisy else None, self._covariance, floor)
        S_w = residual_covariance(rows, self.x if noisy else None, self._weight_covariance, floor)
        dA = db = None
        if noisy:
            ne, r, p = rows.dA.shape
            dA = (self._CT @ rows.dA.reshape(ne, r * p)).reshape(-1, r, p)
            db = self._CT @ rows.db
        self._sample = (rows, S, S_w, dA, db)
        return S, S_w, dA, db

    def residual_covariance(self, rows: Rows) -> np.ndarray:
        """S of one sample at the current estimate (rows x rows)."""
        return self._weigh(rows)[0]

    def outlier_distance(self, rows: Rows) -> float:
        """Mahalanobis distance of the residual against S + A P A^T (P the estimate's covariance); NaN while the
        data are not well posed or the form has no sensitivity."""
        if not self.well_posed or rows.dA is None:
            return math.nan
        r = rows.A @ self.x - rows.b
        AD = rows.A * self._scale                    # P = D (D M D)^-1 D, and (D M D) = L L^T is factored
        S = self.residual_covariance(rows) + AD @ lapack.dpotrs(self._chol, AD.T, lower=1)[0]
        return math.sqrt(max(r @ np.linalg.solve(S, r), 0.0))

    def discount(self, factor: float) -> None:
        """The data so far count `factor` times (codegen/estimation.py, step 2: after an alarm)."""
        self.info, self.rhs, self.bias, self.bias_rhs = (factor * a for a in (self.info, self.rhs, self.bias,
                                                                               self.bias_rhs))

    def covariance(self) -> np.ndarray:
        """M^-1 of the normal matrix of the last update (the prior's before any)."""
        if self._chol is None:
            return np.diag(1.0 / self.prior)
        inverse = np.tril(lapack.dpotri(self._chol, lower=1)[0])     # (D M D)^-1, its lower triangle
        inverse = inverse + np.tril(inverse, -1).T
        return inverse * np.outer(self._scale, self._scale)

    def update(self, rows: Rows) -> EstimatorStep:
        cfg, A, b = self.config, rows.A, rows.b
        xi2 = float(np.linalg.norm(A @ self.x - b))
        _, S_w, dA, db = self._weigh(rows)
        T = np.linalg.cholesky(np.linalg.inv(S_w)).T    # W = S_w^-1 = T^T T: whitened rows T A, T b
        Aw, bw = T @ A, T @ b
        f = self.decay
        self.info = f * self.info + Aw.T @ Aw
        self.rhs = f * self.rhs + Aw.T @ bw
        compensate = cfg.bias_compensation and dA is not None
        if compensate:                               # B = sum_l (T dA_l)^T (T dA_l), beta = sum_l (T dA_l)^T T db_l
            dAw = (T @ dA).reshape(-1, A.shape[1])
            self.bias = f * self.bias + dAw.T @ dAw
            self.bias_rhs = f * self.bias_rhs + dAw.T @ (db @ T.T).ravel()
        self.well_posed = lapack.dpotrf(self.info - 2.0 * self.bias - self._well_posed_floor)[1] == 0
        M, v = self._prior_matrix + self.info, self.prior * self.x0 + self.rhs
        if compensate and self.well_posed:
            M, v = M - self.bias, v - self.bias_rhs
        scale = 1.0 / np.sqrt(M.diagonal())                    # Jacobi scaling: the units differ by 1e6
        chol, info = lapack.dpotrf(M * np.outer(scale, scale), lower=1)
        if info != 0:
            raise FloatingPointError(f"information law: the normal matrix lost positive definiteness "
                                     f"(LAPACK dpotrf info {info})")
        self._chol, self._scale = chol, scale
        self.x = scale * lapack.dpotrs(chol, scale * v, lower=1)[0]
        return EstimatorStep(lambda_min=math.nan, p_used=0, xi2=xi2, d=self._ones, well_posed=bool(self.well_posed))


def residual_covariance(rows: Rows, x: np.ndarray | None, covariance: np.ndarray, residual_floor: float
                        ) -> np.ndarray:
    """S = G Sigma G^T + floor^2 of one sample's rows, G[:, j] = dA_j x - db_j (d residual / d e_j) at x, floor =
    residual_floor (1 + |b|) per row; the floor alone for x None (no sensitivity, or noise-free sensors)."""
    floor = residual_floor * (1.0 + np.abs(rows.b))
    S = np.diag(floor * floor)
    if x is not None:
        G = rows.dA @ x - rows.db                   # (ne, rows)
        S += G.T @ covariance @ G
    return S



class Identifier:
    """Per-run identification: a data form, a law, the current estimate (h, L) and the controller's h.

    Outliers: a sample whose residual is beyond `outlier_sigma` is rejected, but only in bursts of at most
    OUTLIER_BURST samples; a longer run of large residuals is a mismatch between the data so far and the new
    ones (an early outlier among them, a changed target), not bad samples: the sample is used and counted as
    `residual_alarms`, and the information law discounts its data so far by ALARM_DISCOUNT, so that the
    estimator cannot lock itself out.
    """

    def __init__(self, model: Model, config: EstimatorConfig, covariance: np.ndarray, h0: np.ndarray, dt: float,
                 inv_mass_floor: float, weight_covariance: np.ndarray | None = None, window=None):
        """window: ignored (the numpy laws build their rows at each sample; GeneratedEstimator's docstring)."""
        self.config, self.inv_mass_floor = config, inv_mass_floor
        self.form = make_form(model, config.form, config.accelerations)
        x0 = self.form.from_h(np.asarray(h0, dtype=float))
        if config.law == "information":
            self.law = InformationLaw(config, x0, prior_sigma(self.form, x0, config), covariance, dt,
                                      weight_covariance)
        else:
            self.law = ConcurrentLaw(config, x0, dt, self.form.row_count)
        self.projections = 0
        self.residual_alarms = 0
        self._burst = 0
        self._restart = False       # the next update drops the data so far (a run of large residuals)
        self._pending = (None, None, False, None)
        self.rows_used: Rows | None = None      # the rows of the last update (None: the sample was not used)
        self._refresh()

    def rows(self, sample, previous=None, dnu=None) -> Rows:
        return self.form.rows(sample, previous, dnu)

    def issued(self, ddtheta: np.ndarray) -> None:
        """The commanded joint accelerations: unused (the rows are at each sample)."""

    def screen(self, sample, accepted, usable: bool) -> tuple[bool, float]:
        """(outlier, distance) of a sample that passed the sensor checks (`usable`); the update waits for `commit`.
        Rows that need the plant's accelerations or a previous sample are made (and not screened) at commit."""
        self._pending = (sample, accepted, usable, None)
        form = self.form
        if not usable or form.needs_plant_accelerations or (form.needs_previous and accepted is None):
            return False, math.nan
        rows = self.rows(sample, accepted)
        distance = self.outlier_distance(rows)
        outlier = self.is_outlier(distance)
        self._pending = (sample, accepted, usable and not outlier, rows)
        return outlier, distance

    def commit(self, dnu=None) -> EstimatorStep | None:
        """The update with the screened sample (None when it was not used); `dnu`: the plant's accelerations."""
        sample, accepted, usable, rows = self._pending
        if usable and self.form.needs_plant_accelerations:
            rows = self.rows(sample, dnu=dnu)
        self.rows_used = rows if usable else None
        return self.update(rows) if self.rows_used is not None else None

    def outlier_distance(self, rows: Rows) -> float:
        return self.law.outlier_distance(rows)

    def is_outlier(self, distance: float) -> bool:
        """Whether a sample at this residual distance is rejected (class docstring)."""
        if not distance > self.config.outlier_sigma:
            self._burst = 0
            return False
        self._burst += 1
        if self._burst > OUTLIER_BURST:
            self.residual_alarms += 1
            self._restart = True
            return False
        return True

    def update(self, rows: Rows) -> EstimatorStep:
        if self._restart and isinstance(self.law, InformationLaw):
            self.law.discount(ALARM_DISCOUNT)
        self._restart = False
        step = self.law.update(rows)
        self._refresh()
        return step

    def _refresh(self) -> None:
        law, x = self.law, self.law.x
        self.h_sigma = np.full(10, math.nan)    # no covariance: concurrent and gradient laws, the reduced form here
        self.L_sigma = np.full(3, math.nan)
        self.h_covariance = np.full(55, math.nan)
        if isinstance(law, InformationLaw):     # the prior mean until well posed (codegen/estimation.py, step 4)
            x = x if law.well_posed else law.x0
            if not isinstance(self.form, ReducedForm):     # x = (h, L)
                C = law.covariance() if law.well_posed else np.diag(1.0 / law.prior)
                sigma = np.sqrt(np.diag(C))
                self.h_sigma, self.L_sigma = sigma[:10], sigma[10:13] if len(sigma) > 10 else self.L_sigma
                self.h_covariance = pack_symmetric(C[:10, :10])
        self.h = self.form.to_h(x)
        self.L = self.form.momentum(x)
        self.h_control, self.projected = consistent_parameters(self.h, self.inv_mass_floor)
        self.projections += self.projected

