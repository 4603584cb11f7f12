"""The bounded QP of runtime/qp.py as CasADi Functions: `qp_bounds` (SX), `qp_iteration` (SX, one dual Newton
step), `qp_solve` (MX: a fixed number of iterations for given bounds) and `qp_step` (MX: bounds, then solve).
No data-dependent loop, no heap.

    min_{lo <= u <= hi} 1/2 ||u - t||^2 + w ||A u - b||_1        (A = Hbmo, 3 x n; t = ddtheta_bound)

is runtime/qp.py's QP with the slack s_plus - s_minus = A u - b eliminated. Its dual is a 3-variable, box
constrained, concave piecewise quadratic:

    max_{|lambda_i| <= w} D(lambda),  D = min_{u in box} 1/2 ||u - t||^2 + lambda^T (A u - b),
    u(lambda) = clip(t - A^T lambda, lo, hi),  grad D = A u(lambda) - b,  Hessian -A_F A_F^T

(F: the joints strictly inside their bounds). u is unique (strongly convex primal), whatever the dual
solution. Each iteration, from lambda = 0:
- the dual variables at +-w whose gradient points out of the box are held; so are, in up to three passes,
  those that the Newton direction would push out (otherwise the step length would be zero);
- the Newton direction d = (A_F A_F^T)^-1 g on the others, by an LDL^T whose pivots are raised to at least
  `REGULARIZATION` trace(A A^T) (a singular A_F then gives a long step along its null space, which the
  line search cuts to the next kink or to the box);
- an exact line search: along lambda + alpha d, D is concave piecewise quadratic with its kinks where a
  joint reaches a bound (at most 2n of them) and ends at the box. Its slope d^T (A u - b) is evaluated at
  every kink; the maximum lies between the last kink with a positive slope and the first without, where
  the slope is linear.
With the free set right, one Newton step is exact, so the method ends in finitely many steps; on the
recorded closed loop and on random (infeasible, rank-deficient, saturated) instances it needed at most 9.
The converged flag is the dual optimality test: |g_i| <= tol for free lambda_i, and g_i of the right sign
for lambda_i at +-w, with tol = rel_tol (|b| + |A| (|t| + |u| + |A| |lambda|)) (max norms), the size of
the round-off in g. Once converged, lambda is kept.

The joint bounds are runtime.qp.joint_bounds in closed form (sqrt, min, max). With effort limits the solution
is then moved towards the zero-torque acceleration until every joint torque (the torque drive's, at the
controller's estimate) is within its effort (`effort_scaling`): the QP's box stays a box and its dual unchanged.
"""

from __future__ import annotations

import casadi as ca

from spacecl.codegen import linalg
from spacecl.codegen.layout import RETURN_TIME

ITERATIONS = 15              # dual Newton iterations (the most seen: 9)
REGULARIZATION = 1e-13       # pivot floor of the 3x3 LDL^T, relative to trace(A A^T)
TINY = 1e-30                 # absolute floor (an all-zero A); representable in float
BIG = 1e30                   # "no box ahead" step length; representable in float
INPUTS = ("Hbmo", "b", "target", "theta", "dtheta", "lower", "upper", "rate", "acceleration", "dt", "w",
          "braking", "rel_tol")
OUTPUTS = ("ddtheta", "slack", "converged", "bound_conflict", "iterations")
BOUNDS_INPUTS = ("theta", "dtheta", "lower", "upper", "rate", "acceleration", "dt", "braking")
BOUNDS_OUTPUTS = ("lo", "hi", "bound_conflict")
ITERATION_INPUTS = ("Hbmo", "b", "target", "lo", "hi", "w", "rel_tol", "lam", "taken")
ITERATION_OUTPUTS = ("lam_next", "taken_next", "ddtheta", "slack", "converged")
SOLVE_INPUTS = ("Hbmo", "b", "target", "lo", "hi", "w", "rel_tol")
SOLVE_OUTPUTS = ("ddtheta", "slack", "converged", "iterations")


def _clip(x, lo, hi):
    return ca.fmin(ca.fmax(x, lo), hi)


