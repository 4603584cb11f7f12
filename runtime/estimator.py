"""Identification laws on the rows A x = b of a data form (runtime/forms.py), and the consistency projection.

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

from operator import itemgetter
from typing import NamedTuple

import math

import numpy as np
from scipy.linalg import lapack

from spacecl.codegen.spec import inertia_from_parameters
from spacecl.codegen.layout import field_slices, vector
from spacecl.runtime.forms import MU_FLOOR, DataForm, DerivativeForm, ReducedForm, Rows, make_form
from spacecl.runtime.model import Model
from spacecl.runtime.scenario import EstimatorConfig
from spacecl.errors import ScenarioError

Z_FLOOR = 1e-12
WELL_POSED_RATIO = 100.0     # information: the data outweigh the prior by this in every direction
OUTLIER_BURST = 10           # samples: a longer run of large residuals is a mismatch, not outliers
ALARM_DISCOUNT = 0.1          # after it the data so far count this much (codegen/estimation.py, step 2)
INERTIA_MARGIN = 1e-6        # consistency: eigenvalues of tr(I)/2 E - I at least this times the largest


class EstimatorStep(NamedTuple):
    """What one update reports (for the logs)."""

    lambda_min: float     # concurrent: lambda_min(Thetabar), Condition 1 (NaN for the information law)
    p_used: int           # concurrent: past points used this step
    xi2: float            # Eq. (14): ||A x - b|| before the update
    d: np.ndarray         # concurrent: scaling diag D(t) (p,); information: ones
    well_posed: bool      # information: the data outweigh the prior (bias compensation may act)


class HistoryStack:
    """Bounded store of past data points: W_k (6x10), zbar_k (6), their Gram terms and raw Psi_k."""

    def __init__(self, capacity: int, rule: str, size: int = 10, rows: int = 6, bounded: bool = False):
        self.capacity, self.rule, self.bounded = capacity, rule, bounded
        self.vector = np.zeros(size)                     # bounded max_min_eig: warm start (the weakest direction)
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
            slot = self._bounded_replacement(gram, d) if self.bounded else self._best_replacement(gram, d)
            if slot < 0:
                return False
        self.gram[slot], self.rhs[slot], self.psi[slot] = gram, rhs, psi.ravel()
        self.total_gram = self.gram[:self.size].sum(axis=0)     # summed afresh: no drift from running updates
        self.total_rhs = self.rhs[:self.size].sum(axis=0)
        self._count += 1
        self.order[slot] = self._count
        self._last = psi.copy()
        return True

    def _best_replacement(self, gram: np.ndarray, d: np.ndarray) -> int:
        """The slot whose replacement by `gram` maximizes lambda_min of the scaled stack, or -1 if none helps."""
        scale = np.outer(d, d)
        total = self.total_gram
        candidates = (total - self.gram + gram) * scale          # (capacity, 10, 10)
        best = np.linalg.eigvalsh(candidates)[:, 0]      # batched: one call for every candidate stack
        current = lapack.dsyev(total * scale, compute_v=0)[0][0]
        slot = int(np.argmax(best))
        return slot if best[slot] > current else -1

    def _bounded_replacement(self, gram: np.ndarray, d: np.ndarray) -> int:
        """The generated step's rule (codegen/concurrent.py), in numpy: the weakest direction v of the scaled stack S
        by inverse iteration (warm-started), the slot k of least u^T G_k u (u = D v: its contribution along v),
        replaced if lambda_min of S - D (G_k - G) D (inverse iteration from v) beats lambda_min(S); -1 if not."""
        scale = np.outer(d, d)
        S = self.total_gram * scale
        v, lam = inverse_iteration(S, self.vector)
        u = d * v
        slot = int(np.argmin(np.einsum("i,kij,j->k", u, self.gram, u)))
        w, lam_new = inverse_iteration(S - (self.gram[slot] - gram) * scale, v)
        if lam_new > lam:
            self.vector = w
            return slot
        self.vector = v
        return -1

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

    def __init__(self, config: EstimatorConfig, x0: np.ndarray, dt: float, rows: int, implicit: bool = False,
                 bounded: bool = False):
        """implicit: backward Euler instead of the exact step; bounded: the generated step's max_min_eig rule
        (both what codegen/concurrent.py computes; the defaults are the reference numerics)."""
        self.config, self.dt, self.implicit = config, dt, implicit
        self.x = np.array(x0, dtype=float)
        self.stack = (HistoryStack(config.capacity, config.stack, len(x0), rows, bounded)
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
        self.terms = (gram, rhs, d)    # this step's Theta_w, its right-hand side and D (for the tests)
        if self.implicit:      # backward Euler: (E + gamma dt Thetabar) hbar+ = hbar + gamma dt bbar
            theta = gram * (d[:, None] * d)
            gdt = cfg.gamma * self.dt
            self.x = d * np.linalg.solve(np.eye(size) + gdt * theta, self.x / d + gdt * (d * rhs))
            lam0 = np.linalg.eigvalsh(theta)[0]
            return EstimatorStep(lambda_min=max(float(lam0), 0.0), p_used=used, xi2=xi2, d=d, well_posed=True)
        lam, V, info = lapack.dsyev(gram * (d[:, None] * d))     # Thetabar = D Theta_w D
        if info != 0:
            raise FloatingPointError(f"eigendecomposition of Thetabar failed (LAPACK dsyev info {info})")
        # exact step: c <- e^{-rate} c + (1 - e^{-rate}) / lambda V^T bbar, rate = gamma dt lambda; the gain
        # -expm1(-rate) gamma dt / rate tends to gamma dt as lambda -> 0 (lambda below 0 is round-off on a PSD matrix)
        gdt = cfg.gamma * self.dt
        rate = np.maximum(lam * gdt, 1e-300)
        em = np.expm1(-rate)
        c = (V.T @ (self.x / d)) * (1.0 + em) - (em * gdt / rate) * (V.T @ (d * rhs))
        self.x = d * (V @ c)
        return EstimatorStep(lambda_min=max(float(lam[0]), 0.0), p_used=used, xi2=xi2, d=d, well_posed=True)

    def outlier_distance(self, rows: Rows) -> float:
        """No residual model: the paper's law screens no outliers (NaN)."""
        return math.nan


