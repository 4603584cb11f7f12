"""The generated estimator steps as a run's estimator: GeneratedEstimator (the information law on the reduced
form, `<model>_estimator_step`, codegen/estimation.py) and GeneratedConcurrent (concurrent learning and the
gradient law on the derivative form, `<model>_concurrent_step`, codegen/concurrent.py), each packing its
parameter vector from the scenario by the names of the manifest's layout."""

from __future__ import annotations

from operator import itemgetter

import math

import numpy as np

from spacecl.codegen.layout import field_slices, vector
from spacecl.errors import ScenarioError
from spacecl.runtime.estimates import (ALARM_DISCOUNT, GENERATED_STEPS, INERTIA_MARGIN, Z_FLOOR, EstimatorStep,
                                       generated_pairs, prior_sigma)
from spacecl.runtime.forms import MU_FLOOR, DerivativeForm, ReducedForm, Rows
from spacecl.runtime.model import Model
from spacecl.runtime.scenario import EstimatorConfig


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
        if GENERATED_STEPS.get((config.law, config.form)) != "estimator":
            raise ValueError(f"the generated estimator step runs {generated_pairs('estimator')}, not "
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
        if GENERATED_STEPS.get((config.law, config.form)) != "concurrent":
            raise ValueError(f"the generated concurrent step runs {generated_pairs('concurrent')}, not "
                             f"{config.law!r} on {config.form!r}")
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

