"""The identification model along a simulated free motion driven by joint torques (zero external wrench).

Starting with P = 0 and a nonzero angular momentum L, a small-step RK4 of the forward dynamics must keep
P and L constant, Phi h* - y = [0; L] constant, z = Psi h* at every step, z = dy/dt by finite
differences, and least squares over the stacked Psi must give back h*.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import random_state, runtime_model

DT = 1e-3          # s; RK4's momentum drift at this step is below round-off of the sums (~1e-13)
STEPS = 1000
MOMENTUM_TOL = 1e-11      # relative to |L0|, or to the largest |m_i dr_i| for P
REGRESSOR_TOL = 1e-12     # Psi h* = z, relative to |z|
CONSTANT_TOL = 1e-10      # Phi h* - y = [0; L0], relative to |L0|
DERIVATIVE_TOL = 1e-5     # z against the central difference of y, relative to max |z|
LSQ_TOL = 1e-9            # relative error of h from least squares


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


@pytest.fixture(scope="module", params=["paper6dof", "arm3"])
def motion(request, paper_spec, arm3_spec):
    spec = {"paper6dof": paper_spec, "arm3": arm3_spec}[request.param]
    model = runtime_model(spec, request)
    rng = np.random.default_rng(7)
    qb, theta, nu = random_state(rng, model.n, lambda q, t: model.dynamics(q, t, np.zeros(6 + model.n),
                                                                           model.h_true).H)
    amplitude, omega = rng.normal(scale=5.0, size=model.n), rng.uniform(2.0, 8.0, size=model.n)
    states, accels = simulate(model, qb, theta, nu, lambda t: amplitude * np.sin(omega * t))
    return model, states, accels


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
