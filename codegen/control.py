"""The controller step, Eq. (19)-(33), on CasADi SX: one pure function that Python and the target both run.

    controller_step(controller_state, t, qb, theta, nu, h_hat, usable, controller_p)
        -> (controller_state_next, ddtheta, controller_diagnostics, Hbmo, b, bound)

with the vectors of codegen/layout.py (CONTROLLER_STATE, CONTROLLER_PARAMETERS, CONTROLLER_DIAGNOSTICS).

Attitude task (Eq. 19-28), with Hbo, Hbmo, cbo at h_hat (1/m clipped to at least inv_mass_floor):
    delta_eps = eta_b eps_d - eta_d eps_b - eps_d x eps_b,  eta_ref = K_o1 delta_eps,
    deta_ref = K_o1 d(delta_eps)/dt + K_o2 s,  s = eta_ref - w_b  (w_d = 0),
    b = -(Hbo (deta_ref + s/2) + cbo + xi_4 s + Lambda_2 ds),  Lambda_2 = sum_{zeta_i < 0} (xi_3 - zeta_i) mu_i mu_i^T,
with ds = deta_ref - dw_prev (the base angular acceleration differenced from the last two usable samples:
the current one depends on the command being computed). Lambda_2 comes from a fixed-sweep Jacobi
eigendecomposition of Hbo (codegen/linalg.py).
Joint task (Eq. 30): bound = ddtheta_d + f (k_1 (dtheta_d - dtheta) + k_2 (theta_d - theta)), theta_d,i =
A sin(2 pi i t / T), f = joint_feedback.
Priority (Eq. 32-33): ddtheta = bound + Hbmo^T (Hbmo Hbmo^T + rho^2 E)^-1 (b - Hbmo bound), rho = 0 while the
smallest singular value sigma_3 of Hbmo is at least sigma_min and rho^2 = (1 - (sigma_3/sigma_min)^2) sigma_min^2
below (variable damping: ||Hbmo^+|| <= 1/sigma_min whatever the estimate).
Without a usable sample (usable = 0: dropout, stale, NaN, outlier; the sample's values are then ignored) the
last command is repeated for fault_hold s, then the joints brake to rest at braking x their acceleration
limit, with the joint rates dead-reckoned from the commands.
"""

from __future__ import annotations

import math

import casadi as ca

from codegen import linalg
from codegen.layout import CONTROLLER_DIAGNOSTICS, CONTROLLER_PARAMETERS, CONTROLLER_STATE

EIGEN_SWEEPS = 5     # Jacobi sweeps for the 3x3 eigenproblems (4 reach round-off in tests/test_linalg.py)

INPUTS = ("controller_state", "t", "qb", "theta", "nu", "h_hat", "usable", "controller_p")
OUTPUTS = ("controller_state_next", "ddtheta", "controller_diagnostics", "Hbmo", "b", "bound")


def attitude_error(q, q_d) -> ca.SX:
    """delta_eps = eta eps_d - eta_d eps - eps_d x eps (Eq. 19-20), = -vec(q (x) q_d^*); linear in q."""
    return q[0] * q_d[1:4] - q_d[0] * q[1:4] - ca.cross(q_d[1:4], q[1:4])


def reference_velocity(q, w, q_d, k_o1, k_o2) -> tuple[ca.SX, ca.SX]:
    """(deta_ref, s) of Eq. (19)-(20) with w_d = 0; d(delta_eps)/dt is delta_eps of dq = 1/2 (0, w) (x) q."""
    dq = ca.vertcat(-0.5 * ca.dot(w, q[1:4]), 0.5 * (q[0] * w + ca.cross(w, q[1:4])))
    s = k_o1 * attitude_error(q, q_d) - w
    return k_o1 * attitude_error(dq, q_d) + k_o2 * s, s


def joint_reference(t, n: int, amplitude, period) -> tuple[ca.SX, ca.SX, ca.SX]:
    """theta_d, dtheta_d, ddtheta_d of Eq. (30) at time t."""
    w = 2 * math.pi * ca.DM(range(1, n + 1)) / period
    phase = w * t
    s, c = ca.sin(phase), ca.cos(phase)
    return amplitude * s, amplitude * w * c, -amplitude * w * w * s


def negative_part(Hbo: ca.SX, xi3) -> tuple[ca.SX, ca.SX]:
    """(Lambda_2, indefinite): sum over the negative eigenvalues zeta_i of Hbo of (xi_3 - zeta_i) mu_i mu_i^T."""
    zeta, mu = linalg.jacobi_eigen(Hbo, EIGEN_SWEEPS)
    weight = ca.vertcat(*[ca.if_else(zeta[i] < 0, xi3 - zeta[i], 0) for i in range(3)])
    return ca.mtimes([mu, ca.diag(weight), mu.T]), linalg.smallest(zeta) < 0