def braking_rate(theta, v, dt, theta_max, a_max):
    """runtime.qp._braking_rate: the largest next rate that can still stop before theta_max."""
    c = theta + 0.5 * dt * v - theta_max
    disc = (a_max * dt) ** 2 - 8.0 * a_max * c
    root = 0.5 * (-a_max * dt + ca.sqrt(ca.fmax(disc, 0.0)))
    one_step = 2.0 * (theta_max - theta) / dt - v
    beyond = ca.if_else(theta > theta_max, ca.fmin(0.0, ca.fmax(one_step, (theta_max - theta) / RETURN_TIME)),
                        ca.fmin(0.0, one_step))
    return ca.if_else(ca.logic_and(disc >= 0.0, root >= 0.0), root, beyond)


def joint_bounds(theta, dtheta, dt, lower, upper, rate, acceleration, braking):
    """runtime.qp.joint_bounds per joint: (lo, hi, conflict) as SX columns and a 0/1 scalar. The lower limit is
    the upper one of the mirrored joint (-theta, -dtheta, -lower)."""
    lo, hi, conflicts = [], [], []
    for j in range(theta.numel()):
        th, v, r, a = theta[j], dtheta[j], rate[j], acceleration[j]
        w_hi = ca.fmin(braking_rate(th, v, dt, upper[j], braking * a), r)
        w_lo = ca.fmax(-braking_rate(-th, -v, dt, -lower[j], braking * a), -r)
        u_hi = ca.fmin(ca.fmax((w_hi - v) / dt, -a), a)
        u_lo = ca.fmax(ca.fmin((w_lo - v) / dt, a), -a)
        conflict = u_lo > u_hi
        collapsed = ca.fmin(ca.fmax(-v / dt, -a), a)
        lo.append(ca.if_else(conflict, collapsed, u_lo))
        hi.append(ca.if_else(conflict, collapsed, u_hi))
        conflicts.append(conflict)
    return ca.vertcat(*lo), ca.vertcat(*hi), _any(conflicts)


def effort_scaling(Hs, cs, effort, lo, hi, u) -> tuple[ca.SX, ca.SX]:
    """(u, scaled): the command u moved towards the zero-torque acceleration u0 = -Hs^-1 cs until every joint
    torque tau = Hs u + cs is within its effort: u0 + lam (u - u0), lam = min(1, min_i effort_i / |tau_i|) (tau is
    linear along the segment, tau(u0) = 0), then clipped into [lo, hi] (where u0 is outside them the clip may
    pass an effort again; the position and rate bounds come first). u unchanged where every torque is within
    its effort (scaled = 0): the QP's solution is kept whenever the efforts allow it."""
    n = u.numel()
    u0 = linalg.ldl_solve(Hs, -cs)
    tau = ca.mtimes(Hs, u) + cs
    lam = ca.SX(1.0)
    for i in range(n):
        lam = ca.fmin(lam, ca.if_else(ca.fabs(tau[i]) > effort[i], effort[i] / ca.fabs(tau[i]), 1.0))
    scaled = lam < 1.0
    moved = _clip(u0 + lam * (u - u0), lo, hi)
    return ca.if_else(scaled, moved, u), scaled


def effort_switch(name: str, joint_dynamics: ca.Function, n: int) -> ca.Function:
    """(on, qb, theta, nu, h, effort, lo, hi, u) -> (u, scaled): `effort_scaling` with Hs, cs of `joint_dynamics` at
    (qb, theta, nu, h) when `on`, else u and 0 (a Switch: the C computes Hs only when the effort limits are asked
    for)."""
    qb, theta, nu, h = ca.MX.sym("qb", 7), ca.MX.sym("theta", n), ca.MX.sym("nu", 6 + n), ca.MX.sym("h", 10)
    effort, lo, hi, u = ca.MX.sym("effort", n), ca.MX.sym("lo", n), ca.MX.sym("hi", n), ca.MX.sym("u", n)
    inputs = [qb, theta, nu, h, effort, lo, hi, u]
    Hs, cs = joint_dynamics(qb, theta, nu, h)
    sx = [ca.SX.sym("Hs", n, n), ca.SX.sym("cs", n), ca.SX.sym("effort", n), ca.SX.sym("lo", n), ca.SX.sym("hi", n),
          ca.SX.sym("u", n)]
    scale = ca.Function(f"{name}_scaling", sx, list(effort_scaling(*sx)), {"cse": True})
    on = ca.Function(f"{name}_on", inputs, scale(Hs, cs, effort, lo, hi, u))
    off = ca.Function(f"{name}_off", inputs, [u, ca.MX(0)])
    return ca.Function.if_else(name, on, off)