INVERSE_SHIFT, INVERSE_FLOOR, INVERSE_STEPS = 1e-12, 1e-30, 2


def inverse_iteration(S: np.ndarray, start: np.ndarray, steps: int = INVERSE_STEPS) -> tuple[np.ndarray, float]:
    """(v, v^T S v): `steps` inverse iterations on S + s E (s = INVERSE_SHIFT tr S + INVERSE_FLOOR: positive
    definite for a positive semidefinite S) from `start` (all ones if it is zero); v has unit norm and the
    Rayleigh quotient is an upper bound of lambda_min(S). What codegen/concurrent.py unrolls."""
    size = len(start)
    v = start if np.any(start != 0.0) else np.ones(size)
    shifted = S + (INVERSE_SHIFT * np.trace(S) + INVERSE_FLOOR) * np.eye(size)
    for _ in range(steps):
        v = np.linalg.solve(shifted, v)
        v = v / np.abs(v).max()
        v = v / math.sqrt(v @ v)
    return v, float(v @ S @ v)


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


def pack_symmetric(A: np.ndarray) -> np.ndarray:
    """The upper triangle of a symmetric A, column by column (codegen.linalg.pack_symmetric's layout)."""
    return np.array([A[i, j] for j in range(len(A)) for i in range(j + 1)])


def unpack_symmetric(v: np.ndarray, m: int) -> np.ndarray:
    """The symmetric m x m matrix of a packed upper triangle (pack_symmetric's layout)."""
    A = np.empty((m, m))
    rows, cols = np.triu_indices(m)
    order = np.lexsort((rows, cols))              # column by column, then down the column
    A[rows[order], cols[order]] = v
    A[cols[order], rows[order]] = v
    return A


