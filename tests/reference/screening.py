"""The oracle of the generated sample_screen and sensor_fault (codegen/screening.py): the numpy screening and
fault injection the runtime ran before they were generated."""

from __future__ import annotations

import math

import numpy as np

from spacecl.codegen.layout import REJECTION_REASONS
from tests.reference.sensors import product

QUATERNION_TOL = 1e-3      # |norm(q) - 1| of a sample's quaternion beyond which the sample is refused
MAX_READING = 1e30         # |x| of a channel beyond which the sample is refused as non-finite


def screen(sample, last, noisy: bool) -> str | None:
    """Why a sample (runtime.sensors.Sample, None: a dropout) cannot be used against the last accepted one (None:
    none yet), a REJECTION_REASONS entry, or None."""
    if sample is None:
        return "dropout"
    values = [sample.t, *sample.qb.tolist(), *sample.theta.tolist(), *sample.nu.tolist()]
    if not all(math.isfinite(v) and abs(v) <= MAX_READING for v in values):
        return "non_finite"
    if abs(math.hypot(*sample.qb[3:7]) - 1.0) > QUATERNION_TOL:
        return "quaternion"
    if last is not None and (not sample.t > last.t or noisy and (sample.nu == last.nu).all()
                             and (sample.theta == last.theta).all()):
        return "stale"
    return None


assert set(REJECTION_REASONS) >= {"dropout", "non_finite", "quaternion", "stale"}


def small_rotation(quat, phi) -> np.ndarray:
    """quat (x) (1, phi/2), normalized: quat turned by the small rotation phi of its own (base) frame."""
    turned = product(quat, (1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]))
    return turned / math.sqrt(turned @ turned)


def outlier(sample: np.ndarray, size: float) -> np.ndarray:
    """size added to every channel of a sample vector (qb, theta, nu), the quaternion turned by it about x."""
    out = sample.copy()
    out[0:3] += size
    out[3:7] = small_rotation(sample[3:7], (size, 0.0, 0.0))
    out[7:] += size
    return out