def _any(flags):
    out = flags[0]
    for flag in flags[1:]:
        out = ca.logic_or(out, flag)
    return out


def _ldl_solve(M, g, floor):
    """x = M^-1 g for a symmetric positive semidefinite 3x3 M, pivots raised to at least `floor`."""
    L = [[None] * 3 for _ in range(3)]
    D = [None] * 3
    for j in range(3):
        D[j] = ca.fmax(M[j, j] - sum(L[j][k] ** 2 * D[k] for k in range(j)), floor)
        for i in range(j + 1, 3):
            L[i][j] = (M[i, j] - sum(L[i][k] * L[j][k] * D[k] for k in range(j))) / D[j]
    y = [None] * 3
    for i in range(3):
        y[i] = g[i] - sum(L[i][k] * y[k] for k in range(i))
    x = [None] * 3
    for i in reversed(range(3)):
        x[i] = y[i] / D[i] - sum(L[k][i] * x[k] for k in range(i + 1, 3))
    return ca.vertcat(*x)


class _Problem:
    """The data of one QP and the dual quantities at a given lambda."""

    def __init__(self, A, b, t, lo, hi, w, rel_tol):
        self.A, self.b, self.t, self.lo, self.hi, self.w = A, b, t, lo, hi, w
        self.n = t.numel()
        self.scale_A = ca.mmax(ca.fabs(A))
        self.base_scale = ca.mmax(ca.fabs(b)) + self.scale_A * ca.mmax(ca.fabs(t))
        self.rel_tol = rel_tol
        self.floor = REGULARIZATION * ca.sumsqr(A) + TINY

    def primal(self, lam):
        v = self.t - ca.mtimes(self.A.T, lam)
        u = _clip(v, self.lo, self.hi)
        return v, u, ca.mtimes(self.A, u) - self.b

    def at_bounds(self, lam):
        edge = self.w * (1.0 - 1e-14)
        return [lam[i] >= edge for i in range(3)], [lam[i] <= -edge for i in range(3)]

    def optimal(self, lam, u, g):
        """Dual optimality within the round-off of g (module docstring)."""
        up, down = self.at_bounds(lam)
        tol = self.rel_tol * (self.base_scale + self.scale_A * (ca.mmax(ca.fabs(u)) + self.scale_A * ca.mmax(ca.fabs(lam))))
        ok = []
        for i in range(3):
            projected = ca.if_else(up[i], ca.fmin(g[i], 0.0), ca.if_else(down[i], ca.fmax(g[i], 0.0), g[i]))
            ok.append(ca.fabs(projected) <= tol)
        return ca.logic_and(ca.logic_and(ok[0], ok[1]), ok[2])

    def step(self, lam):
        """One safeguarded Newton step with exact line search: the next lambda."""
        A, n = self.A, self.n
        v, u, g = self.primal(lam)
        free = ca.vertcat(*[ca.logic_and(v[j] > self.lo[j], v[j] < self.hi[j]) for j in range(n)])
        M = ca.mtimes(ca.mtimes(A, ca.diag(free)), A.T)
        up, down = self.at_bounds(lam)
        held = [ca.logic_or(ca.logic_and(up[i], g[i] > 0.0), ca.logic_and(down[i], g[i] < 0.0)) for i in range(3)]
        d = None
        for _ in range(3):
            keep = ca.vertcat(*[1.0 - h for h in held])
            Mp = ca.mtimes(ca.mtimes(ca.diag(keep), M), ca.diag(keep)) + ca.diag(1.0 - keep)
            d = _ldl_solve(Mp, keep * g, self.floor) * keep
            held = [ca.logic_or(held[i], ca.logic_or(ca.logic_and(up[i], d[i] > 0.0),
                                                     ca.logic_and(down[i], d[i] < 0.0))) for i in range(3)]
        alpha_max = BIG
        for i in range(3):
            to_box = ca.if_else(d[i] > 0.0, (self.w - lam[i]) / _nonzero(d[i]),
                                ca.if_else(d[i] < 0.0, (-self.w - lam[i]) / _nonzero(d[i]), BIG))
            alpha_max = ca.fmin(alpha_max, to_box)
        c = ca.mtimes(A.T, d)
        db = ca.dot(d, self.b)

        def slope(alpha):
            return ca.dot(c, _clip(v - alpha * c, self.lo, self.hi)) - db

        candidates = [alpha_max]
        for j in range(n):
            moving = ca.fabs(c[j]) > 0.0
            for bound in (self.lo[j], self.hi[j]):
                kink = (v[j] - bound) / _nonzero(c[j])
                candidates.append(ca.if_else(moving, _clip(kink, 0.0, alpha_max), 0.0))
        a_lo, s_lo = 0.0, slope(0.0)
        a_hi, s_hi = alpha_max, slope(alpha_max)
        for alpha in candidates:
            s = slope(alpha)
            rising = ca.logic_and(s > 0.0, alpha > a_lo)
            a_lo, s_lo = ca.if_else(rising, alpha, a_lo), ca.if_else(rising, s, s_lo)
            falling = ca.logic_and(s <= 0.0, alpha < a_hi)
            a_hi, s_hi = ca.if_else(falling, alpha, a_hi), ca.if_else(falling, s, s_hi)
        alpha = ca.if_else(s_hi < 0.0, a_lo + s_lo * (a_hi - a_lo) / _nonzero(s_lo - s_hi), a_hi)
        return _clip(lam + alpha * d, -self.w, self.w)


