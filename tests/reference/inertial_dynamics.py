"""H and c of docs/conventions.md in the inertial frame: the formulation codegen used before its body-frame CRBA/RNEA,
kept in numpy as one more independent oracle (it shares no code with codegen/).

A chain is the dict of tests/reference/pinocchio_ref.py; the kinematics are its `numpy_kinematics`.

H by composite bodies: subtree j (bodies j..n, reference point o_j = p_j, o_0 = r_0) has mass M_j, first
moment h_j = sum m_i (r_i - o_j) and inertia Ibar_j = sum I_i + m_i S(r_i - o_j), S(d) = (d.d) E - d d^T. A
unit rate of joint j gives the subtree the linear momentum f_j = k_j x h_j and the angular momentum
g_j = Ibar_j k_j about p_j, hence H_vv = M_0 E, H_vw = -[h_0 x], H_ww = Ibar_0, H_vtheta[:, j] = f_j,
H_wtheta[:, j] = g_j + (p_j - r_0) x f_j, H_thetatheta[i, j] = k_i . (g_j + (p_j - p_i) x f_j).

c by Newton-Euler with dnu = 0: outward, the bias accelerations of every CoM and body (dk_j/dt = w_{j-1} x k_j);
inward, the body wrenches m_i a_i and I_i alpha_i + w_i x I_i w_i summed from the tip; joint j gets
k_j . (moment about p_j), the base the force and the moment about r_0.
"""

import numpy as np

from tests.reference.pinocchio_ref import fixed_rotations, numpy_kinematics, skew


def _point_inertia(d):
    return (d @ d) * np.eye(3) - np.outer(d, d)


def inertial_dynamics(chain, qb, theta, nu):
    """(H, c) of [0; tau] = H dnu + c in the coordinates of docs/conventions.md."""
    n = len(chain["axis"])
    kin = numpy_kinematics(chain, qb, theta, nu)
    R, r, w = kin["R"], kin["r"], kin["w"]
    mass, fixed = chain["mass"], fixed_rotations(chain)
    inertia = [R[i] @ chain["inertia"][i] @ R[i].T for i in range(n + 1)]
    p = [r[i - 1] + R[i - 1] @ chain["b"][i - 1] for i in range(1, n + 1)]
    k = [R[i - 1] @ fixed[i - 1] @ chain["axis"][i - 1] for i in range(1, n + 1)]   # R_{i-1} R_fixed,i k_i
    origins = [r[0]] + p

    H = np.zeros((6 + n, 6 + n))
    subtree = [(sum(mass[j:]),                                   # subtree j about o_j: M_j, h_j, Ibar_j
                sum(mass[i] * (r[i] - origins[j]) for i in range(j, n + 1)),
                sum(inertia[i] + mass[i] * _point_inertia(r[i] - origins[j]) for i in range(j, n + 1)))
               for j in range(n + 1)]
    total, first, bar = subtree[0]
    H[0:3, 0:3] = total * np.eye(3)
    H[0:3, 3:6] = -skew(first)
    H[3:6, 0:3] = skew(first)
    H[3:6, 3:6] = bar
    for j in range(1, n + 1):
        _, first, bar = subtree[j]
        f, g = np.cross(k[j - 1], first), bar @ k[j - 1]
        H[0:3, 5 + j] = f
        H[3:6, 5 + j] = g + np.cross(origins[j] - r[0], f)
        for i in range(1, j + 1):
            H[5 + i, 5 + j] = k[i - 1] @ (g + np.cross(origins[j] - origins[i], f))
    H = np.triu(H) + np.triu(H, 1).T

    dtheta = nu[6:]
    alpha, acc = [np.zeros(3)], [np.zeros(3)]
    for i in range(1, n + 1):
        lever_parent = p[i - 1] - r[i - 1]
        acc_joint = acc[i - 1] + np.cross(alpha[i - 1], lever_parent) \
            + np.cross(w[i - 1], np.cross(w[i - 1], lever_parent))
        alpha.append(alpha[i - 1] + np.cross(w[i - 1], k[i - 1] * dtheta[i - 1]))
        lever = r[i] - p[i - 1]
        acc.append(acc_joint + np.cross(alpha[i], lever) + np.cross(w[i], np.cross(w[i], lever)))
    force, moment, tau = np.zeros(3), np.zeros(3), np.zeros(n)
    for i in range(n, -1, -1):
        F = mass[i] * acc[i]
        N = inertia[i] @ alpha[i] + np.cross(w[i], inertia[i] @ w[i])
        origin = origins[i]
        if i < n:
            moment = moment + np.cross(p[i] - origin, force)
        force = force + F
        moment = moment + N + np.cross(r[i] - origin, F)
        if i > 0:
            tau[i - 1] = k[i - 1] @ moment
    return H, np.concatenate([force, moment, tau])
