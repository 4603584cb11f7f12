"""The reactionless controller: Eq. (28) makes the true base obey Hbo ds/dt = -Lambda_1 s, the joint task
stays in the null space, and non-physical estimates do not blow up the command."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import random_state
from runtime.controller import ReactionlessController, attitude_error, attitude_error_deg, damped_pinv
from runtime.scenario import ControllerConfig

DT, STEPS = 0.01, 100


def controller(model, **changes):
    cfg = dataclasses.replace(ControllerConfig(), **changes)
    return ReactionlessController(model, cfg, np.array([1.0, 0.0, 0.0, 0.0]), DT, STEPS)


def at_rest_momentum_state(model, seed):
    rng = np.random.default_rng(seed)
    return random_state(rng, model.n, lambda q, t: model.dynamics(q, t, np.zeros(12), model.h_true).H)


def hamilton(a, b):
    return np.r_[a[0] * b[0] - a[1:] @ b[1:], a[0] * b[1:] + b[0] * a[1:] + np.cross(a[1:], b[1:])]


def test_attitude_error_is_minus_the_vector_part_of_the_error_quaternion():
    rng = np.random.default_rng(60)
    q, q_d = rng.normal(size=4), rng.normal(size=4)
    q, q_d = q / np.linalg.norm(q), q_d / np.linalg.norm(q_d)
    np.testing.assert_allclose(attitude_error(q, q_d), -hamilton(q, q_d * [1, -1, -1, -1])[1:], atol=1e-15)
    small = np.r_[np.cos(np.radians(0.01) / 2), np.sin(np.radians(0.01) / 2), 0, 0]
    np.testing.assert_allclose(attitude_error_deg(small, np.r_[1.0, 0, 0, 0]), [0.01], rtol=1e-9)


def test_reference_trajectories(paper_model):
    """theta_d,i = pi/4 sin(2 pi t / T_i), T_i = 100 / i (Eq. 30 and Section 5)."""
    theta_d, dtheta_d, ddtheta_d = controller(paper_model).reference(np.array([12.5]))
    i = np.arange(1, 7)
    w = 2 * np.pi * i / 100
    np.testing.assert_allclose(theta_d[0], np.pi / 4 * np.sin(w * 12.5), rtol=1e-14)
    np.testing.assert_allclose(dtheta_d[0], np.pi / 4 * w * np.cos(w * 12.5), rtol=1e-14)
    np.testing.assert_allclose(ddtheta_d[0], -w ** 2 * theta_d[0], rtol=1e-12)


@pytest.mark.parametrize("seed", [61, 62, 63])
def test_true_model_gives_the_closed_loop_of_eq_29(paper_model, seed):
    """With h_hat = h*: Hbo (deta_ref - dw_b) = -Lambda_1 s for the true base response to the command."""
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, seed)
    ctl = controller(model)
    cmd = ctl.command(7, qb, theta, nu, model.h_true)
    dnu, _ = model.base_response(qb, theta, nu, cmd.ddtheta, model.h_true)
    Hbo = model.attitude_dynamics(qb, theta, nu, model.h_true).Hbo
    deta_ref, s = ctl.reference_velocity(qb[3:7], nu[3:6])
    lambda_1 = Hbo / 2 + ControllerConfig().xi4 * np.eye(3)
    np.testing.assert_allclose(Hbo @ (deta_ref - dnu[3:6]), -lambda_1 @ s, atol=1e-9 * np.abs(Hbo).max())
    assert not cmd.damped and not cmd.hbo_indefinite


def test_joint_task_stays_in_the_null_space(paper_model):
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 64)
    h_hat = 0.8 * model.h_true
    with_pd = controller(model).command(30, qb, theta, nu, h_hat).ddtheta
    without = controller(model, joint_feedback=False).command(30, qb, theta, nu, h_hat).ddtheta
    Hbmo = model.attitude_dynamics(qb, theta, nu, h_hat).Hbmo
    assert np.abs(with_pd - without).max() > 1e-3
    np.testing.assert_allclose(Hbmo @ with_pd, Hbmo @ without, atol=1e-12 * np.abs(Hbmo).max())


def test_damped_pseudoinverse_is_exact_when_well_conditioned_and_bounded_when_not():
    rng = np.random.default_rng(65)
    A = rng.normal(size=(3, 6))
    pinv, sigma, damped = damped_pinv(A, 1e-2)
    np.testing.assert_allclose(pinv, np.linalg.pinv(A), atol=1e-12)
    assert not damped and sigma > 1e-2
    for scale in (1e-3, 1e-6, 0.0):
        B = A.copy()
        B[2] = B[0] + scale * rng.normal(size=6)           # nearly rank 2
        pinv, sigma, damped = damped_pinv(B, 1e-2)
        assert damped and np.isfinite(pinv).all()
        assert np.linalg.norm(pinv, 2) <= 1 / 1e-2 * (1 + 1e-9), "||Hbmo^+|| must stay below 1/sigma_min"


def test_indefinite_or_non_physical_estimates_keep_the_command_finite(paper_model):
    model = paper_model
    qb, theta, nu = at_rest_momentum_state(model, 66)
    ctl = controller(model)
    bad_inertia = model.h_true.copy()
    bad_inertia[4:10] = -60.0 * np.array([1, 0, 0, 1, 0, 1])       # makes Hbo_hat indefinite
    Hbo = model.attitude_dynamics(qb, theta, nu, bad_inertia).Hbo
    assert np.linalg.eigvalsh(Hbo)[0] < 0
    cmd = ctl.command(10, qb, theta, nu, bad_inertia)
    assert cmd.hbo_indefinite and np.isfinite(cmd.ddtheta).all()
    reference = ctl.command(10, qb, theta, nu, model.h_true).ddtheta
    assert np.abs(cmd.ddtheta).max() < 100 * max(np.abs(reference).max(), 1.0)
    for inv_mass in (0.0, -0.01):                                  # 1/m crossing zero: clipped to the floor
        h = model.h_true.copy()
        h[0] = inv_mass
        assert np.isfinite(ctl.command(10, qb, theta, nu, h).ddtheta).all()