def _nonzero(x):
    """x, or 1 where x is 0 (the quotient is then discarded by the caller's if_else)."""
    return ca.if_else(x == 0.0, 1.0, x)


def qp_bounds(n: int, name: str = "qp_bounds") -> ca.Function:
    """BOUNDS_INPUTS -> (lo, hi, bound_conflict): runtime.qp.joint_bounds."""
    theta, dtheta = ca.SX.sym("theta", n), ca.SX.sym("dtheta", n)
    lower, upper = ca.SX.sym("lower", n), ca.SX.sym("upper", n)
    rate, acceleration = ca.SX.sym("rate", n), ca.SX.sym("acceleration", n)
    dt, braking = ca.SX.sym("dt"), ca.SX.sym("braking")
    lo, hi, conflict = joint_bounds(theta, dtheta, dt, lower, upper, rate, acceleration, braking)
    return ca.Function(name, [theta, dtheta, lower, upper, rate, acceleration, dt, braking], [lo, hi, conflict],
                       list(BOUNDS_INPUTS), list(BOUNDS_OUTPUTS), {"cse": True})


def qp_iteration(n: int, name: str = "qp_iteration") -> ca.Function:
    """ITERATION_INPUTS -> ITERATION_OUTPUTS: at the dual point lam, the primal ddtheta = u(lam), slack = A u - b
    and the optimality test; lam_next = lam and taken_next = taken if it holds, else one Newton step and taken + 1."""
    A = ca.SX.sym("Hbmo", 3, n)
    b, t, lo, hi = ca.SX.sym("b", 3), ca.SX.sym("target", n), ca.SX.sym("lo", n), ca.SX.sym("hi", n)
    w, rel_tol, lam, taken = ca.SX.sym("w"), ca.SX.sym("rel_tol"), ca.SX.sym("lam", 3), ca.SX.sym("taken")
    problem = _Problem(A, b, t, lo, hi, w, rel_tol)
    _, u, g = problem.primal(lam)
    done = problem.optimal(lam, u, g)
    return ca.Function(name, [A, b, t, lo, hi, w, rel_tol, lam, taken],
                       [ca.if_else(done, lam, problem.step(lam)), taken + (1 - done), u, g, done],
                       list(ITERATION_INPUTS), list(ITERATION_OUTPUTS), {"cse": True})


