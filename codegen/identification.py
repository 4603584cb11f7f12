"""The momentum-based identification model, linear in h (Eq. 2, 3 and 6 of the paper).

With zero total linear momentum P, split every sum of Eq. (1) into the known bodies (subscript k) and the
unknown last body n. P = 0 gives m_n dr_n = -P_k, so with dr_n = dp_n + w_n x R_n a_n:

    (1/m_n) P_k + [w_n x] R_n a_n = -dp_n                                   (linear rows)
    L_k - p_n x P_k + [P_k x] R_n a_n + R_n W(R_n^T w_n) I_n = L              (angular rows)

where W(w) I = I w for the six entries of the inertia tensor. Hence y = [-dp_n; p_n x P_k - L_k] and
Phi h - y = [0; L], constant along every motion with P = 0 (the angular momentum L may be nonzero).
z = dy/dt and Psi = dPhi/dt (Eq. 3) then satisfy z = Psi h* exactly: they take accelerations, never h.
"""

from __future__ import annotations

import casadi as ca

from codegen.dynamics import Chain, Symbols, time_derivative
from codegen.spatial import skew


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


def _inertia_map(w: ca.SX) -> ca.SX:
    """W(w), 3x6, with W(w) [I_xx, I_xy, I_xz, I_yy, I_yz, I_zz] = I w."""
    zero = ca.SX(0)
    return ca.vertcat(ca.horzcat(w[0], w[1], w[2], zero, zero, zero),
                      ca.horzcat(zero, w[0], zero, w[1], w[2], zero),
                      ca.horzcat(zero, zero, w[0], zero, w[1], w[2]))
