"""The estimator step on CasADi SX: the information law on the reduced form, with the outlier test and the
consistency projection, as one pure function that Python and the target both run.

    estimator_step(estimator_state, qb, theta, nu, usable, ddtheta, estimator_p)
        -> (estimator_state_next, h, h_control, L, estimator_diagnostics, A, b)

with the vectors of codegen/layout.py (ESTIMATOR_STATE, ESTIMATOR_PARAMETERS, ESTIMATOR_DIAGNOSTICS); x =
(hr, L_c) are the unknowns of the reduced rows A x = b, A = [Psir, -E], b = yr (codegen/identification.py).

The rows' sample. Without `rate_window` the sample given. With it (differenced encoders) the centre of the
last RATE_WINDOW consecutive usable samples (`window_sample`): the centre sample's qb and base velocities, the
joint angles and rates fitted to the window's encoder angles and the accelerations commanded between them
(`ddtheta`: the command issued at the step before, held until this sample), exact when the joints realise the
commands; until the window is full the sample is kept but no rows are formed, and a sample that is not usable,
or whose row is an outlier, empties it. The step keeps the window in its state.

Per usable sample (the caller has refused dropouts, NaN, non-unit quaternions and stale samples):
1. Weights at the current estimate: G = dA x - db (d residual / d e), S = diag(floor^2) + G^T Sigma_e G and
   S_w the same with Sigma_w (time-correlated errors at their long-run variance), floor = residual_floor (1 + |b|).
2. Outlier test: d = sqrt(r^T (S + A P A^T)^-1 r), r = A x - b, P = M^-1 of the last update, once the data
   are well posed (else NaN). A sample with d > outlier_sigma is rejected, unless more than outlier_burst
   samples in a row were: a longer run is a mismatch between the data so far and the new ones (an outlier
   taken before the test could act, a changed target), not outliers: the sample is used, the data so far
   discounted by alarm_discount (0.1: the forgetting factor of that one update, so the estimate moves on to
   the new data without a jump), counted (alarms). One outlier in the first sample otherwise had the gate
   reject 165 good samples and left 0.37 at 30 s.
3. Update (weighted recursive least squares with a prior, forgetting factor f): with S_w = L D L^T and
   T = D^-1/2 L^-1, Info <- f Info + (T A)^T (T A), rhs <- f rhs + (T A)^T (T b); errors in variables (C C^T =
   Sigma_e, lower by blocks: Sigma_e is diagonal but for each joint's angle-rate covariance): B <- f B +
   sum_l (T dA_l)^T (T dA_l), beta <- f beta + sum_l (T dA_l)^T (T db_l), dA_l = sum_j C[j, l] dA_j. Well posed when Info - 2 B - ratio Lambda0 is positive definite; then M = Lambda0 + Info - B,
   v = Lambda0 x0 + rhs - beta (plain M = Lambda0 + Info, v = Lambda0 x0 + rhs before). x = M^-1 v through the
   Jacobi-scaled LDL^T (the units of x differ by 1e6).
4. h = parameters_from_reduced(hr) with mu at least mu_floor, of x once the data are well posed and of the
   prior mean x0 before (noise-dominated data would move it anywhere the weak prior lets them: 1e8 off without
   excitation); its 1-sigma h_sigma = sqrt(diag(J M^-1 J^T)), J = [d h / d hr, 0] at the estimate (M^-1, the
   covariance of x, through the same factorization; the prior's Lambda0^-1 before well posed); L and its
   L_sigma the same; h_control = h with 1/m >= inv_mass_floor and an
   inertia a rigid body can have: the eigenvalues of Sigma = tr(I)/2 E - I clipped to at least inertia_margin
   times the largest (fixed-sweep Jacobi), I = tr(Sigma) E - Sigma.
A sample that is not usable, or rejected, changes nothing but the counters. `failed` reports a normal matrix
that lost positive definiteness: the sample is then dropped, the estimate kept (the Python runtime stops the
run; in single precision, where this happens, the C loop goes on and counts it).
"""

from __future__ import annotations

import math

import casadi as ca

