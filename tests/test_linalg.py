"""codegen/linalg.py: the cyclic Jacobi eigensolver's SWEEPS_3X3 sweeps reach round-off on every kind of 3x3
symmetric matrix the steps meet (positive definite, indefinite, graded over ten decades, with a double eigenvalue,
and Gram matrices A A^T as the controller's damping takes), against LAPACK, and one sweep fewer does not; the
balanced reductions are the running ones to round-off (exactly for exact values)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen import linalg

EPS = np.finfo(float).eps


def _matrices(count: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(7)
    out = []
    for k in range(count):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        kind = k % 5
        if kind == 0:
            values = rng.uniform(0, 1, 3)                                   # definite
        elif kind == 1:
            values = rng.normal(size=3) * 10.0 ** rng.uniform(-6, 2, 3)     # indefinite, graded
        elif kind == 2:
            values = 10.0 ** rng.uniform(-8, 2, 3)                          # definite, graded
        elif kind == 3:
            double = rng.uniform(0.1, 1)                                    # a (nearly) double eigenvalue
            values = np.array([double, double * (1 + 1e-9 * rng.normal()), rng.uniform(-1, 1)])
        else:
            M = rng.normal(size=(3, 6)) * 10.0 ** rng.uniform(-3, 1, (3, 1))   # A A^T, rows of unequal size
            out.append(M @ M.T)
            continue
        out.append((Q * values) @ Q.T)
    return np.stack(out)


def _solve(sweeps: int, matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A = ca.SX.sym("A", 3, 3)
    values, V = linalg.jacobi_eigen(A, sweeps)
    batch = ca.Function("jacobi", [A], [values, V]).map(len(matrices))
    got_values, got_V = batch(np.hstack([m.T for m in matrices]))
    return (np.array(got_values).T, np.array(got_V).reshape(3, len(matrices), 3).transpose(1, 0, 2))


def _errors(matrices: np.ndarray, values: np.ndarray, V: np.ndarray) -> tuple[float, float, float]:
    """The worst, relative to ||A||_2, of the eigenvalues' error against LAPACK, of ||A V - V diag(values)||,
    and of ||V^T V - E|| (unscaled)."""
    scale = np.abs(np.linalg.eigvalsh(matrices)).max(axis=1)
    value_error = np.abs(np.sort(values, axis=1) - np.linalg.eigvalsh(matrices)).max(axis=1) / scale
    residual = np.linalg.norm(matrices @ V - V * values[:, None, :], ord=2, axis=(1, 2)) / scale
    orthogonality = np.linalg.norm(np.swapaxes(V, 1, 2) @ V - np.eye(3), ord=2, axis=(1, 2))
    return value_error.max(), residual.max(), orthogonality.max()


def test_the_sweeps_reach_round_off_and_one_fewer_does_not():
    matrices = _matrices()
    value_error, residual, orthogonality = _errors(matrices, *_solve(linalg.SWEEPS_3X3, matrices))
    assert value_error < 16 * EPS and residual < 16 * EPS and orthogonality < 16 * EPS, \
        (value_error / EPS, residual / EPS, orthogonality / EPS)
    fewer, _, _ = _errors(matrices, *_solve(linalg.SWEEPS_3X3 - 1, matrices))
    assert fewer > 100 * EPS, f"{linalg.SWEEPS_3X3 - 1} sweeps reach round-off too ({fewer / EPS:.1f} eps)"


@pytest.mark.parametrize("extra", [1, 2])
def test_more_sweeps_change_no_eigenvalue(extra):
    """Past SWEEPS_3X3 the rotations are the identity to round-off: the smallest eigenvalue, what the controller's
    damping reads, moves by at most an ulp of ||A||."""
    matrices = _matrices(1000)
    values, _ = _solve(linalg.SWEEPS_3X3, matrices)
    more, _ = _solve(linalg.SWEEPS_3X3 + extra, matrices)
    scale = np.abs(values).max(axis=1)
    assert np.all(np.abs(np.sort(values)[:, 0] - np.sort(more)[:, 0]) <= EPS * scale)


def test_a_balanced_reduction_is_the_running_one_to_round_off_and_exact_on_exact_values():
    """linalg.balanced: n - 1 operations for n terms; a sum within round-off of the exact one (math.fsum), a count
    and a max exactly the running ones; linalg.squared_distance is ||a - b||^2 to round-off."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 7, 20, 39, 64):
        x = ca.SX.sym("x", n)
        total = ca.Function("total", [x], [linalg.balanced(ca.vertsplit(x))])
        largest = ca.Function("largest", [x], [linalg.balanced(ca.vertsplit(x), ca.fmax)])
        assert sum(total.instruction_id(i) == ca.OP_ADD for i in range(total.n_instructions())) == n - 1
        values = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3, n)
        assert abs(float(total(values)) - math.fsum(values)) <= 4 * n * EPS * np.abs(values).sum()
        flags = rng.integers(0, 2, n).astype(float)
        assert float(total(flags)) == flags.sum() and float(largest(values)) == values.max()
        a, b = ca.SX.sym("a", n), ca.SX.sym("b", n)
        distance = ca.Function("distance", [a, b], [linalg.squared_distance(a, b)])
        u, v = rng.normal(size=n), rng.normal(size=n)
        assert abs(float(distance(u, v)) - math.fsum((u - v) ** 2)) <= 4 * n * EPS * ((u - v) ** 2).sum()
    assert float(ca.Function("none", [], [linalg.balanced([])])()["o0"]) == 0.0
