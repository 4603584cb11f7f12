"""The torque drive (issue 22, item 3): the generated torque_drive (computed torque at the last accepted sample
with drive_model's choice of h_control or the prior mean, clipped at the effort limits) against a numpy oracle on
the model's generated H and c; drive_model against the summary's parameter scales; the C loop (in process and the
host executable) equal to the stepwise loop to the last bit with and without binding effort limits; the prior
mean in the drive until the estimate is confident; the applied torque within the limits; the summary's torque
figures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spacecl.runtime.engine import simulate_engine
from spacecl.runtime.model import JointLimits
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.run_summary import parameter_scale
from spacecl.runtime.simulation import simulate
from conftest import PAPER, assert_same_run, random_state
from test_engine import NOT_LOGGED, NOT_SUMMARIZED

# paper6dof's commanded torques over the first 3 s reach about [4.2, 4.5, 25, 15, 4.2, 37] N m (both scenarios
# below): these limits bind on joints 1, 2, 4 and 6.
BINDING = np.array([3.0, 3.0, 1e6, 10.0, 1e6, 30.0])
NONE = np.full(6, np.inf)
SCENARIOS = {"noise-free, concurrent": PAPER.replace(duration=3.0, drive="torque"),
             "nominal sensors, information law": Scenario().replace(duration=3.0, drive="torque"),
             "nominal sensors, QP within the efforts": Scenario().replace(
                 duration=3.0, drive="torque", controller={"prioritization": "qp", "qp_effort": True})}


def with_effort(model, effort):
    """The model with other effort limits (the torque drive takes them as an input: no new library)."""
    lim = model.limits
    return dataclasses.replace(model, limits=JointLimits(lim.lower, lim.upper, lim.rate, lim.acceleration,
                                                         np.asarray(effort, float)))


def oracle(model, qb, theta, nu, ddtheta, h, effort):
    """Computed torque by numpy from the generated H and c: the base rows H_bb a_b + H_bm ddtheta + c_b = 0 give
    the base's acceleration a_b, the joint rows tau = H_mb a_b + H_mm ddtheta + c_m; then the clip at effort."""
    H, c = model.dynamics(qb, theta, nu, h)
    a_b = -np.linalg.solve(H[:6, :6], H[:6, 6:] @ ddtheta + c[:6])
    tau = H[6:, :6] @ a_b + H[6:, 6:] @ ddtheta + c[6:]
    return tau, np.clip(tau, -effort, effort)


def test_generated_torque_drive_matches_the_numpy_oracle(paper_model):
    rng = np.random.default_rng(22)
    n, h = paper_model.n, paper_model.h_true
    bound_seen = 0
    for _ in range(20):
        qb, theta, nu = random_state(rng, n)
        ddtheta = rng.normal(scale=0.5, size=n)
        tau_ref, _ = oracle(paper_model, qb, theta, nu, ddtheta, h, NONE)
        effort = np.where(rng.random(n) < 0.5, np.inf, np.abs(tau_ref) * rng.uniform(0.3, 1.5, n))
        tau_cmd, tau_applied = paper_model.torque_drive(qb, theta, nu, ddtheta, h, effort)
        _, applied_ref = oracle(paper_model, qb, theta, nu, ddtheta, h, effort)
        scale = np.abs(tau_ref).max()
        assert np.abs(tau_cmd - tau_ref).max() <= 1e-10 * scale
        assert np.abs(tau_applied - applied_ref).max() <= 1e-10 * scale
        assert np.array_equal(tau_applied, np.clip(tau_cmd, -effort, effort))        # the clip itself: exact
        assert (np.abs(tau_applied) <= effort).all()
        bound_seen += int((np.abs(tau_cmd) > effort).sum())
        free, _ = paper_model.torque_drive(qb, theta, nu, ddtheta, h, NONE)
        assert np.array_equal(free, tau_cmd)
        assert np.array_equal(paper_model.torque_drive(qb, theta, nu, ddtheta, h, NONE)[1], tau_cmd)   # inf: no clip
    assert bound_seen > 10


def test_a_nan_torque_stays_nan_after_the_clip(paper_model):
    """fmin/fmax would make a NaN torque -effort, a finite push from nothing: the clip keeps it NaN (so the plant's
    state goes NaN and the run stops as diverged)."""
    fn = paper_model.workspace().torque_drive
    qb, theta, nu = random_state(np.random.default_rng(3), paper_model.n)
    for buffer, value in zip(fn.inputs, (qb, theta, nu, np.r_[np.nan, np.zeros(5)], paper_model.h_true,
                                         np.r_[1.0, np.full(5, np.inf)])):
        buffer[:] = value
    fn.call_unchecked()
    assert np.isnan(fn.outputs[0]).any() and np.array_equal(np.isnan(fn.outputs[1]), np.isnan(fn.outputs[0]))


