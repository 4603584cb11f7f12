"""The information law (weighted recursive least squares, errors-in-variables compensation, forgetting, outlier
test) on synthetic rows, and the consistency projection. The closed loop is tested in test_robustness.py."""

from __future__ import annotations

import dataclasses

import numpy as np

from spacecl.codegen.spec import inertia_from_parameters
from scipy.linalg import lapack

from spacecl.runtime.estimates import INERTIA_MARGIN, _above_margin, consistent_parameters
from spacecl.runtime.numpy_laws import InformationLaw
from spacecl.runtime.forms import Rows
from spacecl.runtime.scenario import EstimatorConfig

X_STAR = np.array([2.0, -1.0, 0.5, 3.0])
P, R, NE = 4, 3, 5


def config(**changes) -> EstimatorConfig:
    return dataclasses.replace(EstimatorConfig(law="information"), **changes)


def law(covariance, **changes) -> InformationLaw:
    x0 = 0.5 * X_STAR
    return InformationLaw(config(**changes), x0, 10 * np.abs(x0), covariance, 0.01)


def eiv_data(rng, samples: int, sigma: float):
    """Rows A = A0 + sum_j e_j D_j, b = A0 x* + sum_j e_j d_j with e ~ N(0, sigma^2 E): errors in variables."""
    D, d = rng.normal(size=(NE, R, P)), rng.normal(size=(NE, R))
    for _ in range(samples):
        A0 = rng.normal(size=(R, P))
        e = rng.normal(scale=sigma, size=NE)
        yield Rows(A0 + np.einsum("j,jrp->rp", e, D), A0 @ X_STAR + e @ d, D, d)


def test_exact_rows_give_the_truth_and_no_data_keeps_the_guess():
    est = law(np.zeros((NE, NE)))
    np.testing.assert_array_equal(est.x, 0.5 * X_STAR)
    for rows in eiv_data(np.random.default_rng(1), 50, 0.0):
        est.update(rows)
    assert est.well_posed
    np.testing.assert_allclose(est.x, X_STAR, rtol=1e-9)      # the weak prior is outweighed by 1e12 per sample


def test_bias_compensation_removes_the_errors_in_variables_bias():
    """Plain weighted LS shrinks the estimate when A itself is noisy; the compensated one is consistent."""
    sigma = 0.3
    covariance = sigma ** 2 * np.eye(NE)
    plain, compensated = law(covariance, bias_compensation=False), law(covariance)
    for rows in eiv_data(np.random.default_rng(2), 20000, sigma):
        plain.update(rows)
        compensated.update(rows)
    plain_error = np.linalg.norm(plain.x - X_STAR) / np.linalg.norm(X_STAR)
    compensated_error = np.linalg.norm(compensated.x - X_STAR) / np.linalg.norm(X_STAR)
    assert plain_error > 0.05                       # the bias the compensation exists for
    assert compensated_error < plain_error / 10 and compensated_error < 5e-3
    assert compensated.well_posed


def test_residual_covariance_is_first_order_in_the_sensor_errors():
    """S = G Sigma G^T + floor^2, G = d(A x - b)/de at the current estimate: against the empirical spread."""
    rng = np.random.default_rng(3)
    sigma = 1e-3
    est = law(sigma ** 2 * np.eye(NE), residual_floor=1e-12)
    D, d = rng.normal(size=(NE, R, P)), rng.normal(size=(NE, R))
    A0 = rng.normal(size=(R, P))
    residuals = []
    for _ in range(20000):
        e = rng.normal(scale=sigma, size=NE)
        residuals.append((A0 + np.einsum("j,jrp->rp", e, D)) @ est.x - (A0 @ est.x + e @ d))
    S = est.residual_covariance(Rows(A0, A0 @ est.x, D, d))
    np.testing.assert_allclose(np.cov(np.array(residuals), rowvar=False), S, rtol=0.05, atol=0.05 * np.abs(S).max())


def test_outlier_distance_flags_a_gross_error_only():
    rng = np.random.default_rng(4)
    sigma = 1e-3
    est = law(sigma ** 2 * np.eye(NE))
    data = list(eiv_data(rng, 300, sigma))
    assert np.isnan(est.outlier_distance(data[0]))            # not well posed yet: no test
    for rows in data[:-1]:
        est.update(rows)
    clean = data[-1]
    assert est.outlier_distance(clean) < 5.0
    gross = clean._replace(b=clean.b + 100 * sigma)
    assert est.outlier_distance(gross) > 20.0


