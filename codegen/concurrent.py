"""The concurrent-learning step on CasADi SX: the paper's law Eq. (8)-(18), or the gradient law Eq. (7), on the
derivative form z = Psi h, as one pure function that Python and the target both run.

    concurrent_step(concurrent_state, t, qb, theta, nu, dnu, usable, concurrent_p)
        -> (concurrent_state_next, h, h_control, concurrent_diagnostics, z, Psi)

(h_control: h with 1/m at least inv_mass_floor and an inertia a rigid body can have, the consistency projection
of codegen/estimation.py, which the estimator step applies too)

with the vectors of codegen/layout.py (CONCURRENT_STATE, CONCURRENT_PARAMETERS, CONCURRENT_DIAGNOSTICS). The
numpy ConcurrentLaw + HistoryStack of runtime/numpy_laws.py is the reference; this step differs from it by
design in two places, both bounded and unrolled (no LAPACK, no data-dependent loop):

- The update is backward Euler, (E + gamma dt Thetabar) hbar+ = hbar + gamma dt bbar, through an unrolled 10x10
  LDL^T, instead of the exact exponential step (an eigendecomposition): A- and L-stable, which matters because
  with the D(t) scaling the eigenvalues of Thetabar reach 1e5-1e7. lambda_min(Thetabar) (logged) is the
  Rayleigh quotient after INVERSE_STEPS inverse iterations on Thetabar + s E, warm-started from the last
  step's vector (an upper bound; s = 1e-12 tr + 1e-30 keeps the shifted matrix positive definite).
- The "max_min_eig" stack rule: the weakest direction v of the scaled stack Gram matrix S (inverse iteration,
  warm-started), the stored point k with the least u^T G_k u (u = D v: what it contributes along v) is the
  candidate; it is replaced if lambda_min of S - D (G_k - G) D (inverse iteration from v) beats lambda_min(S).
  Two extra 10x10 factorizations instead of 21 eigendecompositions.

Per sample (usable, and with differenced accelerations a previous usable sample; else only the stored sample
changes): W = Psi/||z||, zbar = z/||z|| (zero when ||z|| <= z_floor), d_j = 1/||W[:, j]|| (1 for a zero column or
without scaling), xi2 = ||Psi h - z|| (divided by ||z|| if relative), p = p_high if xi2 > xi2_threshold else
p_low; the past points used are the stored ones with ||Psi_k - Psi||_F > xi1 ||Psi||_F (Eq. 13), at most p of
them, the farthest (or the most recent) first; then the update; then the point is offered to the stack (Eq. 13
against the last recording; a free slot, else the oldest (FIFO) or the rule above).

Cost (the C runs every step): SX does the arithmetic, MX what SX would unroll over every slot. The recording
writes its one slot by a parametric index (the C copies the stack and stores 126 entries, or, called in place,
stores them alone; an SX select over the 20 slots' 2,520 entries took 7,500 instructions), the rule reads the
weakest slot's gram the same way, and the Jacobi eigensolver of the projection runs only when h's inertia is
outside the margin. The sums of the selected past points' grams and rhs over the 20 slots (3,600 instructions, a
third of the step's SX) run only when more than one point is selected; with one (p_low = 1: most steps of a
converged run) its gram and rhs are read by its index, with none the sums are zeros (`_sums_switch`: the same
values); with p <= 1 the choice of the point is the first of the largest key, not a rank of all 20 (190
comparisons; `_select_switch`: the same choice). The structural zeros of
the model's Psi (21 of 60 entries for paper6dof, and the 6 of 55 Gram entries they make) are left out of every
sum and difference. Each Switch is made from Functions of its own inputs (Function.if_else):
ca.if_else(c, a, b, True) makes the branches functions of the step's inputs, so that they recompute all that
leads to a and b.
"""

from __future__ import annotations

import casadi as ca

from spacecl.codegen import linalg, screening
from spacecl.codegen.estimation import consistent_parameters_switch
from spacecl.codegen.layout import (CAPACITY, CONCURRENT_DIAGNOSTICS, CONCURRENT_PARAMETERS, CONCURRENT_STATE,
                            PARAMETER_COUNT, dimensions)

