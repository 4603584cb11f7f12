"""The momentum-based identification model, linear in h (Eq. 2, 3 and 6 of the paper).

With zero total linear momentum P, split every sum of Eq. (1) into the known bodies (subscript k) and the
unknown last body n. P = 0 gives m_n dr_n = -P_k, so with dr_n = dp_n + w_n x R_n a_n:

    (1/m_n) P_k + [w_n x] R_n a_n = -dp_n                                   (linear rows)
    L_k - p_n x P_k + [P_k x] R_n a_n + R_n W(R_n^T w_n) I_n = L              (angular rows)

where W(w) I = I w for the six entries of the inertia tensor. Hence y = [-dp_n; p_n x P_k - L_k] and
Phi h - y = [0; L], constant along every motion with P = 0 (the angular momentum L may be nonzero).
z = dy/dt and Psi = dPhi/dt (Eq. 3) then satisfy z = Psi h* exactly: they take accelerations, never h.

Reduced rows, for any P. Split the system into the known bodies 0..n-1 (mass M_k, CoM r_k, velocity dr_k)
and the unknown body n (mass m, CoM r_n = p_n + R_n a). With d = r_n - r_k and mu = M_k m / (M_k + m), the
angular momentum about the system CoM is L_c = L_k^cm + I_n w_n + mu d x dd, where
L_k^cm = sum_{i<n} I_i w_i + m_i (r_i - r_k) x (dr_i - dr_k); L_c = L - r_c x P is constant along every
free motion and equals L when P = 0. With e = p_n - r_k, de = dp_n - dr_k and d = e + R_n a this is linear
in hr = [mu, c = mu a, J = I + mu (|a|^2 E - a a^T)] (kg, kg m, kg m^2):

    L_c = L_k^cm + mu (e x de) + ([e x][w_n x] R_n - [de x] R_n) c + R_n W(R_n^T w_n) J

so yr = -L_k^cm and Psir = [e x de, [e x][w_n x] R_n - [de x] R_n, R_n W(R_n^T w_n)] give Psir hr* - yr = L_c.
Only relative positions and velocities enter: yr and Psir are built with r0 = 0 and v_b = 0 substituted,
so they do not depend on them at all. hr <-> h: 1/m = 1/mu - 1/M_k, a = c/mu, I = J - (|c|^2 E - c c^T)/mu.

Sensitivities: d(y, vec Phi)/de and d(yr, vec Psir)/de at e = 0 for the measurement errors
e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta) (12 + 2n), where dphi is a small base-frame rotation of the
attitude, q_measured = q (x) (1, dphi/2), i.e. R_measured = R0 (E + [dphi x]) to first order.
"""

from __future__ import annotations

import casadi as ca

from spacecl.codegen.dynamics import Chain, Symbols, _parallel_axis, _tensor
from spacecl.codegen.layout import COM_SCALE_FLOOR
from spacecl.codegen.spatial import joint_rotation, skew
from spacecl.codegen.spec import INERTIA_ENTRIES, ModelSpec

REDUCED_PARAMETER_NAMES = ("mu", "c_x", "c_y", "c_z", "J_xx", "J_xy", "J_xz", "J_yy", "J_yz", "J_zz")
REDUCED_PARAMETER_UNITS = ("kg", "kg m", "kg m", "kg m") + ("kg m^2",) * 6


def momentum_regressor(chain: Chain) -> tuple[ca.SX, ca.SX]:
    """y (6) and Phi (6x10) of Eq. (2) with Phi h* - y = [0; L]; uses no entry of h."""
    n = chain.n
    P_k, L_k = ca.SX.zeros(3), ca.SX.zeros(3)
    for i in range(n):
        P_k = P_k + chain.mass[i] * chain.dr[i]
        L_k = L_k + ca.mtimes(chain.inertia[i], chain.w[i]) + ca.cross(chain.r[i], chain.mass[i] * chain.dr[i])
    R_n, w_n, p_n = chain.R[n], chain.w[n], chain.p[n - 1]
    y = ca.vertcat(-chain.dp[n - 1], ca.cross(p_n, P_k) - L_k)
    linear = ca.horzcat(P_k, ca.mtimes(skew(w_n), R_n), ca.SX(3, 6))
    angular = ca.horzcat(ca.SX(3, 1), ca.mtimes(skew(P_k), R_n), ca.mtimes(R_n, _inertia_map(ca.mtimes(R_n.T, w_n))))
    return y, ca.vertcat(linear, angular)