def test_forgetting_tracks_a_change_that_the_full_memory_averages_away():
    rng = np.random.default_rng(5)
    covariance = np.zeros((NE, NE))
    memory, forgetful = law(covariance), law(covariance, forgetting_time=1.0)
    rows = list(eiv_data(rng, 2000, 0.0))
    for r in rows[:1000]:
        memory.update(r)
        forgetful.update(r)
    shifted = 1.5 * X_STAR
    for r in rows[1000:]:
        moved = r._replace(b=r.A @ shifted)
        memory.update(moved)
        forgetful.update(moved)
    assert np.linalg.norm(forgetful.x - shifted) < 1e-3 * np.linalg.norm(shifted)   # 10 s = 10 forgetting times
    assert np.linalg.norm(memory.x - shifted) > 0.1 * np.linalg.norm(shifted)


def physical(h) -> bool:
    I = inertia_from_parameters(h)
    sigma = 0.5 * np.trace(I) * np.eye(3) - I
    return h[0] > 0 and np.linalg.eigvalsh(I).min() > 0 and np.linalg.eigvalsh(sigma).min() >= -1e-12


def test_projection_keeps_consistent_estimates_and_repairs_the_others(paper_model):
    h = paper_model.h_true.copy()
    same, projected = consistent_parameters(h, 1e-4)
    np.testing.assert_array_equal(same, h)
    assert not projected
    bad = h.copy()
    bad[0] = -0.01
    fixed, projected = consistent_parameters(bad, 1e-4)
    assert projected and fixed[0] == 1e-4 and np.array_equal(fixed[1:], h[1:])
    bad = h.copy()
    bad[9] = 40.0                                        # I_zz > I_xx + I_yy: no rigid body has it
    fixed, projected = consistent_parameters(bad, 1e-4)
    assert projected and physical(fixed) and not physical(bad)
    assert consistent_parameters(fixed, 1e-4)[1] is False                 # idempotent
    I_bad, I_fixed = inertia_from_parameters(bad), inertia_from_parameters(fixed)
    s_bad = 0.5 * np.trace(I_bad) * np.eye(3) - I_bad
    s_fixed = 0.5 * np.trace(I_fixed) * np.eye(3) - I_fixed
    values, vectors = np.linalg.eigh(s_bad)                           # eigenvalues clipped, eigenvectors kept
    np.testing.assert_allclose(vectors.T @ s_fixed @ vectors,
                               np.diag(np.maximum(values, INERTIA_MARGIN * np.abs(values).max())), atol=1e-9)
    negative = h.copy()
    negative[4:10] = [-1.0, 0.0, 0.0, -2.0, 0.0, -3.0]
    assert physical(consistent_parameters(negative, 1e-4)[0])


def test_the_consistency_check_accepts_what_lapack_accepts():
    """The check in floats (a Cholesky factorization pivot by pivot) decides as LAPACK's dpotrf of Sigma - margin E
    on inertias around the margin (Sigma = V diag(l) V^T with eigenvalues from -1 to 4, some within 1e-8 of 0) and
    lets a NaN pass as dpotrf does (the loop's finite check stops the run)."""
    rng = np.random.default_rng(0)
    accepted = 0
    for _ in range(20000):
        V = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        values = rng.uniform(-1.0, 1.0, 3) * 10.0 ** rng.uniform(-8.0, 0.0, 3) + rng.choice([0.0, 1.0, 3.0], 3)
        S = (V * values) @ V.T
        I = np.trace(S) * np.eye(3) - S
        h = np.r_[1.0, 0.0, 0.0, 0.0, I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2]]
        inertia = inertia_from_parameters(h)
        sigma = 0.5 * np.trace(inertia) * np.eye(3) - inertia
        expected = lapack.dpotrf(sigma - INERTIA_MARGIN * np.trace(sigma) * np.eye(3))[1] == 0
        assert _above_margin(*h[4:10]) == expected, h
        accepted += expected
    assert 0.2 < accepted / 20000 < 0.8
    assert _above_margin(*[np.nan] * 6) == (lapack.dpotrf(np.full((3, 3), np.nan))[1] == 0)


def test_only_short_bursts_are_outliers_a_long_run_is_a_mismatch(paper_model):
    """Up to OUTLIER_BURST consecutive samples beyond the threshold are rejected; after that they are used and
    counted as residual alarms (the estimate, not the samples, is wrong), so the estimator cannot lock out."""
    from spacecl.runtime.estimates import OUTLIER_BURST
    from spacecl.runtime.numpy_laws import Identifier
    ident = Identifier(paper_model, EstimatorConfig(), np.eye(24) * 1e-8, paper_model.h_true, 0.01, 1e-4)
    limit = ident.config.outlier_sigma
    assert not ident.is_outlier(limit / 2) and not ident.is_outlier(float("nan"))
    verdicts = [ident.is_outlier(10 * limit) for _ in range(OUTLIER_BURST + 5)]
    assert verdicts == [True] * OUTLIER_BURST + [False] * 5 and ident.residual_alarms == 5
    assert not ident.is_outlier(0.0) and ident.is_outlier(10 * limit)      # a clean sample ends the burst
