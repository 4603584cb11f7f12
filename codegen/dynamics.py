"""Free-floating base + arm on CasADi SX: kinematics, H and c (Eq. 5), momentum (Eq. 1), base-attitude
sub-dynamics (Eq. 21-24), the base response to joint accelerations and forward dynamics.

Coordinates (MODEL.md): qb = (r0, eta, eps), theta (n), nu = (v_b, w_b, dtheta) with v_b and w_b in the
inertial frame, [0; tau] = H dnu + c. The parameters of the last body enter through h (10, see
`codegen.spec.PARAMETER_NAMES`); every other body is a constant of the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from codegen.linalg import ldl_solve
from codegen.spatial import axis_rotation, quaternion_rate, quaternion_to_rotation, skew
from codegen.spec import INERTIA_ENTRIES, ModelSpec


@dataclass(frozen=True)
class Symbols:
    """The symbolic inputs shared by every generated function."""

    qb: ca.SX      # (7,)  r0 (m), eta, eps
    theta: ca.SX   # (n,)  rad
    nu: ca.SX      # (6+n,) v_b (m/s), w_b (rad/s), dtheta (rad/s)
    dnu: ca.SX     # (6+n,) time derivative of nu
    h: ca.SX       # (10,) unknown-body parameters

    @staticmethod
    def make(n: int) -> "Symbols":
        return Symbols(ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n),
                       ca.SX.sym("dnu", 6 + n), ca.SX.sym("h", 10))

    @property
    def state(self) -> ca.SX:
        """x = (qb, theta, nu), the argument of the time derivatives."""
        return ca.vertcat(self.qb, self.theta, self.nu)

    @property
    def state_rate(self) -> ca.SX:
        """dx/dt = (v_b, d(eta, eps)/dt, dtheta, dnu) along the motion."""
        n = self.theta.numel()
        v_b, w_b, dtheta = self.nu[0:3], self.nu[3:6], self.nu[6:6 + n]
        deta, deps = quaternion_rate(self.qb[3], self.qb[4:7], w_b)
        return ca.vertcat(v_b, deta, deps, dtheta, self.dnu)


def time_derivative(expr: ca.SX, sym: Symbols) -> ca.SX:
    """d expr / dt along (x, dx/dt), for an expression of (qb, theta, nu) of any shape."""
    rate = ca.jtimes(ca.vec(expr), sym.state, sym.state_rate)
    return ca.reshape(rate, expr.shape[0], expr.shape[1])


class Chain:
    """Kinematics of every body in the inertial frame, with the unknown body's parameters taken from h.

    Attributes, one entry per body i = 0..n: R (3x3), r (CoM), w (angular velocity), dr (CoM velocity),
    mass, inertia (about the CoM, inertial frame); per joint j = 1..n (list index j-1): p (position), dp
    (its velocity) and k (axis, inertial frame).
    """

    def __init__(self, spec: ModelSpec, sym: Symbols):
        n = spec.n
        self.n = n
        h = sym.h
        r0, eta, eps = sym.qb[0:3], sym.qb[3], sym.qb[4:7]
        v_b, w_b, dtheta = sym.nu[0:3], sym.nu[3:6], sym.nu[6:6 + n]
        self.mass, inertia_local, a = [], [], []
        for i, body in enumerate(spec.bodies):
            if i == n:
                self.mass.append(1 / h[0])
                a.append(h[1:4])
                inertia_local.append(_tensor(h[4:10]))
            else:
                self.mass.append(ca.SX(body.mass))
                a.append(ca.SX(ca.DM(body.a)))
                inertia_local.append(ca.SX(ca.DM(body.inertia)))
        self.R, self.r, self.w, self.dr = [quaternion_to_rotation(eta, eps)], [r0], [w_b], [v_b]
        self.p, self.dp, self.k = [], [], []
        for i in range(1, n + 1):
            parent = spec.bodies[i - 1]
            lever = ca.mtimes(self.R[i - 1], ca.DM(parent.b))
            p_i = self.r[i - 1] + lever
            dp_i = self.dr[i - 1] + ca.cross(self.w[i - 1], lever)
            k_i = ca.mtimes(self.R[i - 1], ca.DM(spec.bodies[i].axis))
            R_i = ca.mtimes(self.R[i - 1], axis_rotation(spec.bodies[i].axis, sym.theta[i - 1]))
            w_i = self.w[i - 1] + k_i * dtheta[i - 1]
            offset = ca.mtimes(R_i, a[i])
            self.p.append(p_i)
            self.dp.append(dp_i)
            self.k.append(k_i)
            self.R.append(R_i)
            self.w.append(w_i)
            self.r.append(p_i + offset)
            self.dr.append(dp_i + ca.cross(w_i, offset))
        self.inertia = [ca.mtimes([R, I, R.T]) for R, I in zip(self.R, inertia_local)]


def mass_matrix(chain: Chain) -> ca.SX:
    """H of Eq. (5) by composite bodies (CRBA in the inertial frame).

    Subtree j (bodies j..n, reference point o_j = p_j, o_0 = r_0) has mass M_j, first moment
    h_j = sum m_i (r_i - o_j) and inertia Ibar_j = sum I_i + m_i S(r_i - o_j), S(d) = (d.d) E - d d^T,
    accumulated from the tip. A unit rate of joint j gives the subtree the linear momentum
    f_j = k_j x h_j and the angular momentum g_j = Ibar_j k_j about p_j, hence
    H_vv = M_0 E, H_vw = -[h_0 x], H_ww = Ibar_0, H_vtheta[:, j] = f_j,
    H_wtheta[:, j] = g_j + (p_j - r_0) x f_j, H_thetatheta[i, j] = k_i . (g_j + (p_j - p_i) x f_j), i <= j.
    """
    n = chain.n
    origins = [chain.r[0]] + chain.p
    mass, first, inertia = [None] * (n + 1), [None] * (n + 1), [None] * (n + 1)
    for j in range(n, -1, -1):
        d = chain.r[j] - origins[j]
        mass[j] = chain.mass[j]
        first[j] = chain.mass[j] * d
        inertia[j] = chain.inertia[j] + chain.mass[j] * _parallel_axis(d)
        if j < n:
            shift = origins[j + 1] - origins[j]
            mass[j] = mass[j] + mass[j + 1]
            first[j] = first[j] + first[j + 1] + mass[j + 1] * shift
            cross_terms = 2 * ca.dot(first[j + 1], shift) * ca.SX.eye(3) \
                - ca.mtimes(first[j + 1], shift.T) - ca.mtimes(shift, first[j + 1].T)
            inertia[j] = inertia[j] + inertia[j + 1] + _symmetric(cross_terms) + mass[j + 1] * _parallel_axis(shift)
    H = ca.SX(6 + n, 6 + n)
    H[0:3, 0:3] = mass[0] * ca.SX.eye(3)
    H[0:3, 3:6] = -skew(first[0])
    H[3:6, 0:3] = H[0:3, 3:6].T
    H[3:6, 3:6] = _symmetric(inertia[0])
    for j in range(1, n + 1):
        f = ca.cross(chain.k[j - 1], first[j])
        g = ca.mtimes(inertia[j], chain.k[j - 1])
        col = 5 + j
        H[0:3, col] = f
        H[3:6, col] = g + ca.cross(origins[j] - chain.r[0], f)
        for i in range(1, j + 1):
            H[5 + i, col] = ca.dot(chain.k[i - 1], g + ca.cross(origins[j] - origins[i], f))
    return _symmetric(H)


def _parallel_axis(d: ca.SX) -> ca.SX:
    """S(d) = (d.d) E - d d^T, the inertia of a unit point mass at offset d."""
    return _symmetric(ca.dot(d, d) * ca.SX.eye(3) - ca.mtimes(d, d.T))


def bias_forces(chain: Chain, sym: Symbols) -> ca.SX:
    """c of Eq. (5): the generalized forces when dnu = 0, by a Newton-Euler pass.

    Outward: bias accelerations of every CoM and body (dnu = 0), using dk_j/dt = w_{j-1} x k_j.
    Inward: body wrenches F_i = m_i a_i and N_i = I_i alpha_i + w_i x I_i w_i, summed from the tip;
    joint j gets k_j . (moment about p_j), the base gets the force and the moment about r_0.
    """
    n = chain.n
    dtheta = sym.nu[6:6 + n]
    alpha, acc = [ca.SX.zeros(3)], [ca.SX.zeros(3)]
    for i in range(1, n + 1):
        w_prev = chain.w[i - 1]
        lever_parent = chain.p[i - 1] - chain.r[i - 1]
        acc_joint = acc[i - 1] + ca.cross(alpha[i - 1], lever_parent) + ca.cross(w_prev, ca.cross(w_prev, lever_parent))
        alpha.append(alpha[i - 1] + ca.cross(w_prev, chain.k[i - 1] * dtheta[i - 1]))
        lever = chain.r[i] - chain.p[i - 1]
        acc.append(acc_joint + ca.cross(alpha[i], lever) + ca.cross(chain.w[i], ca.cross(chain.w[i], lever)))
    force, moment = ca.SX.zeros(3), ca.SX.zeros(3)   # about the current joint, summed from the tip
    tau = [None] * n
    for i in range(n, -1, -1):
        F_i = chain.mass[i] * acc[i]
        N_i = ca.mtimes(chain.inertia[i], alpha[i]) + ca.cross(chain.w[i], ca.mtimes(chain.inertia[i], chain.w[i]))
        origin = chain.p[i - 1] if i > 0 else chain.r[0]
        if i < n:   # move the outer sum from joint i+1 to this body's reference point
            moment = moment + ca.cross(chain.p[i] - origin, force)
        force = force + F_i
        moment = moment + N_i + ca.cross(chain.r[i] - origin, F_i)
        if i > 0:
            tau[i - 1] = ca.dot(chain.k[i - 1], moment)
    return ca.vertcat(force, moment, *tau)


def momentum(chain: Chain) -> tuple[ca.SX, ca.SX]:
    """P = sum m_i dr_i and L = sum (I_i w_i + r_i x m_i dr_i) about the inertial origin (Eq. 1)."""
    P, L = ca.SX.zeros(3), ca.SX.zeros(3)
    for i in range(chain.n + 1):
        P = P + chain.mass[i] * chain.dr[i]
        L = L + ca.mtimes(chain.inertia[i], chain.w[i]) + ca.cross(chain.r[i], chain.mass[i] * chain.dr[i])
    return P, L


def attitude_dynamics(H: ca.SX, c: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Hbo, Hbmo, cbo of Eq. (24): the base-attitude sub-dynamics 0 = Hbo dw_b + Hbmo ddtheta + cbo (Eq. 23)."""
    M = H[0, 0]
    H_vw, J_Tw = H[0:3, 3:6], H[0:3, 6:]
    Hbo = H[3:6, 3:6] - ca.mtimes(H_vw.T, H_vw) / M
    Hbmo = H[3:6, 6:] - ca.mtimes(H_vw.T, J_Tw) / M
    cbo = c[3:6] - ca.mtimes(H_vw.T, c[0:3]) / M
    return _symmetric(Hbo), Hbmo, cbo


