"""The generated controller step (codegen/control.py, run as C through runtime/controller.py).

Against hand-computed cases: Eq. (28) makes the true base obey Hbo ds/dt = -Lambda_1 s, the joint task stays in
the null space, the damping switches exactly at sigma_min, Lambda_2 is the negative part of Hbo with the
sign of Eq. (26), the fault hold repeats then brakes. Against the oracle (tests/reference/controller.py, the
numpy controller the runtime ran before): every command of recorded closed-loop runs, with and without
sensor noise, faults, joint feedback, and with estimates that make Hbo indefinite.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen import control
from conftest import PAPER, random_state
from tests.reference.controller import ReactionlessController, damped_pinv
from spacecl.runtime import simulation
from spacecl.runtime.controller import REFERENCE_SHARE, Command, Controller, attitude_error_deg, joint_reference
from spacecl.runtime.scenario import ControllerConfig
from spacecl.runtime.sensors import Sample
from spacecl.errors import InputWarning, ScenarioError
from spacecl.runtime import run_start

DT = 0.01
Q_D = np.array([1.0, 0.0, 0.0, 0.0])
COMMAND_TOL = 1e-9        # relative, against the oracle: LAPACK vs unrolled LDL/Jacobi round-off, not more


def run_of(config: ControllerConfig):
    """A noise-free scenario of step DT with this controller section (no margins on the QP's bounds)."""
    return PAPER.replace(controller=config)


def controller(model, **changes) -> Controller:
    return Controller(model, run_of(dataclasses.replace(ControllerConfig(), **changes)), Q_D)


def at_rest_momentum_state(model, seed):
    rng = np.random.default_rng(seed)
    return random_state(rng, model.n, lambda q, t: model.dynamics(q, t, np.zeros(12), model.h_true).H)


def sample(qb, theta, nu, t=0.0) -> Sample:
    return Sample(t, qb, theta, nu)


def hamilton(a, b):
    return np.r_[a[0] * b[0] - a[1:] @ b[1:], a[0] * b[1:] + b[0] * a[1:] + np.cross(a[1:], b[1:])]


def sx(fn, *shapes):
    """Evaluate an SX builder of codegen/control.py on numbers (a CasADi Function made on the fly)."""
    symbols = [ca.SX.sym(f"x{i}", *s) for i, s in enumerate(shapes)]
    out = fn(*symbols)
    out = out if isinstance(out, tuple) else (out,)
    f = ca.Function("f", symbols, list(out))
    return lambda *args: [np.array(v) for v in f(*args)] if len(out) > 1 else np.array(f(*args))


def test_attitude_error_is_minus_the_vector_part_of_the_error_quaternion():
    rng = np.random.default_rng(60)
    error = sx(control.attitude_error, (4, 1), (4, 1))
    for _ in range(5):
        q, q_d = rng.normal(size=4), rng.normal(size=4)
        q, q_d = q / np.linalg.norm(q), q_d / np.linalg.norm(q_d)
        np.testing.assert_allclose(error(q, q_d).ravel(), -hamilton(q, q_d * [1, -1, -1, -1])[1:], atol=1e-15)
    small = np.r_[np.cos(np.radians(0.01) / 2), np.sin(np.radians(0.01) / 2), 0, 0]
    np.testing.assert_allclose(attitude_error_deg(small, np.r_[1.0, 0, 0, 0]), [0.01], rtol=1e-9)


def test_reference_trajectories():
    """theta_d,i = A_i sin(2 pi t / T_i), T_i = 100 / i (Eq. 30 and Section 5; per-joint amplitudes here)."""
    A = np.pi / 4 * np.array([1.0, 0.5, 0.25, 1.0, 0.5, 0.25])
    theta_d, dtheta_d, ddtheta_d = sx(lambda t: control.joint_reference(t, ca.DM(A), 100.0, ca.DM(range(1, 7))),
                                      (1, 1))(12.5)
    w = 2 * np.pi * np.arange(1, 7) / 100
    np.testing.assert_allclose(theta_d.ravel(), A * np.sin(w * 12.5), rtol=1e-14)
    np.testing.assert_allclose(dtheta_d.ravel(), A * w * np.cos(w * 12.5), rtol=1e-14)
    np.testing.assert_allclose(ddtheta_d.ravel(), -w ** 2 * theta_d.ravel(), rtol=1e-12)


def test_the_fourier_series_and_its_derivatives():
    """f_i = sum_k a_ik sin(k w0 t) + b_ik (cos(k w0 t) - 1), its first and second derivatives, each harmonic
    evaluated directly (the generated series uses the angle-addition recurrence); 0 at t = 0."""
    a, b = (np.sin(np.arange(30.0) * c).reshape(6, 5) for c in (0.7, 1.3))
    f = sx(lambda t: control.fourier_series(t, ca.DM(a.ravel()), ca.DM(b.ravel()), 7.0, 6), (1, 1))
    w0, t = 2 * np.pi / 7.0, 12.5
    k = np.arange(1, 6)
    s, c = np.sin(k * w0 * t), np.cos(k * w0 * t)
    expected = (a @ s + b @ (c - 1), a @ (k * w0 * c) - b @ (k * w0 * s), -a @ ((k * w0)**2 * s) - b @ ((k * w0)**2 * c))
    for got, want in zip(f(t), expected):
        np.testing.assert_allclose(np.ravel(got), want, rtol=1e-12, atol=1e-13 * np.abs(want).max())
    assert not np.any(np.ravel(f(0.0)[0]))


def _reference_velocity(q, w, q_d, k1, k2, step=1e-6):
    """(deta_ref, s) from the definitions: delta_eps = -vec(q (x) q_d^*), its rate by a central difference of
    the attitude rotated about the inertial w (q(t) = (cos, sin w/|w|) (x) q)."""
    def delta_eps(q):
        return -hamilton(q, q_d * [1, -1, -1, -1])[1:]

    def rotated(tau):
        angle = np.linalg.norm(w) * tau
        return hamilton(np.r_[np.cos(angle / 2), np.sin(angle / 2) * w / np.linalg.norm(w)], q)

    rate = (delta_eps(rotated(step)) - delta_eps(rotated(-step))) / (2 * step)
    s = k1 * delta_eps(q) - w
    return k1 * rate + k2 * s, s


@pytest.mark.parametrize("seed", [61, 62, 63])
def test_true_model_gives_the_closed_loop_of_eq_29(paper_model, seed):
    """With h_hat = h*: Hbo (deta_ref - dw_b) = -Lambda_1 s for the true base response to the command, deta_ref
    and s computed here from their definitions (Eq. 19-20), not by the controller."""
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, seed)
    q_d = np.r_[0.9, 0.1, -0.3, 0.2] / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    cfg = ControllerConfig()
    cmd = Controller(model, run_of(cfg), q_d).step(0.07, sample(qb, theta, nu), model.h_true)
    dnu, _ = model.base_response(qb, theta, nu, cmd.ddtheta, model.h_true)
    Hbo = model.attitude_dynamics(qb, theta, nu, model.h_true).Hbo
    deta_ref, s = _reference_velocity(qb[3:7], nu[3:6], q_d, cfg.k_o1, cfg.k_o2)
    lambda_1 = Hbo / 2 + cfg.xi4 * np.eye(3)
    np.testing.assert_allclose(Hbo @ (deta_ref - dnu[3:6]), -lambda_1 @ s, atol=1e-7 * np.abs(Hbo).max())
    assert not cmd.damped and not cmd.hbo_indefinite