INPUTS = ("concurrent_state", "t", "qb", "theta", "nu", "dnu", "usable", "concurrent_p")
OUTPUTS = ("concurrent_state_next", "h", "h_control", "concurrent_diagnostics", "z", "Psi")
INVERSE_SHIFT, INVERSE_FLOOR, INVERSE_STEPS = 1e-12, 1e-30, 2     # tests/reference/concurrent_numerics.py inverse_iteration
ROWS = 6
RECORDED = ("gram", "rhs", "psi", "order")    # the stack's fields, written at the recording slot (codegen/c_patches.py)


def concurrent_step(name: str, regressor: ca.Function, n: int) -> ca.Function:
    """The Function `name` of the module docstring; regressor (qb, theta, nu, dnu) -> (z, Psi) is the model's
    generated one, called (in MX) at the sample or, differenced, at the midpoint of the last two samples.

    SX functions do the work: `_point` (the sample's data and whether it wants into a full stack under the
    max_min_eig rule), `_rule` (that rule), `_select_switch` (the past points used), `_sums_switch` (the sums of
    their grams and rhs) and `_core` (the update, which slot records). The rule
    runs only when it is needed (an MX short-circuit: an `if` in the C), so FIFO and the gradient law never pay
    for it; its cost is the worst case of a step. The recording itself is an MX write of the one slot (a
    parametric index: the C copies the stack and writes slot `slot` alone, nothing for slot -1; called in place,
    with its state output the input buffer, the C only writes the slot), not a select over every entry of every
    slot. The entries of Psi that the regressor never makes nonzero (its structural
    zeros, and the Gram entries they zero) are left out of every sum and difference (they are 0 in every
    stored point too: the step stores the dense Psi it computed)."""
    dims = dimensions(n)
    structure = _Structure.of(regressor)
    state, p = ca.MX.sym("state", CONCURRENT_STATE.size(dims)), ca.MX.sym("p", CONCURRENT_PARAMETERS.size(dims))
    t, qb, theta, nu = ca.MX.sym("t"), ca.MX.sym("qb", 7), ca.MX.sym("theta", n), ca.MX.sym("nu", 6 + n)
    dnu, usable_in = ca.MX.sym("dnu", 6 + n), ca.MX.sym("usable")
    usable, input_fault = screening.sample_guard(f"{name}_guard", n)(qb, theta, nu, usable_in)
    S_ = {k: state[v] for k, v in CONCURRENT_STATE.slices(dims).items()}
    P = {k: p[v] for k, v in CONCURRENT_PARAMETERS.slices(dims).items()}
    z, Psi = regressor(*_regressor_arguments(f"{name}_arguments", n)(state, t, qb, theta, nu, dnu, p))
    point = _point(f"{name}_point", n, structure)(state, z, Psi, usable, p)
    ruled = point[-1]
    decision = _rule_switch(f"{name}_rule", n, structure)(ruled, state, p, point[1], point[0])
    p_now = point[POINT.index("p_now")]
    selected, used, few, one = _select_switch(f"{name}_select", n, structure)(p_now <= 1, state, p, Psi,
                                                                              point[POINT.index("threshold")], p_now)
    sums = _sums_switch(f"{name}_sums", n, structure)(few, state, selected, one, used)
    rest, h, diag, slot = _core(f"{name}_core", n, structure)(state, t, qb, theta, nu, Psi, usable, p, *point,
                                                              decision, selected, used, sums)
    h_control, projected = consistent_parameters_switch(f"{name}_projection", h, P["inv_mass_floor"],
                                                        P["inertia_margin"])
    at = CONCURRENT_DIAGNOSTICS.slices(dims)["projected"].start
    diag = ca.vertcat(diag[:at], projected, diag[at + 1:], input_fault)
    recorded = dict(zip(RECORDED, (point[1], point[2], ca.vec(Psi), S_["count"] + 1)))
    pieces, run, offset = [], 0, 0    # the core's fields in runs: one copy into the output a run, not a field
    for fld in CONCURRENT_STATE.fields:
        if fld.name in recorded:
            pieces += [rest[run:offset]] if offset > run else []
            pieces.append(_write(S_[fld.name], slot, recorded[fld.name]))
            run = offset
        else:
            offset += fld.length(dims)
    pieces += [rest[run:offset]] if offset > run else []
    return ca.Function(name, [state, t, qb, theta, nu, dnu, usable_in, p],
                       [ca.vertcat(*pieces), h, h_control, diag, z, Psi], list(INPUTS), list(OUTPUTS))