from spacecl.codegen import linalg, screening
from spacecl.codegen.layout import (ESTIMATOR_DIAGNOSTICS, ESTIMATOR_PARAMETERS, ESTIMATOR_STATE, RATE_HALF, RATE_WINDOW,
                            dimensions, rate_window)

INPUTS = ("estimator_state", "qb", "theta", "nu", "usable", "ddtheta", "estimator_p")
OUTPUTS = ("estimator_state_next", "h", "h_control", "L", "estimator_diagnostics", "A", "b")


def _joint_pairs(n: int) -> list[tuple[int, int]]:
    """(angle, rate) indices of each joint's errors in e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta)."""
    return [(6 + i, 12 + n + i) for i in range(n)]


def _covariance(variance: ca.SX, cross: ca.SX, n: int) -> ca.SX:
    """Sigma: the variances on the diagonal, each joint's angle-rate covariance off it."""
    Sigma = ca.diag(variance)
    for i, (angle, rate) in enumerate(_joint_pairs(n)):
        Sigma[angle, rate] = Sigma[rate, angle] = cross[i]
    return Sigma


def _covariance_factor(variance: ca.SX, cross: ca.SX, n: int) -> ca.SX:
    """C with C C^T = Sigma (lower, by 1x1 and 2x2 Cholesky blocks; a zero variance gives a zero column)."""
    C = ca.diag(ca.sqrt(variance))
    for i, (angle, rate) in enumerate(_joint_pairs(n)):
        a, c, b = variance[angle], cross[i], variance[rate]
        below = ca.if_else(a > 0, c / ca.sqrt(a), 0)
        C[rate, angle] = below
        C[rate, rate] = ca.sqrt(ca.fmax(b - below * below, 0))
    return C


def _whiten(S: ca.SX, M: ca.SX) -> ca.SX:
    """T M with T = D^-1/2 L^-1 for S = L D L^T: (T M)^T (T M) = M^T S^-1 M."""
    L, D, _ = linalg.ldl(S)
    r = len(D)
    rows = []
    for i in range(r):
        rows.append(M[i, :] - sum((L[i][k] * rows[k] for k in range(i)), ca.SX.zeros(1, M.shape[1])))
    return ca.vertcat(*[rows[i] / ca.sqrt(D[i]) for i in range(r)])


def _scaled_solve(M: ca.SX, v: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, list, list]:
    """(x, ok, scale, L, D): M x = v through the Jacobi-scaled LDL^T (scale = diag(M)^-1/2)."""
    scale = 1 / ca.sqrt(ca.diag(M))
    L, D, ok = linalg.ldl(M * ca.mtimes(scale, scale.T))
    return scale * linalg.ldl_substitute(L, D, scale * v), ok, scale, L, D


def _normal_matrix(P: dict, info, rhs, bias, bias_rhs, well_posed) -> tuple[ca.SX, ca.SX]:
    """(M, v) of step 3: the prior plus the data, compensated once well posed."""
    prior = P["prior"]
    compensate = ca.logic_and(P["bias_compensation"] > 0, well_posed)
    M = ca.diag(prior) + info - ca.if_else(compensate, bias, ca.SX.zeros(*bias.shape))
    v = prior * P["x0"] + rhs - ca.if_else(compensate, bias_rhs, ca.SX.zeros(*bias_rhs.shape))
    return M, v


def consistent_parameters(h: ca.SX, inv_mass_floor, margin) -> tuple[ca.SX, ca.SX]:
    """(h_control, projected) of step 4."""
    base, fine, mass_projected = _projection_check(h, inv_mass_floor, margin)
    inertia, clip = _clipped_inertia(h, margin)
    clip = ca.logic_and(ca.logic_not(fine), clip)
    return ca.vertcat(base[0:4], ca.if_else(clip, inertia, h[4:10])), ca.logic_or(mass_projected, clip)


def _sigma(h):
    I = ca.vertcat(ca.horzcat(h[4], h[5], h[6]), ca.horzcat(h[5], h[7], h[8]), ca.horzcat(h[6], h[8], h[9]))
    return 0.5 * ca.trace(I) * ca.SX.eye(3) - I