@pytest.mark.parametrize("how", ["in-process", "c"])
@pytest.mark.parametrize("effort", [NONE, BINDING], ids=["no effort limits", "binding effort limits"])
@pytest.mark.parametrize("case", list(SCENARIOS))
def test_the_c_loop_runs_the_torque_drive_as_the_stepwise_loop(paper_model, case, effort, how):
    model, scenario = with_effort(paper_model, effort), SCENARIOS[case]
    ours = simulate(model, scenario) if how == "in-process" else simulate_engine(model, scenario, "c")
    theirs = simulate(model, scenario, stepwise=True)
    assert ours.summary["loop"] == "c" and theirs.summary["loop"] == "python"
    assert_same_run(ours, theirs, NOT_LOGGED[how], NOT_SUMMARIZED[how])     # every channel's bits
    assert np.isfinite(ours.series["tau_applied"][:-1]).all()
    clipped = ours.summary["joint_effort_clipped_s"]
    if "within the efforts" not in case:             # there the commands are scaled within them (clipped less)
        assert (clipped > 0.5) if effort is BINDING else clipped == 0.0


@pytest.mark.parametrize("case", list(SCENARIOS)[:2])
def test_the_applied_torque_never_exceeds_the_effort_limits(paper_model, case):
    result = simulate(with_effort(paper_model, BINDING), SCENARIOS[case])
    cmd, applied = result.series["tau_cmd"][:-1], result.series["tau_applied"][:-1]
    assert (np.abs(applied) <= BINDING).all()
    assert np.array_equal(applied, np.clip(cmd, -BINDING, BINDING))
    assert (np.abs(cmd) > BINDING).any(axis=0)[[0, 1, 3, 5]].all()      # the limits did bind
    assert np.isnan(result.series["tau_cmd"][-1]).all() and np.isnan(result.series["tau_applied"][-1]).all()


def test_the_summary_reports_the_torques_and_the_time_clipped(paper_model):
    scenario = SCENARIOS["noise-free, concurrent"]
    result = simulate(with_effort(paper_model, BINDING), scenario)
    s, cmd = result.summary, result.series["tau_cmd"][:-1]
    assert s["joint_torque_max_nm"] == np.abs(cmd).max(axis=0).tolist()
    assert s["joint_effort_violation_max_nm"] == float(np.maximum(np.abs(cmd) - BINDING, 0.0).max())
    assert s["joint_effort_violation_max_nm"] > 5.0       # joint 6: about 37 N m against 30
    assert s["joint_effort_clipped_s"] == pytest.approx((np.abs(cmd) > BINDING).any(axis=1).sum() * scenario.dt)
    free = simulate(paper_model, scenario).summary
    assert free["joint_effort_violation_max_nm"] == 0.0 and free["joint_effort_clipped_s"] == 0.0
    assert free["joint_torque_max_nm"] != s["joint_torque_max_nm"]      # the clipped torques drove another run
    assert "tau_cmd" in result.series and result.series.keys() >= {"tau_applied"}
    acceleration = simulate(paper_model, scenario.replace(drive="acceleration"))
    assert "joint_torque_max_nm" not in acceleration.summary and "tau_cmd" not in acceleration.series


def _drive_model(model, h, h_sigma, h_prior, confidence):
    fn = model.workspace().drive_model          # unchecked: a NaN sigma is an input it takes
    for buffer, value in zip(fn.inputs, (h, h_sigma, h_prior, confidence)):
        buffer[:] = value
    fn.call_unchecked()
    return fn.outputs[0].copy(), float(fn.outputs[1][0])


def test_the_drive_model_is_the_estimate_once_every_sigma_is_within_its_share_of_the_scale(paper_model):
    """drive_model against parameter_scale (the summary's identification_scale): the estimate exactly when every
    h_sigma_i <= confidence x scale_i (the boundary included), else the prior; a NaN sigma keeps the estimate."""
    rng = np.random.default_rng(7)
    h_prior = paper_model.h_true * 1.3
    chosen = {True: 0, False: 0}
    for trial in range(200):
        h = paper_model.h_true * rng.uniform(0.5, 1.5, 10)
        if trial % 7 == 0:
            h[1:4] = rng.normal(scale=1e-5, size=3)              # a CoM at the joint: the 1 mm floor
        confidence = rng.choice([0.01, 0.1, 0.5])
        scale = parameter_scale(h)
        share = rng.uniform(0.2, 1.05, 10) if trial % 2 else rng.uniform(0.2, 0.99, 10)
        sigma = share * confidence * scale
        confident = bool(np.all(sigma <= confidence * scale))
        h_drive, flag = _drive_model(paper_model, h, sigma, h_prior, confidence)
        assert flag == float(confident)
        assert np.array_equal(h_drive, h if confident else h_prior)
        chosen[confident] += 1
        edge = sigma.copy()
        edge[trial % 10] = confidence * scale[trial % 10]          # on the boundary: within
        h_edge, flag_edge = _drive_model(paper_model, h, np.minimum(edge, confidence * scale), h_prior, confidence)
        assert flag_edge == 1.0 and np.array_equal(h_edge, h)
    assert min(chosen.values()) > 30                                  # both choices tried
    h_nan, flag_nan = _drive_model(paper_model, paper_model.h_true, np.full(10, np.nan), h_prior, 0.1)
    assert flag_nan == 1.0 and np.array_equal(h_nan, paper_model.h_true)   # no covariance: the estimate


