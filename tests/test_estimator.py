"""The concurrent-learning estimator: the exact step against a matrix exponential (stiff case included),
convergence on exact data, the stack rules and the Eq. (13)/(14) choices."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from spacecl.runtime.numpy_laws import ConcurrentLaw, HistoryStack
from spacecl.runtime.forms import Rows
from spacecl.runtime.scenario import EstimatorConfig

H_STAR = np.array([1 / 30, -0.27, 0.0, 0.43, 13.98, -0.69, 0.13, 16.78, 0.51, 14.05])
DT = 0.01
EXACT_TOL = 1e-10


def config(**changes) -> EstimatorConfig:
    """The paper's estimator (derivative form, concurrent learning) with changes."""
    return dataclasses.replace(EstimatorConfig(form="derivative", law="concurrent"), **changes)


class Estimator(ConcurrentLaw):
    """The concurrent law on the derivative form's rows (z, Psi), its estimate x = h."""

    def __init__(self, cfg: EstimatorConfig, h0, dt: float):
        super().__init__(cfg, h0, dt, rows=6)

    def update(self, z, Psi):
        return super().update(Rows(Psi, z, None, None))

    h = property(lambda self: self.x, lambda self, value: setattr(self, "x", value))


def reference_step(h, Psi, z, gamma, dt):
    """h after dt of dhbar/dt = -gamma (Thetabar hbar - bbar) with D, W frozen, by expm of the augmented system."""
    W, zbar = Psi / np.linalg.norm(z), z / np.linalg.norm(z)
    d = 1.0 / np.linalg.norm(W, axis=0)
    Wd = W * d
    A = np.zeros((11, 11))
    A[:10, :10] = -gamma * Wd.T @ Wd
    A[:10, 10] = gamma * Wd.T @ zbar
    return d * (expm(dt * A) @ np.r_[h / d, 1.0])[:10]


@pytest.mark.parametrize("vanishing", [1.0, 1e-4])
def test_exact_step_matches_matrix_exponential(vanishing):
    """Also when a column of Psi nearly vanishes: lambda(Thetabar) ~ 1e7, far beyond explicit Euler's 2/dt."""
    rng = np.random.default_rng(50)
    Psi = rng.normal(size=(6, 10))
    Psi[:, 3] *= vanishing
    z = Psi @ H_STAR
    h0 = 0.8 * H_STAR
    est = Estimator(config(law="gradient"), h0, DT)
    info = est.update(z, Psi)
    expected = reference_step(h0, Psi, z, 1.0, DT)
    assert np.abs(est.h - expected).max() <= EXACT_TOL * np.abs(expected).max()
    assert info.d.max() > 1e3 if vanishing < 1 else info.d.max() < 1e3


def test_stiff_past_data_matches_the_exponential_where_explicit_euler_diverges():
    """Past points scaled by the D of a current point whose column nearly vanishes: lambda(Thetabar) ~ 1e9."""
    rng = np.random.default_rng(51)
    est = Estimator(config(xi1=0.0), 0.8 * H_STAR, DT)
    past = list(exact_data(rng, 8))
    for z, Psi in past:
        est.update(z, Psi)
    Psi = rng.normal(size=(6, 10))
    Psi[:, 0] *= 1e-5
    z = Psi @ H_STAR
    h0 = est.h.copy()
    W = Psi / np.linalg.norm(z)
    d = 1.0 / np.linalg.norm(W, axis=0)
    gram = W.T @ W + sum((P / np.linalg.norm(y)).T @ (P / np.linalg.norm(y)) for y, P in past)
    rhs = W.T @ (z / np.linalg.norm(z)) + sum((P / np.linalg.norm(y)).T @ (y / np.linalg.norm(y)) for y, P in past)
    theta_bar = gram * np.outer(d, d)
    assert np.linalg.eigvalsh(theta_bar)[-1] * DT > 1e6           # explicit Euler's bound is 2
    A = np.zeros((11, 11))
    A[:10, :10], A[:10, 10] = -theta_bar, d * rhs
    expected = d * (expm(DT * A) @ np.r_[h0 / d, 1.0])[:10]
    info = est.update(z, Psi)
    assert info.p_used == len(past)
    # Both routes lose what the conditioning of Thetabar costs: eps * lambda_max / lambda_min (~1e9 here).
    lam = np.linalg.eigvalsh(theta_bar)
    tol = 10 * np.finfo(float).eps * lam[-1] / lam[0]
    assert np.abs(est.h - expected).max() <= tol * np.abs(expected).max()
    assert np.abs(est.h - H_STAR).max() < np.abs(h0 - H_STAR).max()


