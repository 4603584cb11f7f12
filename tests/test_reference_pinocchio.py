"""Self-checks of the Pinocchio reference (tests/reference/pinocchio_ref.py) by independent routes.

Routes: the numpy recursion of docs/conventions.md (no Pinocchio), the quadratic form of the kinetic energy,
the momentum interpretation of the base rows of H nu, Newton-Euler / Lagrange finite differences
for c, and conservation laws along an RK4 integration of the forward dynamics.
"""

import numpy as np
import pytest

from tests.reference.pinocchio_ref import (
    PinocchioChain, axis_rot, numpy_kinematics, numpy_kinetic_energy, numpy_momentum, paper6dof_chain,
)

N_STATES = 5  # random states per check


def three_joint_chain():
    """A made-up 3-joint chain with skew axes, offsets in all directions and full inertias."""

    def inertia(d, angles):
        c, s = np.cos(angles), np.sin(angles)
        Rz = np.array([[c[0], -s[0], 0], [s[0], c[0], 0], [0, 0, 1]])
        Rx = np.array([[1, 0, 0], [0, c[1], -s[1]], [0, s[1], c[1]]])
        R = Rz @ Rx
        return R @ np.diag(d) @ R.T

    axis = np.array([[0.3, -0.4, 0.87], [1.0, 0.2, -0.1], [-0.2, 0.9, 0.4]])
    return {
        "mass": np.array([150.0, 7.0, 5.0, 12.0]),
        "a": np.array([[0, 0, 0], [0.05, -0.02, 0.2], [0.3, 0.1, -0.05], [-0.1, 0.25, 0.15]]),
        "b": np.array([[0.4, 0.3, -0.2], [0.1, 0.0, 0.25], [0.2, -0.15, 0.1], [0, 0, 0]]),
        "inertia": np.array([inertia([12.0, 15.0, 18.0], [0.3, -0.5]),
                             inertia([0.3, 0.4, 0.5], [1.0, 0.2]),
                             inertia([0.2, 0.25, 0.35], [-0.7, 0.9]),
                             inertia([0.8, 1.1, 1.5], [0.4, 1.3])]),
        "axis": axis / np.linalg.norm(axis, axis=1, keepdims=True),
    }


def rotated_chain():
    """three_joint_chain with fixed joint-frame rotations (R_fixed,i of three rpy offsets)."""
    def rpy(roll, pitch, yaw):
        return axis_rot([0, 0, 1], yaw) @ axis_rot([0, 1, 0], pitch) @ axis_rot([1, 0, 0], roll)

    return {**three_joint_chain(), "rotation": np.array([rpy(0.3, -1.2, 0.5), rpy(1.5707963, 0.0, 0.0),
                                                          rpy(-0.4, 0.2, 2.9)])}


CHAINS = {"paper6dof": paper6dof_chain(), "three_joint": three_joint_chain(), "rotated": rotated_chain()}


@pytest.fixture(params=sorted(CHAINS), scope="module")
def setup(request):
    chain = CHAINS[request.param]
    return chain, PinocchioChain(chain)


def random_state(rng, n):
    """(qb, theta, nu) with a unit quaternion, joints inside the model's limits, r0 off the origin."""
    quat = rng.normal(size=4)
    qb = np.concatenate([rng.uniform(-1, 1, 3), quat / np.linalg.norm(quat)])
    theta = rng.uniform(-np.pi / 3, np.pi / 3, n)
    nu = np.concatenate([rng.uniform(-0.1, 0.1, 6), rng.uniform(-0.5, 0.5, n)])
    return qb, theta, nu


def states(seed, n):
    rng = np.random.default_rng(seed)
    return [random_state(rng, n) for _ in range(N_STATES)]


def quat_mul(p, q):
    """Hamilton product, scalar-first quaternions."""
    return np.concatenate([[p[0] * q[0] - p[1:] @ q[1:]],
                           p[0] * q[1:] + q[0] * p[1:] + np.cross(p[1:], q[1:])])