def regressor(chain: Chain, sym: Symbols) -> tuple[ca.SX, ca.SX]:
    """z = dy/dt (6) and Psi = dPhi/dt (6x10) of Eq. (3), functions of (qb, theta, nu, dnu), in closed form.

    The time derivatives of `momentum_regressor`'s y and Phi from the link accelerations, outward in O(n): the
    values of forward-mode AD of y and Phi along dx/dt (`Symbols.state_rate`) to round-off (tests/reference/
    regressor_ad.py), in about half its SX instructions (paper6dof: 1,600 against 3,007). The base's rates are
    inertial (dR_0 = [w_b x] R_0, ddr_0 = dv_b, dw_0 = dw_b); per joint i, k_i is fixed in body i-1 and
    dR_i = [w_i x] R_i, so with the levers R_{i-1} b_{i-1} and offsets R_i a_i of `Chain`:

        dw_i = dw_{i-1} + w_{i-1} x k_i dtheta_i + k_i ddtheta_i,
        ddp_i = ddr_{i-1} + dw_{i-1} x lever_i + w_{i-1} x (w_{i-1} x lever_i),
        ddr_i = ddp_i + dw_i x offset_i + w_i x (w_i x offset_i).

    Over the known bodies dP_k = sum m_i ddr_i and dL_k = sum d(I_i w_i)/dt + r_i x m_i ddr_i, where
    d(I_i w_i)/dt = w_i x I_i w_i + I_i dw_i = R_i g_i with g_i = u_i x J_i u_i + J_i du_i in body i's frame
    (J_i its inertia there, u_i = R_i^T w_i, du_i = R_i^T dw_i: by u_i = G_i^T u_{i-1} + axis_i dtheta_i and
    du_i = G_i^T du_{i-1} + (G_i^T u_{i-1}) x axis_i dtheta_i + axis_i ddtheta_i, G_i = Rot(axis_i, theta_i),
    across a joint without a fixed rotation; the g_i summed inward across such joints, G_i g, and rotated once).
    Then, with A = [w_n x] R_n and W of `_inertia_map`,

        z = [-ddp_n; dp_n x P_k + p_n x dP_k - dL_k],
        Psi = [[dP_k, ([dw_n x] + [w_n x]^2) R_n, 0], [0, [dP_k x] R_n + [P_k x] A, A W(u_n) + R_n W(du_n)]].
    """
    n = chain.n
    dv_b, dw_b, ddtheta = sym.dnu[0:3], sym.dnu[3:6], sym.dnu[6:6 + n]
    dtheta = sym.nu[6:6 + n]
    w, R = chain.w, chain.R
    dw, ddr, ddp = [dw_b], [dv_b], []
    u, du = [ca.mtimes(R[0].T, w[0])], [ca.mtimes(R[0].T, dw_b)]
    rotation = [None] * (n + 1)      # G_i where the recursion ran
    for i in range(1, n + 1):
        k = chain.k[i - 1]
        dw.append(dw[i - 1] + ca.cross(w[i - 1], k * dtheta[i - 1]) + k * ddtheta[i - 1])
        ddp.append(ddr[i - 1] + _point_acceleration(w[i - 1], dw[i - 1], chain.lever[i - 1]))
        if i < n:
            ddr.append(ddp[i - 1] + _point_acceleration(w[i], dw[i], chain.offset[i]))
        if chain.fixed[i] is not None:       # R_i^T w_i is then cheaper than the recursion
            u.append(ca.mtimes(R[i].T, w[i]))
            du.append(ca.mtimes(R[i].T, dw[i]))
        else:
            rot, axis = joint_rotation(chain.axis[i], sym.theta[i - 1]), ca.DM(chain.axis[i])
            rotation[i] = rot
            carried = ca.mtimes(rot.T, u[i - 1])
            u.append(carried + axis * dtheta[i - 1])
            du.append(ca.mtimes(rot.T, du[i - 1]) + ca.cross(carried, axis * dtheta[i - 1]) + axis * ddtheta[i - 1])
    P_k, dP_k, dL_k, g = ca.SX.zeros(3), ca.SX.zeros(3), ca.SX.zeros(3), ca.SX.zeros(3)
    for i in range(n - 1, -1, -1):
        m, J = chain.mass[i], chain.inertia_body[i]
        P_k = P_k + m * chain.dr[i]
        dP_k = dP_k + m * ddr[i]
        dL_k = dL_k + ca.cross(chain.r[i], m * ddr[i])
        g = g + ca.cross(u[i], ca.mtimes(J, u[i])) + ca.mtimes(J, du[i])       # in body i's frame
        if rotation[i] is not None:
            g = ca.mtimes(rotation[i], g)
        else:
            dL_k, g = dL_k + ca.mtimes(R[i], g), ca.SX.zeros(3)
    R_n, w_n, p_n, dp_n = R[n], w[n], chain.p[n - 1], chain.dp[n - 1]
    A = _cross_columns(w_n, R_n)
    z = ca.vertcat(-ddp[n - 1], ca.cross(dp_n, P_k) + ca.cross(p_n, dP_k) - dL_k)
    linear = ca.horzcat(dP_k, ca.mtimes(_point_acceleration_map(w_n, dw[n]), R_n), ca.SX(3, 6))
    angular = ca.horzcat(ca.SX(3, 1), _cross_columns(dP_k, R_n) + _cross_columns(P_k, A),
                         ca.mtimes(A, _inertia_map(u[n])) + ca.mtimes(R_n, _inertia_map(du[n])))
    return z, ca.vertcat(linear, angular)


