"""Dense linear algebra on CasADi SX, unrolled: no LAPACK, no heap, no data-dependent loop in the C.

What the generated steps need in place of LAPACK: an LDL^T factorization that also says whether the matrix
was positive definite, solves with it, and a symmetric eigensolver with a fixed number of cyclic Jacobi
sweeps. Every function takes and returns SX (any size fixed at generation); a branch is an `if_else` whose
untaken side is computed and discarded (the C evaluates `c ? x : 0`, so a NaN there does not leak).
"""

from __future__ import annotations

import casadi as ca

TINY = 1e-37           # keeps 0/0 out of a rotation of an already diagonal pair (a normal float too)
# Cyclic Jacobi sweeps for the 3x3 symmetric eigenproblems of the steps: the fewest that reach round-off on every
# kind of matrix of tests/test_linalg.py (definite, indefinite, graded, clustered); one fewer does not.
SWEEPS_3X3 = 4


def ldl(A: ca.SX) -> tuple[list, list, ca.SX]:
    """(L, D, ok): A = L diag(D) L^T with a unit lower L (lists of SX entries; no pivoting, no square root) and
    whether every pivot D_j is positive, i.e. whether the symmetric A is positive definite."""
    size = A.shape[0]
    L = [[None] * size for _ in range(size)]
    D = [None] * size
    ok = ca.SX(1)
    for j in range(size):
        D[j] = A[j, j] - sum((L[j][k] ** 2 * D[k] for k in range(j)), ca.SX(0))
        ok = ca.logic_and(ok, D[j] > 0)
        for i in range(j + 1, size):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] * D[k] for k in range(j)), ca.SX(0))) / D[j]
    return L, D, ok


def _forward(L: list, column: ca.SX) -> list:
    """y with L y = column, L unit lower (lists of SX entries)."""
    y = [None] * column.shape[0]
    for i in range(len(y)):
        y[i] = column[i] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0))
    return y


def ldl_substitute(L: list, D: list, B: ca.SX) -> ca.SX:
    """X with L diag(D) L^T X = B, column by column."""
    size = len(D)
    columns = []
    for col in range(B.shape[1]):
        x = _forward(L, B[:, col])       # L y = b
        for i in range(size):           # D z = y
            x[i] = x[i] / D[i]
        for i in reversed(range(size)):  # L^T x = z
            x[i] = x[i] - sum((L[k][i] * x[k] for k in range(i + 1, size)), ca.SX(0))
        columns.append(ca.vertcat(*x))
    return ca.horzcat(*columns)


def whitened(L: list, D: list, K: ca.SX) -> ca.SX:
    """W = D^-1/2 L^-1 K for A = L diag(D) L^T, so that W^T W = K^T A^-1 K (one forward substitution per column of
    K; A positive definite)."""
    columns = []
    for col in range(K.shape[1]):
        y = _forward(L, K[:, col])
        columns.append(ca.vertcat(*[y[i] / ca.sqrt(D[i]) for i in range(len(D))]))
    return ca.horzcat(*columns)


def ldl_solve(A: ca.SX, B: ca.SX) -> ca.SX:
    """X with A X = B for a symmetric positive definite A, by an unrolled LDL^T factorization (no pivoting)."""
    L, D, _ = ldl(A)
    return ldl_substitute(L, D, B)


