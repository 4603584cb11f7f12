"""The bounded QP: its joint bounds keep every limit along any feasible motion, it equals the
pseudoinverse law when no bound is active, holds the attitude task whenever it can, uses (and reports)
the slack when it cannot, and a solver failure falls back to the pseudoinverse and is counted."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spacecl.runtime.controller import Controller
from spacecl.runtime.sensors import Sample
from tests.reference.controller import damped_pinv
from spacecl.runtime.qp import BoundedQP, joint_bounds
from conftest import PAPER
from spacecl.runtime.scenario import ControllerConfig
from spacecl.runtime.simulation import simulate
from test_controller import at_rest_momentum_state

DT = 0.01
LIMITS = (np.full(6, -np.pi / 3), np.full(6, np.pi / 3), np.full(6, 0.5), np.full(6, 2.0))    # paper6dof's
LIMITS_LISTS = tuple(a.tolist() for a in LIMITS)
# ranges of an arm's own: two without 0 inside, one a sliver (0.3 rad)
ASYMMETRIC = (np.array([-0.5, 0.1, -1.8, -2.3, -0.2, 0.6]), np.array([1.6, 2.2, 0.3, -0.2, 1.9, 0.9]),
              np.full(6, 0.5), np.full(6, 2.0))


def qp_for(model, **changes):
    cfg = dataclasses.replace(ControllerConfig(), **changes)
    return BoundedQP(model.n, model.limits.bounds(), DT, cfg.qp_slack_weight, cfg.qp_max_iter, cfg.qp_braking)


@pytest.mark.parametrize("braking", [1.0, 0.5])
@pytest.mark.parametrize("limits", [LIMITS, ASYMMETRIC], ids=["symmetric", "asymmetric"])
def test_bounds_keep_every_limit_along_any_feasible_motion(braking, limits):
    """Random accelerations inside [lo, hi], exact ZOH joint kinematics: position, rate and acceleration limits
    hold, on either side of each range."""
    rng = np.random.default_rng(70)
    lower, upper, rate, acceleration = limits
    as_lists = tuple(a.tolist() for a in limits)
    theta, dtheta = 0.5 * (lower + upper), np.zeros(6)
    reached = np.zeros((2, 6), bool)
    for step in range(20000):
        lo, hi, conflict = joint_bounds(theta, dtheta, DT, *as_lists, braking)
        assert not conflict
        lo, hi = np.array(lo), np.array(hi)
        pick = rng.choice([0.0, 1.0, rng.uniform()], size=6)        # push against the bounds often
        u = lo + pick * (hi - lo)
        theta = theta + DT * dtheta + 0.5 * DT ** 2 * u
        dtheta = dtheta + DT * u
        assert np.all(np.abs(u) <= acceleration + 1e-12)
        assert np.all(np.abs(dtheta) <= rate + 1e-12)
        assert np.all(theta <= upper + 1e-12) and np.all(theta >= lower - 1e-12), f"step {step}: {theta}"
        reached |= [theta > upper - 0.05 * (upper - lower), theta < lower + 0.05 * (upper - lower)]
    assert reached.all()                  # the walk did reach every limit


def test_braking_bound_lets_a_joint_stop_at_the_limit():
    """At full speed towards the limit the bound starts braking in time, and it never asks more than braking * a."""
    theta, dtheta = np.full(6, 0.5), np.full(6, 0.5)
    for _ in range(400):
        lo, hi, _ = joint_bounds(theta, dtheta, DT, *LIMITS_LISTS, 0.5)
        u = np.array(hi)                                             # as fast as allowed towards the limit
        theta, dtheta = theta + DT * dtheta + 0.5 * DT ** 2 * u, dtheta + DT * u
    assert np.all(theta <= np.pi / 3 + 1e-12) and np.all(theta > np.pi / 3 - 1e-3) and np.all(np.abs(dtheta) < 1e-2)


def test_without_active_bounds_the_qp_is_the_pseudoinverse_law(paper_model):
    model = paper_model
    qp = qp_for(model)
    rng = np.random.default_rng(71)
    Hbmo = rng.normal(size=(3, 6))
    for _ in range(20):
        target, b = rng.normal(scale=0.2, size=6), rng.normal(scale=0.1, size=3)
        step = qp.solve(Hbmo, b, target, np.zeros(6), np.zeros(6))
        pinv, _, damped = damped_pinv(Hbmo, 1e-2)
        expected = target + pinv @ (b - Hbmo @ target)
        assert not damped and np.abs(expected).max() < 1.0             # no bound active
        assert np.linalg.norm(step.ddtheta - expected) <= 1e-6 * np.linalg.norm(expected)
        assert step.slack <= 1e-9


def test_attitude_task_holds_whenever_feasible(paper_model):
    """b made from a command strictly inside the bounds: zero slack and Hbmo ddtheta = b, bounds held."""
    qp = qp_for(paper_model)
    rng = np.random.default_rng(72)
    for _ in range(50):
        theta, dtheta = rng.uniform(-1.0, 1.0, size=6), rng.uniform(-0.45, 0.45, size=6)
        lo, hi, _ = joint_bounds(theta, dtheta, DT, *LIMITS_LISTS, 0.5)
        lo, hi = np.array(lo), np.array(hi)
        inside = lo + rng.uniform(0.2, 0.8, size=6) * (hi - lo)
        Hbmo = rng.normal(size=(3, 6))
        b = Hbmo @ inside
        step = qp.solve(Hbmo, b, rng.normal(scale=3.0, size=6), theta, dtheta)   # a target far outside
        assert step.slack <= 1e-8
        assert np.abs(Hbmo @ step.ddtheta - b).max() <= 1e-7 * max(np.abs(b).max(), 1.0)
        assert np.all(step.ddtheta >= lo) and np.all(step.ddtheta <= hi)


def test_infeasible_task_uses_the_slack_and_says_so(paper_model):
    qp = qp_for(paper_model)
    rng = np.random.default_rng(73)
    Hbmo = rng.normal(size=(3, 6))
    b = np.array([200.0, -150.0, 80.0])                       # beyond what |ddtheta| <= 2 can produce
    step = qp.solve(Hbmo, b, np.zeros(6), np.zeros(6), np.zeros(6))
    assert step.slack > 1.0
    assert np.all(np.abs(step.ddtheta) <= 2.0)
    assert np.linalg.norm(Hbmo @ step.ddtheta - b, 1) < np.linalg.norm(b, 1)   # it still does what it can


def test_solver_failure_falls_back_to_the_clipped_pseudoinverse_and_is_counted(paper_model):
    """Clarabel starved of iterations: the pseudoinverse command, clipped into the step's joint bounds (as the
    generated QP step does), counted as a fallback."""
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 74)
    starving = dataclasses.replace(ControllerConfig(), prioritization="qp", qp_solver="clarabel", qp_max_iter=1)
    sample = Sample(0.03, qb, theta, nu)
    cmd = Controller(model, PAPER.replace(controller=starving), np.array([1.0, 0, 0, 0])).step(0.03, sample,
                                                                                             model.h_true)
    reference = Controller(model, PAPER.replace(controller=ControllerConfig()), np.array([1.0, 0, 0, 0]))
    pinv = reference.step(0.03, sample, model.h_true).ddtheta
    lo, hi, _ = joint_bounds(theta, nu[6:], DT, *LIMITS_LISTS, starving.qp_braking)
    np.testing.assert_array_equal(cmd.ddtheta, np.minimum(np.maximum(pinv, lo), hi))
    assert np.all(lo <= cmd.ddtheta) and np.all(cmd.ddtheta <= hi) and cmd.fallback
    summary = simulate(model, PAPER.replace(duration=0.5, controller={"prioritization": "qp", "qp_solver": "clarabel",
                                                                         "qp_max_iter": 1})).summary
    assert summary["qp_fallbacks"] == 50


@pytest.mark.parametrize("solver", ["generated", "clarabel"])
def test_closed_loop_qp_keeps_the_limits(paper_model, solver):
    """A 30 s QP run: every limit held, no slack, no fallback, identification and attitude as required. (Below
    5 %, not 1 %: the paper's run is chaotic, and the 1 % time depends on round-off: 16.7 s with Clarabel at its
    default tolerances, beyond 30 s with the generated solver and with Clarabel at 1e-12, which agree to 2e-7 rad.)"""
    scenario = PAPER.replace(duration=30.0, controller={"prioritization": "qp", "qp_solver": solver})
    result = simulate(paper_model, scenario)
    s = result.summary
    assert s["joint_limit_violation_max_rad"] <= 1e-4
    assert s["joint_rate_violation_max"] <= 1e-6 and s["joint_accel_violation_max"] <= 1e-6
    assert s["qp_slack_max"] <= 1e-4 and s["qp_fallbacks"] == 0
    assert s["t_converge_5pct"] is not None and s["t_converge_5pct"] <= 10.0
    assert s["param_error_final_max"] < 0.05 and s["base_attitude_frac_below_2e-4deg"] >= 0.5
    assert s["base_attitude_max_after_10s_deg"] <= 0.01


def test_compare_writes_the_table_and_overlays(tmp_path, capsys):
    import json

    from spacecl.runtime.cli import main as cli
    path = tmp_path / "short.toml"
    path.write_text("duration = 3.0\n")
    assert cli(["compare", str(path), "--out", str(tmp_path / "cmp"), "--quiet", "--solvers", "generated",
                "clarabel"]) == 0
    out = tmp_path / "cmp"
    data = json.loads((out / "comparison.json").read_text())
    assert set(data["position limit: max excess (rad)"]) == {"pinv", "qp", "qp (clarabel)"}
    assert data["QP fallbacks to the pseudoinverse"]["qp"] == 0
    for name in ("comparison.md", "joints_overlay.png", "rates_overlay.png", "attitude_overlay.png",
                 "error_overlay.png", "pinv/summary.json", "qp/summary.json", "qp/joints.png",
                 "qp-clarabel/summary.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "qp-clarabel" / "summary.json").read_text())["scenario"]["controller"]["qp_solver"] == \
        "clarabel"
    printed = capsys.readouterr().out
    assert "| metric | pinv | qp | qp (clarabel) |" in printed
    assert "The two QP solvers, run against each other: joint angles at most" in printed


def test_a_joint_measured_beyond_its_limit_returns_gently():
    """Encoder noise puts a joint that rides its limit a few 1e-5 rad beyond it every other sample; the bound
    then asks for a return at excess / RETURN_TIME, not within one step (which cost the base 0.3 deg)."""
    from spacecl.runtime.qp import RETURN_TIME
    lower, upper, rate, acceleration = (a.tolist() for a in ASYMMETRIC)
    excess = 3e-5
    theta = np.array([upper[0] + excess, lower[1] - excess, -1.0, -1.0, 1.0, 0.7])
    lo, hi, conflict = joint_bounds(theta, np.zeros(6), DT, lower, upper, rate, acceleration, 0.5)
    assert not conflict and lo[0] <= hi[0] and lo[1] <= hi[1]
    assert hi[0] == pytest.approx(-excess / RETURN_TIME / DT, rel=1e-9)        # -3e-3 rad/s^2, not -0.6
    assert lo[1] == pytest.approx(excess / RETURN_TIME / DT, rel=1e-9)         # the same from below
    inside = joint_bounds(theta + [-1e-3 - excess, 1e-3 + excess, 0, 0, 0, 0], np.zeros(6), DT, lower, upper,
                          rate, acceleration, 0.5)
    assert inside[1][0] > 0.0 and inside[0][1] < 0.0
