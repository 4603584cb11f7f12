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
eigendecomposition of Hbo (codegen/linalg.py), run only when Hbo is not certainly positive definite (its Gershgorin
discs, `certainly_definite`); otherwise Lambda_2 = 0, as the sweeps would find (a Switch: the sweeps were half the
law's time: 1.8 us with them, 0.9 us without; no closed-loop run makes Hbo indefinite).
Joint task (Eq. 30): bound = ddtheta_d + f (k_1 (dtheta_d - dtheta) + k_2 (theta_d - theta)), f =
joint_feedback, about the joints' home pose: theta_d,i = home_i + (capture_i - home_i) beta(t) + (1 - beta(t))
(A_i sin(2 pi harmonic_i t / T) + f_i(t)), f_i a Fourier series in 2 pi / T (`fourier_series`, the excitation
designed for the arm: runtime/excitation.py; 0 by default), with beta the quintic blend from 1 at t = 0 to 0 at home_time (and after: 0; beta = 0
throughout for home_time = 0, and with home = capture = 0 this is the paper's A_i sin(2 pi i t / T) to the bit).
It starts at the capture pose at rest (beta' = beta'' = 0 at both ends).
Priority (Eq. 32-33): ddtheta = bound + Hbmo^T (Hbmo Hbmo^T + rho^2 E)^-1 (b - Hbmo bound), rho = 0 while the
smallest singular value sigma_3 of Hbmo is at least sigma_min and rho^2 = (1 - (sigma_3/sigma_min)^2) sigma_min^2
below (variable damping: ||Hbmo^+|| <= 1/sigma_min whatever the estimate).
Without a usable sample (usable = 0: dropout, stale, NaN, outlier; the sample's values are then ignored) the
last command is repeated for fault_hold s, then the joints brake at braking x their acceleration limit, with
the joint rates dead-reckoned from the commands (corrected by each usable sample's at dt / rate_time). The
braking is reactionless (`hold_command`): the base rows' momentum Hbo w_b + Hbmo dtheta is conserved, so the
joints brake under the attitude task that gives the base's share of it to the arm, and the base does not turn
(with hold_reactionless = 0 each joint brakes on its own and the base turns with what the arm leaves it). A
command that is not finite (NaN, or beyond COMMAND_CEILING: an estimate that overflows the arithmetic, as single
precision's can) is not issued either: the step holds as without a usable sample and says so (non_finite).

    controller_qp_step(same inputs) -> (controller_state_next, ddtheta, controller_qp_diagnostics, Hbmo, b, bound)

is the same step with the priority of Eq. (32)-(33) (the attitude task Hbmo ddtheta = b of Eq. 28 first, the
joint task ddtheta = bound of Eq. 30 second) given to the bounded QP of codegen/qp.py instead: from a usable
sample, the QP of qp_step on (Hbmo, b, bound) with the joint bounds at the sample's theta, dtheta (p's limits, each
position_margin and rate_margin inside them, braking, qp_slack_weight, qp_rel_tol); with qp_effort its command is
moved towards the zero-torque acceleration until every joint torque at h_hat is within effort_limit
(codegen.qp.effort_scaling); its command is issued when it converged, else the pseudoinverse command clipped
into the joint bounds of qp_bounds (counted: qp_fallback; unclipped, a pseudoinverse command of a task the joints
cannot meet reached 170x the acceleration limit). Both steps are MX calls of generated functions, so each equation is in one place:
attitude_dynamics, `law` (Eq. 19-33 with the pseudoinverse, the SX function <model>_controller_law), the QP
(controller_qp_step only) and `commit` (<model>_controller_commit: hold and braking, and the state from the
command issued).
"""

from __future__ import annotations

import math

import casadi as ca

from spacecl.codegen import linalg, screening
from spacecl.codegen.layout import (CONTROLLER_DIAGNOSTICS, CONTROLLER_PARAMETERS, CONTROLLER_QP_DIAGNOSTICS,
                            CONTROLLER_STATE, FOURIER_TERMS, dimensions)

COMMAND_CEILING = 1e30   # rad/s^2: a command beyond it (or NaN) is not issued (module docstring); a float's range
DEFINITE_MARGIN = 1e-3   # certainly_definite: how far right of 0 (relative) Hbo's Gershgorin discs must lie

INPUTS = ("controller_state", "t", "qb", "theta", "nu", "h_hat", "usable", "controller_p")
OUTPUTS = ("controller_state_next", "ddtheta", "controller_diagnostics", "Hbmo", "b", "bound")
QP_OUTPUTS = ("controller_state_next", "ddtheta", "controller_qp_diagnostics", "Hbmo", "b", "bound")


def attitude_error(q, q_d) -> ca.SX:
    """delta_eps = eta eps_d - eta_d eps - eps_d x eps (Eq. 19-20), = -vec(q (x) q_d^*); linear in q."""
    return q[0] * q_d[1:4] - q_d[0] * q[1:4] - ca.cross(q_d[1:4], q[1:4])


def reference_velocity(q, w, q_d, k_o1, k_o2) -> tuple[ca.SX, ca.SX]:
    """(deta_ref, s) of Eq. (19)-(20) with w_d = 0; d(delta_eps)/dt is delta_eps of dq = 1/2 (0, w) (x) q."""
    dq = ca.vertcat(-0.5 * ca.dot(w, q[1:4]), 0.5 * (q[0] * w + ca.cross(w, q[1:4])))
    s = k_o1 * attitude_error(q, q_d) - w
    return k_o1 * attitude_error(dq, q_d) + k_o2 * s, s


def joint_reference(t, amplitude, period, harmonic) -> tuple[ca.SX, ca.SX, ca.SX]:
    """theta_d, dtheta_d, ddtheta_d of Eq. (30) at time t: A_i sin(w_i t), w_i = 2 pi harmonic_i / period (the
    paper: harmonic_i = i, each joint's period T / i)."""
    w = 2 * math.pi * harmonic / period
    phase = w * t
    s, c = ca.sin(phase), ca.cos(phase)
    return amplitude * s, amplitude * w * c, -amplitude * w * w * s


def homing_blend(t, home_time) -> tuple[ca.SX, ca.SX, ca.SX]:
    """beta, beta', beta'' of the joint reference's blend (module docstring): 1 - (10 x^3 - 15 x^4 + 6 x^5), x =
    t / home_time, for t < home_time, else 0 (exact zeros: home_time = 0 leaves the reference unchanged)."""
    x = ca.fmin(ca.fmax(t, 0.0) / ca.fmax(home_time, 1e-30), 1.0)     # clamped: no overflow in single precision
    inside = t < home_time
    beta = 1.0 - x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    dbeta = -30.0 * x * x * (1.0 - x) * (1.0 - x) / ca.fmax(home_time, 1e-30)
    ddbeta = -60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / ca.fmax(home_time * home_time, 1e-30)
    return ca.if_else(inside, beta, 0.0), ca.if_else(inside, dbeta, 0.0), ca.if_else(inside, ddbeta, 0.0)


def fourier_series(t, a, b, period, n: int) -> tuple[ca.SX, ca.SX, ca.SX]:
    """f_i, f_i', f_i'' of f_i = sum_k a_ik sin(k w_0 t) + b_ik (cos(k w_0 t) - 1), w_0 = 2 pi / period, k = 1..K
    (K = FOURIER_TERMS; a, b joint-major, n K each): the excitation design's series (runtime/excitation.py), 0 at
    t = 0. sin(k x), cos(k x) by the angle-addition recurrence from sin x, cos x: two libm calls for all joints and
    terms (zero coefficients add exact zeros: the paper's reference keeps its bits)."""
    K, w0 = FOURIER_TERMS, 2 * math.pi / period
    x = w0 * t
    s1, c1 = ca.sin(x), ca.cos(x)
    sk, ck = s1, c1
    f, df, ddf = ca.SX.zeros(n), ca.SX.zeros(n), ca.SX.zeros(n)
    for k in range(1, K + 1):
        if k > 1:
            sk, ck = sk * c1 + ck * s1, ck * c1 - sk * s1
        wk = k * w0
        ak, bk = a[k - 1::K], b[k - 1::K]
        f += ak * sk + bk * (ck - 1.0)
        df += wk * (ak * ck - bk * sk)
        ddf -= wk * wk * (ak * sk + bk * ck)
    return f, df, ddf


def joint_task_reference(t, P: dict) -> tuple[ca.SX, ca.SX, ca.SX]:
    """theta_d, dtheta_d, ddtheta_d of the joint task (Eq. 30 about theta_home, from theta_capture: module
    docstring) from the controller parameters P: the paper's sinusoids plus the Fourier series."""
    s, ds, dds = joint_reference(t, P["amplitude"], P["period"], P["harmonic"])
    f, df, ddf = fourier_series(t, P["fourier_sin"], P["fourier_cos"], P["period"], P["amplitude"].numel())
    s, ds, dds = s + f, ds + df, dds + ddf
    beta, dbeta, ddbeta = homing_blend(t, P["home_time"])
    d, keep = P["theta_capture"] - P["theta_home"], 1.0 - beta
    return (P["theta_home"] + d * beta + keep * s, d * dbeta + keep * ds - dbeta * s,
            d * ddbeta + keep * dds - 2.0 * dbeta * ds - ddbeta * s)


def negative_part(Hbo: ca.SX, xi3) -> tuple[ca.SX, ca.SX]:
    """(Lambda_2, indefinite): sum over the negative eigenvalues zeta_i of Hbo of (xi_3 - zeta_i) mu_i mu_i^T."""
    zeta, mu = linalg.jacobi_eigen(Hbo, linalg.SWEEPS_3X3)
    weight = ca.vertcat(*[ca.if_else(zeta[i] < 0, xi3 - zeta[i], 0) for i in range(3)])
    return ca.mtimes([mu, ca.diag(weight), mu.T]), linalg.smallest(zeta) < 0


def certainly_definite(Hbo: ca.SX) -> ca.SX:
    """1 when every Gershgorin disc of Hbo (radius from both halves) lies right of DEFINITE_MARGIN times
    |Hbo_00| + |Hbo_11| + |Hbo_22|: then every eigenvalue is at least that far above 0, farther than the Jacobi
    sweeps of `negative_part` err (round-off of the arithmetic, 1e-7 relative in single precision), which therefore
    finds no negative eigenvalue. 0 otherwise (and for NaN)."""
    scale = ca.fabs(Hbo[0, 0]) + ca.fabs(Hbo[1, 1]) + ca.fabs(Hbo[2, 2])
    clear = ca.SX(1)
    for i in range(3):
        radius = sum((ca.fmax(ca.fabs(Hbo[i, j]), ca.fabs(Hbo[j, i])) for j in range(3) if j != i), ca.SX(0))
        clear = ca.logic_and(clear, Hbo[i, i] - radius > DEFINITE_MARGIN * scale)
    return clear


def negative_part_switch(name: str) -> ca.Function:
    """(definite, Hbo, xi3) -> (Lambda_2, indefinite): `negative_part`, or zeros when `definite` (certainly_definite
    of Hbo: the Jacobi sweeps would find no negative eigenvalue, Lambda_2 = sum of nothing). A Switch of Functions
    of these inputs alone, so that the C runs the sweeps only when Hbo is not certainly positive definite."""
    Hbo, xi3 = ca.SX.sym("Hbo", 3, 3), ca.SX.sym("xi3")
    jacobi = ca.Function(f"{name}_jacobi", [Hbo, xi3], [ca.densify(out) for out in negative_part(Hbo, xi3)])
    definite = ca.Function(f"{name}_definite", [Hbo, xi3], [ca.DM.zeros(3, 3), ca.DM(0)])
    return ca.Function.if_else(name, definite, jacobi)


def damped_priority(Hbmo: ca.SX, b: ca.SX, bound: ca.SX, sigma_min) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(ddtheta, sigma_3, damped) of Eq. (32)-(33) with the variable damping of the module docstring."""
    AAt = ca.mtimes(Hbmo, Hbmo.T)
    values, _ = linalg.jacobi_eigen(AAt, linalg.SWEEPS_3X3)
    sigma = ca.sqrt(ca.fmax(linalg.smallest(values), 0))
    damped = sigma < sigma_min
    rho2 = ca.if_else(damped, (1 - (sigma / sigma_min) ** 2) * sigma_min ** 2, 0)
    y = linalg.ldl_solve(AAt + rho2 * ca.SX.eye(3), b - ca.mtimes(Hbmo, bound))
    return bound + ca.mtimes(Hbmo.T, y), sigma, damped


def controller_step(name: str, attitude_dynamics: ca.Function, law: ca.Function, commit: ca.Function,
                    n: int) -> ca.Function:
    """The Function `name` of the module docstring (INPUTS -> OUTPUTS): the pseudoinverse command of `law`
    (controller_law), issued through `commit` (controller_commit). `attitude_dynamics` is the model's
    (qb, theta, nu, h) -> (Hbo, Hbmo, cbo). Built in MX so that the C calls these functions instead of copies."""
    step = _Step(attitude_dynamics, law, n)
    issued = step.issued(step.command)
    state_next, ddtheta = commit(step.state, step.t, step.nu, step.command, issued, step.hold(issued),
                                 step.momentum, step.p)
    diagnostics = step.pinv_diagnostics(issued, issued)
    return ca.Function(name, step.inputs, [state_next, ddtheta, _vector(CONTROLLER_DIAGNOSTICS, diagnostics),
                                           step.Hbmo, step.b, step.bound], list(INPUTS), list(OUTPUTS))


def controller_qp_step(name: str, attitude_dynamics: ca.Function, law: ca.Function, commit: ca.Function,
                       qp_solve: ca.Function, qp_bounds: ca.Function, effort: ca.Function, n: int) -> ca.Function:
    """The Function `name` of the module docstring (INPUTS -> QP_OUTPUTS): `law`'s tasks, b (Eq. 28) and bound
    (Eq. 30), to `qp_solve` (codegen.qp.qp_solve: the priority of Eq. 32-33 within the joint bounds of `qp_bounds`,
    the calls qp_step makes), its command (scaled within the effort limits by `effort`, codegen.qp.effort_switch,
    when p's qp_effort is 1) issued through `commit` when it
    converged from a usable sample, else `law`'s pseudoinverse command (Eq. 32-33) clipped into the joint bounds
    of `qp_bounds` (codegen.qp.qp_bounds). Whether a command is issued is judged on the unclipped one (a
    non-finite pseudoinverse command is held, not clipped into a finite one)."""
    step = _Step(attitude_dynamics, law, n)
    P = step.P
    limits = (P["position_lower"] + P["position_margin"], P["position_upper"] - P["position_margin"],
              P["rate_limit"] - P["rate_margin"], P["acceleration_limit"], P["dt"])
    lo, hi, conflict = qp_bounds(step.theta, step.nu[6:], *limits, P["braking"])
    u, slack, converged, iterations = qp_solve(step.Hbmo, step.b, step.bound, lo, hi, P["qp_slack_weight"],
                                               P["qp_rel_tol"])
    ok = step.usable > 0
    solved, fallback = ca.logic_and(ok, converged), ca.logic_and(ok, 1 - converged)
    issued = step.issued(ca.if_else(solved, u, step.command))
    command, _ = effort(P["qp_effort"], step.qb, step.theta, step.nu, step.h, P["effort_limit"], lo, hi,
                        ca.if_else(solved, u, ca.fmin(ca.fmax(step.command, lo), hi)))
    state_next, ddtheta = commit(step.state, step.t, step.nu, command, issued, step.hold(issued), step.momentum,
                                 step.p)
    diagnostics = step.pinv_diagnostics(ca.logic_and(fallback, issued), issued)
    diagnostics.update(qp_slack=ca.if_else(solved, ca.mmax(ca.fabs(slack)), 0), qp_fallback=fallback,
                       qp_bound_conflict=ca.logic_and(ok, conflict), qp_iterations=ca.if_else(ok, iterations, 0))
    return ca.Function(name, step.inputs, [state_next, ddtheta, _vector(CONTROLLER_QP_DIAGNOSTICS, diagnostics),
                                           step.Hbmo, step.b, step.bound], list(INPUTS), list(QP_OUTPUTS))


class _Step:
    """The MX inputs of a controller step and `law` called on them, with Hbo, Hbmo, cbo at the clipped h_hat."""

    def __init__(self, attitude_dynamics: ca.Function, law: ca.Function, n: int):
        dims = dimensions(n)
        state, usable = ca.MX.sym("state", CONTROLLER_STATE.size(dims)), ca.MX.sym("usable")
        self.p = ca.MX.sym("p", CONTROLLER_PARAMETERS.size(dims))
        self.t = ca.MX.sym("t")
        self.qb, self.theta = ca.MX.sym("qb", 7), ca.MX.sym("theta", n)
        self.nu, h_hat = ca.MX.sym("nu", 6 + n), ca.MX.sym("h_hat", 10)
        self.inputs = [state, self.t, self.qb, self.theta, self.nu, h_hat, usable, self.p]
        size = CONTROLLER_STATE.size(dims)
        self.name = law.name()
        guard = screening.step_guard(f"{law.name()}_guard", n, size, CONTROLLER_PARAMETERS.size(dims),
                                     lambda p: ca.SX.zeros(size))         # the initial state: all zeros
        self.state, self.usable, self.state_reset, self.input_fault = guard(state, self.qb, self.theta, self.nu,
                                                                            usable, self.p)
        self.P = {k: self.p[v] for k, v in CONTROLLER_PARAMETERS.slices(dims).items()}
        self.h = h = ca.vertcat(ca.fmax(h_hat[0], self.P["inv_mass_floor"]), h_hat[1:])
        Hbo, self.Hbmo, cbo = attitude_dynamics(self.qb, self.theta, self.nu, h)
        self.momentum = ca.mtimes(Hbo, self.nu[3:6]) + ca.mtimes(self.Hbmo, self.nu[6:])   # base rows of H nu
        self.command, self.b, self.bound, self.sigma, self.damped, self.indefinite = law(
            self.state, self.t, self.qb, self.theta, self.nu, Hbo, self.Hbmo, cbo, self.p)

    def hold(self, issued) -> ca.MX:
        """The hold's braking command (`hold_command`) from the state's dead-reckoned rates and momentum and this
        sample's Hbmo (a hold's inputs are the last usable sample's), zeros when a command is `issued`: a Switch,
        so that the C computes it only in a hold."""
        dims = dimensions(self.theta.shape[0])
        S = CONTROLLER_STATE.slices(dims)
        return hold_switch(f"{self.name}_hold", self.theta.shape[0])(
            issued, self.state[S["rates"]], self.Hbmo, self.state[S["momentum"]], self.p)

    def issued(self, command) -> ca.MX:
        """1 when `command` is issued: a usable sample and every entry finite, within COMMAND_CEILING (NaN compares
        false)."""
        finite = ca.MX(1)
        for i in range(command.shape[0]):
            finite = ca.logic_and(finite, ca.fabs(command[i]) < COMMAND_CEILING)
        self.non_finite = ca.logic_and(self.usable > 0, ca.logic_not(finite))
        return ca.logic_and(self.usable > 0, finite)

    def pinv_diagnostics(self, pinv_issued, issued) -> dict:
        """CONTROLLER_DIAGNOSTICS' values when the pseudoinverse command was `pinv_issued` and some command was
        `issued` (0/1; `issued` called first)."""
        ok = self.usable > 0
        return {"sigma_min": ca.if_else(pinv_issued, self.sigma, math.nan),
                "damped": ca.logic_and(pinv_issued, self.damped), "hbo_indefinite": ca.logic_and(ok, self.indefinite),
                "holding": 1 - issued, "non_finite": self.non_finite, "state_reset": self.state_reset,
                "input_fault": self.input_fault}


def _vector(layout, values: dict):
    return ca.vertcat(*[values[f.name] for f in layout.fields])


def controller_law(name: str, n: int) -> ca.Function:
    """Eq. (19)-(33) on the attitude dynamics Hbo, Hbmo, cbo (at the clipped h_hat):
    (state, t, qb, theta, nu, Hbo, Hbmo, cbo, p) -> (command, b, bound, sigma_3, damped, hbo_indefinite),
    the pseudoinverse command of Eq. (32)-(33) and the tasks of Eq. (28) (b) and Eq. (30) (bound). MX: Lambda_2
    from `negative_part_switch` (the Jacobi sweeps only for an Hbo not certainly positive definite), the rest
    the SX function <name>_core."""
    dims = dimensions(n)
    inputs = [ca.MX.sym("state", CONTROLLER_STATE.size(dims)), ca.MX.sym("t"), ca.MX.sym("qb", 7),
              ca.MX.sym("theta", n), ca.MX.sym("nu", 6 + n), ca.MX.sym("Hbo", 3, 3), ca.MX.sym("Hbmo", 3, n),
              ca.MX.sym("cbo", 3), ca.MX.sym("p", CONTROLLER_PARAMETERS.size(dims))]
    Hbo, p = inputs[5], inputs[8]
    H = ca.SX.sym("Hbo", 3, 3)
    check = ca.Function(f"{name}_definite", [H], [certainly_definite(H)], ["Hbo"], ["definite"])
    Lambda2, indefinite = negative_part_switch(f"{name}_lambda2")(
        check(Hbo), Hbo, p[CONTROLLER_PARAMETERS.slices(dims)["xi3"]])
    command, b, bound, sigma, damped = _law_core(f"{name}_core", n)(*inputs[:8], Lambda2, p)
    return ca.Function(name, inputs, [command, b, bound, sigma, damped, indefinite],
                       ["state", "t", "qb", "theta", "nu", "Hbo", "Hbmo", "cbo", "p"],
                       ["command", "b", "bound", "sigma", "damped", "hbo_indefinite"])


def _law_core(name: str, n: int) -> ca.Function:
    """controller_law given Lambda_2, SX: (state, t, qb, theta, nu, Hbo, Hbmo, cbo, Lambda2, p) -> (command, b,
    bound, sigma_3, damped)."""
    dims = dimensions(n)
    state = ca.SX.sym("state", CONTROLLER_STATE.size(dims))
    p = ca.SX.sym("p", CONTROLLER_PARAMETERS.size(dims))
    t = ca.SX.sym("t")
    qb, theta, nu = ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n)
    Hbo, Hbmo, cbo = ca.SX.sym("Hbo", 3, 3), ca.SX.sym("Hbmo", 3, n), ca.SX.sym("cbo", 3)
    Lambda2 = ca.SX.sym("Lambda2", 3, 3)
    S = {k: state[v] for k, v in CONTROLLER_STATE.slices(dims).items()}
    P = {k: p[v] for k, v in CONTROLLER_PARAMETERS.slices(dims).items()}
    w_b, dtheta = nu[3:6], nu[6:]

    deta_ref, s = reference_velocity(qb[3:7], w_b, P["q_d"], P["k_o1"], P["k_o2"])
    b = -(ca.mtimes(Hbo, deta_ref + 0.5 * s) + cbo + P["xi4"] * s + ca.mtimes(Lambda2, deta_ref - S["dw_prev"]))
    theta_d, dtheta_d, ddtheta_d = joint_task_reference(t, P)
    bound = ddtheta_d + P["joint_feedback"] * (P["k_theta1"] * (dtheta_d - dtheta) + P["k_theta2"] * (theta_d - theta))
    command, sigma, damped = damped_priority(Hbmo, b, bound, P["sigma_min"])
    return ca.Function(name, [state, t, qb, theta, nu, Hbo, Hbmo, cbo, Lambda2, p], [command, b, bound, sigma, damped],
                       ["state", "t", "qb", "theta", "nu", "Hbo", "Hbmo", "cbo", "Lambda2", "p"],
                       ["command", "b", "bound", "sigma", "damped"], {"cse": True})


def controller_commit(name: str, n: int) -> ca.Function:
    """The command issued and the state after it, SX: (state, t, nu, command, usable, hold, momentum, p) ->
    (state_next, ddtheta). From a usable sample ddtheta = command; without one the last command for fault_hold s,
    then `hold` (`hold_command` of the state's rates and momentum). The state keeps `momentum`, this sample's base
    rows' momentum Hbo w_b + Hbmo dtheta averaged over the usable samples (momentum_time: it is conserved), keeps
    ddtheta as `last` and dead-reckons `rates` with it."""
    dims = dimensions(n)
    state = ca.SX.sym("state", CONTROLLER_STATE.size(dims))
    p = ca.SX.sym("p", CONTROLLER_PARAMETERS.size(dims))
    t, usable, nu, command = ca.SX.sym("t"), ca.SX.sym("usable"), ca.SX.sym("nu", 6 + n), ca.SX.sym("command", n)
    hold, momentum = ca.SX.sym("hold", n), ca.SX.sym("momentum", 3)
    S = {k: state[v] for k, v in CONTROLLER_STATE.slices(dims).items()}
    P = {k: p[v] for k, v in CONTROLLER_PARAMETERS.slices(dims).items()}
    w_b, dtheta = nu[3:6], nu[6:]
    dt, ok = P["dt"], usable > 0
    held = ca.if_else(ok, 0, S["held"] + dt)
    first = ca.logic_and(ok, S["has_prev"] <= 0)
    averaged = ca.if_else(first, momentum, ca.if_else(ok, S["momentum"] + dt / P["momentum_time"] * (
        momentum - S["momentum"]), S["momentum"]))
    gain = ca.fmin(dt / P["rate_time"], 1.0)
    rates_now = ca.if_else(first, dtheta, ca.if_else(ok, S["rates"] + gain * (dtheta - S["rates"]), S["rates"]))
    ddtheta = ca.if_else(ok, command, ca.if_else(held > P["fault_hold"], hold, S["last"]))
    rates = rates_now + dt * ddtheta
    fresh = ca.logic_and(ok, ca.logic_and(S["has_prev"] > 0, t > S["t_prev"]))
    dw_prev = ca.if_else(fresh, (w_b - S["w_prev"]) / (t - S["t_prev"]), S["dw_prev"])
    values = {"dw_prev": dw_prev, "w_prev": ca.if_else(ok, w_b, S["w_prev"]), "t_prev": ca.if_else(ok, t, S["t_prev"]),
              "has_prev": ca.fmax(S["has_prev"], ok), "last": ddtheta, "rates": rates, "held": held,
              "momentum": averaged}
    return ca.Function(name, [state, t, nu, command, usable, hold, momentum, p],
                       [_vector(CONTROLLER_STATE, values), ddtheta],
                       ["state", "t", "nu", "command", "usable", "hold", "momentum", "p"], ["state_next", "ddtheta"],
                       {"cse": True})


def hold_switch(name: str, n: int) -> ca.Function:
    """(issued, rates, Hbmo, momentum, p) -> hold: zeros when `issued`, else `hold_command` (a Switch: the C runs
    the hold's priority, a 3x3 eigensolve and solve, only without a command to issue)."""
    dims = dimensions(n)
    rates, Hbmo, momentum = ca.SX.sym("rates", n), ca.SX.sym("Hbmo", 3, n), ca.SX.sym("momentum", 3)
    p = ca.SX.sym("p", CONTROLLER_PARAMETERS.size(dims))
    P = {k: p[v] for k, v in CONTROLLER_PARAMETERS.slices(dims).items()}
    inputs = [rates, Hbmo, momentum, p]
    holding = ca.Function(f"{name}_braking", inputs, [hold_command(rates, Hbmo, momentum, P)])
    nothing = ca.Function(f"{name}_none", inputs, [ca.DM.zeros(n)])
    return ca.Function.if_else(name, nothing, holding)


def hold_command(rates, Hbmo, momentum, P: dict):
    """The braking command of a hold (no usable sample) from the dead-reckoned joint rates: each joint towards rest
    at `braking` x its acceleration limit; with `hold_reactionless`, the rates braked along their own direction
    (-rates / s, s the smallest time, at least dt, that keeps every joint within its braking: so the rates' null
    space part shrinks) as the joint task of Eq. (32)-(33) under the attitude task Hbmo ddtheta = -k_hold (Hbmo
    rates - momentum). The base rows' momentum Hbo w_b + Hbmo dtheta is conserved, so the base turns at w_b =
    Hbo^-1 (momentum - Hbmo dtheta): the task takes the base's rate into the arm at k_hold instead of letting the
    base turn. Clipped at the acceleration limits."""
    brake = P["braking"] * P["acceleration_limit"]
    braking = ca.fmin(ca.fmax(-rates / P["dt"], -brake), brake)
    scale = P["dt"]                   # -rates / scale: the rates' direction, each joint within its braking
    for i in range(rates.shape[0]):
        scale = ca.fmax(scale, ca.fabs(rates[i]) / brake[i])
    task = -P["k_hold"] * (ca.mtimes(Hbmo, rates) - momentum)
    reactionless, _, _ = damped_priority(Hbmo, task, -rates / scale, P["sigma_min"])
    limit = P["acceleration_limit"]
    reactionless = ca.fmin(ca.fmax(reactionless, -limit), limit)
    return ca.if_else(P["hold_reactionless"] > 0, reactionless, braking)
