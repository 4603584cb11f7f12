"""The generated controller step with the bounded QP (`<model>_controller_qp_step`, codegen/control.py) against
controller_step and qp_step composed here by hand, on inputs recorded along a closed-loop run (bounds active,
a dropout with its hold and braking, fallbacks forced by qp_rel_tol = 0); the state it keeps is the command it
issued; and in closed loop it gives Clarabel's trajectory (runtime/qp.py, tolerances 1e-12)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bench_qp_solvers import random_instances, tight_clarabel  # noqa: E402
from spacecl.codegen import qp  # noqa: E402
from spacecl.codegen.layout import field_slices  # noqa: E402
from conftest import PAPER  # noqa: E402
from spacecl.runtime import simulation  # noqa: E402
from spacecl.runtime.controller import Controller, controller_parameters  # noqa: E402
from spacecl.runtime.scenario import Scenario  # noqa: E402
from spacecl.runtime import run_start

DT = 0.01
# joints started at and near their rate limit (0.5 rad/s): the QP's bounds are active from the first step, and the
# attitude task is beyond them on some steps (slack > 0)
NEAR_LIMITS = {"joint_rates": [0.5, -0.5, 0.48, -0.48, 0.5, 0.3]}
RECORDED = Scenario(duration=1.5, seed=4).replace(capture=NEAR_LIMITS, faults={"dropout": [[0.5, 0.8]]},
                                                    controller={"prioritization": "qp"})
TRAJECTORY = {"theta": 1e-6, "qb": 1e-7}    # generated against Clarabel, 20 s of the paper's run (measured: 1.5e-7,
COMMAND_5S = 1e-9                           # 1.5e-8 and, over the first 5 s, 2.9e-10 in the command)


class _Recorder(Controller):
    """The run's controller, remembering each step's state and inputs."""

    log: list = []

    def step(self, t, smp, h_hat):
        _Recorder.log.append((self.state, t, smp, np.array(h_hat)))
        return super().step(t, smp, h_hat)


@pytest.fixture(scope="module")
def recorded(paper_model):
    """(state, t, qb, theta, nu, h_hat, usable) of every step of RECORDED; a step without a sample gets the last
    sample's values (the step must ignore them)."""
    _Recorder.log = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(run_start, "Controller", _Recorder)
        simulation.simulate(paper_model, RECORDED, stepwise=True)      # the loop that calls the patched class
    assert len(_Recorder.log) == RECORDED.steps            # every step went through the recorder
    steps, last = [], None
    for state, t, smp, h_hat in _Recorder.log:
        last = smp or last
        steps.append((state, t, last.qb, last.theta, last.nu, h_hat, float(smp is not None)))
    return steps


def _parameters(model, **changes):
    p = controller_parameters(model, RECORDED, np.array([1.0, 0.0, 0.0, 0.0]))
    for name, value in changes.items():
        p[field_slices(model.manifest["layouts"]["controller_parameters"])[name]] = value
    return p


def _rates_now(P, S, state, nu):
    """The joint rates a usable sample gives the state: its own at the first one, else the dead-reckoned ones
    corrected towards them at dt / rate_time."""
    if state[S["has_prev"]][0] <= 0:
        return nu[6:]
    rates = state[S["rates"]]
    return rates + min(P["dt"][0] / P["rate_time"][0], 1.0) * (nu[6:] - rates)