def base_response(H: ca.SX, c: ca.SX, ddtheta: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Base acceleration for commanded joint accelerations (Eq. 21-23) and the joint torques that make them.

    dw_b solves Eq. (23), dv_b follows from Eq. (22a); returns dnu = (dv_b, dw_b, ddtheta) and
    tau = rows 7.. of H dnu + c.
    """
    Hbo, Hbmo, cbo = attitude_dynamics(H, c)
    dw = ldl_solve(Hbo, -(ca.mtimes(Hbmo, ddtheta) + cbo))
    dv = -(ca.mtimes(H[0:3, 3:6], dw) + ca.mtimes(H[0:3, 6:], ddtheta) + c[0:3]) / H[0, 0]
    dnu = ca.vertcat(dv, dw, ddtheta)
    return dnu, (ca.mtimes(H, dnu) + c)[6:]


def forward_dynamics(H: ca.SX, c: ca.SX, tau: ca.SX) -> ca.SX:
    """dnu = H^-1 ([0; tau] - c): the free-floating response to joint torques (zero external wrench)."""
    return ldl_solve(H, ca.vertcat(ca.SX.zeros(6), tau) - c)


def _tensor(entries: ca.SX) -> ca.SX:
    """Symmetric 3x3 tensor from (xx, xy, xz, yy, yz, zz)."""
    T = ca.SX(3, 3)
    for value, (r, c) in zip(ca.vertsplit(entries), INERTIA_ENTRIES):
        T[r, c] = T[c, r] = value
    return T


def _symmetric(A: ca.SX) -> ca.SX:
    """A with its lower triangle replaced by its upper one (the same SX nodes, so exactly symmetric)."""
    out = ca.SX(A.shape[0], A.shape[1])
    for row in range(A.shape[0]):
        for col in range(row, A.shape[1]):
            out[row, col] = out[col, row] = A[row, col]
    return out