def test_joint_task_stays_in_the_null_space(paper_model):
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 64)
    h_hat = 0.8 * model.h_true
    with_pd = controller(model).step(0.3, sample(qb, theta, nu), h_hat).ddtheta
    without = controller(model, joint_feedback=False).step(0.3, sample(qb, theta, nu), h_hat).ddtheta
    Hbmo = model.attitude_dynamics(qb, theta, nu, h_hat).Hbmo
    assert np.abs(with_pd - without).max() > 1e-3
    np.testing.assert_allclose(Hbmo @ with_pd, Hbmo @ without, atol=1e-12 * np.abs(Hbmo).max())


@pytest.mark.parametrize("ratio", [0.3, 0.9, 0.99, 1.01, 1.1, 3.0])
def test_damping_switches_at_sigma_min_exactly(ratio):
    """Hbmo with sigma_3 = ratio * sigma_min: damped iff ratio < 1, the command that of the oracle's damped
    pseudoinverse (which is the exact one above the threshold), ||Hbmo^+|| <= 1/sigma_min."""
    rng = np.random.default_rng(65)
    U, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    V, _ = np.linalg.qr(rng.normal(size=(6, 3)))
    sigma_min = 1e-2
    A = U @ np.diag([2.0, 0.5, ratio * sigma_min]) @ V.T
    b, bound = rng.normal(size=3), rng.normal(size=6)
    ddtheta, sigma, damped = sx(lambda A, b, t: control.damped_priority(A, b, t, sigma_min),
                                (3, 6), (3, 1), (6, 1))(A, b, bound)
    pinv, sigma_ref, damped_ref = damped_pinv(A, sigma_min)
    assert bool(damped) == (ratio < 1) == damped_ref
    np.testing.assert_allclose(sigma.item(), ratio * sigma_min, rtol=1e-9)
    np.testing.assert_allclose(ddtheta.ravel(), bound + pinv @ (b - A @ bound), rtol=1e-9)
    if ratio >= 1:
        np.testing.assert_allclose(ddtheta.ravel(), bound + np.linalg.pinv(A) @ (b - A @ bound), rtol=1e-8)
    assert np.linalg.norm(pinv, 2) <= 1 / sigma_min * (1 + 1e-9)