def _by_hand(model, p, state, t, qb, theta, nu, h_hat, usable):
    """controller_step, then qp_step on its tasks from a usable sample: the QP's command if it converged, else
    the pseudoinverse's clipped into qp_bounds, with `last` and `rates` of the state from the command issued."""
    P = {k: p[v] for k, v in field_slices(model.manifest["layouts"]["controller_parameters"]).items()}
    S = field_slices(model.manifest["layouts"]["controller_state"])
    pinv = model.controller_step(state, [t], qb, theta, nu, h_hat, [usable], p)
    state_next, ddtheta = pinv.controller_state_next.copy(), pinv.ddtheta.copy()
    diag = list(pinv.controller_diagnostics)
    if not usable:
        return state_next, ddtheta, diag + [0.0, 0.0, 0.0, 0.0]
    limits = (P["position_lower"] + P["position_margin"], P["position_upper"] - P["position_margin"],
              P["rate_limit"] - P["rate_margin"], P["acceleration_limit"], P["dt"])      # the margins inside
    solved = model.qp_step(pinv.Hbmo, pinv.b, pinv.bound, theta, nu[6:], *limits, P["qp_slack_weight"], P["braking"],
                           P["qp_rel_tol"])
    converged = bool(solved.converged[0])
    if not converged:                                    # the pseudoinverse command, clipped into the joint bounds
        lo, hi, _ = model.qp_bounds(theta, nu[6:], *limits, P["braking"])
        ddtheta = np.minimum(np.maximum(ddtheta, lo), hi)
    else:
        ddtheta = solved.ddtheta
        diag[0], diag[1] = np.nan, 0.0                   # sigma_min and damped: of the pseudoinverse command only
    state_next[S["last"]] = ddtheta
    state_next[S["rates"]] = _rates_now(P, S, state, nu) + P["dt"] * ddtheta
    return state_next, ddtheta, diag + [np.abs(solved.slack).max() if converged else 0.0, float(not converged),
                                        float(solved.bound_conflict[0]), float(solved.iterations[0])]


@pytest.mark.parametrize("rel_tol", [1e-14, 0.0])
def test_the_step_is_controller_step_and_qp_step_composed(paper_model, recorded, rel_tol):
    """Every recorded step, to the last bit: qp_rel_tol = 1e-14 (the default: the QP converges, its bounds active
    on most steps) and 0 (the optimality test then holds only where the projected dual gradient is exactly zero:
    1 of the 120 usable steps here; every other step falls back to the pseudoinverse)."""
    p = _parameters(paper_model, qp_rel_tol=rel_tol)
    fields = [f["name"] for f in paper_model.manifest["layouts"]["controller_qp_diagnostics"]]
    counts = dict.fromkeys(("holding", "qp_fallback", "qp", "qp_differs"), 0)
    for inputs in recorded:
        ours = paper_model.controller_qp_step(*inputs[:1], [inputs[1]], *inputs[2:6], [inputs[6]], p)
        state_next, ddtheta, diag = _by_hand(paper_model, p, *inputs)
        np.testing.assert_array_equal(ours.ddtheta, ddtheta)
        np.testing.assert_array_equal(ours.controller_state_next, state_next)
        np.testing.assert_array_equal(ours.controller_qp_diagnostics, diag)
        flags = dict(zip(fields, diag))
        counts["holding"] += flags["holding"]
        counts["qp_fallback"] += flags["qp_fallback"]
        used = not (flags["holding"] or flags["qp_fallback"])
        counts["qp"] += used
        pinv = paper_model.controller_step(*inputs[:1], [inputs[1]], *inputs[2:6], [inputs[6]], p).ddtheta
        counts["qp_differs"] += used and np.abs(pinv - ddtheta).max() > 1e-6
    unusable = sum(1 for inputs in recorded if not inputs[6])      # the dropout's 30 (10 held, 20 braking) and
    assert counts["holding"] == unusable >= 30                     # the samples the estimator rejected
    if rel_tol:
        assert counts["qp_fallback"] == 0 and counts["qp_differs"] >= 20      # bounds active
    else:
        assert counts["qp_fallback"] + counts["qp"] == len(recorded) - unusable and counts["qp_fallback"] >= 100


def test_the_state_keeps_the_command_issued(paper_model, recorded):
    """`last` is the command, `rates` the sample's joint rates (filtered: `_rates_now`; the last rates while
    holding) plus dt times it."""
    p = _parameters(paper_model)
    P = {k: p[v] for k, v in field_slices(paper_model.manifest["layouts"]["controller_parameters"]).items()}
    S = field_slices(paper_model.manifest["layouts"]["controller_state"])
    for state, t, qb, theta, nu, h_hat, usable in recorded:
        ours = paper_model.controller_qp_step(state, [t], qb, theta, nu, h_hat, [usable], p)
        np.testing.assert_array_equal(ours.controller_state_next[S["last"]], ours.ddtheta)
        before = _rates_now(P, S, state, nu) if usable else state[S["rates"]]
        np.testing.assert_array_equal(ours.controller_state_next[S["rates"]], before + DT * ours.ddtheta)


