"""Self-checks of the sympy Lagrangian reference (tests/reference/sympy_lagrange.py).

Each check uses a route of its own: a plain numpy forward kinematics (momenta, kinetic energy),
finite differences of H, and a torque-free RK4 simulation that must conserve P, L and T.
"""

import numpy as np
import pytest

from tests.reference.sympy_lagrange import LagrangianChain, small_chain

SYMMETRY_TOL = 1e-12      # relative asymmetry of H
ENERGY_TOL = 1e-12        # relative, 1/2 nu^T H nu vs the derived T vs numpy T
MOMENTUM_TOL = 1e-12      # relative, rows of H nu vs numpy momenta
POWER_TOL = 1e-7          # relative, nu^T c vs 1/2 nu^T dH/dt nu (central difference)
FD_STEP = 1e-5            # time step of that central difference
CONSERVATION_TOL = 1e-9   # relative drift of P, L, T over the simulation
RK4_STEP = 2e-3
RK4_DURATION = 1.0


@pytest.fixture(scope="module", params=[1, 2], ids=["n1", "n2"])
def model(request):
    chain = small_chain(request.param)
    return chain, LagrangianChain(chain)


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _quat_mult(p, q):
    """Hamilton product, scalar first."""
    return np.concatenate([[p[0] * q[0] - p[1:] @ q[1:]],
                           p[0] * q[1:] + q[0] * p[1:] + np.cross(p[1:], q[1:])])


def _attitude(quat):
    eta, eps = quat[0], quat[1:]
    return (eta**2 - eps @ eps) * np.eye(3) + 2 * np.outer(eps, eps) + 2 * eta * _skew(eps)


def _random_state(rng, n):
    quat = rng.normal(size=4)
    qb = np.concatenate([rng.normal(size=3), quat / np.linalg.norm(quat)])
    return qb, rng.uniform(-np.pi, np.pi, n), 0.5 * rng.normal(size=6 + n)


def _momenta(chain, qb, theta, nu):
    """(P, L about the origin, T) from a plain numpy forward kinematics (docs/conventions.md)."""
    rot = _attitude(qb[3:] / np.linalg.norm(qb[3:]))
    r, dr, w = qb[:3], nu[:3], nu[3:6]
    P, L, T = np.zeros(3), np.zeros(3), 0.0
    for i in range(len(chain["mass"])):
        if i > 0:
            k = chain["axis"][i - 1]
            rot = rot @ (np.eye(3) + np.sin(theta[i - 1]) * _skew(k)
                         + (1 - np.cos(theta[i - 1])) * _skew(k) @ _skew(k))
            w = w + rot @ k * nu[5 + i]
            r, dr = p + rot @ chain["a"][i], dp + np.cross(w, rot @ chain["a"][i])
        m, inertia = chain["mass"][i], rot @ chain["inertia"][i] @ rot.T
        P += m * dr
        L += inertia @ w + np.cross(r, m * dr)
        T += 0.5 * (m * dr @ dr + w @ inertia @ w)
        p, dp = r + rot @ chain["b"][i], dr + np.cross(w, rot @ chain["b"][i])
    return P, L, T


def _states(n, seed):
    rng = np.random.default_rng(seed)
    states = [_random_state(rng, n) for _ in range(5)]
    qb, theta, nu = _random_state(rng, n)          # pitch 90 deg: singular for plain XYZ angles
    qb[3:] = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]
    return states + [(qb, theta, nu)]


def test_mass_matrix_and_energy(model):
    chain, lag = model
    for qb, theta, nu in _states(lag.n, seed=1):
        H, _ = lag.dynamics(qb, theta, nu)
        assert np.abs(H - H.T).max() <= SYMMETRY_TOL * np.abs(H).max()
        assert np.linalg.eigvalsh(H).min() > 0
        T_h = 0.5 * nu @ H @ nu
        assert T_h == pytest.approx(lag.kinetic_energy(qb, theta, nu), rel=ENERGY_TOL)
        assert T_h == pytest.approx(_momenta(chain, qb, theta, nu)[2], rel=ENERGY_TOL)


def test_momentum_rows(model):
    """Rows 1-3 of H nu are P, rows 4-6 the angular momentum about r_0 (docs/conventions.md)."""
    chain, lag = model
    for qb, theta, nu in _states(lag.n, seed=2):
        H, _ = lag.dynamics(qb, theta, nu)
        P, L, _ = _momenta(chain, qb, theta, nu)
        h = H @ nu
        scale = np.linalg.norm(np.concatenate([P, L]))
        assert np.linalg.norm(h[:3] - P) <= MOMENTUM_TOL * scale
        assert np.linalg.norm(h[3:6] - (L - np.cross(qb[:3], P))) <= MOMENTUM_TOL * scale


def _advance(qb, theta, nu, dt):
    """Configuration after dt at constant nu (exact quaternion flow for constant w_b)."""
    w = nu[3:6]
    half = 0.5 * np.linalg.norm(w) * dt
    dq = np.concatenate([[np.cos(half)], np.sin(half) * w / np.linalg.norm(w)])
    return np.concatenate([qb[:3] + dt * nu[:3], _quat_mult(dq, qb[3:])]), theta + dt * nu[6:]


def test_power_balance(model):
    """nu^T c = 1/2 nu^T (dH/dt) nu, i.e. c does no work beyond the change of H."""
    _, lag = model
    for qb, theta, nu in _states(lag.n, seed=3):
        H, c = lag.dynamics(qb, theta, nu)
        H_plus, _ = lag.dynamics(*_advance(qb, theta, nu, FD_STEP), nu)
        H_minus, _ = lag.dynamics(*_advance(qb, theta, nu, -FD_STEP), nu)
        dH = (H_plus - H_minus) / (2 * FD_STEP)
        assert nu @ c == pytest.approx(0.5 * nu @ dH @ nu, rel=POWER_TOL,
                                       abs=POWER_TOL * np.abs(c).max())


def test_torque_free_conservation(model):
    chain, lag = model
    n = lag.n
    qb, theta, nu = _random_state(np.random.default_rng(4), n)

    def rhs(x):
        qb, theta, nu = x[:7], x[7:7 + n], x[7 + n:]
        H, c = lag.dynamics(qb, theta, nu)
        dquat = 0.5 * _quat_mult(np.concatenate([[0.0], nu[3:6]]), qb[3:])
        return np.concatenate([nu[:3], dquat, nu[6:], -np.linalg.solve(H, c)])

    x = np.concatenate([qb, theta, nu])
    P0, L0, T0 = _momenta(chain, qb, theta, nu)
    for _ in range(round(RK4_DURATION / RK4_STEP)):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * RK4_STEP * k1)
        k3 = rhs(x + 0.5 * RK4_STEP * k2)
        k4 = rhs(x + RK4_STEP * k3)
        x = x + RK4_STEP / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    P, L, T = _momenta(chain, x[:7], x[7:7 + n], x[7 + n:])

    assert np.linalg.norm(x[7 + n:] - nu) > 1e-2 * np.linalg.norm(nu)   # the motion is not trivial
    assert np.linalg.norm(P - P0) <= CONSERVATION_TOL * np.linalg.norm(P0)
    assert np.linalg.norm(L - L0) <= CONSERVATION_TOL * np.linalg.norm(L0)
    assert T == pytest.approx(T0, rel=CONSERVATION_TOL)
