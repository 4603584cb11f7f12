"""The generated QP step (codegen/qp.py, C through the runtime) against Clarabel (runtime/qp.py BoundedQP, with
tight tolerances): recorded closed-loop tasks, the pseudoinverse law when no bound is active, an infeasible
attitude task that takes (and reports) the slack, active bounds; and its joint bounds against
runtime.qp.joint_bounds."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bench_prioritization import recorded_tasks  # noqa: E402
from bench_qp_solvers import random_instances, reference, solve_bounds  # noqa: E402
from conftest import PAPER  # noqa: E402
from tests.reference.controller import damped_pinv  # noqa: E402
from spacecl.runtime.qp import joint_bounds  # noqa: E402
from spacecl.runtime.scenario import ControllerConfig  # noqa: E402

DT = 0.01
W = ControllerConfig().qp_slack_weight
BRAKING = ControllerConfig().qp_braking
TOL = 1e-6


def step(model, Hbmo, b, target, theta, dtheta, w=W):
    lim = model.limits
    return model.qp_step(Hbmo, b, target, theta, dtheta, lim.lower, lim.upper, lim.rate, lim.acceleration, [DT], [w],
                         [BRAKING], [1e-14])


@pytest.fixture(scope="module")
def clarabel_tight():
    return reference(6, W)


def test_recorded_tasks_equal_clarabel(paper_model, clarabel_tight):
    """Every step of 17 s of the paper's run with the QP (bounds are active from 16 s)."""
    active = 0
    for Hbmo, b, target, theta, dtheta in recorded_tasks(paper_model, 1700, PAPER):
        ours = step(paper_model, Hbmo, b, target, theta, dtheta)
        ref = clarabel_tight.solve(Hbmo, b, target, theta, dtheta)
        assert ours.converged == 1.0 and ref is not None
        assert np.abs(ours.ddtheta - ref.ddtheta).max() <= TOL
        assert abs(np.abs(ours.slack).max() - ref.slack) <= TOL
        lim = paper_model.limits
        lo, hi, _ = joint_bounds(theta, dtheta, DT, *(a.tolist() for a in (lim.lower, lim.upper, lim.rate,
                                                                          lim.acceleration)), BRAKING)
        active += bool(np.any(np.isclose(ours.ddtheta, lo, atol=1e-12) | np.isclose(ours.ddtheta, hi, atol=1e-12)))
    assert active > 0


def test_no_active_bound_is_the_pseudoinverse_law(paper_model):
    rng = np.random.default_rng(120)
    Hbmo = rng.normal(scale=20.0, size=(3, 6))
    pinv, _, damped = damped_pinv(Hbmo, 1e-2)
    for _ in range(20):
        target, b = rng.normal(scale=0.2, size=6), rng.normal(scale=0.1, size=3)
        expected = target + pinv @ (b - Hbmo @ target)
        assert not damped and np.abs(expected).max() < 1.0
        ours = step(paper_model, Hbmo, b, target, np.zeros(6), np.zeros(6))
        np.testing.assert_allclose(ours.ddtheta, expected, rtol=0, atol=1e-12)
        assert np.abs(ours.slack).max() <= 1e-12 and ours.converged == 1.0 and ours.iterations == 1.0


def test_infeasible_attitude_task_uses_the_slack_and_reports_it(paper_model, clarabel_tight):
    """b far beyond what the acceleration limits can give: the slack is the least violation, as Clarabel's."""
    rng = np.random.default_rng(121)
    Hbmo = rng.normal(scale=20.0, size=(3, 6))
    b = np.array([500.0, -300.0, 200.0])
    target = rng.normal(size=6)
    ours = step(paper_model, Hbmo, b, target, np.zeros(6), np.zeros(6))
    ref = clarabel_tight.solve(Hbmo, b, target, np.zeros(6), np.zeros(6))
    assert ours.converged == 1.0
    np.testing.assert_allclose(ours.slack, Hbmo @ ours.ddtheta - b, atol=1e-9)
    assert np.abs(ours.slack).max() > 100.0
    assert abs(np.abs(ours.slack).max() - ref.slack) <= TOL
    assert np.abs(ours.ddtheta - ref.ddtheta).max() <= TOL
    assert np.abs(ours.ddtheta).max() == pytest.approx(paper_model.limits.acceleration[0])


