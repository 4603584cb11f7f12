"""What every estimator of a run shares: the report of one update (EstimatorStep), the consistency projection
the controller's estimate goes through (`consistent_parameters`), the prior, the packed storage of symmetric
matrices, and the constants the numpy laws and the generated steps (codegen/estimation.py, codegen/concurrent.py)
are given alike, and the table of the (law, form) pairs that have a generated step."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from spacecl.codegen.spec import inertia_from_parameters
from spacecl.runtime.forms import DataForm, ReducedForm
from spacecl.runtime.scenario import EstimatorConfig


Z_FLOOR = 1e-12
WELL_POSED_RATIO = 100.0     # information: the data outweigh the prior by this in every direction
OUTLIER_BURST = 10           # samples: a longer run of large residuals is a mismatch, not outliers
ALARM_DISCOUNT = 0.1          # after it the data so far count this much (codegen/estimation.py, step 2)
INERTIA_MARGIN = 1e-6        # consistency: eigenvalues of tr(I)/2 E - I at least this times the largest

# (law, form) -> the generated step that runs it: "estimator" (`<model>_estimator_step`) or "concurrent"
# (`<model>_concurrent_step`); the one table of the pairs with a generated step, for both loops.
GENERATED_STEPS = {("information", "reduced"): "estimator", ("concurrent", "derivative"): "concurrent",
                   ("gradient", "derivative"): "concurrent"}


def generated_pairs(step: str) -> str:
    """The (law, form) pairs a generated step runs, in words: "'concurrent' or 'gradient' on 'derivative'"."""
    pairs = [pair for pair, kind in GENERATED_STEPS.items() if kind == step]
    forms = sorted({form for _, form in pairs})
    return "; ".join(" or ".join(repr(law) for law, f in pairs if f == form) + f" on {form!r}" for form in forms)


class EstimatorStep(NamedTuple):
    """What one update reports (for the logs)."""

    lambda_min: float     # concurrent: lambda_min(Thetabar), Condition 1 (NaN for the information law)
    p_used: int           # concurrent: past points used this step
    xi2: float            # Eq. (14): ||A x - b|| before the update
    d: np.ndarray         # concurrent: scaling diag D(t) (p,); information: ones
    well_posed: bool      # information: the data outweigh the prior (bias compensation may act)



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

