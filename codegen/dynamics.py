"""Free-floating base + arm on CasADi SX: kinematics in the inertial frame (`Chain`: momentum, identification),
H and c (Eq. 5) by CRBA and RNEA in body frames (`BodyFrames`), momentum (Eq. 1), base-attitude sub-dynamics
(Eq. 21-24), the base response to joint accelerations (O(n), from the base's rows of Eq. 5) and forward
dynamics.

Coordinates (docs/conventions.md): qb = (r0, eta, eps), theta (n), nu = (v_b, w_b, dtheta) with v_b and w_b in
the inertial frame, [0; tau] = H dnu + c. The parameters of the last body enter through h (10, see
`codegen.spec.PARAMETER_NAMES`); every other body is a constant of the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from spacecl.codegen.linalg import ldl_solve
from spacecl.codegen.spatial import axis_rotation, in_parent, joint_rotation, quaternion_rate, quaternion_to_rotation, skew
from spacecl.codegen.spec import INERTIA_ENTRIES, ModelSpec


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


class Chain:
    """Kinematics of every body in the inertial frame, with the unknown body's parameters taken from h.

    R_i = R_{i-1} R_fixed,i Rot(k_i, theta_i) (R_fixed,i: joint i's fixed rotation, `Body.rotation`, often E).
    Attributes, one entry per body i = 0..n: R (3x3), r (CoM), w (angular velocity), dr (CoM velocity),
    mass, inertia (about the CoM, inertial frame), inertia_body (the same in body i's frame), offset
    (r_i - p_i = R_i a_i, zero for the base), and for the links (None for the base) axis (`Body.axis`) and
    fixed (`Body.rotation`, None when aligned); per joint j = 1..n (list index j-1): p (position), dp (its
    velocity), k (axis, inertial frame) and lever (p_j - r_{j-1} = R_{j-1} b_{j-1}).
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
        self.p, self.dp, self.k, self.lever, self.offset = [], [], [], [], [ca.SX.zeros(3)]
        self.axis = [None] + [body.axis for body in spec.bodies[1:]]
        self.fixed = [None] + [body.rotation for body in spec.bodies[1:]]
        for i in range(1, n + 1):
            parent = spec.bodies[i - 1]
            lever = ca.mtimes(self.R[i - 1], ca.DM(parent.b))
            p_i = self.r[i - 1] + lever
            dp_i = self.dr[i - 1] + ca.cross(self.w[i - 1], lever)
            body = spec.bodies[i]
            k_i = ca.mtimes(self.R[i - 1], in_parent(body.rotation, ca.DM(body.axis)))
            R_i = ca.mtimes(self.R[i - 1], in_parent(body.rotation, axis_rotation(body.axis, sym.theta[i - 1])))
            w_i = self.w[i - 1] + k_i * dtheta[i - 1]
            offset = ca.mtimes(R_i, a[i])
            self.p.append(p_i)
            self.dp.append(dp_i)
            self.k.append(k_i)
            self.lever.append(lever)
            self.offset.append(offset)
            self.R.append(R_i)
            self.w.append(w_i)
            self.r.append(p_i + offset)
            self.dr.append(dp_i + ca.cross(w_i, offset))
        self.inertia_body = inertia_local
        self.inertia = [ca.mtimes([R, I, R.T]) for R, I in zip(self.R, inertia_local)]


class BodyFrames:
    """The chain in body-fixed frames, for H (composite bodies) and c (recursive Newton-Euler).

    Frame 0 sits at the base CoM r_0 with the base's axes; frame i (1..n) at joint i (p_i) with body i's axes.
    Per joint i (list index i-1): rotation[i] = R_fixed,i Rot(k_i, theta_i) maps frame-i vectors to frame i-1, and
    offset[i] is the origin p_i in frame i-1 (b_0 for i = 1, a_{i-1} + b_{i-1} after). Per body i: mass m_i,
    first moment m_i a_i and inertia J_i = I_i + m_i S(a_i) about the frame origin, in the frame (body 0:
    m_0, 0, I_0); the unknown body's come from h. Only R_0 depends on the attitude: the recursions run in
    the body frames, and R_0 maps the base's rows of H and c to the inertial frame at the end.
    """

    def __init__(self, spec: ModelSpec, sym: Symbols):
        n = spec.n
        self.n = n
        self.R0 = quaternion_to_rotation(sym.qb[3], sym.qb[4:7])
        self.axis = [None] + [ca.DM(body.axis) for body in spec.bodies[1:]]
        self.joints = [None] + [(tuple(float(v) for v in body.axis), body.rotation, theta)
                                for body, theta in zip(spec.bodies[1:], ca.vertsplit(sym.theta))]
        self.rotation = [None] + [in_parent(body.rotation, joint_rotation(body.axis, theta))
                                  for body, theta in zip(spec.bodies[1:], ca.vertsplit(sym.theta))]
        self.offset = [None, ca.DM(spec.bodies[0].b)] + [
            ca.DM(spec.bodies[i - 1].a) + ca.DM(spec.bodies[i - 1].b) for i in range(2, n + 1)]
        self.mass, self.first, self.inertia = [ca.SX(spec.bodies[0].mass)], [ca.SX.zeros(3)], \
            [ca.SX(ca.DM(spec.bodies[0].inertia))]
        for i in range(1, n + 1):
            body = spec.bodies[i]
            if i == n:
                mass, a, inertia = 1 / sym.h[0], sym.h[1:4], _tensor(sym.h[4:10])
            else:
                mass, a, inertia = ca.SX(body.mass), ca.SX(ca.DM(body.a)), ca.SX(ca.DM(body.inertia))
            self.mass.append(mass)
            self.first.append(mass * a)
            self.inertia.append(_symmetric(inertia + mass * _parallel_axis(a)))

    def inertia_to_parent(self, i: int, J: ca.SX) -> ca.SX:
        """A symmetric J in frame i -> rotation[i] J rotation[i]^T in frame i-1 (upper triangle computed, mirrored).

        About a coordinate axis +-e_a, Rot turns the plane (p, q) = (a+1, a+2) mod 3 by +-theta, and its 2x2 block
        is rotated as rows then columns, its second diagonal entry from the trace (X_qq = J_pp + J_qq - X_pp); any
        other axis, or a joint with a fixed rotation, by the matrix product.
        """
        axis, fixed, theta = self.joints[i]
        if fixed is not None or sorted(abs(v) for v in axis) != [0.0, 0.0, 1.0]:
            return _symmetric(ca.mtimes([self.rotation[i], J, self.rotation[i].T]))
        a = next(k for k, v in enumerate(axis) if v != 0.0)
        p, q = (a + 1) % 3, (a + 2) % 3
        c, s = ca.cos(theta), axis[a] * ca.sin(theta)
        X = ca.SX(3, 3)
        row_pp, row_pq = c * J[p, p] - s * J[p, q], c * J[p, q] - s * J[q, q]
        X[p, p] = c * row_pp - s * row_pq
        X[p, q] = X[q, p] = s * row_pp + c * row_pq
        X[q, q] = J[p, p] + J[q, q] - X[p, p]
        X[p, a] = X[a, p] = c * J[p, a] - s * J[q, a]
        X[q, a] = X[a, q] = s * J[p, a] + c * J[q, a]
        X[a, a] = J[a, a]
        return X

    def to_parent(self, i: int, force: ca.SX, moment: ca.SX) -> tuple[ca.SX, ca.SX]:
        """A wrench (force, moment about p_i) in frame i -> the same wrench in frame i-1, moment about its origin."""
        force = ca.mtimes(self.rotation[i], force)
        return force, ca.mtimes(self.rotation[i], moment) + ca.cross(self.offset[i], force)


def composite_bodies(frames: BodyFrames) -> tuple[list, list, list]:
    """Composite j (bodies j..n) about origin j in frame j, j = 0..n: its mass M_j, first moment c_j and inertia
    Jbar_j, accumulated from the tip: a child's c and Jbar rotated into the parent and shifted by the offset d,
    g = c + M d and Jbar + M S(d) + 2 (d.c) E - d c^T - c d^T, written Jbar + (d.(c + g)) E - d g^T - c d^T. Composite
    0 is the whole system about the base CoM.
    """
    mass, first, inertia = list(frames.mass), list(frames.first), list(frames.inertia)
    for j in range(frames.n, 0, -1):
        rot, d = frames.rotation[j], frames.offset[j]
        c = ca.mtimes(rot, first[j])
        g = c + mass[j] * d
        shift = ca.dot(d, c + g) * ca.SX.eye(3) - ca.mtimes(d, g.T) - ca.mtimes(c, d.T)
        inertia[j - 1] = _symmetric(inertia[j - 1] + frames.inertia_to_parent(j, inertia[j]) + shift)
        first[j - 1] = first[j - 1] + g
        mass[j - 1] = mass[j - 1] + mass[j]
    return mass, first, inertia


def _base_block(R0: ca.SX, mass: ca.SX, first: ca.SX, inertia: ca.SX) -> ca.SX:
    """The base block H[0:6, 0:6] from composite 0 (M_0, c_0, Jbar_0): M_0 E, -[R_0 c_0 x] and R_0 Jbar_0 R_0^T."""
    Hb = ca.SX(6, 6)
    Hb[0:3, 0:3] = mass * ca.SX.eye(3)
    Hb[0:3, 3:6] = -skew(ca.mtimes(R0, first))
    Hb[3:6, 0:3] = Hb[0:3, 3:6].T
    Hb[3:6, 3:6] = ca.mtimes([R0, inertia, R0.T])
    return Hb


def mass_matrix(frames: BodyFrames) -> ca.SX:
    """H of Eq. (5) by composite rigid bodies (CRBA) in the body frames.

    The composites (M_j, c_j, Jbar_j) of `composite_bodies`. A unit rate of joint j gives composite j the momentum
    (f_j, g_j) = (k_j x c_j, Jbar_j k_j) about p_j; carried down the chain as a wrench it gives H[i, j] = k_i . g
    in frame i (i <= j) and, in frame 0, the base column (R_0 f, R_0 g). The base block is M_0 E,
    -[R_0 c_0 x] and R_0 Jbar_0 R_0^T.
    """
    n, R0 = frames.n, frames.R0
    mass, first, inertia = composite_bodies(frames)
    H = ca.SX(6 + n, 6 + n)
    H[0:6, 0:6] = _base_block(R0, mass[0], first[0], inertia[0])
    for j in range(1, n + 1):
        k = frames.axis[j]
        force, moment = ca.cross(k, first[j]), ca.mtimes(inertia[j], k)
        for i in range(j, 0, -1):
            H[5 + i, 5 + j] = ca.dot(frames.axis[i], moment)
            force, moment = frames.to_parent(i, force, moment)
        H[0:3, 5 + j] = ca.mtimes(R0, force)
        H[3:6, 5 + j] = ca.mtimes(R0, moment)
    return _symmetric(H)


def bias_forces(frames: BodyFrames, sym: Symbols) -> ca.SX:
    """c of Eq. (5): the generalized forces when dnu = 0, by the recursive Newton-Euler algorithm (RNEA).

    c does not depend on v_b (a uniform velocity added to every body changes neither H nor the forces), so
    the pass runs with v_b = 0: base angular velocity w_0 = R_0^T w_b and zero acceleration at the base CoM.
    Outward, in frame i at p_i: w_i = Rot^T w_{i-1} + k_i dtheta_i, alpha_i = Rot^T alpha_{i-1} + (Rot^T w_{i-1}) x
    k_i dtheta_i, and the acceleration of the origin p_i (fixed in body i-1) a_i = Rot^T (a_{i-1} + alpha_{i-1} x d_i
    + w_{i-1} x (w_{i-1} x d_i)). Body wrench about p_i: force m a + alpha x c + w x (w x c), moment J alpha +
    w x J w + c x a. Inward: joint i gets k_i . moment, the parent the wrench carried to its origin; the base's
    sum, rotated by R_0, is the force and the moment about r_0 in the inertial frame.
    """
    force, moment, tau = _newton_euler(frames, sym)
    return ca.vertcat(ca.mtimes(frames.R0, force), ca.mtimes(frames.R0, moment), *tau)


def _newton_euler(frames: BodyFrames, sym: Symbols, ddtheta: ca.SX | None = None) -> tuple[ca.SX, ca.SX, list]:
    """The RNEA passes of `bias_forces` with the base acceleration zero: the base wrench (force, moment about the
    base CoM) in frame 0 and the joint torques (a Function without them drops their operations). With `ddtheta` the
    joint accelerations enter: alpha_i gains k_i ddtheta_i (a_i follows from the parent's alpha as before), and the base
    wrench is then (H_bm ddtheta + c_b) in frame 0, the torques H_mm ddtheta + c_m.
    """
    n, R0 = frames.n, frames.R0
    dtheta = sym.nu[6:6 + n]
    w, alpha, acc = [ca.mtimes(R0.T, sym.nu[3:6])], [ca.SX.zeros(3)], [ca.SX.zeros(3)]
    for i in range(1, n + 1):
        rot, d = frames.rotation[i], frames.offset[i]
        joint_rate = frames.axis[i] * dtheta[i - 1]
        w_carried = ca.mtimes(rot.T, w[i - 1])
        alpha_i = ca.mtimes(rot.T, alpha[i - 1]) + ca.cross(w_carried, joint_rate)
        if ddtheta is not None:
            alpha_i = alpha_i + frames.axis[i] * ddtheta[i - 1]
        acc.append(ca.mtimes(rot.T, acc[i - 1] + ca.cross(alpha[i - 1], d) + ca.cross(w[i - 1], ca.cross(w[i - 1], d))))
        w.append(w_carried + joint_rate)
        alpha.append(alpha_i)
    force, moment = ca.SX.zeros(3), ca.SX.zeros(3)
    tau = [None] * n
    for i in range(n, -1, -1):
        m, c, J = frames.mass[i], frames.first[i], frames.inertia[i]
        force = force + m * acc[i] + ca.cross(alpha[i], c) + ca.cross(w[i], ca.cross(w[i], c))
        moment = moment + ca.mtimes(J, alpha[i]) + ca.cross(w[i], ca.mtimes(J, w[i])) + ca.cross(c, acc[i])
        if i > 0:
            tau[i - 1] = ca.dot(frames.axis[i], moment)
            force, moment = frames.to_parent(i, force, moment)
    return force, moment, tau


def base_acceleration(frames: BodyFrames, sym: Symbols, ddtheta: ca.SX) -> ca.SX:
    """dnu = (dv_b, dw_b, ddtheta) for commanded joint accelerations (Eq. 21-23) in O(n), from the base's rows alone.

    The base rows of [0; tau] = H dnu + c are H_b (dv_b; dw_b) + F = 0 with F = H_bm ddtheta + c_b: F = (R_0 f, R_0 g),
    (f, g) the base wrench in frame 0 of the Newton-Euler pass of `bias_forces` run with the base acceleration zero and
    the joint accelerations in (alpha_i = Rot^T alpha_{i-1} + w_i x k_i dtheta_i + k_i ddtheta_i, a_i as there). H_b
    is the base block of `mass_matrix` from composite 0 of `composite_bodies` (M, c, Jbar about the base CoM, frame 0):
    M E, H_vw = -[R_0 c x], H_ww = R_0 Jbar R_0^T. The rows are solved in frame 0: R_0 = s Q with Q a rotation and
    s = eta^2 + eps.eps (1 for a unit quaternion; the plant's RK4 stages are not unit, and there dnu is the same
    function of q as Eq. (22a)-(24) on the full H and c). With dv_b = R_0 y and dw_b = R_0 z / s the rows read
    M y - c x z = -f and c x y + Jbar z = -g / s, so that

        Hbo_0 z = c x f / M - g / s,   Hbo_0 = Jbar - (|c|^2 E - c c^T) / M,   y = (c x z - f) / M,

    Hbo_0 being Hbo of Eq. (24) in frame 0 (the system's inertia about its CoM): positive definite.
    """
    mass, first, inertia = composite_bodies(frames)
    force, moment, _ = _newton_euler(frames, sym, ddtheta)
    eta, eps = sym.qb[3], sym.qb[4:7]
    scale = eta**2 + ca.dot(eps, eps)
    M, c = mass[0], first[0]
    u = c / M
    Hbo = _symmetric(inertia[0] - (ca.dot(c, u) * ca.SX.eye(3) - ca.mtimes(c, u.T)))
    z = ldl_solve(Hbo, ca.cross(u, force) - moment / scale)
    y = (ca.cross(c, z) - force) / M
    return ca.vertcat(ca.mtimes(frames.R0, y), ca.mtimes(frames.R0, z) / scale, ddtheta)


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


def base_response(frames: BodyFrames, sym: Symbols, H: ca.SX, c: ca.SX, ddtheta: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Base acceleration for commanded joint accelerations (Eq. 21-23) and the joint torques that make them.

    dnu = (dv_b, dw_b, ddtheta) of `base_acceleration` (dw_b solves Eq. 23, dv_b follows from Eq. 22a; the base's
    rows only, O(n)) and tau = rows 7.. of H dnu + c.
    """
    dnu = base_acceleration(frames, sym, ddtheta)
    return dnu, (ca.mtimes(H, dnu) + c)[6:]


def torque_drive(tau: ca.SX, effort: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(tau, tau clipped at the effort limits): sign(tau_i) effort_i where |tau_i| > effort_i, else tau_i (an
    infinite effort no clip; a NaN torque stays NaN, as numpy's clip keeps it, where fmin/fmax would make it
    -effort_i)."""
    return tau, ca.if_else(ca.fabs(tau) > effort, ca.sign(tau) * effort, tau)


def forward_dynamics(H: ca.SX, c: ca.SX, tau: ca.SX) -> ca.SX:
    """dnu = H^-1 ([0; tau] - c): the free-floating response to joint torques (zero external wrench)."""
    return ldl_solve(H, ca.vertcat(ca.SX.zeros(6), tau) - c)


def _parallel_axis(d: ca.SX) -> ca.SX:
    """S(d) = (d.d) E - d d^T, the inertia of a unit point mass at offset d."""
    return _symmetric(ca.dot(d, d) * ca.SX.eye(3) - ca.mtimes(d, d.T))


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
