"""The plant's generated RK4 step against a numpy RK4 of the generated dynamics, and its invariants."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import random_state
from spacecl.runtime.plant import Plant
from test_identification import quaternion_rate

STEP_TOL = 1e-13     # generated step against the numpy RK4, relative to the state's scale


def numpy_rk4(model, qb, theta, nu, u, dt, response):
    """One RK4 step with u held, through the checked runtime calls; quaternion renormalized at the end."""
    n = model.n

    def rate(x):
        out = response(x[0:7], x[7:7 + n], x[7 + n:])
        return np.concatenate([x[7 + n:7 + n + 3], quaternion_rate(x[3:7], x[7 + n + 3:7 + n + 6]),
                               x[7 + n + 6:], out])

    x = np.concatenate([qb, theta, nu])
    k1 = rate(x)
    k2 = rate(x + dt / 2 * k1)
    k3 = rate(x + dt / 2 * k2)
    k4 = rate(x + dt * k3)
    x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    x[3:7] /= np.linalg.norm(x[3:7])
    return x, k1[7 + n:]


@pytest.mark.parametrize("drive", ["acceleration", "torque"])
def test_generated_step_equals_numpy_rk4(paper_model, drive):
    model, h = paper_model, paper_model.h_true
    rng = np.random.default_rng(40)
    qb, theta, nu = random_state(rng, model.n)
    u = rng.normal(size=model.n)
    dt = 0.01
    ws = model.workspace()
    step = ws.plant_step if drive == "acceleration" else ws.plant_step_torque
    raw = ws.base_response if drive == "acceleration" else ws.forward_dynamics

    def response(q, th, v):   # unchecked: the RK4 stages' quaternions are not unit
        for buffer, value in zip(raw.inputs, (q, th, v, u, h)):
            buffer[:] = value
        raw.call_unchecked()
        return raw.outputs[0].copy()

    expected, dnu0 = numpy_rk4(model, qb, theta, nu, u, dt, response)
    out = step(qb, theta, nu, u, h, [dt])
    got = np.concatenate(out[:3])
    assert np.abs(got - expected).max() <= STEP_TOL * max(np.abs(expected).max(), 1.0)
    np.testing.assert_allclose(out[3], dnu0, rtol=0, atol=1e-12)
    assert abs(np.linalg.norm(out[0][3:7]) - 1.0) < 1e-15


def test_plant_starts_at_rest_and_keeps_zero_momentum(paper_model):
    plant = Plant(paper_model, paper_model.h_true, 0.01)
    np.testing.assert_array_equal(plant.momentum(), np.zeros(6))
    rng = np.random.default_rng(41)
    for _ in range(300):
        dnu = plant.step(rng.normal(size=6))
    H = paper_model.dynamics(plant.qb, plant.theta, plant.nu, paper_model.h_true).H
    arm = np.abs(H[0:6, 6:] @ plant.nu[6:]).max()        # the momentum the joints' motion alone carries
    drift = np.abs(plant.momentum()).max()
    assert drift <= 1e-9 * arm, f"RK4 momentum drift {drift:.2e} against {arm:.2e}"   # dt = 0.01, random inputs
    assert np.abs(plant.nu[6:]).max() > 0.1 and np.isfinite(dnu).all()
    assert abs(np.linalg.norm(plant.qb[3:7]) - 1.0) < 1e-15
