"""A run's estimator, by the scenario's [estimator] law and form:

- "information" (the default): weighted recursive least squares, the limit of an unbounded history stack;
- "concurrent": the paper's concurrent learning, Eq. (8)-(18);
- "gradient": Eq. (7), the same step with no past points.

The pairs of GENERATED_STEPS (runtime/estimates.py) run the generated steps (runtime/generated_estimators.py), the others the numpy laws
(runtime/numpy_laws.py `Identifier`). What all share (the update's report, the consistency projection given to
the controller, the prior, the table of generated pairs): runtime/estimates.py.
"""

from __future__ import annotations

import numpy as np

from spacecl.runtime.estimates import GENERATED_STEPS
from spacecl.runtime.generated_estimators import GeneratedConcurrent, GeneratedEstimator
from spacecl.runtime.model import Model
from spacecl.runtime.numpy_laws import Identifier
from spacecl.runtime.scenario import EstimatorConfig

_CLASSES = {"estimator": GeneratedEstimator, "concurrent": GeneratedConcurrent}


def make_estimator(model: Model, config: EstimatorConfig, covariance: np.ndarray, h0: np.ndarray, dt: float,
                   inv_mass_floor: float, weight_covariance: np.ndarray | None = None, window=None):
    """The run's estimator: the generated step of GENERATED_STEPS for its (law, form), the numpy laws
    (runtime/numpy_laws.py) for the others until they are generated too."""
    cls = _CLASSES.get(GENERATED_STEPS.get((config.law, config.form)), Identifier)
    return cls(model, config, covariance, h0, dt, inv_mass_floor, weight_covariance, window)