def test_lambda_2_is_the_negative_part_of_hbo():
    """Lambda_2 = sum over zeta_i < 0 of (xi_3 - zeta_i) mu_i mu_i^T (Eq. 26), by numpy's eigh here."""
    rng = np.random.default_rng(66)
    xi3 = 1e-5
    part = sx(lambda H: control.negative_part(H, xi3), (3, 3))
    for zeta in ([2.0, -0.5, 1.0], [-1.0, -3.0, 4.0], [1.0, 2.0, 3.0], [-2.0, -2.0, 5.0]):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        Hbo = Q @ np.diag(zeta) @ Q.T
        Lambda2, indefinite = part(Hbo)
        values, vectors = np.linalg.eigh(Hbo)
        neg = values < 0
        expected = (vectors[:, neg] * (xi3 - values[neg])) @ vectors[:, neg].T
        np.testing.assert_allclose(Lambda2, expected, atol=1e-12 * np.abs(zeta).max())
        assert bool(indefinite) == bool(neg.any())


def test_lambda_2_switch_skips_the_sweeps_only_where_they_find_no_negative_eigenvalue():
    """certainly_definite (Gershgorin discs DEFINITE_MARGIN right of 0) holds for a diagonally dominant Hbo and not
    for an indefinite, a barely definite or a NaN one; where it holds, the Jacobi sweeps find no negative
    eigenvalue (Lambda_2 = 0, the switch's zeros); elsewhere the switch gives the sweeps' Lambda_2 to the bit."""
    rng = np.random.default_rng(67)
    xi3 = 1e-5
    definite = sx(control.certainly_definite, (3, 3))
    part = sx(lambda H: control.negative_part(H, xi3), (3, 3))
    switch = control.negative_part_switch("lambda2")
    margin = control.DEFINITE_MARGIN
    dominant = np.array([[60.0, -4.3, -16.4], [-4.3, 129.5, -0.5], [-16.4, -0.5, 119.3]])   # a paper-run Hbo
    cases = {"dominant": dominant, "diagonal": np.diag([1.0, 2.0, 3.0])}
    for zeta in ([2.0, -0.5, 1.0], [1.0, 2.0, 3.0], [1e-6, 1.0, 2.0], [-1e-9, 1.0, 1.0]):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        cases[f"eig {zeta}"] = Q @ np.diag(zeta) @ Q.T
    edge = np.diag([1.0, 1.0, 1.0])
    edge[0, 1] = edge[1, 0] = 1.0 - 3.0 * margin * 1.001     # rows 0, 1: 1 - radius just above margin * 3 ...
    cases["edge in"] = edge
    edge = edge.copy()
    edge[0, 1] = edge[1, 0] = 1.0 - 3.0 * margin * 0.999     # ... and just below
    cases["edge out"] = edge
    cases["nan"] = np.full((3, 3), np.nan)
    expected = {"dominant": 1, "diagonal": 1, "eig [2.0, -0.5, 1.0]": 0, "eig [1e-06, 1.0, 2.0]": 0,
                "eig [-1e-09, 1.0, 1.0]": 0, "edge in": 1, "edge out": 0, "nan": 0}
    for name, Hbo in cases.items():
        certified = definite(Hbo).item()
        if name in expected:
            assert certified == expected[name], name
        Lambda2, indefinite = part(Hbo)
        out = switch(certified, Hbo, xi3)
        if certified:
            assert not indefinite and np.all(Lambda2 == 0) and np.linalg.eigvalsh(Hbo)[0] > 0, name
            assert np.all(np.array(out[0]) == 0) and np.array(out[1]).item() == 0, name
        else:
            np.testing.assert_array_equal(np.array(out[0]), Lambda2, err_msg=name)
            assert np.array(out[1]).item() == indefinite.item(), name


