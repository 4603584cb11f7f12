"""Independent reference: Lagrangian equations of motion of a free-floating chain (sympy).

Used only by tests. Conventions follow docs/conventions.md: body 0 is the free-floating
base, bodies 1..n hang by revolute joints; R_i = R_{i-1} Rot(k_i, theta_i),
r_i = p_i + R_i a_i, p_{i+1} = r_i + R_i b_i, p_1 = r_0 + R_0 b_0; nu = (v_b, w_b, dtheta)
with v_b, w_b in the inertial frame; [0; tau] = H dnu/dt + c. No gravity.

Coordinates. The base attitude is written relative to a constant reference attitude R_ref,
R_0 = R_ref Reul(phi), Reul = Rx(phi_1) Ry(phi_2) Rz(phi_3) (body-fixed XYZ Euler angles),
and the base position as r_0 = R_ref s; q = (s, phi, theta). Since |R_ref x| = |x| and
body-frame angular velocities do not involve R_ref, T(q, qdot) contains no R_ref and is derived
once. Numerically R_ref is the current R_0, so phi = 0 always: no Euler-angle singularity
(phi_2 = +-pi/2) and no extraction of angles from a matrix.

Lagrange. M_L = d2T/dqdot2, b_L = sum_j d(dT/dqdot)/dq_j qdot_j - dT/dq, M_L qddot + b_L = Q.
At phi = 0 these need only T and dT/dphi at phi = 0, i.e. T to first order in phi, so
sin(phi_k), cos(phi_k) are replaced by their second-order Taylor polynomials (velocities exact
to first order) and v, w, T are truncated to first order in phi: the result at phi = 0 is exact.
T is a polynomial in (qdot, phi, sin theta, cos theta) handled in a sympy polynomial ring.

Mapping to the conventions. qdot = A nu with A = blkdiag(R_ref^T, K(phi) R_ref^T, E_n), where
K = E_B^{-1} Reul^T and w^B = E_B(phi) phidot is the base-frame angular velocity; so
qddot = A dnu + dA nu and power equivalence Q.qdot = F.nu gives F = A^T Q, hence
H = A^T M_L A, c = A^T (M_L dA nu + b_L). At phi = 0, K = E_3 and
dA nu = (0, sum_k dK/dphi_k phidot_k phidot, 0) with phidot = R_0^T w_b.
"""

import numpy as np
import sympy as sp


def small_chain(n):
    """Made-up asymmetric chain (n = 1, 2 or 3) as the dict taken by LagrangianChain.

    Non-diagonal inertias, CoM offsets along all axes, joint axes z, y and an oblique one.
    """
    if n not in (1, 2, 3):
        raise ValueError("small_chain is defined for n = 1, 2, 3")
    mass = np.array([50.0, 6.0, 4.0, 2.5])
    a = np.array([[0.0, 0.0, 0.0],
                  [0.05, -0.08, 0.21],
                  [0.18, 0.04, -0.11],
                  [-0.07, 0.12, 0.09]])
    b = np.array([[0.31, -0.12, 0.26],
                  [0.03, 0.07, 0.24],
                  [0.27, -0.06, 0.05],
                  [0.0, 0.0, 0.0]])
    inertia = np.array([[[4.1, 0.23, -0.17], [0.23, 3.6, 0.31], [-0.17, 0.31, 4.8]],
                        [[0.21, -0.02, 0.03], [-0.02, 0.19, 0.015], [0.03, 0.015, 0.08]],
                        [[0.05, 0.012, -0.008], [0.012, 0.14, 0.02], [-0.008, 0.02, 0.12]],
                        [[0.031, -0.004, 0.006], [-0.004, 0.027, 0.003], [0.006, 0.003, 0.018]]])
    axis = np.array([[0.0, 0.0, 1.0],
                     [0.0, 1.0, 0.0],
                     [2.0 / 3.0, -1.0 / 3.0, 2.0 / 3.0]])
    b = b[:n + 1].copy()
    b[n] = 0.0
    return {"mass": mass[:n + 1], "a": a[:n + 1], "b": b,
            "inertia": inertia[:n + 1], "axis": axis[:n]}


def quat_to_rot(quat):
    """R_0 of docs/conventions.md from the unit quaternion (eta, eps) (scalar first)."""
    eta, eps = quat[0], np.asarray(quat[1:4])
    eps_x = np.array([[0.0, -eps[2], eps[1]], [eps[2], 0.0, -eps[0]], [-eps[1], eps[0], 0.0]])
    return (eta**2 - eps @ eps) * np.eye(3) + 2.0 * np.outer(eps, eps) + 2.0 * eta * eps_x


def _rot(k, sin, cos):
    """Rotation about the unit axis k (Rodrigues) given sin and cos of the angle (object array)."""
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return _obj(np.eye(3)) + _obj(kx) * sin + _obj(kx @ kx) * (1 - cos)


def _sin_cos(theta):
    """Arguments S, C of the lambdified functions."""
    theta = np.asarray(theta, dtype=float)
    return list(np.sin(theta)) + list(np.cos(theta))


def _obj(x):
    """Numeric array -> object array of Python floats (mixes with ring elements)."""
    return np.array(np.asarray(x, dtype=float).tolist(), dtype=object)