def advance_pose(qb, theta, nu, s):
    """Configuration moved by s along the velocity nu: exact for the attitude (w_b inertial,
    so the increment multiplies on the left), linear for r0 and theta."""
    w = nu[3:6]
    angle = np.linalg.norm(w) * s
    dq = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * w / np.linalg.norm(w)])
    qb_s = np.concatenate([qb[:3] + s * nu[:3], quat_mul(dq, qb[3:7])])
    return qb_s, theta + s * nu[6:]


def test_com_positions_match_numpy(setup):
    chain, ref = setup
    TOL = 1e-12  # m
    for qb, theta, nu in states(1, ref.n):
        kin = numpy_kinematics(chain, qb, theta, nu)
        np.testing.assert_allclose(ref.com_positions(qb, theta), kin["r"], rtol=0, atol=TOL)


def test_kinetic_energy_three_routes(setup):
    chain, ref = setup
    RTOL = 1e-12
    for qb, theta, nu in states(2, ref.n):
        ke_np = numpy_kinetic_energy(chain, qb, theta, nu)
        H = ref.mass_matrix(qb, theta)
        assert ref.kinetic_energy(qb, theta, nu) == pytest.approx(ke_np, rel=RTOL)
        assert 0.5 * nu @ H @ nu == pytest.approx(ke_np, rel=RTOL)


def test_mass_matrix_is_the_numpy_energy_hessian(setup):
    """H_jk = KE(e_j + e_k) - KE(e_j) - KE(e_k) exactly, since KE is quadratic in nu."""
    chain, ref = setup
    ATOL = 1e-10  # kg m^2 (entries up to ~1e3)
    basis = np.eye(6 + ref.n)
    for qb, theta, _ in states(3, ref.n)[:2]:
        ke = lambda v: numpy_kinetic_energy(chain, qb, theta, v)
        diag = np.array([ke(e) for e in basis])
        H_np = np.array([[ke(ej + ek) - diag[j] - diag[k] for k, ek in enumerate(basis)]
                         for j, ej in enumerate(basis)])
        np.testing.assert_allclose(ref.mass_matrix(qb, theta), H_np, rtol=0, atol=ATOL)


def test_momentum_matches_numpy_and_base_rows_of_H_nu(setup):
    """(H nu)[0:3] = P and (H nu)[3:6] = angular momentum about the base CoM = L - r0 x P."""
    chain, ref = setup
    ATOL = 1e-11  # kg m/s, kg m^2/s
    for qb, theta, nu in states(4, ref.n):
        P, L = ref.momentum(qb, theta, nu)
        P_np, L_np = numpy_momentum(chain, qb, theta, nu)
        np.testing.assert_allclose(P, P_np, rtol=0, atol=ATOL)
        np.testing.assert_allclose(L, L_np, rtol=0, atol=ATOL)
        Hnu = ref.mass_matrix(qb, theta) @ nu
        np.testing.assert_allclose(Hnu[:3], P_np, rtol=0, atol=ATOL)
        np.testing.assert_allclose(Hnu[3:6], L_np - np.cross(qb[:3], P_np), rtol=0, atol=ATOL)


def test_bias_by_finite_differences(setup):
    """c from Newton-Euler for the base and Lagrange for the joints, with dnu = 0:
    force = d/dt P, moment about the base CoM = d/dt L_0 + v_b x P, tau_j = d/dt dT/d(dtheta_j)
    - dT/dtheta_j, where d/dt (H nu) = (dH/dt) nu and dT/dtheta_j is taken at fixed nu
    (v_b, w_b do not depend on theta, so this is the Lagrangian partial)."""
    chain, ref = setup
    STEP = 1e-5  # s (time step along the motion) and rad (theta step)
    ATOL = 1e-7  # N, N m (c entries ~1e-1)
    for qb, theta, nu in states(5, ref.n):
        dH = (ref.mass_matrix(*advance_pose(qb, theta, nu, STEP))
              - ref.mass_matrix(*advance_pose(qb, theta, nu, -STEP))) / (2 * STEP)
        dT_dtheta = np.array([
            (numpy_kinetic_energy(chain, qb, theta + STEP * e, nu)
             - numpy_kinetic_energy(chain, qb, theta - STEP * e, nu)) / (2 * STEP)
            for e in np.eye(ref.n)])
        P = ref.mass_matrix(qb, theta)[:3] @ nu
        c_fd = dH @ nu + np.concatenate([np.zeros(3), np.cross(nu[:3], P), -dT_dtheta])
        np.testing.assert_allclose(ref.bias(qb, theta, nu), c_fd, rtol=0, atol=ATOL)


