"""The independent oracle of the generated sensor_sample (codegen/measurement.py): the numpy measurement the
runtime ran before it was generated, with the rotations written another way (R v as q (x) (0, v) (x) q^*)."""

from __future__ import annotations

import numpy as np


def product(p, q) -> np.ndarray:
    """p (x) q, scalar first, from the 4x4 left-multiplication matrix of p."""
    p0, p1, p2, p3 = p
    left = np.array([[p0, -p1, -p2, -p3], [p1, p0, -p3, p2], [p2, p3, p0, -p1], [p3, -p2, p1, p0]])
    return left @ np.asarray(q, dtype=float)


def rotate(quat, v) -> np.ndarray:
    """R(q) v, the base frame to the inertial one."""
    conjugate = np.r_[quat[0], -np.asarray(quat[1:4])]
    return product(product(quat, np.r_[0.0, v]), conjugate)[1:]


def rotation(quat) -> np.ndarray:
    """R(q) column by column."""
    return np.column_stack([rotate(quat, e) for e in np.eye(3)])


def sample(qb, theta, nu, errors, encoder, dt: float, attitude_noise: bool, differenced: bool):
    """(the measured (qb, theta, nu) as one vector, this encoder reading) of a true state and a sample's errors
    (dr0 3, dphi 3, dtheta n, dv_b 3, gyro b_g + n_g 3 in the base frame, tachometer n)."""
    n = len(theta)
    dr0, dphi, dtheta = errors[0:3], errors[3:6], errors[6:6 + n]
    dv, gyro, drate = errors[6 + n:9 + n], errors[9 + n:12 + n], errors[12 + n:]
    quat, w = np.asarray(qb[3:7], dtype=float), np.asarray(nu[3:6], dtype=float)
    conjugate = np.r_[quat[0], -quat[1:4]]
    if attitude_noise:
        turned = product(quat, np.r_[1.0, 0.5 * dphi])
        quat_m = turned / np.linalg.norm(turned)
        omega = rotate(conjugate, w) + gyro                  # what the gyro reads, base frame
        w_m = rotate(quat_m, omega)
    else:
        quat_m, w_m = quat, w + rotate(quat, gyro)
    theta_m = theta + dtheta
    rates = (theta_m - encoder) / dt if differenced else nu[6:] + drate
    return np.concatenate([qb[0:3] + dr0, quat_m, theta_m, nu[0:3] + dv, w_m, rates]), theta_m