def jacobi_eigen(A: ca.SX, sweeps: int) -> tuple[ca.SX, ca.SX]:
    """(values, V): A V = V diag(values) for a symmetric A, by `sweeps` cyclic Jacobi sweeps (unsorted).

    Each rotation zeroes one off-diagonal pair with the stable tangent t = sign(d) 2 a / (|d| + sqrt(d^2 + 4 a^2)),
    d = a_qq - a_pp (sign(0) = +1: equal diagonals rotate by 45 deg); convergence is quadratic, so a few sweeps
    reach round-off for the 3x3 cases used here (SWEEPS_3X3; tests/test_linalg.py measures how many).
    """
    n = A.shape[0]
    a = [[A[i, j] for j in range(n)] for i in range(n)]
    v = [[ca.SX(1.0 if i == j else 0.0) for j in range(n)] for i in range(n)]
    for _ in range(sweeps):
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq, d = a[p][q], a[q][q] - a[p][p]
                sign = ca.if_else(d >= 0, 1.0, -1.0)
                t = sign * 2 * apq / ca.fmax(ca.fabs(d) + ca.sqrt(d * d + 4 * apq * apq), TINY)
                c = ca.sqrt(1 / (1 + t * t))     # not 1 / sqrt: CasADi turns each x * (1 / y) into a division
                s = t * c
                for k in range(n):          # A <- A J (columns p, q), then J^T A (rows p, q)
                    akp, akq = a[k][p], a[k][q]
                    a[k][p], a[k][q] = c * akp - s * akq, s * akp + c * akq
                for k in range(n):
                    apk, aqk = a[p][k], a[q][k]
                    a[p][k], a[q][k] = c * apk - s * aqk, s * apk + c * aqk
                a[p][q] = a[q][p] = ca.SX(0)
                for k in range(n):
                    vkp, vkq = v[k][p], v[k][q]
                    v[k][p], v[k][q] = c * vkp - s * vkq, s * vkp + c * vkq
    values = ca.vertcat(*[a[i][i] for i in range(n)])
    return values, ca.vertcat(*[ca.horzcat(*row) for row in v])


def smallest(values: ca.SX) -> ca.SX:
    """The smallest entry of a vector."""
    out = values[0]
    for i in range(1, values.numel()):
        out = ca.fmin(out, values[i])
    return out


def pack_symmetric(A: ca.SX) -> ca.SX:
    """The upper triangle of a symmetric A, column by column: (0,0), (0,1), (1,1), (0,2), ... (size (m+1)m/2)."""
    m = A.shape[0]
    return ca.vertcat(*[A[i, j] for j in range(m) for i in range(j + 1)])


def unpack_symmetric(v: ca.SX, m: int) -> ca.SX:
    """The symmetric m x m matrix of a packed upper triangle (pack_symmetric's layout); both halves share entries."""
    rows = [[None] * m for _ in range(m)]
    k = 0
    for j in range(m):
        for i in range(j + 1):
            rows[i][j] = rows[j][i] = v[k]
            k += 1
    return ca.vertcat(*[ca.horzcat(*row) for row in rows])


def packed_gram(W: ca.SX) -> ca.SX:
    """W^T W, packed (pack_symmetric's layout), computing each of its entries once."""
    m = W.shape[1]
    return ca.vertcat(*[ca.dot(W[:, i], W[:, j]) for j in range(m) for i in range(j + 1)])


def balanced(terms: list, op=lambda a, b: a + b) -> ca.SX:
    """op over `terms` in pairs (a balanced tree; a sum by default, 0 for none): the same number of operations as a
    running reduction, but log2(n) of them in a row instead of n, so that the CPU overlaps independent ones (a
    running sum of 39 squares is a chain of 39 dependent additions, 3-4 cycles each). For an associative op on
    exact values (a max, a count) the result is the running one's; a floating sum differs at round-off."""
    terms = list(terms)
    if not terms:
        return ca.SX(0)
    while len(terms) > 1:
        terms = [op(terms[i], terms[i + 1]) for i in range(0, len(terms) - 1, 2)] + terms[len(terms) - len(terms) % 2:]
    return terms[0]


def squared_distance(a: ca.SX, b: ca.SX) -> ca.SX:
    """||a - b||^2 of two vectors, its squares summed by `balanced`."""
    return balanced([(a[i] - b[i]) ** 2 for i in range(a.numel())])


def masked(v: ca.SX, keep: list[int]) -> ca.SX:
    """v with the entries not in `keep` replaced by constant zeros: structural zeros of the data (an input's
    entries that its producer never makes nonzero), never read, and CasADi drops every operation they touch."""
    kept = set(keep)
    return ca.vertcat(*[v[i] if i in kept else ca.SX(0) for i in range(v.numel())])