def _point_acceleration(w: ca.SX, dw: ca.SX, d: ca.SX) -> ca.SX:
    """dw x d + w x (w x d): the acceleration of a body's point at d from another of its points, relative to it
    (w x d is the velocity term `Chain` formed)."""
    return ca.cross(dw, d) + ca.cross(w, ca.cross(w, d))


def _point_acceleration_map(w: ca.SX, dw: ca.SX) -> ca.SX:
    """[dw x] + [w x]^2 = [dw x] + w w^T - |w|^2 E, the matrix of `_point_acceleration` in d."""
    ww = [[w[r] * w[c] for c in range(3)] for r in range(3)]
    return ca.vertcat(ca.horzcat(-(ww[1][1] + ww[2][2]), ww[0][1] - dw[2], ww[0][2] + dw[1]),
                      ca.horzcat(ww[0][1] + dw[2], -(ww[0][0] + ww[2][2]), ww[1][2] - dw[0]),
                      ca.horzcat(ww[0][2] - dw[1], ww[1][2] + dw[0], -(ww[0][0] + ww[1][1])))


def _cross_columns(v: ca.SX, M: ca.SX) -> ca.SX:
    """[v x] M, column by column."""
    return ca.horzcat(*(ca.cross(v, M[:, j]) for j in range(M.shape[1])))


def known_mass(spec: ModelSpec) -> float:
    """M_k (kg), the total mass of the known bodies 0..n-1."""
    return float(sum(body.mass for body in spec.bodies[:spec.n]))


def reduced_regressor(chain: Chain, sym: Symbols) -> tuple[ca.SX, ca.SX]:
    """yr = -L_k^cm (3) and Psir (3x10) with Psir hr* - yr = L_c (module docstring); no r0, v_b, h."""
    n = chain.n
    masses = chain.mass[:n]
    M_k = sum(masses[1:], masses[0])
    r_k = sum((m * r for m, r in zip(masses, chain.r)), ca.SX.zeros(3)) / M_k
    dr_k = sum((m * dr for m, dr in zip(masses, chain.dr)), ca.SX.zeros(3)) / M_k
    L_k = ca.SX.zeros(3)
    for i in range(n):
        L_k = L_k + ca.mtimes(chain.inertia[i], chain.w[i]) + masses[i] * ca.cross(chain.r[i] - r_k, chain.dr[i] - dr_k)
    e, de = chain.p[n - 1] - r_k, chain.dp[n - 1] - dr_k
    R_n, w_n = chain.R[n], chain.w[n]
    Psir = ca.horzcat(ca.cross(e, de),
                      ca.mtimes([skew(e), skew(w_n), R_n]) - ca.mtimes(skew(de), R_n),
                      ca.mtimes(R_n, _inertia_map(ca.mtimes(R_n.T, w_n))))
    absolute = ca.vertcat(sym.qb[0:3], sym.nu[0:3])   # r0, v_b: cancel in every relative quantity
    yr, Psir = ca.substitute([-L_k, Psir], [absolute], [ca.SX.zeros(6)])
    return yr, Psir


