"""The numerics of the generated concurrent step (codegen/concurrent.py) in numpy, on the reference law of
runtime/numpy_laws.py: backward Euler instead of the exact step, and the bounded max_min_eig stack rule (the
weakest direction by warm-started inverse iteration). tests/test_concurrent_step.py runs this against the
generated step on every step of recorded runs, and keeps each step's terms (Theta_w, its right-hand side, D)
to compare the backward Euler step with the exact one."""

from __future__ import annotations

import math

import numpy as np

from spacecl.runtime.numpy_laws import ConcurrentLaw, HistoryStack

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


class BoundedStack(HistoryStack):
    """HistoryStack with the generated step's max_min_eig rule."""

    def __init__(self, capacity: int, rule: str, size: int = 10, rows: int = 6):
        super().__init__(capacity, rule, size, rows)
        self.vector = np.zeros(size)           # warm start: the weakest direction

    def _replacement(self, gram: np.ndarray, d: np.ndarray) -> int:
        return self._bounded_replacement(gram, d)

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


class GeneratedNumerics(ConcurrentLaw):
    """ConcurrentLaw stepping as the generated step does: backward Euler, (E + gamma dt Thetabar) hbar+ = hbar +
    gamma dt bbar, and the bounded stack rule; `terms` holds the last step's (Theta_w, right-hand side, D)."""

    stack_class = BoundedStack

    def integrate(self, gram: np.ndarray, rhs: np.ndarray, d: np.ndarray) -> float:
        self.terms = (gram, rhs, d)
        theta = gram * (d[:, None] * d)
        gdt = self.config.gamma * self.dt
        self.x = d * np.linalg.solve(np.eye(len(d)) + gdt * theta, self.x / d + gdt * (d * rhs))
        return float(np.linalg.eigvalsh(theta)[0])