def test_indefinite_or_non_physical_estimates_keep_the_command_finite(paper_model):
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 66)
    bad_inertia = model.h_true.copy()
    bad_inertia[4:10] = -60.0 * np.array([1, 0, 0, 1, 0, 1])       # makes Hbo_hat indefinite
    Hbo = model.attitude_dynamics(qb, theta, nu, bad_inertia).Hbo
    assert np.linalg.eigvalsh(Hbo)[0] < 0
    cmd = controller(model).step(0.1, sample(qb, theta, nu), bad_inertia)
    assert cmd.hbo_indefinite and np.isfinite(cmd.ddtheta).all()
    reference = controller(model).step(0.1, sample(qb, theta, nu), model.h_true).ddtheta
    assert np.abs(cmd.ddtheta).max() < 100 * max(np.abs(reference).max(), 1.0)
    for inv_mass in (0.0, -0.01):                                  # 1/m crossing zero: clipped to the floor
        h = model.h_true.copy()
        h[0] = inv_mass
        assert np.isfinite(controller(model).step(0.1, sample(qb, theta, nu), h).ddtheta).all()


def test_without_samples_the_command_is_held_then_the_joints_brake(paper_model):
    """hold_reactionless = false, fault_hold = 0.1 s: ten steps repeat the last command, then -rates/dt clipped to
    braking * a_max, with the rates dead-reckoned from the commands."""
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 67)
    ctl = controller(model, hold_reactionless=False)
    last = ctl.step(0.0, sample(qb, theta, nu), model.h_true).ddtheta
    rates = nu[6:] + DT * last
    brake = ControllerConfig().qp_braking * model.limits.acceleration
    for k in range(1, 600):                   # the held command spins the joints up to ~4 rad/s: 4 s of braking
        cmd = ctl.step(k * DT, None, model.h_true)
        expected = last if k * DT <= 0.1 + 1e-12 else np.clip(-rates / DT, -brake, brake)
        np.testing.assert_allclose(cmd.ddtheta, expected, rtol=1e-12, atol=1e-15)
        assert np.isnan(cmd.sigma_min) and not cmd.damped
        rates = rates + DT * cmd.ddtheta
        last = cmd.ddtheta
    assert np.abs(rates).max() < 1e-12        # braked to rest


@pytest.mark.parametrize("prioritization", ["pinv", "qp"])
def test_a_reactionless_hold_brakes_the_joints_and_keeps_the_base_momentum_in_the_arm(paper_model, prioritization):
    """After fault_hold, the hold brakes the joints with the base's share of the momentum kept: Hbo w_b = m - Hbmo
    dtheta goes to 0 (m the base rows' momentum of the samples, here one sample with a base rate), the joints
    come to rest where the base rate allows, every command within the acceleration limits; open-loop braking
    (hold_reactionless = false) leaves the base turning."""
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 69)
    h = model.h_true
    H = model.dynamics(qb, theta, nu, h).H
    nu = nu.copy()
    nu[:6] = -np.linalg.solve(H[:6, :6], H[:6, 6:] @ nu[6:])     # P = L = 0: the captured system at rest
    turning = np.array([2e-4, -1e-4, 1.5e-4])
    nu[3:6] += turning                                          # then the base turning at the last sample
    Hbo, Hbmo, _ = model.attitude_dynamics(qb, theta, nu, h)
    momentum = Hbo @ nu[3:6] + Hbmo @ nu[6:]
    turned = {}
    for reactionless in (True, False):
        ctl = controller(model, prioritization=prioritization, hold_reactionless=reactionless, fault_hold=0.0)
        rates = nu[6:] + DT * ctl.step(0.0, sample(qb, theta, nu), h).ddtheta
        limit = model.limits.acceleration
        for k in range(1, 800):
            cmd = ctl.step(k * DT, None, h)
            assert np.all(np.abs(cmd.ddtheta) <= limit * (1 + 1e-12))
            rates = rates + DT * cmd.ddtheta
        turned[reactionless] = np.linalg.norm(np.linalg.solve(Hbo, momentum - Hbmo @ rates))   # the base's rate
        assert np.abs(rates).max() < 0.05          # braked (the arm carries the base's momentum)
    assert turned[True] < 1e-6 * np.linalg.norm(turning) and turned[False] > 0.5 * np.linalg.norm(turning)