class LagrangianChain:
    """Lagrangian reference dynamics of a free-floating chain with n revolute joints.

    chain: dict with "mass" (n+1,), "a" (n+1, 3) (row 0 unused), "b" (n+1, 3) (row n unused),
    "inertia" (n+1, 3, 3) about the CoM in the body frame, "axis" (n, 3) unit axes in frame i.
    """

    def __init__(self, chain):
        mass, a, b = _obj(chain["mass"]), _obj(chain["a"]), _obj(chain["b"])
        inertia, axis = _obj(chain["inertia"]), _obj(chain["axis"])
        self.n = n = len(mass) - 1

        names = ([f"qd{j}" for j in range(6 + n)] + [f"phi{k}" for k in range(3)]
                 + [f"S{j}" for j in range(n)] + [f"C{j}" for j in range(n)])
        ring, *gens = sp.ring(names, sp.RR)
        qd, phi = gens[:6 + n], gens[6 + n:9 + n]
        sin_t, cos_t = gens[9 + n:9 + 2 * n], gens[9 + 2 * n:]
        phi_idx = range(6 + n, 9 + n)

        def first_order(p):
            """Drop the terms of degree > 1 in phi."""
            return ring.from_dict({m: c for m, c in p.items() if sum(m[i] for i in phi_idx) <= 1})

        def d_theta(p, j):
            """Partial derivative with respect to theta_j (chain rule through sin, cos)."""
            return p.diff(sin_t[j]) * cos_t[j] - p.diff(cos_t[j]) * sin_t[j]

        def d_dq(p):
            """Partial derivatives with respect to q = (s, phi, theta); T does not involve s."""
            return [ring.zero] * 3 + [p.diff(x) for x in phi] + [d_theta(p, j) for j in range(n)]

        def ddt(p):
            """Time derivative of a polynomial in q (qdot = qd)."""
            return sum((d * x for d, x in zip(d_dq(p), qd)), ring.zero)

        ddt_v = np.vectorize(ddt, otypes=[object])
        first_v = np.vectorize(first_order, otypes=[object])

        reul = _obj(np.eye(3))
        for k in range(3):          # second-order Taylor polynomials of sin, cos of phi_k
            reul = reul @ _rot(np.eye(3)[k], phi[k], 1 - phi[k] ** 2 / 2)
        w_x = reul.T @ ddt_v(reul)
        w_body = first_v(np.array([w_x[2, 1], w_x[0, 2], w_x[1, 0]]))   # E_B(phi) phidot

        v0 = np.array(qd[:3], dtype=object)
        T = 0.5 * mass[0] * (v0 @ v0) + 0.5 * (w_body @ inertia[0] @ w_body)
        # rot = R_0^T R_i, pos = R_0^T (p_i - r_0), w = angular velocity of body i in frame i
        rot, pos, w = _obj(np.eye(3)), b[0], w_body
        for i in range(1, n + 1):
            rot_j = _rot(axis[i - 1], sin_t[i - 1], cos_t[i - 1])
            rot = rot @ rot_j
            w = rot_j.T @ w + axis[i - 1] * qd[5 + i]
            com = pos + rot @ a[i]
            v = v0 + first_v(ddt_v(reul @ com))
            T += 0.5 * (mass[i] * (v @ v) + w @ inertia[i] @ w)
            pos = com + rot @ b[i]
        T = first_order(T)

        def at0(p):
            return p.subs([(x, 0) for x in phi])

        dT_dqd = [T.diff(x) for x in qd]
        m_l = [[at0(p.diff(x)) for x in qd] for p in dT_dqd]
        b_l = [at0(ddt(p) - g) for p, g in zip(dT_dqd, d_dq(T))]   # ddt here: qddot = 0

        args = [sp.symbols(names[9 + n:]), sp.symbols(names[:6 + n])]
        self._f = sp.lambdify(args, [[[p.as_expr() for p in row] for row in m_l],
                                     [p.as_expr() for p in b_l]], modules="numpy", cse=True)
        self._T = sp.lambdify(args, at0(T).as_expr(), modules="numpy", cse=True)

        # dK/dphi_k at phi = 0 for K = E_B^{-1} Reul^T: E_B(0) = Reul(0) = E_3 gives
        # dK/dphi_k = dReul^T/dphi_k - dE_B/dphi_k.
        e_b = np.array([[w_body[i].diff(qd[3 + j]) for j in range(3)] for i in range(3)])
        self._dk = np.array([[[float(at0(p.diff(x)).const()) for p in row] for row in reul.T - e_b]
                             for x in phi])

    def _velocities(self, qb, theta, nu):
        """(A, qdot) at phi = 0 with R_ref = R_0 (the quaternion is normalized)."""
        qb = np.asarray(qb, dtype=float)
        r0 = quat_to_rot(qb[3:7] / np.linalg.norm(qb[3:7]))
        a_map = np.eye(6 + self.n)
        a_map[:3, :3] = a_map[3:6, 3:6] = r0.T
        return a_map, a_map @ np.asarray(nu, dtype=float)

    def dynamics(self, qb, theta, nu):
        """(H, c) in the coordinates of docs/conventions.md for qb = (r0, eta, eps), theta (n,), nu (6+n,)."""
        a_map, qd = self._velocities(qb, theta, nu)
        m_l, b_l = self._f(_sin_cos(theta), list(qd))
        m_l, b_l = np.array(m_l, dtype=float), np.array(b_l, dtype=float)
        phid = qd[3:6]
        da_nu = np.zeros(6 + self.n)
        da_nu[3:6] = np.einsum("k,kij,j->i", phid, self._dk, phid)
        return a_map.T @ m_l @ a_map, a_map.T @ (m_l @ da_nu + b_l)

    def kinetic_energy(self, qb, theta, nu):
        """Kinetic energy T, evaluated directly from the derived T(q, qdot)."""
        _, qd = self._velocities(qb, theta, nu)
        return float(self._T(_sin_cos(theta), list(qd)))
