"""Task priority as a bounded QP (Clarabel): the reactionless task first, joint tracking second, every
joint inside its position, rate and acceleration limits.

Each step solves, in x = (ddtheta (n), s_plus (3), s_minus (3)),

    min  1/2 ||ddtheta - ddtheta_bound||^2 + w 1^T (s_plus + s_minus)
    s.t. Hbmo ddtheta - s_plus + s_minus = b          (the attitude task of Eq. 28: Hbmo ddtheta = b)
         lo <= ddtheta <= hi,  s_plus, s_minus >= 0    (joint bounds, below)

With no bound active and zero slack this is min ||ddtheta - ddtheta_bound|| on Hbmo ddtheta = b, whose
solution is Eq. (32) exactly. The slack is an exact (L1) penalty: for w above the task's Lagrange
multipliers it is zero whenever the attitude task can hold within the bounds, and otherwise it is the
least violation; every step records it.

Bounds (per joint, ZOH acceleration u over dt, v the rate, theta_max, v_max, a_max the limits): after the
step the rate is w = v + dt u and the angle theta + dt (v + w) / 2. A joint measured beyond its limit (a
perturbed start, or encoder noise while it rides the limit) returns at the rate (excess / RETURN_TIME). Braking: the joint must still be able
to stop before the limit at full deceleration, theta + dt (v + w)/2 + w^2 / (2 a_max) <= theta_max for
w >= 0, which bounds w by the positive root of a quadratic (and, when already moving away, by the angle
alone). That set is invariant under u = -a_max, so the bounds never conflict with the acceleration limit
in exact arithmetic (a one-step position bound would, near a limit). The braking curve uses a fraction
`braking` of a_max (the set is then invariant under u = -braking a_max): the rest of the acceleration range
stays free for the attitude task while a joint brakes. With |w| <= v_max and |u| <= a_max
this gives lo <= u <= hi; if rounding ever makes lo > hi, both collapse to the braking value and the
step is counted.

Clarabel is built once per run with a fixed sparsity pattern (presolve off) and each step `update`s q, A
(the entries of Hbmo) and b. A status other than Solved/AlmostSolved returns None: the caller falls back
to the pseudoinverse law for that step and counts it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import clarabel
import numpy as np
import scipy.sparse as sp

from spacecl.codegen.layout import RETURN_TIME

ACCEPTED = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)


class QPStep(NamedTuple):
    ddtheta: np.ndarray
    slack: float          # max |s_plus - s_minus|, the attitude-task violation (units of b)
    almost: bool          # Clarabel reported AlmostSolved (reduced accuracy)
    bound_conflict: bool  # lo > hi in some joint: bounds collapsed to braking


def joint_bounds(theta, dtheta, dt, lower, upper, rate, acceleration, braking: float = 1.0
                 ) -> tuple[list[float], list[float], bool]:
    """(lo, hi, conflict): bounds on this step's joint accelerations from the three limits (module docstring);
    the braking curve assumes the deceleration braking * acceleration; the lower limit is the upper one of the
    mirrored joint (-theta, -dtheta, -lower). Plain floats: six joints, every step."""
    lo, hi = [], []
    conflict = False
    for th, v, low, up, r, a in zip(theta.tolist(), dtheta.tolist(), lower, upper, rate, acceleration):
        w_hi = min(_braking_rate(th, v, dt, up, braking * a), r)
        w_lo = max(-_braking_rate(-th, -v, dt, -low, braking * a), -r)
        # within [-a, a] on both ends: on the braking curve (w_hi - v) / dt is -braking a up to round-off,
        # and outside it (a perturbed start) full braking is the best there is
        u_hi, u_lo = min(max((w_hi - v) / dt, -a), a), max(min((w_lo - v) / dt, a), -a)
        if u_lo > u_hi:
            conflict = True
            u_lo = u_hi = min(max(-v / dt, -a), a)
        lo.append(u_lo)
        hi.append(u_hi)
    return lo, hi, conflict


def _braking_rate(theta: float, v: float, dt: float, theta_max: float, a_max: float) -> float:
    """Largest next rate w with theta + dt (v + w)/2 + max(w, 0)^2 / (2 a_max) <= theta_max; beyond the limit,
    the return rate -(theta - theta_max) / RETURN_TIME instead of a return within one step."""
    c = theta + 0.5 * dt * v - theta_max                  # w^2 + a dt w + 2 a c <= 0 for w >= 0
    disc = (a_max * dt) ** 2 - 8.0 * a_max * c
    if disc >= 0.0:
        root = 0.5 * (-a_max * dt + math.sqrt(disc))
        if root >= 0.0:
            return root
    one_step = 2.0 * (theta_max - theta) / dt - v         # w < 0: only the angle after the step counts
    if theta > theta_max:
        return min(0.0, max(one_step, (theta_max - theta) / RETURN_TIME))
    return min(0.0, one_step)


class BoundedQP:
    """One Clarabel solver per run; `solve` updates its data and solves one step."""

    def __init__(self, n: int, limits: tuple, dt: float, slack_weight: float, max_iter: int, braking: float):
        self.n, self.dt, self.braking = n, dt, braking
        self._limits = tuple(list(values) for values in limits)     # (lower, upper, rate, acceleration)
        self.slack_weight = slack_weight
        P = sp.block_diag([sp.eye(n), sp.csc_matrix((6, 6))], format="csc")
        A = sp.vstack([
            sp.hstack([sp.csc_matrix(np.ones((3, n))), -sp.eye(3), sp.eye(3)]),   # Hbmo, set each step
            sp.hstack([sp.eye(n), sp.csc_matrix((n, 6))]),                        # ddtheta <= hi
            sp.hstack([-sp.eye(n), sp.csc_matrix((n, 6))]),                       # -ddtheta <= -lo
            sp.hstack([sp.csc_matrix((6, n)), -sp.eye(6)]),                       # slack >= 0
        ], format="csc")
        A.sort_indices()
        self._A = A
        # in each of the first n columns the 3 Hbmo rows come first: where their values live in A.data
        self._hbmo_index = (A.indptr[:n, None] + np.arange(3)).ravel()
        self._q = np.concatenate([np.zeros(n), np.full(6, slack_weight)])
        self._b = np.zeros(3 + 2 * n + 6)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False          # data updates need the problem as given
        settings.input_sparse_dropzeros = False   # keep the pattern: Hbmo entries may be zero now and then
        settings.max_iter = max_iter
        self._solver = clarabel.DefaultSolver(sp.triu(P, format="csc"), self._q, A, self._b,
                                              [clarabel.ZeroConeT(3), clarabel.NonnegativeConeT(2 * n + 6)],
                                              settings)

    def clip(self, ddtheta: np.ndarray, theta, dtheta) -> np.ndarray:
        """A command clipped into this step's joint bounds: what a step whose QP did not solve issues (its
        pseudoinverse command, which knows no limit)."""
        lo, hi, _ = joint_bounds(theta, dtheta, self.dt, *self._limits, self.braking)
        return np.minimum(np.maximum(ddtheta, lo), hi)

    def solve(self, Hbmo: np.ndarray, b: np.ndarray, target: np.ndarray, theta, dtheta) -> QPStep | None:
        """The bounded command for this step, or None when Clarabel does not solve it."""
        n = self.n
        lo, hi, conflict = joint_bounds(theta, dtheta, self.dt, *self._limits, self.braking)
        data = self._A.data
        data[self._hbmo_index] = Hbmo.ravel(order="F")
        self._q[:n] = -target
        self._b[:3], self._b[3:3 + n], self._b[3 + n:3 + 2 * n] = b, hi, lo
        self._b[3 + n:3 + 2 * n] *= -1.0
        self._solver.update(q=self._q, A=data, b=self._b)
        result = self._solver.solve()
        if result.status not in ACCEPTED:
            return None
        x = result.x
        slack = max(abs(x[n + i] - x[n + 3 + i]) for i in range(3))
        # clipping moves the command by at most the solver's feasibility tolerance (~1e-8)
        ddtheta = np.array([min(max(u, low), high) for u, low, high in zip(x[:n], lo, hi)])
        return QPStep(ddtheta, slack, result.status != clarabel.SolverStatus.Solved, conflict)
