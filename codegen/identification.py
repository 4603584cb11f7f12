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

from codegen.dynamics import Chain, Symbols, _parallel_axis, _tensor, time_derivative
from codegen.spatial import skew
from codegen.spec import INERTIA_ENTRIES, ModelSpec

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
    """z = dy/dt (6) and Psi = dPhi/dt (6x10) of Eq. (3), functions of (qb, theta, nu, dnu)."""
    y, Phi = momentum_regressor(chain)
    return time_derivative(y, sym), time_derivative(Phi, sym)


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