@pytest.mark.parametrize("prioritization", ["pinv", "qp"])
def test_a_non_finite_command_is_not_issued_the_step_holds(paper_model, prioritization):
    """An estimate the arithmetic cannot carry (NaN here; single precision's overflow on the boards) makes the
    law's command NaN: the step holds the last command instead, as without a usable sample, and says so."""
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 68)
    ctl = controller(model, prioritization=prioritization)
    last = ctl.step(0.0, sample(qb, theta, nu), model.h_true).ddtheta
    broken = model.h_true.copy()
    broken[4] = np.nan
    fn = ctl._step
    cmd = ctl.step(DT, sample(qb, theta, nu, DT), broken)
    diag = dict(zip([f["name"] for f in model.manifest["layouts"][ctl.diagnostics]], fn.outputs[2].tolist()))
    np.testing.assert_array_equal(cmd.ddtheta, last)
    assert diag["non_finite"] == 1.0 and diag["holding"] == 1.0 and cmd.non_finite
    cmd = ctl.step(2 * DT, sample(qb, theta, nu, 2 * DT), model.h_true)
    diag = dict(zip([f["name"] for f in model.manifest["layouts"][ctl.diagnostics]], fn.outputs[2].tolist()))
    assert np.isfinite(cmd.ddtheta).all() and diag["non_finite"] == 0.0 and diag["holding"] == 0.0
    assert not cmd.non_finite


class _Recorder(Controller):
    """The generated controller, remembering every step's inputs and command."""

    log: list = []

    def step(self, t, smp, h_hat):
        cmd = super().step(t, smp, h_hat)
        _Recorder.log.append((t, smp, np.array(h_hat), cmd))
        return cmd


def _oracle_replay(model, scenario, q_d, steps, log) -> list[Command]:
    """The oracle driven with the recorded inputs, as the simulation drove it before the step was generated."""
    oracle = ReactionlessController(model, scenario, q_d, steps)
    out = []
    for t, smp, h_hat, _ in log:
        if smp is None:
            out.append(oracle.hold(h_hat))
        else:
            out.append(oracle.command(int(round(t / DT)), smp.qb, smp.theta, smp.nu, h_hat))
            oracle.observe(smp.t, smp.nu[3:6])
    return out


FOURIER = tuple([[0.03 * np.sin(3.0 * i + k + c) for k in range(5)] for i in range(6)] for c in (0.0, 1.0))
RUNS = {
    "paper": PAPER.replace(duration=5.0),
    "no feedback": PAPER.replace(duration=3.0, controller={"joint_feedback": False}),
    "nominal sensors, faults": PAPER.replace(
        duration=5.0, sensors={"preset": "nominal"},
        faults={"dropout": [[1.0, 1.5]], "stale": [[2.0, 2.05]], "nan_at": [3.0], "outlier_at": [3.5]}),
    "gains changed": PAPER.replace(duration=3.0, controller={"k_o1": 2.0, "xi4": 0.5, "sigma_min": 0.5,
                                                             "amplitude": 0.3, "period": 40.0}),
    # the hold's gains away from 1 (braking 0.5 x 2 rad/s^2 and momentum_time 1 s hide a product for a quotient)
    "hold gains changed, dropout": PAPER.replace(
        duration=3.0, sensors={"preset": "nominal"}, faults={"dropout": [[1.0, 1.6]]},
        controller={"qp_braking": 0.25, "momentum_time": 0.4, "rate_time": 0.3, "k_hold": 2.0}),
    "reference per joint": PAPER.replace(duration=3.0, controller={
        "amplitude": [0.3, 0.2, 0.1, 0.3, 0.2, 0.1], "harmonics": [1.0, 1.5, 2.0, 3.0, 0.5, 1.0], "period": 20.0}),
    "bent capture, homing": PAPER.replace(duration=4.0, capture={"theta": [0.4, -0.6, 0.9, -0.2, 0.5, -0.8]},
                                          controller={"theta_home": [0.1, -0.2, 0.3, 0.0, 0.2, -0.3],
                                                      "amplitude": 0.3}),
    "Fourier series, homing": PAPER.replace(duration=4.0, capture={"theta": [0.4, -0.6, 0.9, -0.2, 0.5, -0.8]},
                                            controller={"amplitude": 0.0, "period": 8.0, "fourier_sin": FOURIER[0],
                                                        "fourier_cos": FOURIER[1]}),
}


