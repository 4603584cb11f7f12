"""Concurrent-learning identification of h (Section 3 of the paper), and the gradient-law baseline.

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

from typing import NamedTuple

import math

import numpy as np
from scipy.linalg import lapack

from runtime.scenario import EstimatorConfig

Z_FLOOR = 1e-12


class EstimatorStep(NamedTuple):
    """What one update reports (for the logs)."""

    lambda_min: float     # lambda_min(Thetabar), Condition 1
    p_used: int           # past points used this step
    xi2: float            # Eq. (14)
    d: np.ndarray         # scaling diag D(t) (10,)


class HistoryStack:
    """Bounded store of past data points: W_k (6x10), zbar_k (6), their Gram terms and raw Psi_k."""

    def __init__(self, capacity: int, rule: str):
        self.capacity, self.rule = capacity, rule
        self.gram = np.zeros((capacity, 10, 10))     # W_k^T W_k
        self.rhs = np.zeros((capacity, 10))          # W_k^T zbar_k
        self.psi = np.zeros((capacity, 60))          # raw Psi_k, flattened, for Eq. (13)
        self.order = np.zeros(capacity, dtype=np.int64)   # recording counter of each slot
        self.total_gram, self.total_rhs = np.zeros((10, 10)), np.zeros(10)   # sums over the stored points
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
            slot = self._best_replacement(gram, d)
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

    def past_terms(self, psi: np.ndarray, p: int, xi1: float, how: str) -> tuple[np.ndarray, np.ndarray, int]:
        """(sum W_k^T W_k, sum W_k^T zbar_k, count) over up to p stored points satisfying Eq. (13) against Psi.

        The sums are read-only views when every stored point qualifies (the usual case).
        """
        change = self.psi[:self.size] - psi.ravel()
        distance2 = np.einsum("ij,ij->i", change, change)
        eligible = distance2 > xi1 * xi1 * np.vdot(psi, psi)
        count = int(eligible.sum())
        if count == self.size and count <= p:
            return self.total_gram, self.total_rhs, count
        if count <= p:   # all but a few (the points recorded nearest to now): subtract those from the totals
            out = np.flatnonzero(~eligible)
            return self.total_gram - self.gram[out].sum(axis=0), self.total_rhs - self.rhs[out].sum(axis=0), count
        key = np.where(eligible, distance2 if how == "farthest" else self.order[:self.size], -1.0)
        if p == 1:
            best = int(np.argmax(key))
            return self.gram[best], self.rhs[best], 1
        chosen = np.argpartition(-key, p - 1)[:p]
        return self.gram[chosen].sum(axis=0), self.rhs[chosen].sum(axis=0), p


class Estimator:
    """Per-run identification state: the estimate h and, for concurrent learning, the history stack."""

    def __init__(self, config: EstimatorConfig, h0: np.ndarray, dt: float):
        self.config, self.dt = config, dt
        self.h = np.array(h0, dtype=float)
        self.stack = HistoryStack(config.capacity, config.stack) if config.law == "concurrent" else None

    def update(self, z: np.ndarray, Psi: np.ndarray) -> EstimatorStep:
        """One exact step of Eq. (8) (or Eq. 7) over dt with the data (z, Psi) of this instant."""
        cfg = self.config
        norm_z = math.sqrt(z @ z)
        has_data = norm_z > Z_FLOOR
        inv_z = 1.0 / norm_z if has_data else 0.0     # no data: W = 0, zbar = 0
        W, zbar = Psi * inv_z, z * inv_z
        if cfg.scaling:
            columns = np.sqrt(np.einsum("ij,ij->j", W, W))
            d = 1.0 / np.where(columns > 0.0, columns, 1.0)
        else:
            d = np.ones(10)
        r = Psi @ self.h - z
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
        lam, V, info = lapack.dsyev(gram * (d[:, None] * d))     # Thetabar = D Theta_w D
        if info != 0:
            raise FloatingPointError(f"eigendecomposition of Thetabar failed (LAPACK dsyev info {info})")
        # exact step: c <- e^{-rate} c + (1 - e^{-rate}) / lambda V^T bbar, rate = gamma dt lambda; the gain
        # -expm1(-rate) gamma dt / rate tends to gamma dt as lambda -> 0 (lambda below 0 is round-off on a PSD matrix)
        gdt = cfg.gamma * self.dt
        rate = np.maximum(lam * gdt, 1e-300)
        em = np.expm1(-rate)
        c = (V.T @ (self.h / d)) * (1.0 + em) - (em * gdt / rate) * (V.T @ (d * rhs))
        self.h = d * (V @ c)
        return EstimatorStep(lambda_min=max(float(lam[0]), 0.0), p_used=used, xi2=xi2, d=d)