def _projection_check(h, inv_mass_floor, margin) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(h with 1/m at least inv_mass_floor, whether the inertia is within the margin, whether 1/m was raised)."""
    sigma = _sigma(h)
    _, _, fine = linalg.ldl(sigma - margin * ca.trace(sigma) * ca.SX.eye(3))
    return ca.vertcat(ca.fmax(h[0], inv_mass_floor), h[1:10]), fine, ca.logic_not(h[0] >= inv_mass_floor)


def _clipped_inertia(h, margin) -> tuple[ca.SX, ca.SX]:
    """(the inertia entries with the eigenvalues of Sigma clipped, whether some was below the floor)."""
    sigma = _sigma(h)
    values, V = linalg.jacobi_eigen(sigma, linalg.SWEEPS_3X3)
    largest = ca.fmax(ca.fmax(ca.fabs(values[0]), ca.fabs(values[1])), ca.fabs(values[2]))
    floor = margin * ca.fmax(largest, 1e-12)
    clip = linalg.smallest(values) < floor
    clipped = ca.mtimes([V, ca.diag(ca.fmax(values, floor)), V.T])
    J = ca.trace(clipped) * ca.SX.eye(3) - clipped
    entries = ca.vertcat(J[0, 0], J[0, 1], J[0, 2], J[1, 1], J[1, 2], J[2, 2])
    return ca.if_else(clip, entries, h[4:10]), clip


def consistent_parameters_switch(name: str, h: ca.MX, inv_mass_floor: ca.MX, margin: ca.MX) -> tuple[ca.MX, ca.MX]:
    """consistent_parameters in MX: the Jacobi eigensolver only when the inertia is not within the margin (an
    MX short-circuit: an `if` in the C). Within the margin, consistent_parameters keeps h's inertia whatever
    the eigenvalues are, so the result is the same."""
    hs, floor, m = ca.SX.sym("h", 10), ca.SX.sym("inv_mass_floor"), ca.SX.sym("margin")
    check = ca.Function(f"{name}_check", [hs, floor, m], list(_projection_check(hs, floor, m)), {"cse": True})
    clip = ca.Function(f"{name}_clip", [hs, m], [ca.vertcat(*_clipped_inertia(hs, m))], {"cse": True})
    keep = ca.Function(f"{name}_keep", [hs, m], [ca.vertcat(hs[4:10], 0)])
    # a Switch of Functions of (h, margin) alone: ca.if_else(c, a, b, True) would make its branches functions
    # of the step's inputs, which recompute the whole step before the projection
    switch = ca.Function.if_else(f"{name}_switch", clip, keep)
    base, fine, mass_projected = check(h, inv_mass_floor, margin)
    inertia = switch(ca.logic_not(fine), h, margin)
    return ca.vertcat(base[0:4], inertia[0:6]), ca.logic_or(mass_projected, inertia[6])


def estimator_step(name: str, regressor: ca.Function, sensitivity: ca.Function, from_reduced: ca.Function,
                   n: int) -> ca.Function:
    """The Function `name` of the module docstring; regressor (qb, theta, nu) -> (yr, Psir), sensitivity
    -> (dyr [3 x ne], dPsir [30 x ne]), from_reduced hr -> h: the model's generated reduced-form functions.
    Built in MX so that the C calls the generated regressor and sensitivity instead of copies of them."""
    dims = dimensions(n)
    state_in, p = ca.MX.sym("state", ESTIMATOR_STATE.size(dims)), ca.MX.sym("p", ESTIMATOR_PARAMETERS.size(dims))
    qb, theta, nu, usable_in = ca.MX.sym("qb", 7), ca.MX.sym("theta", n), ca.MX.sym("nu", 6 + n), ca.MX.sym("usable")
    ddtheta = ca.MX.sym("ddtheta", n)
    size, x0 = ESTIMATOR_STATE.size(dims), ESTIMATOR_PARAMETERS.slices(dims)["x0"]
    guard = screening.step_guard(f"{name}_guard", n, size, ESTIMATOR_PARAMETERS.size(dims),
                                 lambda q: ca.vertcat(q[x0], ca.SX.zeros(size - (x0.stop - x0.start))))
    state, usable, state_reset, input_fault = guard(state_in, qb, theta, nu, usable_in, p)
    S_ = {k: state[v] for k, v in ESTIMATOR_STATE.slices(dims).items()}
    P = {k: p[v] for k, v in ESTIMATOR_PARAMETERS.slices(dims).items()}
    # the rows' sample: this one, or the centre of the encoder window once it is full
    windowed = P["rate_window"] > 0
    centre = window_sample(f"{name}_window", n)(S_["window_theta"], S_["window_u"], S_["window_qb"], S_["window_nu"],
                                                 theta, ddtheta, P["dt"])
    qb_r, theta_r, nu_r = (ca.if_else(windowed, c, x) for c, x in zip(centre, (qb, theta, nu)))
    full = S_["window_count"] >= RATE_WINDOW - 1
    rows_usable = ca.if_else(windowed, ca.logic_and(usable > 0, full), usable)
    yr, Psir = regressor(qb_r, theta_r, nu_r)
    dyr, dPsir = sensitivity(qb_r, theta_r, nu_r)
    core = _estimator_core(f"{name}_core", from_reduced, n, _structural_nonzeros(sensitivity))
    state_next, h, h_fast, L, diag, A, b = core(state, yr, Psir, dyr, dPsir, rows_usable, p)
    h_control, projected = consistent_parameters_switch(f"{name}_projection", h, P["inv_mass_floor"],
                                                        P["inertia_margin"])
    # the core's h_control, projections and projected are those of the projection without its eigensolver
    # (consistent_parameters_switch runs it when needed): the counter and the flag are redone here
    at, count = ESTIMATOR_DIAGNOSTICS.slices(dims), ESTIMATOR_STATE.slices(dims)["projections"].start
    accepted = diag[at["accepted"].start]
    # the window shifts by this sample when it was usable and its row (if any) no outlier; else it empties
    keep = ca.logic_and(usable > 0, ca.logic_not(diag[at["outlier"].start] > 0))
    window = ca.vertcat(_shift(S_["window_theta"], theta), _shift(S_["window_u"], ddtheta), _shift(S_["window_qb"], qb),
                        _shift(S_["window_nu"], nu),
                        ca.if_else(keep, ca.fmin(S_["window_count"] + 1, RATE_WINDOW - 1), 0))
    start = ESTIMATOR_STATE.slices(dims)["window_theta"].start
    state_next = ca.vertcat(state_next[:count], S_["projections"] + ca.logic_and(accepted, projected),
                            state_next[count + 1:start], window)
    diag = ca.vertcat(diag[:at["projected"].start], projected, diag[at["projected"].start + 1:], state_reset,
                      input_fault)
    return ca.Function(name, [state_in, qb, theta, nu, usable_in, ddtheta, p],
                       [state_next, h, h_control, L, diag, A, b], list(INPUTS), list(OUTPUTS))


def _shift(window: ca.MX, newest: ca.MX) -> ca.MX:
    """The window (oldest first) without its oldest entry and with `newest` appended."""
    return ca.vertcat(window[newest.numel():], newest)


def window_sample(name: str, n: int) -> ca.Function:
    """The rows' sample with differenced encoders, `name`(window_theta, window_u, window_qb, window_nu, theta,
    ddtheta, dt) -> (qb, theta, nu): at the centre c = k - RATE_HALF of the last RATE_WINDOW samples (the window's
    RATE_WINDOW - 1 earlier ones, oldest first, and this sample's theta) and of the RATE_WINDOW - 1 accelerations
    commanded between them (the window's and ddtheta, the last: held over [t_k-1, t_k]). qb and (v_b, w_b) are the
    centre sample's; the joint angles and rates the least-squares parabola through the encoder angles less the
    commanded accelerations' part (codegen/layout.py `rate_window`), exact when the joints realise the commands up to
    an acceleration constant over the window. Their errors, of variances 0.108 sigma_e^2 and sigma_e^2 / (770 dt^2)
    for 21 samples
    (differencing: 2 sigma_e^2 / dt^2, correlated with the angle's sigma_e^2), are uncorrelated: the rows carry
    tachometer-like errors (nominal sensors: 1.1e-4 rad/s against 4.2e-3)."""
    wt, wu = ca.SX.sym("window_theta", (RATE_WINDOW - 1) * n), ca.SX.sym("window_u", (RATE_WINDOW - 2) * n)
    wq, wv = ca.SX.sym("window_qb", RATE_HALF * 7), ca.SX.sym("window_nu", RATE_HALF * (6 + n))
    theta, ddtheta, dt = ca.SX.sym("theta", n), ca.SX.sym("ddtheta", n), ca.SX.sym("dt")
    angles = ca.horzcat(ca.reshape(wt, n, RATE_WINDOW - 1), theta)       # column j: sample k - RATE_WINDOW + 1 + j
    commands = ca.horzcat(ca.reshape(wu, n, RATE_WINDOW - 2), ddtheta)   # column i: held from that sample on
    a, b, c, d = rate_window()

    def combine(weights, columns):
        return sum((float(w) * columns[:, j] for j, w in enumerate(weights) if w != 0.0), ca.SX.zeros(n))

    middle = angles[:, RATE_HALF]
    relative = angles - ca.repmat(middle, 1, RATE_WINDOW)     # sum a_j = 1, sum b_j = 0: less round-off in floats
    angle = middle + combine(a, relative) - dt * dt * combine(c, commands)
    rate = combine(b, relative) / dt - dt * combine(d, commands)
    return ca.Function(name, [wt, wu, wq, wv, theta, ddtheta, dt], [wq[0:7], angle, ca.vertcat(wv[0:6], rate)],
                       ["window_theta", "window_u", "window_qb", "window_nu", "theta", "ddtheta", "dt"],
                       ["qb_c", "theta_c", "nu_c"], {"cse": True})


def _structural_nonzeros(sensitivity: ca.Function) -> tuple[list[int], list[int]]:
    """The entries of (dyr, dPsir), column-major, that the model's sensitivity can make nonzero (all of them for a
    sensitivity that is not an SX Function): the dr0 and dv_b columns are zero, and more entries for a model."""
    if not sensitivity.is_a("SXFunction"):
        return tuple(list(range(sensitivity.nnz_out(i))) for i in range(2))
    outputs = sensitivity(*sensitivity.sx_in())     # its expressions: constant zeros where structural
    return tuple(ca.sparsify(ca.vec(out)).sparsity().row() for out in outputs)


def _estimator_core(name: str, from_reduced: ca.Function, n: int, nonzeros=None) -> ca.Function:
    """Everything of the step but the regressor and its sensitivity, which come in as (yr, Psir, dyr, dPsir);
    `nonzeros`: which entries of (dyr, dPsir) can be nonzero (the others are left out of every sum, and the
    columns of e that are zero altogether out of the errors-in-variables loop). The projection's eigensolver
    is left out: h_control, the projections counter and the projected flag are those of consistent_parameters
    without it (the step redoes them with consistent_parameters_switch)."""
    dims = dimensions(n)
    ne, size = dims["ne"], dims["x"]
    state = ca.SX.sym("state", ESTIMATOR_STATE.size(dims))
    p = ca.SX.sym("p", ESTIMATOR_PARAMETERS.size(dims))
    usable = ca.SX.sym("usable")
    yr, Psir, dyr_in, dPsir_in = ca.SX.sym("yr", 3), ca.SX.sym("Psir", 3, 10), ca.SX.sym("dyr", 3, ne), \
        ca.SX.sym("dPsir", 30, ne)
    dyr, dPsir = dyr_in, dPsir_in
    if nonzeros is not None:
        dyr, dPsir = (ca.reshape(linalg.masked(ca.vec(x), keep), *x.shape)
                      for x, keep in zip((dyr_in, dPsir_in), nonzeros))
    zero = [all(ca.vertcat(dyr[:, j], dPsir[:, j])[i].is_zero() for i in range(33)) for j in range(ne)]
    S_ = {k: state[v] for k, v in ESTIMATOR_STATE.slices(dims).items()}
    P = {k: p[v] for k, v in ESTIMATOR_PARAMETERS.slices(dims).items()}
    x, info, rhs = S_["x"], linalg.unpack_symmetric(S_["info"], size), S_["rhs"]
    bias, bias_rhs = linalg.unpack_symmetric(S_["bias"], size), S_["bias_rhs"]
    well_posed = S_["well_posed"] > 0

    rows = 3
    A, b = ca.horzcat(Psir, -ca.SX.eye(3)), yr
    dA = [ca.horzcat(ca.reshape(dPsir[:, j], rows, 10), ca.SX.zeros(rows, 3)) for j in range(ne)]   # d A / d e_j
    db = [dyr[:, j] for j in range(ne)]

    # 1. weights
    floor = P["residual_floor"] * (1 + ca.fabs(b))
    G = ca.horzcat(*[ca.mtimes(dA[j], x) - db[j] for j in range(ne)])        # rows x ne
    S = ca.diag(floor * floor) + ca.mtimes([G, _covariance(P["error_variance"], P["error_cross"], n), G.T])
    S_w = ca.diag(floor * floor) + ca.mtimes([G, _covariance(P["weight_variance"], P["weight_cross"], n), G.T])
    # 2. outlier test against the last update's M
    r = ca.mtimes(A, x) - b
    M_old, _ = _normal_matrix(P, info, rhs, bias, bias_rhs, well_posed)
    _, solvable_old, scale_old, L_old, D_old = _scaled_solve(M_old, ca.SX.zeros(size))
    AD = A * ca.repmat(scale_old.T, rows, 1)
    S_total = S + ca.mtimes(AD, linalg.ldl_substitute(L_old, D_old, AD.T))
    distance = ca.if_else(well_posed, ca.sqrt(ca.fmax(ca.dot(r, linalg.ldl_solve(S_total, r)), 0)), math.nan)
    large = distance > P["outlier_sigma"]          # NaN compares false
    burst = ca.if_else(usable > 0, ca.if_else(large, S_["burst"] + 1, 0), S_["burst"])
    alarm = ca.logic_and(usable > 0, ca.logic_and(large, burst > P["outlier_burst"]))
    outlier = ca.logic_and(usable > 0, ca.logic_and(large, ca.logic_not(burst > P["outlier_burst"])))
    accept = ca.logic_and(usable > 0, ca.logic_not(outlier))
    # 3. update; after a run of large residuals longer than the burst the data so far disagree with the new ones
    # (an early outlier among them, a changed target): they are discounted by alarm_discount (step 2)
    f = ca.if_else(alarm, P["alarm_discount"], P["decay"])
    Aw, bw = _whiten(S_w, A), _whiten(S_w, b)
    C = _covariance_factor(P["error_variance"], P["error_cross"], n)
    info_packed = f * S_["info"] + linalg.packed_gram(Aw)     # symmetric sums: each entry computed once
    rhs_new = f * rhs + ca.mtimes(Aw.T, bw)
    bias_packed, bias_rhs_new = f * S_["bias"], f * bias_rhs
    for l in range(ne):
        terms = [j for j in range(ne) if not C[j, l].is_zero() and not zero[j]]   # column l of C: one or two
        if not terms:
            continue
        dA_l = sum((C[j, l] * dA[j] for j in terms), ca.SX.zeros(rows, size))
        db_l = sum((C[j, l] * db[j] for j in terms), ca.SX.zeros(rows, 1))
        dAw_l = _whiten(S_w, dA_l)
        bias_packed += linalg.packed_gram(dAw_l)
        bias_rhs_new += ca.mtimes(dAw_l.T, _whiten(S_w, db_l))
    compensating = P["bias_compensation"] > 0
    bias_packed = ca.if_else(compensating, bias_packed, S_["bias"])
    info_new, bias_new = linalg.unpack_symmetric(info_packed, size), linalg.unpack_symmetric(bias_packed, size)
    bias_rhs_new = ca.if_else(compensating, bias_rhs_new, bias_rhs)
    _, _, posed = linalg.ldl(info_new - 2 * bias_new - ca.diag(P["well_posed_ratio"] * P["prior"]))
    M, v = _normal_matrix(P, info_new, rhs_new, bias_new, bias_rhs_new, posed)
    x_new, solvable, scale_new, L_new, D_new = _scaled_solve(M, v)
    failed = ca.logic_and(accept, ca.logic_not(solvable))
    updated = ca.logic_and(accept, solvable)

    def keep(new, old):
        return ca.if_else(updated, new, old)

    x_next = keep(x_new, x)
    posed_next = keep(posed, S_["well_posed"])
    # 4. parameters for the caller and the controller: the prior mean until the data are well posed
    x_out = ca.if_else(posed_next, x_next, P["x0"])
    hr = ca.vertcat(ca.fmax(x_out[0], P["mu_floor"]), x_out[1:10])
    h = from_reduced(hr)
    h_sigma, L_sigma, h_covariance = _parameter_sigma(from_reduced, hr, size, P["prior"], posed_next,
                                                      ca.if_else(updated, solvable, solvable_old), updated,
                                                      (scale_new, L_new, D_new), (scale_old, L_old, D_old))
    h_control, projected = _fast_projection(h, P["inv_mass_floor"], P["inertia_margin"])
    values = {"x": x_next, "info": keep(info_packed, S_["info"]), "rhs": keep(rhs_new, rhs),
              "bias": keep(bias_packed, S_["bias"]), "bias_rhs": keep(bias_rhs_new, bias_rhs),
              "well_posed": posed_next, "burst": burst, "alarms": S_["alarms"] + alarm,
              "projections": S_["projections"] + ca.logic_and(accept, projected)}
    # the encoder window passes through (the step shifts it)
    state_next = ca.vertcat(*[values.get(fld.name, S_[fld.name]) for fld in ESTIMATOR_STATE.fields])
    diagnostics = {"xi2": ca.norm_2(r), "distance": distance, "outlier": outlier, "accepted": accept, "alarm": alarm,
                   "well_posed": posed_next, "projected": projected, "failed": failed,
                   "h_sigma": h_sigma, "L_sigma": L_sigma, "h_covariance": h_covariance}
    diag = ca.vertcat(*[diagnostics[fld.name] for fld in ESTIMATOR_DIAGNOSTICS.fields if fld.name in diagnostics])
    outputs = [state_next, h, h_control, x_out[10:13], diag, A, b]
    return ca.Function(name, [state, yr, Psir, dyr_in, dPsir_in, usable, p], [ca.densify(out) for out in outputs],
                       {"cse": True})


def _parameter_sigma(from_reduced: ca.Function, hr, size: int, prior, posed, solvable, updated, new, old
                     ) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(h_sigma, L_sigma, h_covariance) of step 4: C = J M^-1 J^T, J = d (h, L) / d x = [[d h / d hr, 0], [0, E]],
    with M^-1 = S (S M S)^-1 S from the factorization (S, L, D) of the new normal matrix where the sample
    updated the estimate, else of the kept one; NaN where that M is not positive definite. Before the data are
    well posed (the estimate is the prior mean) the prior's: J Lambda0^-1 J^T. The sigmas are sqrt(diag(C)),
    h_covariance h's block of C, packed (linalg.pack_symmetric's layout)."""
    hs = ca.SX.sym("hr", 10)
    dh = ca.Function("J", [hs], [ca.jacobian(from_reduced(hs), hs)])(hr)
    J = ca.vertcat(ca.horzcat(dh, ca.SX.zeros(10, size - 10)),
                   ca.horzcat(ca.SX.zeros(size - 10, 10), ca.SX.eye(size - 10)))
    W_new, W_old = (linalg.whitened(L, D, (J * ca.repmat(scale.T, size, 1)).T) for scale, L, D in (new, old))
    W = ca.if_else(posed, ca.if_else(updated, W_new, W_old), J.T * ca.repmat(1.0 / ca.sqrt(prior), 1, size))
    ok = ca.logic_or(ca.logic_not(posed), solvable)
    variance = ca.sum1(W * W).T
    sigma = ca.if_else(ok, ca.sqrt(variance), math.nan)
    covariance = ca.if_else(ok, linalg.packed_gram(W[:, :10]), math.nan)
    return sigma[:10], sigma[10:], covariance


def _fast_projection(h, inv_mass_floor, margin):
    """consistent_parameters without the eigensolver (the inertia kept)."""
    base, _, mass_projected = _projection_check(h, inv_mass_floor, margin)
    return base, mass_projected