@pytest.mark.parametrize("run", sorted(RUNS))
def test_every_command_of_a_recorded_run_equals_the_oracle(paper_model, monkeypatch, run):
    scenario = RUNS[run]
    _Recorder.log = []
    monkeypatch.setattr(run_start, "Controller", _Recorder)
    result = simulation.simulate(paper_model, scenario, stepwise=True)     # the loop that calls the patched class
    log = _Recorder.log
    q_d = result.series["qb"][0, 3:7]
    oracle = _oracle_replay(paper_model, scenario, q_d, scenario.steps, log)
    held = 0
    for (t, smp, _, ours), theirs in zip(log, oracle):
        scale = max(np.linalg.norm(theirs.ddtheta), 1e-3)
        assert np.linalg.norm(ours.ddtheta - theirs.ddtheta) <= COMMAND_TOL * scale, f"t = {t}"
        assert (ours.damped, ours.hbo_indefinite) == (theirs.damped, theirs.hbo_indefinite), f"t = {t}"
        held += smp is None
    if run == "nominal sensors, faults":
        assert held >= 50          # the dropout alone is 50 steps: the hold and the braking were compared


def test_estimates_that_make_hbo_indefinite_give_the_oracle_command(paper_model):
    """Lambda_2 acts only where Hbo_hat is indefinite, which no closed-loop run reaches: recorded states with a
    non-physical inertia estimate, replayed through both."""
    model = paper_model
    _Recorder.log = []
    run = simulation.simulate
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(run_start, "Controller", _Recorder)
        run(model, PAPER.replace(duration=1.0), stepwise=True)      # the loop that calls the patched class
    assert len(_Recorder.log) == 100
    bad = model.h_true.copy()
    bad[4:10] = -60.0 * np.array([1, 0, 0, 1, 0, 1])
    log = [(t, smp, bad * (1 + 0.01 * np.sin(t)), None) for t, smp, _, _ in _Recorder.log]
    ours = Controller(model, run_of(ControllerConfig()), Q_D)
    theirs = _oracle_replay(model, run_of(ControllerConfig()), Q_D, len(log), log)
    for (t, smp, h_hat, _), ref in zip(log, theirs):
        cmd = ours.step(t, smp, h_hat)
        assert cmd.hbo_indefinite and ref.hbo_indefinite
        assert np.linalg.norm(cmd.ddtheta - ref.ddtheta) <= COMMAND_TOL * np.linalg.norm(ref.ddtheta), f"t = {t}"


def test_the_joint_reference_keeps_within_each_joints_limits(paper_model):
    """The automatic amplitude: pi/4 on the paper's model (its limits allow it), less on a joint whose rate or
    acceleration limit binds first (a fast reference), each joint within REFERENCE_SHARE of its three limits; a
    given amplitude beyond them is warned about naming the joint; a count other than 1 or n refused."""
    lim = paper_model.limits
    ref = joint_reference(paper_model, PAPER)
    assert np.array_equal(ref.amplitude, np.full(6, math.pi / 4)) and np.array_equal(ref.harmonic, np.arange(1.0, 7.0))
    assert not ref.home.any() and not ref.capture.any() and ref.home_time == 0.0     # the paper's: no blend
    fast = PAPER.replace(controller={"period": 20.0})
    amplitude, harmonic = (ref := joint_reference(paper_model, fast)).amplitude, ref.harmonic
    w = 2 * math.pi * harmonic / 20.0
    share = REFERENCE_SHARE * (1 + 1e-12)
    assert np.all(amplitude <= share * lim.upper) and np.all(amplitude * w <= share * lim.rate)
    assert np.all(amplitude * w**2 <= share * lim.acceleration) and np.all(amplitude <= math.pi / 4)
    assert amplitude[0] == math.pi / 4 and amplitude[5] == pytest.approx(REFERENCE_SHARE * lim.rate[5] / w[5])
    with pytest.warns(InputWarning, match=r"passes the model's limits at joint 1: 1.2 rad, 0.0754 rad/s, 0.00474 "
                                          r"rad/s\^2 against 1.05, .*; joint 2: .*; joint 6: 1.2 rad, 0.452 rad/s"):
        joint_reference(paper_model, PAPER.replace(controller={"amplitude": 1.2}))
    with pytest.raises(ScenarioError, match=r"controller.harmonics: one number or 6 .* got 2"):
        joint_reference(paper_model, PAPER.replace(controller={"harmonics": [1.0, 2.0]}))