def qp_solve(n: int, name: str = "qp_solve", iteration: ca.Function | None = None,
             iterations: int = ITERATIONS, short_circuit: bool = True) -> ca.Function:
    """SOLVE_INPUTS -> SOLVE_OUTPUTS for given bounds: `iterations` + 1 calls of `iteration` (the last one only
    evaluates), built in MX so that the C calls the SX iteration instead of inlining it.

    With `short_circuit` every call after the first sits in a conditional (`<name>_continue`, a CasADi Switch:
    an `if` in the C) that passes the previous call's outputs through once they were optimal, so a solve
    costs the calls until convergence plus one pass-through test per remaining call (the result is the same:
    a converged call returns lam unchanged). Without, every call runs (SX evaluates both sides of its if_else):
    kept for benchmarks/bench_qp_step.py."""
    iteration = iteration or qp_iteration(n)
    A, b, t = ca.MX.sym("Hbmo", 3, n), ca.MX.sym("b", 3), ca.MX.sym("target", n)
    lo, hi, w, rel_tol = ca.MX.sym("lo", n), ca.MX.sym("hi", n), ca.MX.sym("w"), ca.MX.sym("rel_tol")
    data = [A, b, t, lo, hi, w, rel_tol]
    lam, taken, *out = iteration(*data, ca.MX.zeros(3), ca.MX.zeros(1))
    step = _continuation(n, f"{name}_continue", iteration) if short_circuit else None
    for _ in range(iterations):
        if step is None:
            lam, taken, *out = iteration(*data, lam, taken)
        else:
            lam, taken, *out = step(out[-1], *data, lam, taken, *out)
    u, g, converged = out
    # taken counts the step the last call computed too; the steps to the evaluated lam are one fewer unless optimal
    return ca.Function(name, data, [u, g, converged, taken - (1 - converged)], list(SOLVE_INPUTS),
                       list(SOLVE_OUTPUTS))


def _continuation(n: int, name: str, iteration: ca.Function) -> ca.Function:
    """(converged, data, lam, taken, u, g, converged) -> the inputs' (lam, taken, u, g, converged) when converged,
    else those of one more `iteration` call at (lam, taken)."""
    A, b, t = ca.MX.sym("Hbmo", 3, n), ca.MX.sym("b", 3), ca.MX.sym("target", n)
    lo, hi, w, rel_tol = ca.MX.sym("lo", n), ca.MX.sym("hi", n), ca.MX.sym("w"), ca.MX.sym("rel_tol")
    lam, taken, u, g, done = ca.MX.sym("lam", 3), ca.MX.sym("taken"), ca.MX.sym("ddtheta", n), ca.MX.sym("slack", 3), \
        ca.MX.sym("converged")
    inputs = [A, b, t, lo, hi, w, rel_tol, lam, taken, u, g, done]
    keep = ca.Function(f"{name}_keep", inputs, [lam, taken, u, g, done])
    advance = ca.Function(f"{name}_advance", inputs, iteration(A, b, t, lo, hi, w, rel_tol, lam, taken))
    return ca.Function.if_else(name, keep, advance)


def qp_step(n: int, name: str = "qp_step", bounds: ca.Function | None = None,
            solve: ca.Function | None = None) -> ca.Function:
    """The Function `name`: INPUTS -> OUTPUTS, `bounds` then `solve` (MX calls of the two).

    slack = A u - b (= s_plus - s_minus of runtime/qp.py); iterations = the Newton steps taken before the
    optimality test held (ITERATIONS when it never did, converged = 0: the caller falls back)."""
    bounds = bounds or qp_bounds(n)
    solve = solve or qp_solve(n)
    A = ca.MX.sym("Hbmo", 3, n)
    b, t = ca.MX.sym("b", 3), ca.MX.sym("target", n)
    theta, dtheta = ca.MX.sym("theta", n), ca.MX.sym("dtheta", n)
    lower, upper = ca.MX.sym("lower", n), ca.MX.sym("upper", n)
    rate, acceleration = ca.MX.sym("rate", n), ca.MX.sym("acceleration", n)
    dt, w, braking, rel_tol = ca.MX.sym("dt"), ca.MX.sym("w"), ca.MX.sym("braking"), ca.MX.sym("rel_tol")
    lo, hi, conflict = bounds(theta, dtheta, lower, upper, rate, acceleration, dt, braking)
    u, g, converged, taken = solve(A, b, t, lo, hi, w, rel_tol)
    return ca.Function(name, [A, b, t, theta, dtheta, lower, upper, rate, acceleration, dt, w, braking, rel_tol],
                       [u, g, converged, conflict, taken], list(INPUTS), list(OUTPUTS))