def reduced_parameters(h: ca.SX, known_mass: float) -> ca.SX:
    """hr = [mu, c, J] of h: mu = M_k m/(M_k + m) = 1/(1/m + 1/M_k), c = mu a, J = I + mu (|a|^2 E - a a^T)."""
    mu = 1 / (h[0] + 1 / known_mass)
    a = h[1:4]
    return ca.vertcat(mu, mu * a, _entries(_tensor(h[4:10]) + mu * _parallel_axis(a)))


def parameters_from_reduced(hr: ca.SX, known_mass: float) -> ca.SX:
    """h of hr: 1/m = 1/mu - 1/M_k, a = c/mu, I = J - (|c|^2 E - c c^T)/mu."""
    mu, c = hr[0], hr[1:4]
    return ca.vertcat(1 / mu - 1 / known_mass, c / mu, _entries(_tensor(hr[4:10]) - _parallel_axis(c) / mu))


def sensitivity(outputs: tuple[ca.SX, ...], sym: Symbols) -> tuple[ca.SX, ...]:
    """d vec(out)/de at e = 0 for each output of (qb, theta, nu), e the measurement errors (module docstring)."""
    n = sym.theta.numel()
    e = ca.SX.sym("e", 12 + 2 * n)
    dr0, half, dtheta = e[0:3], e[3:6] / 2, e[6:6 + n]
    eta, eps = sym.qb[3], sym.qb[4:7]
    qb = ca.vertcat(sym.qb[0:3] + dr0, eta - ca.dot(eps, half), eta * half + eps + ca.cross(eps, half))  # q (x) (1, dphi/2)
    measured = ca.substitute([ca.vec(out) for out in outputs], [sym.qb, sym.theta, sym.nu],
                             [qb, sym.theta + dtheta, sym.nu + e[6 + n:]])
    return tuple(ca.substitute(ca.jacobian(out, e), e, ca.SX.zeros(e.numel())) for out in measured)


def _entries(T: ca.SX) -> ca.SX:
    """The six entries (xx, xy, xz, yy, yz, zz) of a symmetric 3x3 tensor, the order of h[4:10]."""
    return ca.vertcat(*(T[r, c] for r, c in INERTIA_ENTRIES))


def _inertia_map(w: ca.SX) -> ca.SX:
    """W(w), 3x6, with W(w) [I_xx, I_xy, I_xz, I_yy, I_yz, I_zz] = I w."""
    zero = ca.SX(0)
    return ca.vertcat(ca.horzcat(w[0], w[1], w[2], zero, zero, zero),
                      ca.horzcat(zero, w[0], zero, w[1], w[2], zero),
                      ca.horzcat(zero, zero, w[0], zero, w[1], w[2]))


def identification_scale(h: ca.SX) -> ca.SX:
    """The scale each parameter of h is known against (the summary's identification_scale, runtime.simulation.
    parameter_scale): |1/m|, |a| for the CoM entries (at least COM_SCALE_FLOOR), |tr(I)|/3 for the inertia ones."""
    com = ca.fmax(ca.norm_2(h[1:4]), COM_SCALE_FLOOR)
    inertia = ca.fabs(h[4] + h[7] + h[9]) / 3
    return ca.vertcat(ca.fabs(h[0]), com, com, com, *([inertia] * 6))


def drive_model(h: ca.SX, h_sigma: ca.SX, h_prior: ca.SX, confidence: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(h_drive, confident): the model the torque drive computes its torques with. The estimate h once every
    h_sigma_i is within `confidence` of its identification_scale(h)_i, the prior mean h_prior before; a NaN sigma
    (a law without a covariance: concurrent, gradient) leaves the estimate. With the estimate throughout, the Kinova
    holding a target of 1.5 x the prior's mass diverged at 6.1 s: its first well-posed estimate, 1/m = 3.1 +- 13
    for 0.033, gave the torques of a 0.3 kg target (tests/test_urdf.py)."""
    scale = identification_scale(h)
    unsure = ca.SX(0)
    for i in range(10):
        unsure = ca.logic_or(unsure, h_sigma[i] > confidence * scale[i])       # NaN compares false
    return ca.if_else(unsure, h_prior, h), 1 - unsure