def damped_priority(Hbmo: ca.SX, b: ca.SX, bound: ca.SX, sigma_min) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(ddtheta, sigma_3, damped) of Eq. (32)-(33) with the variable damping of the module docstring."""
    AAt = ca.mtimes(Hbmo, Hbmo.T)
    values, _ = linalg.jacobi_eigen(AAt, EIGEN_SWEEPS)
    sigma = ca.sqrt(ca.fmax(linalg.smallest(values), 0))
    damped = sigma < sigma_min
    rho2 = ca.if_else(damped, (1 - (sigma / sigma_min) ** 2) * sigma_min ** 2, 0)
    y = linalg.ldl_solve(AAt + rho2 * ca.SX.eye(3), b - ca.mtimes(Hbmo, bound))
    return bound + ca.mtimes(Hbmo.T, y), sigma, damped


def controller_step(name: str, attitude_dynamics: ca.Function, n: int) -> ca.Function:
    """The Function `name` of the module docstring; `attitude_dynamics` is the model's (qb, theta, nu, h) ->
    (Hbo, Hbmo, cbo). Built in MX so that the C calls the generated attitude_dynamics instead of a copy of it."""
    dims = {"n": n}
    state, p = ca.MX.sym("state", CONTROLLER_STATE.size(dims)), ca.MX.sym("p", CONTROLLER_PARAMETERS.size(dims))
    t, usable = ca.MX.sym("t"), ca.MX.sym("usable")
    qb, theta, nu, h_hat = ca.MX.sym("qb", 7), ca.MX.sym("theta", n), ca.MX.sym("nu", 6 + n), ca.MX.sym("h_hat", 10)
    floor = p[CONTROLLER_PARAMETERS.slices(dims)["inv_mass_floor"]]
    Hbo, Hbmo, cbo = attitude_dynamics(qb, theta, nu, ca.vertcat(ca.fmax(h_hat[0], floor), h_hat[1:]))
    core = _controller_core(f"{name}_core", n)
    return ca.Function(name, [state, t, qb, theta, nu, h_hat, usable, p],
                       core(state, t, qb, theta, nu, Hbo, Hbmo, cbo, usable, p), list(INPUTS), list(OUTPUTS))


def _controller_core(name: str, n: int) -> ca.Function:
    """Everything of the step but the attitude dynamics, which come in as Hbo, Hbmo, cbo (at the clipped h_hat)."""
    dims = {"n": n}
    state = ca.SX.sym("state", CONTROLLER_STATE.size(dims))
    p = ca.SX.sym("p", CONTROLLER_PARAMETERS.size(dims))
    t, usable = ca.SX.sym("t"), ca.SX.sym("usable")
    qb, theta, nu = ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n)
    Hbo, Hbmo, cbo = ca.SX.sym("Hbo", 3, 3), ca.SX.sym("Hbmo", 3, n), ca.SX.sym("cbo", 3)
    S = {k: state[v] for k, v in CONTROLLER_STATE.slices(dims).items()}
    P = {k: p[v] for k, v in CONTROLLER_PARAMETERS.slices(dims).items()}
    w_b, dtheta = nu[3:6], nu[6:]

    deta_ref, s = reference_velocity(qb[3:7], w_b, P["q_d"], P["k_o1"], P["k_o2"])
    Lambda2, indefinite = negative_part(Hbo, P["xi3"])
    b = -(ca.mtimes(Hbo, deta_ref + 0.5 * s) + cbo + P["xi4"] * s + ca.mtimes(Lambda2, deta_ref - S["dw_prev"]))
    theta_d, dtheta_d, ddtheta_d = joint_reference(t, n, P["amplitude"], P["period"])
    bound = ddtheta_d + P["joint_feedback"] * (P["k_theta1"] * (dtheta_d - dtheta) + P["k_theta2"] * (theta_d - theta))
    command, sigma, damped = damped_priority(Hbmo, b, bound, P["sigma_min"])

    dt, ok = P["dt"], usable > 0
    held = ca.if_else(ok, 0, S["held"] + dt)
    brake = P["braking"] * P["acceleration_limit"]
    braking = ca.fmin(ca.fmax(-S["rates"] / dt, -brake), brake)
    ddtheta = ca.if_else(ok, command, ca.if_else(held > P["fault_hold"], braking, S["last"]))
    rates = ca.if_else(ok, dtheta, S["rates"]) + dt * ddtheta
    fresh = ca.logic_and(ok, ca.logic_and(S["has_prev"] > 0, t > S["t_prev"]))
    dw_prev = ca.if_else(fresh, (w_b - S["w_prev"]) / (t - S["t_prev"]), S["dw_prev"])
    values = {"dw_prev": dw_prev, "w_prev": ca.if_else(ok, w_b, S["w_prev"]), "t_prev": ca.if_else(ok, t, S["t_prev"]),
              "has_prev": ca.fmax(S["has_prev"], ok), "last": ddtheta, "rates": rates, "held": held}
    state_next = ca.vertcat(*[values[f.name] for f in CONTROLLER_STATE.fields])
    diagnostics = {"sigma_min": ca.if_else(ok, sigma, math.nan), "damped": ca.logic_and(ok, damped),
                   "hbo_indefinite": ca.logic_and(ok, indefinite), "holding": 1 - ok}
    diag = ca.vertcat(*[diagnostics[f.name] for f in CONTROLLER_DIAGNOSTICS.fields])
    return ca.Function(name, [state, t, qb, theta, nu, Hbo, Hbmo, cbo, usable, p],
                       [state_next, ddtheta, diag, Hbmo, b, bound], {"cse": True})