def test_active_bounds_equal_clarabel(paper_model, clarabel_tight):
    """Joints near their position and rate limits, moving towards them: some bounds are active."""
    rng = np.random.default_rng(122)
    for _ in range(30):
        theta = rng.uniform(0.8, 1.04, size=6) * rng.choice([-1, 1], size=6)
        dtheta = 0.45 * np.sign(theta)
        Hbmo, b = rng.normal(scale=20.0, size=(3, 6)), rng.normal(scale=2.0, size=3)
        target = rng.normal(scale=3.0, size=6)
        ours = step(paper_model, Hbmo, b, target, theta, dtheta)
        ref = clarabel_tight.solve(Hbmo, b, target, theta, dtheta)
        assert ours.converged == 1.0
        assert np.abs(ours.ddtheta - ref.ddtheta).max() <= TOL
        assert abs(np.abs(ours.slack).max() - ref.slack) <= TOL


def test_random_bounds_and_weights_equal_clarabel(paper_model):
    """qp_solve with arbitrary boxes (fixed joints among them) and small slack weights."""
    refs = {}
    for kind, A, b, t, lo, hi, w in random_instances(np.random.default_rng(123), 40):
        ours = paper_model.qp_solve(A, b, t, lo, hi, [w], [1e-14])
        if w not in refs:
            refs[w] = reference(6, w)
        ref = solve_bounds(refs[w], A, b, t, lo, hi)
        assert ours.converged == 1.0, kind
        assert np.abs(ours.ddtheta - ref.ddtheta).max() <= 1e-5, kind     # Clarabel's own accuracy, w = 1e5
        assert np.all(ours.ddtheta >= lo) and np.all(ours.ddtheta <= hi)


@pytest.mark.parametrize("braking", [1.0, 0.5])
def test_joint_bounds_equal_runtime(paper_model, braking):
    """Inside, on and beyond the limits (the return rate), at and beyond the rate limit, on asymmetric ranges (two
    without 0 inside). (lo > hi needs rounding, runtime/qp.py: no sample here has it, so the flag is only checked
    to agree.)"""
    rng = np.random.default_rng(124)
    lower, upper = np.array([-np.pi / 3, 0.1, -1.8, -2.3, -0.2, 0.6]), np.array([np.pi / 3, 2.2, 0.3, -0.2, 1.9, 0.9])
    rate, acceleration = np.full(6, 0.5), np.full(6, 2.0)
    for _ in range(300):
        theta = rng.uniform(lower - 0.25, upper + 0.25)
        dtheta = rng.uniform(-0.7, 0.7, size=6)
        on = rng.uniform(size=6)
        theta = np.where(on < 0.1, lower, np.where(on > 0.9, upper, theta))
        lo, hi, conflict = joint_bounds(theta, dtheta, DT, lower.tolist(), upper.tolist(), rate.tolist(),
                                        acceleration.tolist(), braking)
        ours = paper_model.qp_bounds(theta, dtheta, lower, upper, rate, acceleration, [DT], [braking])
        np.testing.assert_allclose(ours.lo, lo, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours.hi, hi, rtol=0, atol=1e-12)
        assert bool(ours.bound_conflict) == conflict


@pytest.mark.parametrize("times", [30.0, 300.0])
def test_the_qp_does_not_stop_short_of_its_tolerance(paper_model, times):
    """A task residual at lambda = 0 of `times` its stopping tolerance (rel_tol (|b| + |A| (|t| + |u|)), the
    module docstring of codegen/qp.py) is not accepted: one more Newton step removes it, and the command is the
    exact minimum-norm correction t + A^T (A A^T)^-1 (b - A t) (no bound active) to round-off."""
    rng = np.random.default_rng(7)
    lim, rel_tol = paper_model.limits, 1e-14
    for _ in range(10):
        A = rng.normal(scale=20.0, size=(3, 6))
        target = rng.normal(scale=0.2, size=6)
        tol = rel_tol * (np.abs(A @ target).max() + np.abs(A).max() * 2 * np.abs(target).max())
        direction = rng.normal(size=3)
        b = A @ target + times * tol * direction / np.abs(direction).max()
        ours = paper_model.qp_solve(A, b, target, -lim.acceleration, lim.acceleration, [W], [rel_tol])
        exact = target + A.T @ np.linalg.solve(A @ A.T, b - A @ target)
        assert ours.converged == 1.0 and ours.iterations == 1.0
        assert np.abs(A @ ours.ddtheta - b).max() <= tol
        np.testing.assert_allclose(ours.ddtheta, exact, rtol=0, atol=1e-15)