def consistent_parameters(h: np.ndarray, inv_mass_floor: float) -> tuple[np.ndarray, bool]:
    """(h', projected): 1/m at least inv_mass_floor and an inertia a rigid body can have.

    A central inertia I is that of some mass distribution iff tr(I)/2 E - I is positive semidefinite (the
    triangle inequality; Wensing et al.'s pseudo-inertia condition at the CoM); the projection clips that
    matrix's eigenvalues to at least INERTIA_MARGIN times its largest (so I is positive definite) and maps
    back, I = tr(Sigma) E - Sigma. The CoM offset is free.
    """
    out = np.array(h, dtype=float)
    projected = False
    if not out[0] >= inv_mass_floor:
        out[0] = inv_mass_floor
        projected = True
    if _above_margin(*out[4:10].tolist()):
        return out, projected     # every eigenvalue above the margin (tr(Sigma) >= the largest): consistent
    inertia = inertia_from_parameters(out)
    sigma = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    values, vectors = np.linalg.eigh(sigma)
    floor = INERTIA_MARGIN * max(abs(values).max(), 1e-12)
    if values.min() < floor:
        sigma = (vectors * np.maximum(values, floor)) @ vectors.T
        inertia = np.trace(sigma) * np.eye(3) - sigma
        out[4:10] = [inertia[0, 0], inertia[0, 1], inertia[0, 2], inertia[1, 1], inertia[1, 2], inertia[2, 2]]
        projected = True
    return out, projected


def _above_margin(xx: float, xy: float, xz: float, yy: float, yz: float, zz: float) -> bool:
    """Whether Sigma - INERTIA_MARGIN tr(Sigma) E is positive definite, Sigma = tr(I)/2 E - I of the inertia entries of
    h: the Cholesky factorization in floats, pivot by pivot as LAPACK's dpotrf (which it replaces: numpy's and
    f2py's per-call cost dominate 3x3 matrices), so a NaN passes as there and the loop's finite check stops the run."""
    half = 0.5 * (xx + yy + zz)
    s_xx, s_yy, s_zz = half - xx, half - yy, half - zz
    margin = INERTIA_MARGIN * (s_xx + s_yy + s_zz)
    pivot = s_xx - margin
    if pivot <= 0.0:
        return False
    scale = 1.0 / math.sqrt(pivot)
    u_xy, u_xz = -xy * scale, -xz * scale
    pivot = s_yy - margin - u_xy * u_xy
    if pivot <= 0.0:
        return False
    u_yz = (-yz - u_xy * u_xz) * (1.0 / math.sqrt(pivot))
    return not s_zz - margin - (u_xz * u_xz + u_yz * u_yz) <= 0.0


def prior_sigma(form: DataForm, x0: np.ndarray, config: EstimatorConfig) -> np.ndarray:
    """1-sigma of the prior per unknown: prior_scale times the initial guess's size per group (1/m or mu;
    the CoM entries by |a| or |c|, at least 1 cm (times mu); the inertia entries by tr/3), prior_momentum for L."""
    s = config.prior_scale
    first = abs(x0[0])
    com = max(np.linalg.norm(x0[1:4]), 1e-2 * (first if isinstance(form, ReducedForm) else 1.0))
    trace = abs(x0[4] + x0[7] + x0[9]) / 3.0
    sigma = np.array([first] + [com] * 3 + [trace] * 6) * s
    return np.concatenate([sigma, np.full(len(x0) - 10, config.prior_momentum)])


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