def test_forward_dynamics_solves_H_and_c(setup):
    """ABA (forward_dynamics) against CRBA + RNEA (mass_matrix, bias): H dnu + c = [0; tau]."""
    _, ref = setup
    ATOL = 1e-10  # N, N m
    rng = np.random.default_rng(6)
    for qb, theta, nu in states(6, ref.n):
        tau = rng.uniform(-5, 5, ref.n)
        dnu = ref.forward_dynamics(qb, theta, nu, tau)
        residual = ref.mass_matrix(qb, theta) @ dnu + ref.bias(qb, theta, nu)
        np.testing.assert_allclose(residual, np.concatenate([np.zeros(6), tau]), rtol=0, atol=ATOL)


def rk4_run(ref, qb, theta, nu, tau, dt, steps):
    """Fixed-step RK4 of the free-floating dynamics; dq_b/dt = 1/2 [0, w_b] (x) q_b (w_b inertial)."""
    n = ref.n

    def f(x):
        qb, theta, nu = x[:7], x[7:7 + n], x[7 + n:]
        dquat = 0.5 * quat_mul(np.concatenate([[0.0], nu[3:6]]), qb[3:7])
        return np.concatenate([nu[:3], dquat, nu[6:], ref.forward_dynamics(qb, theta, nu, tau)])

    x = np.concatenate([qb, theta, nu])
    out = [x]
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[3:7] /= np.linalg.norm(x[3:7])
        out.append(x)
    return [(x[:7], x[7:7 + n], x[7 + n:]) for x in out]


@pytest.mark.parametrize("torque", [0.0, 2.0])
def test_rk4_motion_conserves_momentum_and_balances_energy(setup, torque):
    """Joint torques are internal: P and L are constant and KE changes by tau . (theta - theta_0)
    (tau constant). The base rows of H nu obey d/dt (H nu)[0:3] = 0 and d/dt (H nu)[3:6] = -v_b x P
    (momentum about the moving base CoM), checked in integrated form: (H nu)[0:3] and
    (H nu)[3:6] + r0 x P stay constant (a central difference at step DT is only O(DT^2) accurate)."""
    _, ref = setup
    DT, STEPS = 0.005, 100  # s (RK4 drift ~1e-10 here, scaling as DT^4)
    RTOL = 1e-9  # relative drift of P, L, energy balance, base rows of H nu
    qb, theta, nu = states(7, ref.n)[0]
    tau = torque * np.linspace(-1, 1, ref.n)
    traj = rk4_run(ref, qb, theta, nu, tau, DT, STEPS)
    P0, L0 = ref.momentum(*traj[0])
    ke0 = ref.kinetic_energy(*traj[0])
    base0 = ref.mass_matrix(*traj[0][:2]) @ traj[0][2]
    base0[3:6] += np.cross(traj[0][0][:3], P0)
    for qb_t, theta_t, nu_t in traj:
        P, L = ref.momentum(qb_t, theta_t, nu_t)
        assert np.linalg.norm(P - P0) <= RTOL * np.linalg.norm(P0)
        assert np.linalg.norm(L - L0) <= RTOL * np.linalg.norm(L0)
        work = tau @ (theta_t - traj[0][1])
        assert ref.kinetic_energy(qb_t, theta_t, nu_t) - work == pytest.approx(ke0, rel=RTOL)
        base = ref.mass_matrix(qb_t, theta_t) @ nu_t
        assert np.linalg.norm(base[:3] - base0[:3]) <= RTOL * np.linalg.norm(P0)
        base_ang = base[3:6] + np.cross(qb_t[:3], P0)
        assert np.linalg.norm(base_ang - base0[3:6]) <= RTOL * np.linalg.norm(L0)
