"""Independent reference: Lagrangian equations of motion of a free-floating chain (sympy).

Used only by tests. Conventions follow /work/shared/MODEL.md: body 0 is the free-floating
base, bodies 1..n hang by revolute joints; R_i = R_{i-1} Rot(k_i, theta_i),
r_i = p_i + R_i a_i, p_{i+1} = r_i + R_i b_i, p_1 = r_0 + R_0 b_0; nu = (v_b, w_b, dtheta)
with v_b, w_b in the inertial frame; [0; tau] = H dnu/dt + c. No gravity.

Derivation. To avoid any Euler-angle singularity, the base attitude is written relative to a
constant reference attitude R_ref: R_0 = R_ref Reul(phi), Reul = Rx(phi_1) Ry(phi_2) Rz(phi_3)
(body-fixed XYZ Euler angles), and the base position as r_0 = R_ref s. The generalized
coordinates are q = (s, phi, theta). Because |R_ref x| = |x| and body-frame angular velocities
do not depend on R_ref, the kinetic energy T(q, qdot) contains no R_ref at all, so it is derived
once. Numerically, R_ref is set to the current R_0, so phi = 0 (far from the singularity
phi_2 = +-pi/2) and the Euler angles are never extracted from a matrix.

From T: M_L = d2T/dqdot2 and b_L = sum_j d(dT/dqdot)/dq_j qdot_j - dT/dq, so that
M_L qddot + b_L = Q. With qdot = A(q) nu, qddot = A dnu + dA nu, and power equivalence
Q.qdot = F.nu (F = A^T Q, F the MODEL.md generalized force), one gets
H = A^T M_L A and c = A^T (M_L dA nu + b_L). Here A = blkdiag(R_ref^T, K(phi) R_ref^T, E_n),
K = E_B^{-1} Reul^T, where w^B = E_B(phi) phidot is the base angular velocity in the base frame
(so phidot = K R_ref^T w_b); at phi = 0, K = E_3 and dA nu = (0, sum_k dK/dphi_k phidot_k
R_ref^T w_b, 0).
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


def quat_to_rot(qb_att):
    """R_0 of MODEL.md from the unit quaternion (eta, eps) (scalar first)."""
    eta, eps = qb_att[0], np.asarray(qb_att[1:4])
    eps_x = np.array([[0.0, -eps[2], eps[1]], [eps[2], 0.0, -eps[0]], [-eps[1], eps[0], 0.0]])
    return (eta**2 - eps @ eps) * np.eye(3) + 2.0 * np.outer(eps, eps) + 2.0 * eta * eps_x


def _skew(k):
    return sp.Matrix([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])


def _rot(k, angle):
    """Rotation by angle about the unit axis k (Rodrigues)."""
    kx = _skew(k)
    return sp.eye(3) + sp.sin(angle) * kx + (1 - sp.cos(angle)) * kx * kx


def _vee(w_x):
    return sp.Matrix([w_x[2, 1], w_x[0, 2], w_x[1, 0]])


def _num(x):
    """Numeric array -> sympy Matrix of Floats."""
    return sp.Matrix(np.asarray(x, dtype=float).tolist())


class LagrangianChain:
    """Lagrangian reference dynamics of a free-floating chain with n revolute joints.

    chain: dict with "mass" (n+1,), "a" (n+1, 3) (row 0 unused), "b" (n+1, 3) (row n unused),
    "inertia" (n+1, 3, 3) about the CoM in the body frame, "axis" (n, 3) unit axes in frame i.
    """

    def __init__(self, chain):
        mass = np.asarray(chain["mass"], dtype=float)
        a, b = np.asarray(chain["a"], dtype=float), np.asarray(chain["b"], dtype=float)
        inertia = np.asarray(chain["inertia"], dtype=float)
        axis = np.asarray(chain["axis"], dtype=float)
        self.n = n = len(mass) - 1

        s = sp.Matrix(sp.symbols("s1:4"))
        phi = sp.Matrix(sp.symbols("phi1:4"))
        theta = sp.Matrix(sp.symbols(f"theta1:{n + 1}"))
        q = sp.Matrix.vstack(s, phi, theta)
        qd = sp.Matrix(sp.symbols(f"qd1:{n + 7}"))

        def ddt(expr):
            """Total time derivative of an expression in q (qdot = qd)."""
            return expr.jacobian(q) * qd

        reul = _rot([1, 0, 0], phi[0]) * _rot([0, 1, 0], phi[1]) * _rot([0, 0, 1], phi[2])
        w_body = _vee(reul.T * ddt(reul.reshape(9, 1)).reshape(3, 3))   # w^B = E_B(phi) phidot

        # Kinetic energy; positions are relative to r_0, in the base frame, then rotated by Reul.
        T = sp.Rational(1, 2) * mass[0] * (qd[:3, 0].T * qd[:3, 0])[0]
        T += sp.Rational(1, 2) * (w_body.T * _num(inertia[0]) * w_body)[0]
        rot, pos, w = sp.eye(3), _num(b[0]), w_body       # R_0^T R_i, R_0^T (p_i - r_0); w_i in frame i
        for i in range(1, n + 1):
            k = _num(axis[i - 1])
            rot_j = _rot(k, theta[i - 1])
            rot = rot * rot_j
            w = rot_j.T * w + k * qd[5 + i]
            com = pos + rot * _num(a[i])
            v = qd[:3, 0] + ddt(reul * com)
            T += sp.Rational(1, 2) * (mass[i] * (v.T * v)[0] + (w.T * _num(inertia[i]) * w)[0])
            pos = com + rot * _num(b[i])

        # Only phi = 0 is ever evaluated and the equations of motion there need T and dT/dphi at
        # phi = 0 only, so the first-order expansion of T in phi gives exactly the same M_L, b_L.
        at0 = {p: 0 for p in phi}
        T = T.xreplace(at0) + sum(p * T.diff(p).xreplace(at0) for p in phi)

        dT_dqd = sp.Matrix([T]).jacobian(qd).T
        m_l = dT_dqd.jacobian(qd).xreplace(at0)
        b_l = (dT_dqd.jacobian(q) * qd - sp.Matrix([T]).jacobian(q).T).xreplace(at0)
        args = [list(theta), list(qd)]
        self._f = sp.lambdify(args, [m_l, b_l], modules="numpy", cse=True)
        self._T = sp.lambdify(args, T.xreplace(at0), modules="numpy", cse=True)

        # dK/dphi_k at phi = 0 for K = E_B^{-1} Reul^T, where E_B(0) = Reul(0) = E_3.
        e_b = w_body.jacobian(qd[3:6])
        self._dk = np.array([np.array((reul.diff(p).T - e_b.diff(p)).xreplace(at0), dtype=float)
                             for p in phi])

    def _velocities(self, qb, theta, nu):
        """(R_0, A, qdot) at phi = 0 with R_ref = R_0."""
        qb = np.asarray(qb, dtype=float)
        att = qb[3:7] / np.linalg.norm(qb[3:7])
        r0 = quat_to_rot(att)
        a_map = np.eye(6 + self.n)
        a_map[:3, :3] = a_map[3:6, 3:6] = r0.T
        return r0, a_map, a_map @ np.asarray(nu, dtype=float)

    def dynamics(self, qb, theta, nu):
        """(H, c) in MODEL.md coordinates; qb = (r0, eta, eps), the quaternion is normalized."""
        r0, a_map, qd = self._velocities(qb, theta, nu)
        m_l, b_l = self._f(list(theta), list(qd))
        m_l, b_l = np.asarray(m_l, dtype=float), np.asarray(b_l, dtype=float).ravel()
        phid = qd[3:6]
        da_nu = np.zeros(6 + self.n)
        da_nu[3:6] = np.einsum("k,kij->ij", phid, self._dk) @ phid   # dK/dt R_0^T w_b, R_0^T w_b = phidot
        return a_map.T @ m_l @ a_map, a_map.T @ (m_l @ da_nu + b_l)

    def kinetic_energy(self, qb, theta, nu):
        """Kinetic energy T evaluated directly from the symbolic T(q, qdot)."""
        _, _, qd = self._velocities(qb, theta, nu)
        return float(self._T(list(theta), list(qd)))
