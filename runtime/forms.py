"""Identification data forms: from one sample to rows A x = b, linear in the unknowns x, and their sensitivity
to the measurement error (for the weights and the errors-in-variables compensation of the information law).

- "reduced": x = (hr, L_c), rows Psir hr - L_c = yr (3 rows, generated `reduced_regressor`): the angular
  momentum about the system CoM with v_b eliminated; no accelerations, no v_b, no r0, holds for any P.
  hr = (mu, c = mu a, J = I + mu (|a|^2 E - a a^T)), mu = M_k m / (M_k + m); h = parameters_from_reduced(hr).
- "momentum": x = (h, L), rows Phi h - [0; L] = y (Eq. 2; 6 rows): needs P = 0 and the measured v_b.
- "derivative": x = h, rows Psi h = z (Eq. 3; 6 rows): needs accelerations. "differenced": dnu = (nu_k -
  nu_k-1) / dt with the regressor evaluated at the midpoint of the two samples (second order in dt);
  "exact_plant": the plant's own accelerations (the paper's setting; no spacecraft measures them).

Every form evaluates generated C (one workspace per run); the equations live in codegen/identification.py.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from spacecl.runtime.model import Model
from spacecl.runtime.sensors import Sample

MU_FLOOR = 1e-9          # reduced form: mu is mapped back to h with at least this times M_k


class Rows(NamedTuple):
    """A x = b for one sample, and d/de of A and b (ne, rows, p) and (ne, rows), or None (no sensitivity)."""

    A: np.ndarray
    b: np.ndarray
    dA: np.ndarray | None
    db: np.ndarray | None


class DataForm:
    """A form of the identification model: unknowns x = (10 parameters, constants), rows from samples."""

    row_count = 6                # rows per sample
    needs_previous = False       # rows use the previous sample (differenced accelerations)
    needs_plant_accelerations = False
    has_momentum = True          # x ends with the angular momentum constant L (3)

    def __init__(self, model: Model):
        self.n = model.n
        self._ws = model.workspace()

    @property
    def size(self) -> int:
        """Number of unknowns."""
        return 10 + (3 if self.has_momentum else 0)

    def to_h(self, x: np.ndarray) -> np.ndarray:
        """The last-body parameters h of an estimate x."""
        return x[:10].copy()

    def from_h(self, h: np.ndarray) -> np.ndarray:
        """x for parameters h (and zero constants)."""
        return np.concatenate([h, np.zeros(self.size - 10)])

    def momentum(self, x: np.ndarray) -> np.ndarray | None:
        """The estimated angular momentum constant, or None when the form has none."""
        return x[10:13].copy() if self.has_momentum else None

    def rows(self, sample: Sample, previous: Sample | None = None, dnu: np.ndarray | None = None) -> Rows:
        raise NotImplementedError

    @staticmethod
    def _call(fn, *args):
        for buffer, value in zip(fn.inputs, args):
            buffer[...] = value
        fn.call_unchecked()
        return fn.outputs


class _MomentumRows(DataForm):
    """Rows M x_p - C L = y of a generated (y, M) and their generated sensitivity: the constant L enters through C."""

    regressor = sensitivity = ""     # generated function names
    constant = np.zeros((0, 3))      # C, (row_count x 3)

    def rows(self, sample, previous=None, dnu=None):
        args = (sample.qb, sample.theta, sample.nu)
        y, M = self._call(getattr(self._ws, self.regressor), *args)
        dy, dM = self._call(getattr(self._ws, self.sensitivity), *args)
        ne, r = dy.shape[1], self.row_count
        dA = np.zeros((ne, r, 13))   # the -C columns carry no measurement error
        dA[:, :, :10] = dM.reshape((r, 10, ne), order="F").transpose(2, 0, 1)   # dM[i + r j, e] = d M[i, j] / d e
        return Rows(np.hstack([M, -self.constant]), y.copy(), dA, dy.T.copy())


class ReducedForm(_MomentumRows):
    """Psir hr - L_c = yr (3 rows, no v_b, no accelerations)."""

    row_count = 3
    regressor, sensitivity = "reduced_regressor", "reduced_sensitivity"
    constant = np.eye(3)

    def __init__(self, model: Model):
        super().__init__(model)
        self._mu_floor = MU_FLOOR * model.manifest["parameters"]["known_mass"]

    def to_h(self, x):
        """h of hr; an estimate with mu <= 0 (no positive mass has it) maps with mu at its floor (a tiny mass,
        which the controller's projection then clips at its 1/m floor)."""
        hr = x[:10].copy()
        hr[0] = max(hr[0], self._mu_floor)
        return self._call(self._ws.parameters_from_reduced, hr)[0].copy()

    def from_h(self, h):
        return np.concatenate([self._call(self._ws.reduced_parameters, h)[0], np.zeros(3)])


class MomentumForm(_MomentumRows):
    """Phi h - [0; L] = y (Eq. 2, 6 rows), with P = 0."""

    regressor, sensitivity = "momentum_regressor", "momentum_sensitivity"
    constant = np.vstack([np.zeros((3, 3)), np.eye(3)])


class DerivativeForm(DataForm):
    """Psi h = z (Eq. 3, 6 rows) with differenced or exact plant accelerations; no sensitivity (unit weights)."""

    has_momentum = False

    def __init__(self, model: Model, accelerations: str):
        super().__init__(model)
        self.needs_previous = accelerations == "differenced"
        self.needs_plant_accelerations = accelerations == "exact_plant"

    def rows(self, sample, previous=None, dnu=None):
        if dnu is None:   # differenced: the regressor at the midpoint of the two samples
            dt = sample.t - previous.t
            qb = 0.5 * (sample.qb + previous.qb)
            qb[3:7] /= np.linalg.norm(qb[3:7])
            args = (qb, 0.5 * (sample.theta + previous.theta), 0.5 * (sample.nu + previous.nu),
                    (sample.nu - previous.nu) / dt)
        else:
            args = (sample.qb, sample.theta, sample.nu, dnu)
        z, Psi = self._call(self._ws.regressor, *args)
        return Rows(Psi.copy(order="K"), z.copy(), None, None)   # column-major as generated: the same BLAS sums


def make_form(model: Model, form: str, accelerations: str) -> DataForm:
    """The DataForm of a scenario's `estimator.form`."""
    if form == "reduced":
        return ReducedForm(model)
    if form == "momentum":
        return MomentumForm(model)
    if form == "derivative":
        return DerivativeForm(model, accelerations)
    raise ValueError(f"unknown estimator form {form!r}; known: reduced, momentum, derivative")
