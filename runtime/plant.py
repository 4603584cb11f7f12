"""The true plant: the free-floating base + arm with the true h*, zero external wrench (Eq. 5, 21).

Per run state on top of an immutable Model. One `step` is one generated RK4 step (the C function
`<model>_plant_step` or `_plant_step_torque`) with the input held over dt and the quaternion renormalized;
it also returns the accelerations at the start of the step (for the logs and the explicitly named
`exact_plant` option only: no estimator or controller sees them otherwise). The run starts at rest or at the
capture state `nu0` (`capture_velocity`); the momentum monitor reports any drift from the initial (P, L).
"""

from __future__ import annotations

import numpy as np

from spacecl.runtime.model import Model


class Plant:
    """x = (qb, theta, nu), advanced by `step(u)` with u = joint accelerations or torques."""

    def __init__(self, model: Model, h_true: np.ndarray, dt: float, drive: str = "acceleration",
                 qb0=(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), theta0=None, nu0=None):
        n = model.n
        ws = model.workspace()
        self.n, self.dt = n, dt
        self._step = ws.plant_step if drive == "acceleration" else ws.plant_step_torque
        self._momentum = ws.momentum
        qb, theta, nu, u, h, step_dt = self._step.inputs
        qb[:] = qb0
        theta[:] = 0.0 if theta0 is None else theta0
        nu[:] = 0.0 if nu0 is None else nu0
        h[:] = h_true
        step_dt[:] = dt
        self._momentum.inputs[3][:] = h_true
        self.qb, self.theta, self.nu, self.u = qb, theta, nu, u   # views of the C inputs: the state lives there
        self.state = self._step.input_span("qb", "nu")            # x = (qb, theta, nu), one view of the same
        self._next = self._step.output_span("qb_next", "nu_next")
        self.dnu = self._step.outputs[3]

    def step(self, u: np.ndarray) -> np.ndarray:
        """Advance one step under input u held over dt; returns dnu at the start of the step (a view of the C
        output, valid until the next step)."""
        self.u[:] = u
        self._step.call_unchecked()
        self.state[:] = self._next
        return self.dnu

    def momentum(self) -> np.ndarray:
        """(P, L) of the current state (6,), with the true parameters."""
        fn = self._momentum
        fn.inputs[0][:] = self.qb
        fn.inputs[1][:] = self.theta
        fn.inputs[2][:] = self.nu
        fn.call_unchecked()
        return np.concatenate(fn.outputs)


def capture_velocity(model: Model, h_true: np.ndarray, qb: np.ndarray, theta: np.ndarray, w_b, dtheta,
                     P) -> np.ndarray:
    """nu = (v_b, w_b, dtheta) with v_b solved so that the linear momentum H[0:3] nu equals P (Eq. 1)."""
    nu = np.concatenate([np.zeros(3), w_b, dtheta])
    H = model.dynamics(qb, theta, nu, h_true).H
    nu[0:3] = (np.asarray(P, dtype=float) - H[0:3, 3:] @ nu[3:]) / H[0, 0]
    return nu


def momentum_about_com(model: Model, h_true: np.ndarray, qb, theta, nu) -> tuple[np.ndarray, np.ndarray]:
    """(P, L_c): the linear momentum and the angular momentum about the system CoM, L - r_c x P, with
    r_c = r0 + h0 / M read from H (H[0:3, 3:6] = -[h0 x], M = H[0, 0]); L_c is constant for any P."""
    H = model.dynamics(qb, theta, nu, h_true).H
    P, L = model.momentum(qb, theta, nu, h_true)
    first = np.array([H[1, 5], H[2, 3], H[0, 4]])      # -[h0 x] = [[0, h0z, -h0y], [-h0z, 0, h0x], [h0y, -h0x, 0]]
    r_c = qb[0:3] + first / H[0, 0]
    return P, L - np.cross(r_c, P)
