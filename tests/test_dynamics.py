"""H, c, momentum and the derived dynamics of the CasADi model against independent derivations.

References: Pinocchio (free-flyer mapped to the coordinates of docs/conventions.md), a sympy Lagrangian on small chains,
the inertial-frame composite bodies and Newton-Euler in numpy (codegen's formulation before its body-frame
CRBA/RNEA), and a plain numpy forward kinematics; all in tests/reference/, sharing no code with codegen/.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen.dynamics import BodyFrames, Symbols
from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import model_from_dict
from conftest import ARM3_TOML, PAPER_TOML, TESTS, chain_dict, random_state, spec_from_chain, symbolic_model
from tests.reference.inertial_dynamics import inertial_dynamics
from tests.reference.pinocchio_ref import PinocchioChain, numpy_kinetic_energy, numpy_momentum, paper6dof_chain
from tests.reference.sympy_lagrange import LagrangianChain, small_chain

STATES = 5
REL_TOL = 1e-11   # relative to the largest entry of the reference


def call(spec, name, *args):
    """Evaluate the CasADi Function `<model>_<name>` and return flat numpy outputs (matrices as 2-D)."""
    out = symbolic_model(spec).function(name)(*args)
    out = out if isinstance(out, tuple) else (out,)
    return tuple(np.array(o).squeeze(axis=1) if o.shape[1] == 1 else np.array(o) for o in out)


def mass_matrix_of(spec):
    return lambda qb, theta: call(spec, "dynamics", qb, theta, np.zeros(6 + spec.n), spec.h_true)[0]


def random_dynamics(spec, seed):
    """(qb, theta, nu, H, c) at STATES random states of the generator seeded with `seed`."""
    rng = np.random.default_rng(seed)
    for _ in range(STATES):
        qb, theta, nu = random_state(rng, spec.n)
        yield (qb, theta, nu, *call(spec, "dynamics", qb, theta, nu, spec.h_true))


def assert_close(actual, reference, what, rel=REL_TOL):
    scale = max(np.abs(reference).max(), 1.0)
    err = np.abs(np.asarray(actual) - reference).max() / scale
    assert err <= rel, f"{what}: relative error {err:.3g} > {rel:g}"


def test_paper_model_file_matches_model_md(paper_spec):
    """The TOML against an independent transcription of Table 1 of the paper (in the Pinocchio reference)."""
    ours, theirs = chain_dict(paper_spec), paper6dof_chain()
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
    np.testing.assert_allclose(paper_spec.h_true, [1 / 30, -0.27, 0, 0.43, 13.98, -0.69, 0.13, 16.78, 0.51, 14.05],
                               rtol=1e-15)


def test_mass_matrix_symmetric_positive_definite(any_spec):
    for _, _, _, H, _ in random_dynamics(any_spec, 1):
        np.testing.assert_array_equal(H, H.T)
        assert np.linalg.eigvalsh(H)[0] > 0.0


def test_kinetic_energy_is_half_nu_H_nu(any_spec):
    """1/2 nu^T H nu against sum 1/2 (m |dr|^2 + w^T I w) from a plain numpy forward kinematics."""
    chain = chain_dict(any_spec)
    for qb, theta, nu, H, _ in random_dynamics(any_spec, 2):
        energy = numpy_kinetic_energy(chain, qb, theta, nu)
        assert abs(0.5 * nu @ H @ nu - energy) <= 1e-12 * energy


def test_dynamics_and_momentum_match_pinocchio(any_spec):
    rng = np.random.default_rng(3)
    pin = PinocchioChain(chain_dict(any_spec))
    for _ in range(STATES):
        qb, theta, nu = random_state(rng, any_spec.n)
        H, c = call(any_spec, "dynamics", qb, theta, nu, any_spec.h_true)
        assert_close(H, pin.mass_matrix(qb, theta), "H")
        assert_close(c, pin.bias(qb, theta, nu), "c")
        P, L = call(any_spec, "momentum", qb, theta, nu, any_spec.h_true)
        P_ref, L_ref = pin.momentum(qb, theta, nu)
        assert_close(P, P_ref, "P")
        assert_close(L, L_ref, "L")
        tau = rng.normal(size=any_spec.n)
        (dnu,) = call(any_spec, "forward_dynamics", qb, theta, nu, tau, any_spec.h_true)
        assert_close(dnu, pin.forward_dynamics(qb, theta, nu, tau), "forward dynamics")


def test_momentum_matches_numpy_and_base_rows_of_H(any_spec):
    """P, L against plain numpy sums; rows 1-6 of H nu are P and the angular momentum about r0 (docs/conventions.md)."""
    rng = np.random.default_rng(4)
    chain = chain_dict(any_spec)
    for _ in range(STATES):
        qb, theta, nu = random_state(rng, any_spec.n)
        P, L = call(any_spec, "momentum", qb, theta, nu, any_spec.h_true)
        P_ref, L_ref = numpy_momentum(chain, qb, theta, nu)
        assert_close(P, P_ref, "P")
        assert_close(L, L_ref, "L")
        H, _ = call(any_spec, "dynamics", qb, theta, nu, any_spec.h_true)
        assert_close((H @ nu)[0:3], P, "H nu, linear rows")
        assert_close((H @ nu)[3:6], L - np.cross(qb[0:3], P), "H nu, angular rows about r0")


@pytest.mark.parametrize("n", [1, 2])
def test_dynamics_match_sympy_lagrangian(n):
    """A Lagrangian in Euler angles, mapped to the coordinates of docs/conventions.md, on small asymmetric chains."""
    chain = small_chain(n)
    spec = spec_from_chain(chain, f"lagrange{n}")
    reference = LagrangianChain(chain)
    rng = np.random.default_rng(10 + n)
    for _ in range(STATES):
        qb, theta, nu = random_state(rng, n)
        H, c = call(spec, "dynamics", qb, theta, nu, spec.h_true)
        H_ref, c_ref = reference.dynamics(qb, theta, nu)
        assert_close(H, H_ref, "H", rel=1e-10)
        assert_close(c, c_ref, "c", rel=1e-10)


def test_dynamics_depend_on_h_as_the_unknown_body(any_spec):
    """Evaluating at another h equals the model whose last body has those parameters (Pinocchio)."""
    chain = chain_dict(any_spec)
    chain["mass"][-1] = 55.0
    chain["a"][-1] = [0.1, -0.2, 0.6]
    chain["inertia"][-1] = [[40.0, 2.0, -1.5], [2.0, 35.0, 0.8], [-1.5, 0.8, 30.0]]
    other = spec_from_chain(chain, "other")
    pin = PinocchioChain(chain)
    qb, theta, nu = random_state(np.random.default_rng(5), any_spec.n)
    H, c = call(any_spec, "dynamics", qb, theta, nu, other.h_true)
    assert_close(H, pin.mass_matrix(qb, theta), "H at another h")
    assert_close(c, pin.bias(qb, theta, nu), "c at another h")


def test_attitude_dynamics_consistent_with_H_and_c(any_spec):
    """Eq. (24) from H and c, and Eq. (23) holding for the base response to joint accelerations (Eq. 21)."""
    rng = np.random.default_rng(6)
    n, h = any_spec.n, any_spec.h_true
    for _ in range(STATES):
        qb, theta, nu = random_state(rng, n)
        H, c = call(any_spec, "dynamics", qb, theta, nu, h)
        Hbo, Hbmo, cbo = call(any_spec, "attitude_dynamics", qb, theta, nu, h)
        M, H_vw, J_Tw = H[0, 0], H[0:3, 3:6], H[0:3, 6:]
        assert_close(Hbo, H[3:6, 3:6] - H_vw.T @ H_vw / M, "Hbo")
        assert_close(Hbmo, H[3:6, 6:] - H_vw.T @ J_Tw / M, "Hbmo")
        assert_close(cbo, c[3:6] - H_vw.T @ c[0:3] / M, "cbo")
        np.testing.assert_array_equal(Hbo, Hbo.T)
        assert np.linalg.eigvalsh(Hbo)[0] > 0.0
        ddtheta = rng.normal(size=n)
        dnu, tau = call(any_spec, "base_response", qb, theta, nu, ddtheta, h)
        np.testing.assert_array_equal(dnu[6:], ddtheta)
        assert_close(Hbo @ dnu[3:6] + Hbmo @ ddtheta + cbo, np.zeros(3), "Eq. (23)", rel=1e-11)
        assert_close(H @ dnu + c, np.concatenate([np.zeros(6), tau]), "Eq. (5) with the base response")


def flipped_axes(spec):
    """A spec whose joints turn about negative coordinate axes, aligned (no fixed rotation): the chain of `spec` with
    joint i about -e_(i mod 3)."""
    chain = chain_dict(spec)
    chain["axis"] = np.array([-np.eye(3)[i % 3] for i in range(spec.n)])
    return spec_from_chain(chain, f"{spec.name}_flipped")


@pytest.fixture(scope="module", params=["paper6dof", "arm3", "arm4_sat", "arm7_sat", "arm3_flipped", "arm1", "arm4_mixed"])
def every_spec(request):
    """Every model of the project (codegen/models, tests/models: the URDF-based ones have fixed rotations and general
    axes; arm1 has one joint; arm4_mixed aligned joints about negative axes between rotated ones) and one with
    negative coordinate axes."""
    if request.param == "arm3_flipped":
        return flipped_axes(load_model(ARM3_TOML))
    return load_model(PAPER_TOML if request.param == "paper6dof" else TESTS / "models" / f"{request.param}.toml")


def dense_base_response(H, c, ddtheta):
    """dnu of Eq. (22a)-(24) on the full H and c (base_response's formula before the O(n) pass)."""
    M, H_vw, J_Tw = H[0, 0], H[0:3, 3:6], H[0:3, 6:]
    dw = np.linalg.solve(H[3:6, 3:6] - H_vw.T @ H_vw / M,
                         -((H[3:6, 6:] - H_vw.T @ J_Tw / M) @ ddtheta + c[3:6] - H_vw.T @ c[0:3] / M))
    dv = -(H_vw @ dw + J_Tw @ ddtheta + c[0:3]) / M
    return np.concatenate([dv, dw, ddtheta])


def test_base_response_solves_the_base_rows_of_H_and_c(every_spec):
    """base_response's dnu, the plant's rate (the O(n) base rows: Newton-Euler with ddtheta, composite 0, solved in
    the base frame), at random states: against the formula of Eq. (22a)-(24) on the full H and c of the
    inertial-frame numpy reference (tests/reference/inertial_dynamics.py, no code shared with codegen/), with the base
    rows of H dnu + c of the generated `dynamics` vanishing to round-off; and at a quaternion off the unit sphere
    (R_0 = |q|^2 Q, as at the plant's RK4 stages) against the formula on the generated H and c there."""
    spec, chain = every_spec, chain_dict(every_spec)
    rng = np.random.default_rng(12)
    n, h = spec.n, spec.h_true
    for _ in range(STATES):
        qb, theta, nu = random_state(rng, n)
        ddtheta = rng.normal(size=n)
        dnu, tau = call(spec, "base_response", qb, theta, nu, ddtheta, h)
        np.testing.assert_array_equal(dnu[6:], ddtheta)
        H_ref, c_ref = inertial_dynamics(chain, qb, theta, nu)
        assert_close(dnu, dense_base_response(H_ref, c_ref, ddtheta), "dnu against the full-H formula", rel=1e-13)
        H, c = call(spec, "dynamics", qb, theta, nu, h)
        scale = (np.abs(H[0:6]) @ np.abs(dnu) + np.abs(c[0:6])).max()
        base = H[0:6] @ dnu + c[0:6]
        assert np.abs(base).max() <= 1e-14 * scale, f"base rows of H dnu + c: {np.abs(base).max() / scale:.3g}"
        assert_close(tau, (H @ dnu + c)[6:], "tau", rel=1e-14)
        qb[3:7] *= 1.1
        dnu, _ = call(spec, "base_response", qb, theta, nu, ddtheta, h)
        H, c = call(spec, "dynamics", qb, theta, nu, h)
        assert_close(dnu, dense_base_response(H, c, ddtheta), "dnu off the unit sphere", rel=1e-13)


def test_inertia_to_parent_is_the_rotation_product():
    """BodyFrames.inertia_to_parent (a plane rotation about a coordinate axis) against rotation J rotation^T, about
    every signed coordinate axis and a general one, with and without a fixed rotation."""
    rng = np.random.default_rng(13)
    axes = [tuple(sign * e) for e in np.eye(3) for sign in (1.0, -1.0)] + [(0.0, 0.6, 0.8)]
    fixed = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    fixed *= np.linalg.det(fixed)
    bodies = [{"name": "base", "mass": 10.0, "b": [0.1, 0.2, 0.3], "inertia": np.eye(3).tolist()}]
    for i, axis in enumerate(axes + axes):
        body = {"name": f"body{i + 1}", "mass": 1.0, "a": [0.1, 0.0, 0.0], "b": [0.0, 0.1, 0.0], "axis": list(axis),
                "inertia": np.eye(3).tolist()}
        if i >= len(axes):
            body["rotation"] = fixed.tolist()
        bodies.append(body)
    spec = model_from_dict({"name": "axes", "unknown_body": bodies[-1]["name"], "bodies": bodies,
                            "joint_limits": {"position": 1.0, "rate": 1.0, "acceleration": 1.0}})
    sym = Symbols.make(spec.n)
    frames = BodyFrames(spec, sym)
    J = rng.normal(size=(3, 3))
    J = J @ J.T
    theta = rng.uniform(-3.0, 3.0, size=spec.n)
    for i in range(1, spec.n + 1):
        rotated = ca.Function("f", [sym.theta], [frames.inertia_to_parent(i, ca.SX(ca.DM(J))), frames.rotation[i]])
        X, R = (np.array(out) for out in rotated(theta))
        np.testing.assert_array_equal(X, X.T)
        assert np.abs(X - R @ J @ R.T).max() <= 1e-15 * np.abs(J).max(), f"joint {i}: axis {spec.bodies[i].axis}"


def test_dynamics_match_inertial_formulation(every_spec):
    """H and c against the inertial-frame composite bodies and Newton-Euler (the formulation codegen used
    before its body-frame CRBA/RNEA), to round-off, on every model."""
    chain = chain_dict(every_spec)
    for qb, theta, nu, H, c in random_dynamics(every_spec, 7):
        H_ref, c_ref = inertial_dynamics(chain, qb, theta, nu)
        assert_close(H, H_ref, "H", rel=1e-14)
        assert_close(c, c_ref, "c", rel=1e-14)