def _prior_torques(model, result, h_prior):
    """tau_cmd of every row but the last had the drive used h_prior at the row's sample and command."""
    s = result.series
    out = []
    for k in range(len(s["t"]) - 1):
        qb, theta, nu = s["measured_qb"][k], s["measured_theta"][k], s["measured_nu"][k]
        out.append(model.torque_drive(qb, theta, nu, s["ddtheta_applied"][k], h_prior, NONE).tau_cmd)
    return np.array(out)


def test_the_torque_drive_takes_the_prior_mean_until_the_estimate_is_confident(paper_model):
    """Nominal sensors, information law, 5 s, drive_confidence 0.01 (this arm's estimate is at 1.7 % when its data
    become well posed, at 2.87 s, so that the default 1 changes nothing here): the drive's torques are the prior mean's (the estimator's h_control
    before any data) up to the first step whose estimate has every h_sigma within drive_confidence of its scale,
    and the estimate's from there on; drive_confidence = 1e6 keeps the estimate throughout, as without the gate."""
    scenario = SCENARIOS["nominal sensors, information law"].replace(duration=5.0, drive_confidence=0.01)
    gated, free = simulate(paper_model, scenario), simulate(paper_model, scenario.replace(drive_confidence=1e6))
    for result in (gated, free):      # every sample accepted, no projection: the drive's h_control is the row's h
        assert result.summary["projections"] == 0 and np.all(result.series["rejected"][:-1] < 0)
    s = gated.series
    h_prior = s["h"][0]                                          # no data yet: the prior mean
    tau, prior = s["tau_cmd"][:-1], _prior_torques(paper_model, gated, h_prior)
    # row k's drive has row k's estimate h and its sigma, the series' h_sigma of row k - 1 (logged after the commit)
    scales = np.array([parameter_scale(h) for h in s["h"][1:-1]])
    confident = np.all(s["h_sigma"][:-2] <= scenario.drive_confidence * scales, axis=1)
    switch = 1 + int(np.argmax(confident))
    assert confident[switch - 1] and 1 < switch < len(tau) - 50, switch    # the switch falls inside the run
    np.testing.assert_allclose(tau[:switch], prior[:switch], rtol=1e-12, atol=1e-9)
    assert np.all(np.abs(tau[switch:] - prior[switch:]).max(axis=1) > 1e-9)    # the estimate's, not the prior's
    posed = int(np.argmax(free.series["well_posed"][:-1] > 0))
    assert 0 < posed < switch                     # ungated, the estimate drove from well posed on: a difference
    free_prior = _prior_torques(paper_model, free, h_prior)
    assert np.abs(free.series["tau_cmd"][posed + 1:switch] - free_prior[posed + 1:switch]).max() > 1e-6


def test_the_generated_joint_dynamics_are_the_torque_drives_torques_as_an_affine_map(paper_model):
    """joint_dynamics' Hs, cs against the numpy oracle's Schur complement of the generated H (Hs = H_mm - H_mb
    H_bb^-1 H_bm, cs = c_m - H_mb H_bb^-1 c_b) and against torque_drive: tau = Hs ddtheta + cs."""
    rng = np.random.default_rng(23)
    n = paper_model.n
    for _ in range(10):
        qb, theta, nu = random_state(rng, n)
        h = paper_model.h_true * rng.uniform(0.5, 1.5, 10)
        H, c = paper_model.dynamics(qb, theta, nu, h)
        Hs, cs = paper_model.joint_dynamics(qb, theta, nu, h)
        K = H[6:, :6] @ np.linalg.inv(H[:6, :6])
        np.testing.assert_allclose(Hs, H[6:, 6:] - K @ H[:6, 6:], rtol=1e-11, atol=1e-11 * np.abs(Hs).max())
        np.testing.assert_allclose(cs, c[6:] - K @ c[:6], rtol=1e-11, atol=1e-11 * np.abs(cs).max())
        assert np.array_equal(Hs, Hs.T) or np.abs(Hs - Hs.T).max() <= 1e-13 * np.abs(Hs).max()
        assert np.linalg.eigvalsh(0.5 * (Hs + Hs.T)).min() > 0
        ddtheta = rng.normal(size=n)
        tau, _ = paper_model.torque_drive(qb, theta, nu, ddtheta, h, NONE)
        np.testing.assert_allclose(Hs @ ddtheta + cs, tau, rtol=1e-11, atol=1e-11 * np.abs(tau).max())