class GeneratedEstimator:
    """Per-run identification by the generated estimator step (codegen/estimation.py, the C a target links):
    the information law on the reduced form with its outlier test and consistency projection.

    The same two-phase use as `Identifier`: `screen` runs the step on a sample (the verdict is needed before the
    controller acts, which must still see the estimate before this sample), `commit` makes its result current.
    The parameter vector is packed from the scenario by the names of the manifest's layout.
    """

    FAILURE = "information law: the normal matrix lost positive definiteness"     # its "failed" diagnostic

    def __init__(self, model: Model, config: EstimatorConfig, covariance: np.ndarray, h0: np.ndarray, dt: float,
                 inv_mass_floor: float, weight_covariance: np.ndarray | None = None,
                 window: tuple[np.ndarray, np.ndarray] | None = None):
        """window: None (rows at each sample), or (error covariance, weight covariance) of the centre sample of the
        encoder window (`SensorSuite.window_covariances`: differenced encoders), where the rows are then built (the
        step's `rate_window` parameter: no rows until the window holds RATE_WINDOW consecutive usable samples)."""
        if config.law != "information" or config.form != "reduced":
            raise ValueError(f"the generated estimator step is the information law on the reduced form, not "
                             f"{config.law!r} on {config.form!r}")
        self.config = config
        self.form = ReducedForm(model)
        x0 = self.form.from_h(np.asarray(h0, dtype=float))
        weight = covariance if weight_covariance is None else weight_covariance
        if window is not None:
            covariance, weight = window
        variance, cross = _covariance_parts(covariance, model.n)
        weight_variance, weight_cross = _covariance_parts(weight, model.n)
        layouts = model.manifest["layouts"]
        self._state = field_slices(layouts["estimator_state"])
        diag = _scalar_offsets(layouts["estimator_diagnostics"])
        self._verdict = itemgetter(diag["accepted"], diag["outlier"], diag["distance"])     # what screen reads
        self._report = itemgetter(diag["failed"], diag["projected"], diag["xi2"], diag["well_posed"])   # and commit
        self._sigma = itemgetter(*(field_slices(layouts["estimator_diagnostics"])[k]
                                   for k in ("h_sigma", "L_sigma", "h_covariance")))
        self._fn = model.workspace().estimator_step
        inputs, outputs = self._fn.inputs, self._fn.outputs
        self._rows = Rows(outputs[5], outputs[6], None, None)     # views of the step's outputs
        inputs[0][:] = vector(layouts["estimator_state"], {"x": x0})
        inputs[6][:] = vector(layouts["estimator_parameters"], {
            "x0": x0, "prior": 1.0 / prior_sigma(self.form, x0, config) ** 2,
            "error_variance": variance, "error_cross": cross, "weight_variance": weight_variance,
            "weight_cross": weight_cross, "decay": math.exp(-dt / config.forgetting_time) if config.forgetting_time > 0
            else 1.0, "residual_floor": config.residual_floor, "outlier_sigma": config.outlier_sigma,
            "bias_compensation": float(config.bias_compensation), "alarm_discount": ALARM_DISCOUNT,
            "mu_floor": MU_FLOOR * model.manifest["parameters"]["known_mass"], "inv_mass_floor": inv_mass_floor,
            "rate_window": float(window is not None), "dt": dt})
        self._usable = False
        self.screen(None, None, False)       # no sample: the outputs of the initial state, nothing changes
        self.commit()

    def issued(self, ddtheta: np.ndarray) -> None:
        """The joint accelerations commanded this step (held until the next sample): the encoder window's input."""
        self._fn.inputs[5][:] = ddtheta

    def screen(self, sample, accepted, usable: bool) -> tuple[bool, float]:
        """(outlier, distance): runs the step on the sample (`usable`: it passed the sensor checks)."""
        _, qb, theta, nu, flag, _, _ = self._fn.inputs
        flag[0] = usable
        if usable:
            qb[:], theta[:], nu[:] = sample.qb, sample.theta, sample.nu
        self._fn.call_unchecked()
        self._diagnostics = diag = self._fn.outputs[4].tolist()
        accepted, outlier, distance = self._verdict(diag)
        self._usable = bool(accepted)
        return bool(outlier), distance

    def commit(self, dnu=None) -> EstimatorStep | None:
        """Make the screened step current; the step's report when the sample updated the estimate. `rows_used` are
        views of the step's outputs, valid until the next `screen`."""
        state_next, h, h_control, L = self._fn.outputs[:4]
        failed, projected, xi2, well_posed = self._report(self._diagnostics)
        if failed:
            raise FloatingPointError(self.FAILURE)
        self._fn.inputs[0][:] = state_next
        self.h, self.h_control, self.L = h.copy(), h_control.copy(), L.copy()
        self.h_sigma, self.L_sigma, self.h_covariance = (a.copy() for a in self._sigma(self._fn.outputs[4]))
        self.projected = bool(projected)
        self.rows_used = self._rows if self._usable else None
        if not self._usable:
            return None
        return EstimatorStep(math.nan, 0, xi2, _UNIT_SCALING, bool(well_posed))

    @property
    def x(self) -> np.ndarray:
        """The current estimate (hr, L_c)."""
        return self._fn.inputs[0][self._state["x"]].copy()

    @property
    def projections(self) -> int:
        return int(self._fn.inputs[0][self._state["projections"]][0])

    @property
    def residual_alarms(self) -> int:
        return int(self._fn.inputs[0][self._state["alarms"]][0])