def exact_data(rng, count):
    """Exact identification data z = Psi h* with varied regressors."""
    for _ in range(count):
        Psi = rng.normal(size=(6, 10)) * rng.uniform(0.1, 3.0, size=10)
        yield Psi @ H_STAR, Psi


def test_concurrent_learning_converges_on_exact_data_and_beats_the_gradient_law():
    rng = np.random.default_rng(52)
    data = list(exact_data(rng, 600))
    cl = Estimator(config(), 0.8 * H_STAR, DT)
    grad = Estimator(config(law="gradient"), 0.8 * H_STAR, DT)
    for z, Psi in data:
        info = cl.update(z, Psi)
        grad.update(z, Psi)
    error_cl = np.abs(cl.h - H_STAR).max() / np.abs(H_STAR).max()
    error_grad = np.abs(grad.h - H_STAR).max() / np.abs(H_STAR).max()
    assert error_cl < 1e-8
    assert error_grad > 10 * error_cl
    assert info.lambda_min > 0.0 and grad.stack is None


def test_fifo_keeps_the_last_points():
    stack = HistoryStack(3, "fifo")
    rng = np.random.default_rng(53)
    stored = []
    for z, Psi in exact_data(rng, 5):
        assert stack.offer(Psi, z, Psi, np.ones(10), 0.01)
        stored.append(Psi.ravel())
    np.testing.assert_array_equal(sorted(map(tuple, stack.psi)), sorted(map(tuple, stored[-3:])))
    np.testing.assert_allclose(stack.total_gram, sum(stack.gram), rtol=1e-15)


def test_max_min_eig_never_lowers_lambda_min():
    stack = HistoryStack(4, "max_min_eig")
    rng = np.random.default_rng(54)
    previous = 0.0
    for z, Psi in exact_data(rng, 40):
        stack.offer(Psi, z, Psi, np.ones(10), 0.0)
        current = np.linalg.eigvalsh(stack.gram[:stack.size].sum(axis=0))[0]
        if stack.size == stack.capacity:
            assert current >= previous - 1e-12
            previous = current


def test_recording_rule_eq13():
    stack = HistoryStack(5, "fifo")
    rng = np.random.default_rng(55)
    Psi = rng.normal(size=(6, 10))
    assert stack.offer(Psi, np.ones(6), Psi, np.ones(10), 0.01)
    assert not stack.offer(Psi * 1.005, np.ones(6), Psi * 1.005, np.ones(10), 0.01)   # 0.5 % change
    assert stack.offer(Psi * 1.02, np.ones(6), Psi * 1.02, np.ones(10), 0.01)          # 2 % change
    assert stack.size == 2


def test_p_follows_xi2_eq14():
    """Large residual: up to p_high points; once the estimate fits (xi2 small), p_low."""
    rng = np.random.default_rng(56)
    data = list(exact_data(rng, 30))
    est = Estimator(config(capacity=30), 0.5 * H_STAR, DT)
    used = [est.update(z, Psi).p_used for z, Psi in data[:25]]
    assert max(used) == 20
    est.h = H_STAR.copy()
    assert est.update(*data[25]).p_used == 1


def test_zero_z_brings_no_instantaneous_data():
    est = Estimator(config(), 0.8 * H_STAR, DT)
    info = est.update(np.zeros(6), np.zeros((6, 10)))
    np.testing.assert_array_equal(est.h, 0.8 * H_STAR)
    assert info.lambda_min == 0.0 and est.stack.size == 0