def _effort_scaling(Hs, cs, effort, lo, hi, u):
    import casadi as ca
    from spacecl.codegen import qp
    n = len(u)
    sx = [ca.SX.sym("Hs", n, n), ca.SX.sym("cs", n), ca.SX.sym("effort", n), ca.SX.sym("lo", n), ca.SX.sym("hi", n),
          ca.SX.sym("u", n)]
    out = ca.Function("f", sx, list(qp.effort_scaling(*sx)))(Hs, cs, effort, lo, hi, u)
    return np.array(out[0]).ravel(), float(out[1])


def test_the_effort_scaling_keeps_the_command_when_it_can_and_the_torques_within_the_efforts_when_not():
    """codegen.qp.effort_scaling on random SPD Hs: a command whose torques are within the efforts comes back
    unchanged (bit for bit); otherwise it moves along the segment to the zero-torque acceleration u0 = -Hs^-1 cs
    until the tightest torque is at its effort, and every torque is within its effort (u0 inside the bounds)."""
    rng = np.random.default_rng(31)
    kept = moved = 0
    for _ in range(300):
        n = 6
        G = rng.normal(size=(n, n))
        Hs = G @ G.T + 0.1 * np.eye(n)
        cs = rng.normal(size=n)
        u0 = -np.linalg.solve(Hs, cs)
        lo, hi = u0 - rng.uniform(0.5, 3.0, n), u0 + rng.uniform(0.5, 3.0, n)
        u = rng.uniform(lo, hi)
        tau = Hs @ u + cs
        effort = np.abs(tau) * rng.uniform(0.6, 2.0, n)
        effort[rng.random(n) < 0.3] = 1e30                       # no limit on some joints
        out, scaled = _effort_scaling(Hs, cs, effort, lo, hi, u)
        if np.all(np.abs(tau) <= effort):
            assert scaled == 0.0 and np.array_equal(out, u)
            kept += 1
            continue
        moved += 1
        lam = np.min(effort / np.abs(tau))
        assert scaled == 1.0 and 0 < lam < 1
        np.testing.assert_allclose(out, u0 + lam * (u - u0), rtol=1e-9, atol=1e-9)
        torques = Hs @ out + cs
        assert np.all(np.abs(torques) <= effort * (1 + 1e-9))
        assert np.isclose(np.max(np.abs(torques) / effort), 1.0, rtol=1e-9)      # the tightest one at its effort
        assert np.all(out >= lo) and np.all(out <= hi)
    assert kept > 20 and moved > 20                               # both cases tried


def test_with_qp_effort_the_commanded_torques_stay_within_the_efforts(paper_model):
    """The paper arm with 50 N m on every joint, nominal sensors, the QP, the torque drive, 200 s: without qp_effort
    the commanded torques pass 50 N m (clipped for 0.01 s of 200 s); with it every commanded torque is within the
    efforts (the drive and the scaling use the same estimate once it is confident, from its first well-posed
    step on this arm) and nothing is clipped."""
    model = with_effort(paper_model, np.full(6, 50.0))
    scenario = Scenario().replace(drive="torque", controller={"prioritization": "qp"})
    plain = simulate(model, scenario)
    within = simulate(model, scenario.replace(controller={"prioritization": "qp", "qp_effort": True}))
    assert np.abs(plain.series["tau_cmd"][:-1]).max() > 50.0 and plain.summary["joint_effort_clipped_s"] > 0
    assert np.abs(within.series["tau_cmd"][:-1]).max() <= 50.0 * (1 + 1e-9)
    assert within.summary["joint_effort_clipped_s"] == 0.0


def test_qp_effort_needs_the_generated_qp():
    from spacecl.runtime.scenario import scenario_from_dict
    from spacecl.errors import ScenarioError
    for controller in ({"qp_effort": True}, {"qp_effort": True, "prioritization": "qp", "qp_solver": "clarabel"}):
        with pytest.raises(ScenarioError, match=r"controller\.qp_effort: needs prioritization = \"qp\" and qp_solver"):
            scenario_from_dict({"controller": controller})