class GeneratedConcurrent:
    """Per-run concurrent learning (Eq. 8) or the gradient law (Eq. 7) on the derivative form by the generated
    step (codegen/concurrent.py): backward Euler and a bounded history stack.

    The two-phase use of `Identifier`: the derivative form has no outlier test, so `screen` only keeps the sample
    and `commit(dnu)` runs the step (with the plant's dnu for exact_plant accelerations; differenced, the step
    keeps the previous usable sample in its state). The stack's slot count is fixed at generation: a scenario
    asking for more is refused, fewer are run as the step's `capacity` parameter (active slots).
    """

    FAILURE = "concurrent step: E + gamma dt Thetabar lost positive definiteness"    # its "failed" diagnostic

    def __init__(self, model: Model, config: EstimatorConfig, covariance: np.ndarray, h0: np.ndarray, dt: float,
                 inv_mass_floor: float, weight_covariance: np.ndarray | None = None, window=None):
        if config.law not in ("concurrent", "gradient") or config.form != "derivative":
            raise ValueError(f"the generated concurrent step is concurrent learning or the gradient law on the "
                             f"derivative form, not {config.law!r} on {config.form!r}")
        layouts = model.manifest["layouts"]
        slots = next(e["size"] for e in layouts["concurrent_state"] if e["name"] == "order")
        if config.law == "concurrent" and not 1 <= config.capacity <= slots:
            raise ScenarioError(f"estimator.capacity = {config.capacity}: the generated concurrent step of "
                                f"{model.name} has {slots} stack slots (fixed at generation); use 1 .. {slots}")
        self.config, self.inv_mass_floor = config, inv_mass_floor
        self.form = DerivativeForm(model, config.accelerations)
        self._state = field_slices(layouts["concurrent_state"])
        diag = _scalar_offsets(layouts["concurrent_diagnostics"])
        self._report = itemgetter(*(diag[name] for name in ("failed", "updated", "projected", "lambda_min", "p_used",
                                                           "xi2")))      # what commit reads
        self._scaling = field_slices(layouts["concurrent_diagnostics"])["d"]
        self._fn = model.workspace().concurrent_step
        inputs, outputs = self._fn.inputs, self._fn.outputs
        self._rows = Rows(outputs[5], outputs[4], None, None)     # (Psi, z): views of the step's outputs
        inputs[0][:] = vector(layouts["concurrent_state"], {"h": np.asarray(h0, dtype=float)})
        inputs[7][:] = vector(layouts["concurrent_parameters"], {
            "dt": dt, "gamma": config.gamma, "xi1": config.xi1, "xi2_threshold": config.xi2_threshold,
            "p_high": config.p_high, "p_low": config.p_low, "scaling": float(config.scaling),
            "xi2_relative": float(config.xi2_norm == "relative"), "select_recent": float(config.select == "recent"),
            "max_min_eig": float(config.stack == "max_min_eig"), "concurrent": float(config.law == "concurrent"),
            "differenced": float(config.accelerations == "differenced"),
            "capacity": float(min(config.capacity, slots)), "z_floor": Z_FLOOR, "inv_mass_floor": inv_mass_floor,
            "inertia_margin": INERTIA_MARGIN})
        self.L = None
        self.projections = self.residual_alarms = 0
        self.rows_used: Rows | None = None
        self._pending = (None, False)
        inputs[6][0] = 0.0
        self._fn.call_unchecked()             # no sample: the step's h_control of h0, its state unchanged
        self.h, self.h_control = np.array(h0, dtype=float), outputs[2].copy()
        self.h_sigma = np.full(10, math.nan)       # the concurrent and gradient laws carry no covariance
        self.L_sigma, self.h_covariance = np.full(3, math.nan), np.full(55, math.nan)
        self.projected = bool(outputs[3][diag["projected"]])

    def issued(self, ddtheta: np.ndarray) -> None:
        """The commanded joint accelerations: unused (the differenced form takes the measured velocities)."""

    def screen(self, sample, accepted, usable: bool) -> tuple[bool, float]:
        """No outlier test on the derivative form: keeps the sample for `commit`."""
        self._pending = (sample, usable)
        return False, math.nan

    def commit(self, dnu=None) -> EstimatorStep | None:
        """Run the step on the kept sample; the step's report when it updated the estimate. `rows_used` are views of
        the step's outputs, valid until the next `commit`."""
        sample, usable = self._pending
        state, t, qb, theta, nu, dnu_in, flag, _ = self._fn.inputs
        flag[0] = usable
        if usable:
            t[0], qb[:], theta[:], nu[:] = sample.t, sample.qb, sample.theta, sample.nu
            if self.form.needs_plant_accelerations:
                dnu_in[:] = dnu
        self._fn.call_unchecked()
        state_next, h, h_control, diag = self._fn.outputs[:4]
        self.last_diagnostics = diag = diag.copy()
        failed, updated, projected, lambda_min, p_used, xi2 = self._report(diag.tolist())
        if failed:
            raise FloatingPointError(self.FAILURE)
        state[:] = state_next
        if not updated:
            self.rows_used = None
            return None
        self.h, self.h_control, self.projected = h.copy(), h_control.copy(), bool(projected)
        self.projections += self.projected
        self.rows_used = self._rows
        return EstimatorStep(lambda_min, int(p_used), xi2, diag[self._scaling], True)

    @property
    def x(self) -> np.ndarray:
        return self._fn.inputs[0][self._state["h"]].copy()

    def stack_field(self, name: str) -> np.ndarray:
        """A field of the step's state (the stack's slots, counters, ...), as stored."""
        return self._fn.inputs[0][self._state[name]].copy()