def _regressor_arguments(name: str, n: int) -> ca.Function:
    """(state, t, qb, theta, nu, dnu, p) -> the regressor's (qb, theta, nu, dnu): the sample's, or differenced
    (p's `differenced`, after a usable sample) the midpoint of the last two samples (the attitude's quaternion
    renormalized) with dnu their difference over the time between them. SX: as MX, each of these vector
    operations was a loop of its own in the C (1,300 instructions a step)."""
    state, p, S_, P = _symbols(n)
    t, qb, theta, nu, dnu = ca.SX.sym("t"), ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n), \
        ca.SX.sym("dnu", 6 + n)
    midpoint = ca.logic_and(P["differenced"] > 0, S_["has_prev"] > 0)
    q_mid = 0.5 * (qb + S_["qb_prev"])
    q_mid = ca.vertcat(q_mid[0:3], q_mid[3:7] / ca.norm_2(q_mid[3:7]))
    dt = ca.if_else(midpoint, t - S_["t_prev"], 1)
    args = [ca.if_else(midpoint, q_mid, qb), ca.if_else(midpoint, 0.5 * (theta + S_["theta_prev"]), theta),
            ca.if_else(midpoint, 0.5 * (nu + S_["nu_prev"]), nu),
            ca.if_else(P["differenced"] > 0, (nu - S_["nu_prev"]) / dt, dnu)]
    return ca.Function(name, [state, t, qb, theta, nu, dnu, p], args,
                       ["state", "t", "qb", "theta", "nu", "dnu", "p"], ["qb_r", "theta_r", "nu_r", "dnu_r"],
                       {"cse": True})


def _read(field: slice, slot: ca.MX, size: int, state: ca.MX) -> ca.MX:
    """Slot `slot` (0..CAPACITY-1) of the state's stack field `field`, `size` entries a slot: a parametric slice,
    which the C reads at a pointer offset with no bounds check, so the slot is clamped into the stack first."""
    slot = ca.fmin(ca.fmax(slot, 0), CAPACITY - 1)
    return state.get_nz(False, ca.Slice(field.start, field.start + size), slot * size)


def _write(stack: ca.MX, slot: ca.MX, value: ca.MX) -> ca.MX:
    """The stack field with slot `slot`'s entries set to `value` (parametric: no write for a slot out of range,
    -1 when nothing is recorded)."""
    size = value.numel()
    out = ca.MX(stack)
    out.nz[slot * size + ca.DM(list(range(size)))] = value
    return out


