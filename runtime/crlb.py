"""The Cramer-Rao bound of a run's data: what the best unbiased estimator could know of h from the samples the
run took, against which h_sigma (what the estimator says it knows) and the error (what it knows) are judged.

The Fisher information of the reduced rows (runtime/forms.py) at the true states with the truth x* = (hr*, L_c*):
each accepted sample adds A^T S^-1 A, A = [Psir, -E] at the true state and S = G Sigma_e G^T + floor^2, G[:, j] =
dA_j x* - db_j (the residual covariance the sensors cause, white errors at Sigma_e), floor = residual_floor
(1 + |b|) as the estimator's; the prior Lambda0 of the information law is added (the bound of the estimate
the prior and the data make, finite without excitation). The information is summed over every STRIDE-th
accepted sample, times STRIDE: the rows change over seconds, not steps (the full sum and the strided one
differ in h_crlb_sigma by 0.46 % on a 60 s default run with nominal sensors, 0.03 % on a 200 s one; a tenth of
the cost, 0.06 s a 200 s run). h_crlb_sigma =
sqrt(diag(J F^-1 J^T)) with J = d h / d hr at the truth (central differences).
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from spacecl.runtime.numpy_laws import residual_covariance
from spacecl.runtime.forms import ReducedForm
from spacecl.runtime.model import Model
from spacecl.runtime.sensors import Sample

STRIDE = 10      # samples: one in STRIDE enters, weighted STRIDE


class FisherInformation:
    """The information of the true rows of a run, added a chunk of logged states at a time."""

    def __init__(self, model: Model, x_true: np.ndarray, covariance: np.ndarray, residual_floor: float,
                 prior: np.ndarray):
        self.form, self.n = ReducedForm(model), model.n
        self.x_true, self.covariance, self.floor = np.asarray(x_true, float), covariance, residual_floor
        self.info = np.diag(prior)
        self.samples = 0          # accepted samples seen (every one counts towards the stride)

    def add(self, states: np.ndarray, accepted: np.ndarray) -> None:
        """The logged true states (rows of (qb, theta, nu)) whose sample the estimator accepted (`accepted`)."""
        n = self.n
        for index in np.flatnonzero(accepted):
            self.samples += 1
            if self.samples % STRIDE:
                continue
            x = states[index]
            rows = self.form.rows(Sample(0.0, x[:7], x[7:7 + n], x[7 + n:]))
            S = residual_covariance(rows, self.x_true, self.covariance, self.floor)
            self.info += STRIDE * rows.A.T @ np.linalg.solve(S, rows.A)

    def h_sigma(self) -> list[float] | None:
        """h_crlb_sigma: the bound's 1-sigma of each parameter of h; None where round-off leaves the information
        not positive definite (noise-free data: weights of 1/floor^2, 1e12 and more)."""
        scale = 1.0 / np.sqrt(np.diag(self.info))            # Jacobi scaling: the units differ by 1e6
        try:
            factor = linalg.cho_factor(self.info * np.outer(scale, scale))
        except linalg.LinAlgError:
            return None
        P = (linalg.cho_solve(factor, np.eye(len(scale))) * np.outer(scale, scale))[:10, :10]
        x = self.x_true
        J = np.empty((10, 10))
        for j in range(10):
            step = 1e-6 * max(abs(x[j]), 1e-9)
            up, down = x.copy(), x.copy()
            up[j] += step
            down[j] -= step
            J[:, j] = (self.form.to_h(up) - self.form.to_h(down)) / (2.0 * step)
        variance = np.diag(J @ P @ J.T)
        return np.sqrt(variance).tolist() if np.all(variance > 0) else None