_UNIT_SCALING = np.ones(10)          # the information law's D
_UNIT_SCALING.setflags(write=False)


def _scalar_offsets(entries: list[dict]) -> dict[str, int]:
    """Field name -> index of the one-entry fields of a step's vector (its diagnostics, read as a list)."""
    return {e["name"]: e["offset"] for e in entries if e["size"] == 1}


def _covariance_parts(covariance: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(diagonal, angle-rate covariance per joint) of a sensor error covariance; ValueError if it has any other
    off-diagonal entry (the generated step assumes that structure, runtime/sensors.py makes it)."""
    cov = np.asarray(covariance, dtype=float)
    angles, rates = np.arange(6, 6 + n), np.arange(12 + n, 12 + 2 * n)
    rest = cov - np.diag(cov.diagonal())
    cross = rest[angles, rates].copy()
    rest[angles, rates] = rest[rates, angles] = 0.0
    if np.any(rest != 0.0):
        i, j = np.argwhere(rest != 0.0)[0]
        raise ValueError(f"sensor error covariance: entry ({i}, {j}) is not on the diagonal or an angle-rate pair")
    return cov.diagonal().copy(), cross


def make_estimator(model: Model, config: EstimatorConfig, covariance: np.ndarray, h0: np.ndarray, dt: float,
                   inv_mass_floor: float, weight_covariance: np.ndarray | None = None, window=None):
    """The run's estimator: the generated steps for the information law on the reduced form (the default) and for
    concurrent learning or the gradient law on the derivative form (the paper's runs), the numpy laws
    (runtime/estimator.py) for the others until they are generated too."""
    if (config.law, config.form) == ("information", "reduced"):
        cls = GeneratedEstimator
    elif config.law in ("concurrent", "gradient") and config.form == "derivative":
        cls = GeneratedConcurrent
    else:
        cls = Identifier
    return cls(model, config, covariance, h0, dt, inv_mass_floor, weight_covariance, window)