class _Structure:
    """Which entries of Psi (column-major) and of a packed W^T W can be nonzero: the regressor's structural
    nonzeros (all of them for a regressor that is not an SX Function)."""

    def __init__(self, psi: list[int]):
        self.psi = psi
        W = ca.SX(ca.Sparsity.triplet(ROWS, PARAMETER_COUNT, [i % ROWS for i in psi], [i // ROWS for i in psi]),
                  ca.SX.sym("w", len(psi)))
        self.gram = ca.sparsify(linalg.packed_gram(W)).sparsity().row()

    @staticmethod
    def of(regressor: ca.Function) -> "_Structure":
        if not regressor.is_a("SXFunction"):
            return _Structure(list(range(ROWS * PARAMETER_COUNT)))
        Psi = regressor(*regressor.sx_in())[1]        # its expressions: constant zeros where structural
        return _Structure(ca.sparsify(ca.vec(Psi)).sparsity().row())

    def psi_matrix(self, Psi: ca.SX) -> ca.SX:
        """Psi with its structural zeros as constant zeros."""
        return ca.reshape(linalg.masked(ca.vec(Psi), self.psi), ROWS, PARAMETER_COUNT)


def _unit(v: ca.SX) -> ca.SX:
    """v / ||v||, scaled by its largest entry first (no overflow in float); e/sqrt(size) for a zero or NaN v."""
    size = v.numel()
    big = ca.fabs(v[0])
    for i in range(1, size):
        big = ca.fmax(big, ca.fabs(v[i]))
    w = v / ca.fmax(big, 1e-30)
    norm = ca.sqrt(ca.dot(w, w))
    return ca.if_else(norm > 0, w / ca.fmax(norm, 1e-30), ca.SX.ones(size) / size ** 0.5)


def inverse_iteration(S: ca.SX, start: ca.SX, steps: int = INVERSE_STEPS) -> tuple[ca.SX, ca.SX]:
    """(v, v^T S v): `steps` inverse iterations on S + s E (s = INVERSE_SHIFT tr S + INVERSE_FLOOR) from `start`
    (all ones if zero); S symmetric positive semidefinite. The Rayleigh quotient bounds lambda_min from above."""
    size = S.shape[0]
    zero = ca.dot(start, start) > 0
    v = ca.if_else(zero, start, ca.SX.ones(size))
    L, D, _ = linalg.ldl(S + (INVERSE_SHIFT * ca.trace(S) + INVERSE_FLOOR) * ca.SX.eye(size))
    for _ in range(steps):
        v = _unit(linalg.ldl_substitute(L, D, v))
    return v, ca.dot(v, ca.mtimes(S, v))


def _argmin(values: list, allowed: list) -> ca.SX:
    """Index of the first smallest of `values` among the `allowed` (0 if none is)."""
    best, index = values[0], ca.SX(0)
    found = allowed[0]
    for k in range(1, len(values)):
        better = ca.logic_and(allowed[k], ca.logic_or(ca.logic_not(found), values[k] < best))
        best, index = ca.if_else(better, values[k], best), ca.if_else(better, k, index)
        found = ca.logic_or(found, allowed[k])
    return index


GRAM = PARAMETER_COUNT * (PARAMETER_COUNT + 1) // 2       # a packed symmetric 10x10
POINT = ("d", "gram", "rhs", "has_data", "update", "want", "threshold", "xi2", "p_now", "ruled")
RULE_SIZE = 2 + 2 * PARAMETER_COUNT + 1                    # (weakest, replace, v, w, stack_lambda)


def _symbols(n: int) -> tuple[ca.SX, ca.SX, dict, dict]:
    """(state, p) symbols and their fields by name."""
    dims = dimensions(n)
    state, p = ca.SX.sym("state", CONCURRENT_STATE.size(dims)), ca.SX.sym("p", CONCURRENT_PARAMETERS.size(dims))
    return (state, p, {k: state[v] for k, v in CONCURRENT_STATE.slices(dims).items()},
            {k: p[v] for k, v in CONCURRENT_PARAMETERS.slices(dims).items()})


def _slots(S_: dict, field: str, size: int, keep: list[int] | None = None) -> list:
    slots = [S_[field][k * size:(k + 1) * size] for k in range(CAPACITY)]
    return slots if keep is None else [linalg.masked(slot, keep) for slot in slots]


def _point(name: str, n: int, structure: _Structure) -> ca.Function:
    """(state, z, Psi, usable, p) -> POINT: the sample's scaling D, W^T W (packed), W^T zbar, whether it is data
    and updates the estimate, whether it wants into the stack (Eq. 13 against the last recording), the Eq. (13)
    threshold, xi2 (Eq. 14) at the current estimate, p (Eq. 14: p_high when xi2 exceeds its threshold, else p_low)
    and whether the max_min_eig rule must decide."""
    m = PARAMETER_COUNT
    state, p, S_, P = _symbols(n)
    z, Psi_in, usable = ca.SX.sym("z", ROWS), ca.SX.sym("Psi", ROWS, m), ca.SX.sym("usable")
    Psi = structure.psi_matrix(Psi_in)
    update = ca.logic_and(usable > 0, ca.logic_or(P["differenced"] <= 0, S_["has_prev"] > 0))
    norm_z = ca.norm_2(z)
    has_data = norm_z > P["z_floor"]
    inv_z = ca.if_else(has_data, 1 / ca.fmax(norm_z, 1e-30), 0)
    W, zbar = Psi * inv_z, z * inv_z
    columns = ca.sqrt(ca.sum1(W * W)).T
    d = ca.vertcat(*[ca.if_else(ca.logic_and(P["scaling"] > 0, columns[j] > 0), 1 / ca.fmax(columns[j], 1e-30), 1)
                     for j in range(m)])
    xi2 = ca.norm_2(ca.mtimes(Psi, S_["h"]) - z) * ca.if_else(ca.logic_and(P["xi2_relative"] > 0, has_data), inv_z, 1)
    psi = ca.vec(Psi)[structure.psi]
    threshold = P["xi1"] * P["xi1"] * linalg.balanced([x * x for x in ca.vertsplit(psi)])
    novel = ca.logic_or(S_["has_last"] <= 0, linalg.squared_distance(psi, S_["last_psi"][structure.psi]) > threshold)
    want = ca.logic_and(ca.logic_and(update, has_data), ca.logic_and(P["concurrent"] > 0, novel))
    ruled = ca.logic_and(want, ca.logic_and(S_["size"] >= P["capacity"], P["max_min_eig"] > 0))
    p_now = ca.if_else(xi2 > P["xi2_threshold"], P["p_high"], P["p_low"])
    outputs = [d, linalg.packed_gram(W), ca.mtimes(W.T, zbar), has_data, update, want, threshold, xi2, p_now, ruled]
    return ca.Function(name, [state, z, Psi_in, usable, p], [ca.densify(out) for out in outputs],
                       ["state", "z", "Psi", "usable", "p"], list(POINT), {"cse": True})


def _rule_switch(name: str, n: int, structure: _Structure) -> ca.Function:
    """(ruled, state, p, gram, d) -> decision: the rule when ruled, else zeros (a Switch of Functions of these
    inputs alone: ca.if_else(c, a, b, True) would make its branches functions of the step's inputs, which
    recompute the regressor and the point)."""
    dims = dimensions(n)
    state, p = ca.MX.sym("state", CONCURRENT_STATE.size(dims)), ca.MX.sym("p", CONCURRENT_PARAMETERS.size(dims))
    gram, d = ca.MX.sym("gram", GRAM), ca.MX.sym("d", PARAMETER_COUNT)
    rule = ca.Function(name, [state, p, gram, d], [_rule(name, n, structure, state, p, gram, d)])
    skip = ca.Function(f"{name}_skip", [state, p, gram, d], [ca.DM.zeros(RULE_SIZE)])
    return ca.Function.if_else(f"{name}_switch", rule, skip)


def _rule(name: str, n: int, structure: _Structure, state: ca.MX, p: ca.MX, gram: ca.MX, d: ca.MX) -> ca.MX:
    """(weakest, replace, v, w, stack_lambda): the bounded max_min_eig rule of the module docstring, for a full
    stack and the point's packed gram and scaling d. Two SX functions, the weakest slot's gram read in between
    (a parametric index: one slot, not a sum over all of them)."""
    stack, v, stack_lambda, weakest = _rule_weakest(f"{name}_weakest", n, structure)(state, p, d)
    removed = _read(CONCURRENT_STATE.slices(dimensions(n))["gram"], weakest, GRAM, state)
    replace, w = _rule_candidate(f"{name}_candidate", structure)(stack, removed, gram, d, v, stack_lambda)
    return ca.vertcat(weakest, replace, v, w, stack_lambda)


def _rule_weakest(name: str, n: int, structure: _Structure) -> ca.Function:
    """(state, p, d) -> (stack, v, stack_lambda, weakest): the stack's packed sum (unscaled), its weakest direction
    after scaling and the Rayleigh quotient, the slot that contributes least along it."""
    m = PARAMETER_COUNT
    state, p, S_, P = _symbols(n)
    d = ca.SX.sym("d", m)
    grams = _slots(S_, "gram", GRAM, structure.gram)
    active = [P["capacity"] > k for k in range(CAPACITY)]
    total = sum((active[k] * grams[k] for k in range(CAPACITY)), ca.SX.zeros(GRAM))
    v, stack_lambda = inverse_iteration(linalg.unpack_symmetric(total, m) * _outer(d), S_["stack_vector"])
    u = d * v
    along = ca.vertcat(*[u[i] * u[j] * (1 if i == j else 2) for j in range(m) for i in range(j + 1)])  # u^T G u
    weakest = _argmin([ca.dot(along, grams[k]) for k in range(CAPACITY)], active)
    return ca.Function(name, [state, p, d], [ca.densify(total), v, stack_lambda, weakest],
                       ["state", "p", "d"], ["stack", "v", "stack_lambda", "weakest"], {"cse": True})


def _rule_candidate(name: str, structure: _Structure) -> ca.Function:
    """(stack, removed, gram, d, v, stack_lambda) -> (replace, w): lambda_min of the scaled stack with the weakest
    slot's gram `removed` replaced by the point's, by inverse iteration from v, and whether it beats stack_lambda."""
    m = PARAMETER_COUNT
    inputs = [ca.SX.sym(key, GRAM) for key in ("stack", "removed", "gram")]
    total, removed, gram = (linalg.masked(x, structure.gram) for x in inputs)
    d, v, stack_lambda = ca.SX.sym("d", m), ca.SX.sym("v", m), ca.SX.sym("stack_lambda")
    scale = _outer(d)
    stack = linalg.unpack_symmetric(total, m) * scale
    w, candidate_lambda = inverse_iteration(stack - linalg.unpack_symmetric(removed - gram, m) * scale, v)
    return ca.Function(name, [*inputs, d, v, stack_lambda], [candidate_lambda > stack_lambda, w],
                       ["stack", "removed", "gram", "d", "v", "stack_lambda"], ["replace", "w"], {"cse": True})


def _outer(d: ca.SX) -> ca.SX:
    """d d^T, each product d_i d_j computed once."""
    m = d.numel()
    products = {(i, j): d[i] * d[j] for j in range(m) for i in range(j + 1)}
    return ca.vertcat(*[ca.horzcat(*[products[min(i, j), max(i, j)] for j in range(m)]) for i in range(m)])


def _select_switch(name: str, n: int, structure: _Structure) -> ca.Function:
    """(at_most_one, state, p, Psi, threshold, p_now) -> (selected, used, few, one): the past points of Eq. (13)
    against the current Psi, at most p_now of them, the farthest or the most recent first; few: at most one is
    (used <= 1); one: the selected slot's index when one is (0 when none). A Switch of Functions of these inputs
    alone: with p_now <= 1 (at_most_one; p_low = 1 in most steps of a converged run) the first of the largest key
    (20 comparisons), else the rank of every point (190)."""
    first = _select(f"{name}_first", n, structure, _first_of_largest)
    ranked = _select(f"{name}_ranked", n, structure, _ranked)
    return ca.Function.if_else(name, first, ranked)


def _select(name: str, n: int, structure: _Structure, choose) -> ca.Function:
    """(state, p, Psi, threshold, p_now) -> (selected, used, few, one) of `_select_switch`, the eligible points
    (Eq. 13: filled, concurrent, ||Psi_k - Psi||_F^2 above the threshold) chosen by `choose(rank, eligible, p_now)`
    (rank: the key of an eligible point, -1 for the others)."""
    m, cap = PARAMETER_COUNT, CAPACITY
    state, p, S_, P = _symbols(n)
    Psi_in, threshold, p_now = ca.SX.sym("Psi", ROWS, m), ca.SX.sym("threshold"), ca.SX.sym("p_now")
    psis = [slot[structure.psi] for slot in _slots(S_, "psi", ROWS * m)]
    orders = [S_["order"][k] for k in range(cap)]
    concurrent = P["concurrent"] > 0
    filled = [S_["size"] > k for k in range(cap)]
    psi = ca.vec(structure.psi_matrix(Psi_in))[structure.psi]
    change2 = [linalg.squared_distance(psis[k], psi) for k in range(cap)]
    eligible = [ca.logic_and(concurrent, ca.logic_and(filled[k], change2[k] > threshold)) for k in range(cap)]
    key = [ca.if_else(P["select_recent"] > 0, orders[k], change2[k]) for k in range(cap)]
    # The keys of eligible points are >= 0 (a distance, or the order of a filled slot), so an ineligible point, at
    # -1, never comes before one.
    rank = [ca.if_else(eligible[k], key[k], -1) for k in range(cap)]
    selected = choose(rank, eligible, p_now)
    used = linalg.balanced(selected)
    one = linalg.balanced([k * selected[k] for k in range(1, cap)])
    return ca.Function(name, [state, p, Psi_in, threshold, p_now],
                       [ca.densify(out) for out in (ca.vertcat(*selected), used, used <= 1, one)],
                       ["state", "p", "Psi", "threshold", "p_now"], ["selected", "used", "few", "one"], {"cse": True})


def _ranked(rank: list, eligible: list, p_now: ca.SX) -> list:
    """The eligible points with fewer than p_now ahead of them. ahead[k]: the points that come before k (a larger
    rank; of equal ranks the lower slot); one comparison per pair: a before b (a < b) unless b's rank is larger."""
    cap = len(rank)
    ahead = [ca.SX(k) for k in range(cap)]
    for a in range(cap):
        for b in range(a + 1, cap):
            later = rank[b] > rank[a]
            ahead[a], ahead[b] = ahead[a] + later, ahead[b] - later
    return [ca.logic_and(eligible[k], ahead[k] < p_now) for k in range(cap)]


def _first_of_largest(rank: list, eligible: list, p_now: ca.SX) -> list:
    """For p_now <= 1, what `_ranked` selects: the eligible point with none ahead of it, the lowest slot of the
    largest rank (fmax returns one of its arguments, so `== best` finds the largest exactly), if p_now > 0."""
    best = linalg.balanced(rank, ca.fmax)
    wanted, earlier = ca.logic_and(p_now > 0, best >= 0), ca.SX(0)
    selected = []
    for k, value in enumerate(rank):
        largest = value == best
        selected.append(ca.logic_and(ca.logic_and(wanted, largest), ca.logic_not(earlier)))
        earlier = ca.logic_or(earlier, largest)
    return selected


def _sums_switch(name: str, n: int, structure: _Structure) -> ca.Function:
    """(few, state, selected, one, used) -> sums: the sums over the slots of selected_k gram_k (packed) and of
    selected_k rhs_k, in one vector (gram's, then rhs'). A Switch of Functions of these inputs alone: with at most
    one slot selected (few), that slot's gram and rhs read by its index (times used: 0 or 1), else the sum over
    every slot in slot order. The same values: a term of an unselected slot is a zero, which changes no sum but
    for the sign of an exactly zero one (a zero entry of both sums and of the sample's own gram or rhs)."""
    m, cap = PARAMETER_COUNT, CAPACITY
    dims = dimensions(n)
    state, p, S_, _ = _symbols(n)
    selected = ca.SX.sym("selected", cap)
    one, used = ca.SX.sym("one"), ca.SX.sym("used")
    grams, rhss = _slots(S_, "gram", GRAM, structure.gram), _slots(S_, "rhs", m)
    every = ca.Function(f"{name}_every", [state, selected, one, used], [ca.densify(ca.vertcat(
        sum((selected[k] * grams[k] for k in range(cap)), ca.SX.zeros(GRAM)),
        sum((selected[k] * rhss[k] for k in range(cap)), ca.SX.zeros(m, 1))))], {"cse": True})
    state_mx, selected_mx = ca.MX.sym("state", CONCURRENT_STATE.size(dims)), ca.MX.sym("selected", cap)
    one_mx, used_mx = ca.MX.sym("one"), ca.MX.sym("used")
    fields = CONCURRENT_STATE.slices(dims)
    gram, rhs = _read(fields["gram"], one_mx, GRAM, state_mx), _read(fields["rhs"], one_mx, m, state_mx)
    single = ca.Function(f"{name}_one", [state_mx, selected_mx, one_mx, used_mx], [used_mx * ca.vertcat(gram, rhs)])
    return ca.Function.if_else(name, single, every)


def _core(name: str, n: int, structure: _Structure) -> ca.Function:
    """The update and which slot records (-1: none), from the sample's POINT, the rule's decision, the selected
    past points (`_select_switch`) and the sums of their grams and rhs (`_sums_switch`); the state's fields but the
    stack's (gram, rhs, psi, order), which the caller writes."""
    m, cap = PARAMETER_COUNT, CAPACITY
    state, p, S_, P = _symbols(n)
    t, qb, theta, nu, usable = ca.SX.sym("t"), ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n), \
        ca.SX.sym("usable")
    Psi_in = ca.SX.sym("Psi", ROWS, m)
    point = [ca.SX.sym(key, size) for key, size in zip(POINT, (m, GRAM, m, 1, 1, 1, 1, 1, 1, 1))]
    d, gram, rhs, has_data, update, want, threshold, xi2, _, ruled = point
    gram = linalg.masked(gram, structure.gram)
    decision = ca.SX.sym("decision", RULE_SIZE)
    selected_in, used, sums = ca.SX.sym("selected", cap), ca.SX.sym("used"), ca.SX.sym("sums", GRAM + m)
    selected = [selected_in[k] for k in range(cap)]
    weakest, replace = decision[0], decision[1] > 0
    v, w, stack_lambda = decision[2:2 + m], decision[2 + m:2 + 2 * m], decision[2 + 2 * m]
    h = S_["h"]
    orders = [S_["order"][k] for k in range(cap)]
    size, count = S_["size"], S_["count"]
    active = [P["capacity"] > k for k in range(cap)]
    total_gram = gram + linalg.masked(sums[:GRAM], structure.gram)
    total_rhs = rhs + sums[GRAM:]

    # backward Euler on the scaled law
    gdt = P["gamma"] * P["dt"]
    Theta = linalg.unpack_symmetric(total_gram, m) * _outer(d)
    L, D, solvable = linalg.ldl(ca.SX.eye(m) + gdt * Theta)
    h_new = d * linalg.ldl_substitute(L, D, h / d + gdt * (d * total_rhs))
    theta_vector, lambda_min = inverse_iteration(Theta, S_["theta_vector"])

    # recording: a free slot, the oldest (FIFO), or the max_min_eig rule's decision
    free = size < P["capacity"]
    oldest = _argmin(orders, active)
    slot = ca.if_else(free, size, ca.if_else(P["max_min_eig"] > 0, ca.if_else(replace, weakest, -1), oldest))
    recorded = ca.logic_and(want, slot >= 0)

    def keep(flag, new, old):
        return ca.if_else(flag, new, old)

    usable_now = usable > 0
    values = {
        "h": keep(update, h_new, h),
        "size": size + ca.logic_and(recorded, free), "count": count + recorded,
        "last_psi": keep(recorded, ca.vec(Psi_in), S_["last_psi"]),
        "has_last": ca.logic_or(S_["has_last"] > 0, recorded),
        "stack_vector": keep(ruled, keep(replace, w, v), S_["stack_vector"]),
        "theta_vector": keep(update, theta_vector, S_["theta_vector"]),
        "t_prev": keep(usable_now, t, S_["t_prev"]), "qb_prev": keep(usable_now, qb, S_["qb_prev"]),
        "theta_prev": keep(usable_now, theta, S_["theta_prev"]), "nu_prev": keep(usable_now, nu, S_["nu_prev"]),
        "has_prev": ca.logic_or(S_["has_prev"] > 0, usable_now),
    }
    rest = ca.vertcat(*[values[fld.name] for fld in CONCURRENT_STATE.fields if fld.name in values])
    h_next = values["h"]
    slot_used = ca.if_else(recorded, slot, -1)
    diagnostics = {"updated": update, "has_data": has_data, "xi2": xi2, "p_used": used,
                   "selected": ca.vertcat(*selected), "recorded": recorded, "slot": slot_used,
                   "lambda_min": ca.fmax(lambda_min, 0),
                   "stack_lambda": ca.if_else(ruled, stack_lambda, float("nan")), "d": d,
                   "failed": ca.logic_and(update, ca.logic_not(solvable)), "projected": 0}   # the caller's
    diag = ca.vertcat(*[diagnostics[fld.name] for fld in CONCURRENT_DIAGNOSTICS.fields if fld.name in diagnostics])
    return ca.Function(name, [state, t, qb, theta, nu, Psi_in, usable, p, *point, decision, selected_in, used, sums],
                       [ca.densify(out) for out in (rest, h_next, diag, slot_used)], {"cse": True})
