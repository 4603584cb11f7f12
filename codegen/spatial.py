"""Rotations and cross products on CasADi SX, in the conventions of docs/conventions.md."""

from __future__ import annotations

import casadi as ca


def skew(v) -> ca.SX:
    """[v x], the 3x3 matrix with skew(v) @ u = v x u."""
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]),
                      ca.horzcat(v[2], 0, -v[0]),
                      ca.horzcat(-v[1], v[0], 0))


def quaternion_to_rotation(eta, eps) -> ca.SX:
    """R_0 = (eta^2 - eps.eps) E + 2 eps eps^T + 2 eta [eps x], scalar-first q = (eta, eps); base -> inertial.

    eps eps^T with each product eps_i eps_j once (the same values: a product does not depend on the order)."""
    outer = ca.SX(3, 3)
    for i in range(3):
        for j in range(i, 3):
            outer[i, j] = outer[j, i] = eps[i] * eps[j]
    return (eta**2 - ca.dot(eps, eps)) * ca.SX.eye(3) + 2 * outer + 2 * eta * skew(eps)


def quaternion_rate(eta, eps, w) -> tuple[ca.SX, ca.SX]:
    """d/dt (eta, eps) = 1/2 (0, w) (x) (eta, eps) for the angular velocity w in the inertial frame."""
    return -0.5 * ca.dot(w, eps), 0.5 * (eta * w + ca.cross(w, eps))


def axis_rotation(axis: tuple[float, float, float], theta) -> ca.SX:
    """Rot(k, theta) by Rodrigues' formula for a constant unit axis k; exact zeros stay structural."""
    k = ca.DM(axis)
    c, s = ca.cos(theta), ca.sin(theta)
    return c * ca.SX.eye(3) + (1 - c) * ca.mtimes(k, k.T) + s * skew(k)


def joint_rotation(axis: tuple[float, float, float], theta) -> ca.SX:
    """Rot(k, theta) = k k^T + cos(theta) (E - k k^T) + sin(theta) [k x] with numeric coefficients.

    The same rotation as `axis_rotation`, written so that about a coordinate axis every entry is exactly
    0, 1, +-cos or +-sin (axis_rotation's diagonal entry on the axis is the expression c + (1 - c)).
    """
    k = ca.DM(axis)
    kk = ca.mtimes(k, k.T)
    return ca.SX(kk) + ca.cos(theta) * (ca.DM.eye(3) - kk) + ca.sin(theta) * ca.SX(skew(k))


def in_parent(fixed, value):
    """R_fixed value: a joint-frame vector or matrix expressed in the parent body's frame, R_fixed being the joint
    frame's fixed rotation at theta = 0 (`Body.rotation`). With None (an aligned joint frame) `value` itself, so
    that an aligned model's expressions gain no SX operation."""
    return value if fixed is None else ca.mtimes(ca.DM(fixed), value)
