"""The identification model along a simulated free motion driven by joint torques (zero external wrench).

Starting with P = 0 and a nonzero angular momentum L, a small-step RK4 of the forward dynamics must keep
P and L constant, Phi h* - y = [0; L] constant, z = Psi h* at every step, z = dy/dt by finite
differences, and least squares over the stacked Psi must give back h*.

The closed-form z and Psi of every model equal the forward-mode AD of y and Phi (tests/reference/regressor_ad.py)
at random states, entry structure included.

The reduced rows hold for any P: along a motion with P != 0, Psir hr* - yr = L_c = L - r_c x P (r_c from
H, an independent route), least squares over [Psir, -E] gives back [hr*, L_c], and they do not see r0 or
v_b. The maps h <-> hr against numpy, and the measurement-error sensitivities against central differences.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import INERTIA_ENTRIES
from conftest import TESTS, random_state, runtime_model, symbolic_model
from spacecl.paths import MODELS_DIR
from tests.reference.regressor_ad import regressor_by_ad

DT = 1e-3          # s; RK4's momentum drift at this step is below round-off of the sums (~1e-13)
STEPS = 1000
MOMENTUM_TOL = 1e-11      # relative to |L0|, or to the largest |m_i dr_i| for P
REGRESSOR_TOL = 1e-12     # Psi h* = z, relative to |z|
AD_TOL = 1e-12            # closed-form z, Psi against AD, relative per block (see test_regressor_equals_ad)
CONSTANT_TOL = 1e-10      # Phi h* - y = [0; L0], relative to |L0|
DERIVATIVE_TOL = 1e-5     # z against the central difference of y, relative to max |z|
LSQ_TOL = 1e-9            # relative error of h from least squares
REDUCED_TOL = 1e-10       # Psir hr* - yr = L_c, relative to |L_c|
REDUCED_LSQ_TOL = 1e-8    # [hr, L_c] from least squares, relative
MAP_TOL = 1e-13           # h -> hr -> h and hr against numpy, relative per block (1/m, a, I)
SENSITIVITY_TOL = 1e-6    # against central differences, relative per column
FD_STEP = 1e-6
DRIFT = np.array([0.5, -0.3, 0.2])   # N s, the total linear momentum of the drifting motion


def quaternion_rate(quat, w):
    """d/dt (eta, eps) = 1/2 (0, w) (x) (eta, eps), w in the inertial frame."""
    eta, eps = quat[0], quat[1:]
    return np.concatenate([[-0.5 * w @ eps], 0.5 * (eta * w + np.cross(w, eps))])


def simulate(model, qb, theta, nu, torque):
    """RK4 of x = (qb, theta, nu) under tau(t); returns the states and the accelerations at each step."""
    n, h = model.n, model.h_true

    def rate(t, x):
        qb, theta, nu = x[0:7], x[7:7 + n], x[7 + n:]
        (dnu,) = model.forward_dynamics(qb, theta, nu, torque(t), h)
        return np.concatenate([nu[0:3], quaternion_rate(qb[3:7], nu[3:6]), nu[6:], dnu]), dnu

    x = np.concatenate([qb, theta, nu])
    states, accels = [], []
    for step in range(STEPS):
        t = step * DT
        k1, dnu = rate(t, x)
        states.append(x.copy())
        accels.append(dnu)
        k2, _ = rate(t + DT / 2, x + DT / 2 * k1)
        k3, _ = rate(t + DT / 2, x + DT / 2 * k2)
        k4, _ = rate(t + DT, x + DT * k3)
        x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[3:7] /= np.linalg.norm(x[3:7])
    return np.array(states), np.array(accels)


def free_motion(model, P=np.zeros(3), torque=5.0, speed=1.0):
    """A torque-driven free motion from a random state whose total linear momentum is P (joint torques of
    amplitudes drawn with scale `torque`, N m; the random state's velocities times `speed`)."""
    rng = np.random.default_rng(7)
    at_rest = lambda q, t: model.dynamics(q, t, np.zeros(6 + model.n), model.h_true).H
    qb, theta, nu = random_state(rng, model.n, at_rest)
    nu *= speed
    nu[0:3] += P / at_rest(qb, theta)[0, 0]
    amplitude, omega = rng.normal(scale=torque, size=model.n), rng.uniform(2.0, 8.0, size=model.n)
    states, accels = simulate(model, qb, theta, nu, lambda t: amplitude * np.sin(omega * t))
    return model, states, accels


@pytest.fixture(scope="module", params=["paper6dof", "arm3"])
def motion(request, paper_spec, arm3_spec):
    spec = {"paper6dof": paper_spec, "arm3": arm3_spec}[request.param]
    return free_motion(runtime_model(spec, request))


@pytest.fixture(scope="module", params=["paper6dof", "arm3"])
def drifting_motion(request, paper_spec, arm3_spec):
    """The same kind of motion with P = DRIFT != 0."""
    spec = {"paper6dof": paper_spec, "arm3": arm3_spec}[request.param]
    return free_motion(runtime_model(spec, request), DRIFT)


def split(model, x):
    n = model.n
    return x[0:7], x[7:7 + n], x[7 + n:]


def test_momentum_conserved(motion):
    model, states, _ = motion
    P0, L0 = model.momentum(*split(model, states[0]), model.h_true)
    H0 = model.dynamics(*split(model, states[0]), model.h_true).H
    p_scale = np.abs(H0[0:3, 6:]).max()     # momentum the joints alone would carry at unit rate
    assert np.abs(P0).max() <= MOMENTUM_TOL * p_scale
    assert np.linalg.norm(L0) > 1.0
    for x in states[1:]:
        P, L = model.momentum(*split(model, x), model.h_true)
        assert np.abs(P).max() <= MOMENTUM_TOL * p_scale
        assert np.abs(L - L0).max() <= MOMENTUM_TOL * np.linalg.norm(L0)


def test_regressor_identities_along_motion(motion):
    model, states, accels = motion
    h = model.h_true
    _, L0 = model.momentum(*split(model, states[0]), h)
    constant = np.concatenate([np.zeros(3), L0])
    ys, zs, Psis = [], [], []
    for x, dnu in zip(states, accels):
        y, Phi = model.momentum_regressor(*split(model, x))
        z, Psi = model.regressor(*split(model, x), dnu)
        assert np.abs(Phi @ h - y - constant).max() <= CONSTANT_TOL * np.linalg.norm(L0)
        assert np.abs(Psi @ h - z).max() <= REGRESSOR_TOL * max(np.abs(z).max(), 1.0)
        ys.append(y)
        zs.append(z)
        Psis.append(Psi)
    ys, zs = np.array(ys), np.array(zs)
    central = (ys[2:] - ys[:-2]) / (2 * DT)
    assert np.abs(central - zs[1:-1]).max() <= DERIVATIVE_TOL * np.abs(zs).max()
    stacked_Psi, stacked_z = np.concatenate(Psis[::10]), np.concatenate(zs[::10])
    h_ls = np.linalg.lstsq(stacked_Psi, stacked_z, rcond=None)[0]
    assert np.abs(h_ls - h).max() <= LSQ_TOL * np.abs(h).max()


def test_momentum_regressor_does_not_need_h(motion):
    """y and Phi, z and Psi take no h: the estimator can evaluate them before it knows anything."""
    model, _, _ = motion
    names = {entry["short"]: [p["name"] for p in entry["inputs"]] for entry in model.manifest["functions"]}
    assert names["momentum_regressor"] == ["qb", "theta", "nu"]
    assert names["regressor"] == ["qb", "theta", "nu", "dnu"]


MODEL_FILES = sorted(MODELS_DIR.glob("*.toml")) + sorted((TESTS / "models").glob("*.toml"))


@pytest.mark.parametrize("path", MODEL_FILES, ids=[path.stem for path in MODEL_FILES])
def test_regressor_equals_ad(path):
    """The closed-form z, Psi (codegen/identification.py) against forward-mode AD of y, Phi at random states: per
    row block (linear, angular) and column of [z, Psi] (each column has its own unit), relative to the oracle's
    norm there; a block the oracle has exactly zero must be zero. The structural zeros, which the concurrent step
    leaves out of its sums, must be the same."""
    spec = load_model(path)
    ours, oracle = symbolic_model(spec).function("regressor"), regressor_by_ad(spec)
    structure = lambda f: ca.sparsify(f(*f.sx_in())[1]).sparsity()
    assert structure(ours) == structure(oracle)
    rng = np.random.default_rng(41)
    worst = 0.0
    for _ in range(8):
        qb, theta, nu = random_state(rng, spec.n)
        theta = rng.uniform(-2.0, 2.0, size=spec.n)
        dnu = rng.normal(scale=1.0, size=6 + spec.n)
        ours_zPsi = np.hstack([np.array(out) for out in ours(qb, theta, nu, dnu)])
        ad_zPsi = np.hstack([np.array(out) for out in oracle(qb, theta, nu, dnu)])
        for rows in (slice(0, 3), slice(3, 6)):
            for col in range(ad_zPsi.shape[1]):
                scale = np.linalg.norm(ad_zPsi[rows, col])
                error = np.linalg.norm(ours_zPsi[rows, col] - ad_zPsi[rows, col])
                assert error <= AD_TOL * scale, f"{spec.name} rows {rows} column {col}: {error:.3g} of {scale:.3g}"
                worst = max(worst, error / scale) if scale else worst
    assert worst > 0.0       # round-off: the two routes differ, so the comparison is not of one expression


def momentum_about_com(model, x):
    """L_c = L - r_c x P with r_c = r0 + h0/M read from H (H[0:3, 3:6] = -[h0 x], M = H[0, 0]), and P."""
    qb, theta, nu = split(model, x)
    P, L = model.momentum(qb, theta, nu, model.h_true)
    H = model.dynamics(qb, theta, nu, model.h_true).H
    S = H[0:3, 3:6]
    r_c = qb[0:3] + np.array([-S[2, 1], -S[0, 2], -S[1, 0]]) / H[0, 0]
    return L - np.cross(r_c, P), P


def test_reduced_regressor_gives_the_momentum_about_the_com(drifting_motion):
    """P != 0: Psir hr* - yr = L_c = L - r_c x P at every step, L_c constant; [hr*, L_c] from least squares."""
    model, states, _ = drifting_motion
    hr = model.reduced_parameters(model.h_true).hr
    L_c0, P0 = momentum_about_com(model, states[0])
    np.testing.assert_allclose(P0, DRIFT, rtol=1e-12)
    assert np.linalg.norm(L_c0) > 1.0
    rows, rhs = [], []
    for x in states:
        L_c, _ = momentum_about_com(model, x)
        yr, Psir = model.reduced_regressor(*split(model, x))
        assert np.abs(Psir @ hr - yr - L_c).max() <= REDUCED_TOL * np.linalg.norm(L_c0)
        assert np.abs(L_c - L_c0).max() <= REDUCED_TOL * np.linalg.norm(L_c0)
        rows.append(np.hstack([Psir, -np.eye(3)]))
        rhs.append(yr)
    solution = np.linalg.lstsq(np.concatenate(rows[::10]), np.concatenate(rhs[::10]), rcond=None)[0]
    truth = np.concatenate([hr, L_c0])
    assert np.linalg.norm(solution - truth) <= REDUCED_LSQ_TOL * np.linalg.norm(truth)


def test_reduced_regressor_gives_L_when_P_is_zero(motion):
    model, states, _ = motion
    hr = model.reduced_parameters(model.h_true).hr
    for x in states[::50]:
        _, L = model.momentum(*split(model, x), model.h_true)
        yr, Psir = model.reduced_regressor(*split(model, x))
        assert np.abs(Psir @ hr - yr - L).max() <= REDUCED_TOL * np.linalg.norm(L)


def test_reduced_rows_do_not_see_r0_or_v_b(any_spec, request):
    model = runtime_model(any_spec, request)
    rng = np.random.default_rng(31)
    for _ in range(5):
        qb, theta, nu = random_state(rng, model.n)
        moved_qb, moved_nu = qb.copy(), nu.copy()
        moved_qb[0:3] += rng.normal(scale=10.0, size=3)
        moved_nu[0:3] += rng.normal(scale=3.0, size=3)
        for name in ("reduced_regressor", "reduced_sensitivity"):
            for a, b in zip(model.evaluate(name, qb, theta, nu), model.evaluate(name, moved_qb, theta, moved_nu)):
                np.testing.assert_array_equal(a, b)


def random_parameters(rng):
    """A physically consistent h: a mass, a CoM offset and the central inertia of a random point cloud."""
    mass = rng.uniform(1.0, 100.0)
    points = rng.normal(scale=rng.uniform(0.1, 1.0, size=3), size=(20, 3))
    points -= points.mean(axis=0)
    inertia = mass / len(points) * sum(p @ p * np.eye(3) - np.outer(p, p) for p in points)
    entries = [inertia[r, c] for r, c in INERTIA_ENTRIES]
    return np.concatenate([[1 / mass], rng.normal(scale=0.5, size=3), entries])


def reduced_reference(h, known_mass):
    """mu, c, J of h in numpy, straight from the definitions."""
    m, a = 1 / h[0], h[1:4]
    mu = known_mass * m / (known_mass + m)
    J = np.zeros((3, 3))
    for value, (r, c) in zip(h[4:10], INERTIA_ENTRIES):
        J[r, c] = J[c, r] = value
    J += mu * (a @ a * np.eye(3) - np.outer(a, a))
    return np.concatenate([[mu], mu * a, [J[r, c] for r, c in INERTIA_ENTRIES]])


def assert_blocks_close(actual, expected, tol):
    for block in (slice(0, 1), slice(1, 4), slice(4, 10)):
        assert np.linalg.norm(actual[block] - expected[block]) <= tol * np.linalg.norm(expected[block])


def test_reduced_parameter_maps(any_spec, request):
    model = runtime_model(any_spec, request)
    known_mass = sum(body.mass for body in any_spec.bodies[:-1])
    assert model.manifest["parameters"]["known_mass"] == known_mass
    rng = np.random.default_rng(32)
    for h in [model.h_true] + [random_parameters(rng) for _ in range(20)]:
        hr = model.reduced_parameters(h).hr
        assert_blocks_close(hr, reduced_reference(h, known_mass), MAP_TOL)
        assert_blocks_close(model.parameters_from_reduced(hr).h, h, MAP_TOL)


def perturbed(qb, theta, nu, e):
    """The measured inputs for the error e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta): q (x) (1, dphi/2), normalised."""
    n = theta.size
    eta, eps, half = qb[3], qb[4:7], e[3:6] / 2
    quat = np.concatenate([[eta - eps @ half], eta * half + eps + np.cross(eps, half)])
    return np.concatenate([qb[0:3] + e[0:3], quat / np.linalg.norm(quat)]), theta + e[6:6 + n], nu + e[6 + n:]


@pytest.mark.parametrize("function, sensitivity", [("momentum_regressor", "momentum_sensitivity"),
                                                   ("reduced_regressor", "reduced_sensitivity")])
def test_sensitivities_equal_central_differences(any_spec, request, function, sensitivity):
    model = runtime_model(any_spec, request)
    n, ne = model.n, 12 + 2 * model.n
    rng = np.random.default_rng(33)
    for _ in range(3):
        qb, theta, nu = random_state(rng, n)
        derivatives = model.evaluate(sensitivity, qb, theta, nu)
        for out, derivative in enumerate(derivatives):
            assert derivative.shape[1] == ne
            central = np.zeros_like(derivative)
            for j in range(ne):
                step = np.zeros(ne)
                step[j] = FD_STEP
                plus = model.evaluate(function, *perturbed(qb, theta, nu, step))[out]
                minus = model.evaluate(function, *perturbed(qb, theta, nu, -step))[out]
                central[:, j] = np.ravel((plus - minus) / (2 * FD_STEP), order="F")
            floor = 1e-3 * np.linalg.norm(derivative)
            for j in range(ne):
                scale = max(np.linalg.norm(derivative[:, j]), floor)
                assert np.linalg.norm(derivative[:, j] - central[:, j]) <= SENSITIVITY_TOL * scale, \
                    f"{sensitivity} output {out} column {j}"
            if function == "reduced_regressor":   # dr0 and dv_b columns
                assert not derivative[:, [0, 1, 2, 6 + n, 7 + n, 8 + n]].any()