def test_the_runtime_controller_runs_the_generated_step_alone(paper_model, recorded):
    """qp_solver = "generated": Controller.step returns the step's command and diagnostics and keeps its state,
    nothing patched (the Command of a converged step: sigma_min NaN, slack the step's)."""
    p = _parameters(paper_model)
    ctl = Controller(paper_model, RECORDED, np.array([1.0, 0.0, 0.0, 0.0]))
    assert ctl.function == "controller_qp_step"
    from spacecl.runtime.sensors import Sample
    slacks = 0
    for state, t, qb, theta, nu, h_hat, usable in recorded:
        ctl._step.inputs[0][:] = state
        cmd = ctl.step(t, Sample(t, qb, theta, nu) if usable else None, h_hat)
        ours = paper_model.controller_qp_step(state, [t], qb, theta, nu, h_hat, [usable], p)
        np.testing.assert_array_equal(cmd.ddtheta, ours.ddtheta)
        np.testing.assert_array_equal(ctl.state, ours.controller_state_next)
        d = dict(zip([f["name"] for f in paper_model.manifest["layouts"]["controller_qp_diagnostics"]],
                     ours.controller_qp_diagnostics))
        assert cmd.slack == d["qp_slack"] and cmd.fallback == bool(d["qp_fallback"]) and not cmd.almost
        assert np.isnan(cmd.sigma_min) == (not usable or not d["qp_fallback"])
        slacks += cmd.slack > 0
    assert slacks >= 5


def test_skipping_the_calls_after_convergence_changes_nothing():
    """qp_solve with the short circuit equals the one that evaluates every call, to the bit: converged instances
    and ones that never converge (rel_tol = 0), where `iterations` is the full ITERATIONS."""
    short, full = qp.qp_solve(6), qp.qp_solve(6, short_circuit=False)
    never = 0
    for kind, A, b, t, lo, hi, w in random_instances(np.random.default_rng(130), 60):
        for rel_tol in (1e-14, 0.0):
            ours, theirs = ([np.array(v) for v in f(A, b, t, lo, hi, w, rel_tol)] for f in (short, full))
            for a, c in zip(ours, theirs):
                np.testing.assert_array_equal(a, c, err_msg=kind)
            if not ours[2]:
                never += 1
                assert ours[3].item() == qp.ITERATIONS
    assert never >= 10
    assert [f.class_name() for f in short.find_functions()].count("Switch") == 1       # the skip is really there


def test_in_closed_loop_the_generated_qp_gives_clarabels_trajectory(paper_model):
    """20 s of the paper's run with the QP (its rate bounds active from 5 s: there the pseudoinverse leaves the
    rate limit, the QP keeps it exactly): the generated solver against Clarabel at 1e-12."""
    scenario = PAPER.replace(duration=20.0, controller={"prioritization": "qp"})
    ours = simulation.simulate(paper_model, scenario)
    with tight_clarabel():
        theirs = simulation.simulate(paper_model, scenario.replace(controller={"qp_solver": "clarabel"}))
    pinv = simulation.simulate(paper_model, scenario.replace(controller={"prioritization": "pinv"}))
    for name, tol in TRAJECTORY.items():
        assert np.abs(ours.series[name] - theirs.series[name]).max() <= tol, name
    first = ours.series["t"][:-1] < 5.0
    assert np.abs(ours.series["ddtheta_cmd"][:-1][first] - theirs.series["ddtheta_cmd"][:-1][first]).max() <= COMMAND_5S
    s = ours.summary
    assert s["qp_fallbacks"] == 0 and s["qp_slack_max"] <= 1e-9
    assert s["joint_limit_violation_max_rad"] == 0 and s["joint_rate_violation_max"] == 0
    assert s["joint_accel_violation_max"] == 0
    assert pinv.summary["joint_rate_violation_max"] > 1e-2
