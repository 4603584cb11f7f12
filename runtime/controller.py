"""The per-run controller: the generated controller steps (codegen/control.py, Eq. 19-33), or the step and
Clarabel.

Each step calls the C that a target links: `<model>_controller_step` (prioritization = "pinv") or
`<model>_controller_qp_step` (prioritization = "qp" with qp_solver = "generated", the default): the attitude
task at the estimate, the joint task, the damped-pseudoinverse priority or the bounded QP of codegen/qp.py
(the pseudoinverse command where it does not converge), the fault hold and braking, and its own state (the
last usable sample's base rate for ds, the last command, the dead-reckoned joint rates). Its gains and limits
are the parameter vector `p`, packed here from the scenario by the names of the manifest's layout.

With qp_solver = "clarabel" the pinv step's attitude and joint tasks (Hbmo, b, bound) go to the bounded QP of
runtime/qp.py (Clarabel) instead, and its command replaces the step's in the state (`last`, `rates`); when it
does not solve, the step's pseudoinverse command clipped into the joint bounds is used and counted. This is the
reference the generated QP is tested against.
"""

from __future__ import annotations

from typing import NamedTuple

import math
import warnings
from operator import itemgetter

import numpy as np

from codegen.layout import field_slices, vector
from runtime.model import Model
from runtime.qp import BoundedQP
from runtime.scenario import ControllerConfig
from runtime.sensors import Sample
from spacecl.errors import InputWarning, ScenarioError


class Command(NamedTuple):
    """One control step: the joint-acceleration command and what the logs keep of it."""

    ddtheta: np.ndarray
    sigma_min: float        # smallest singular value of Hbmo_hat (NaN when the QP solved the step or it held)
    damped: bool            # the pseudoinverse was damped this step
    hbo_indefinite: bool    # Hbo_hat had a negative eigenvalue (Lambda_2 active)
    slack: float            # QP: attitude-task violation max |Hbmo ddtheta - b| (0 with "pinv" and on fallback)
    fallback: bool          # QP: the solver did not solve (converge), the pseudoinverse law was used
    almost: bool            # QP with Clarabel: it reported AlmostSolved (reduced accuracy)
    bound_conflict: bool    # QP: some joint's bounds crossed and were collapsed to braking
    non_finite: bool = False    # the law's command was not finite: the step held instead (codegen/control.py)


def attitude_error_deg(q: np.ndarray, q_d: np.ndarray) -> np.ndarray:
    """Angle (deg) of the rotation from q_d to q (one quaternion or rows of them): 2 atan2(|vec(e)|, |e_0|)
    with e = q_d^* (x) q (the same angle as q (x) q_d^*)."""
    q = np.atleast_2d(q)
    scalar = q @ q_d
    vector = q_d[0] * q[:, 1:] - q[:, :1] * q_d[1:] - np.cross(q_d[1:], q[:, 1:])
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(vector, axis=1), np.abs(scalar)))


REFERENCE_SHARE = 0.8    # the automatic amplitude keeps each joint's reference within this share of its limits


def joint_reference(model: Model, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(A_i, harmonic_i) of the joint reference theta_d,i = A_i sin(w_i t), w_i = 2 pi harmonic_i / period (Eq.
    30), for the model's joints. The automatic amplitude (`amplitude` none) is pi/4, less where a joint's limits
    need it: at most REFERENCE_SHARE of its position limit, of its rate limit / w_i and of its acceleration limit
    / w_i^2. A given amplitude whose reference passes a limit is legal (the QP bounds the joints, the
    pseudoinverse does not) and warned about, naming the joint."""
    n, lim = model.n, model.limits
    harmonic = np.arange(1.0, n + 1.0) if config.harmonics is None else _per_joint(config.harmonics, n, "harmonics")
    w = 2 * math.pi * harmonic / config.period
    reach = np.minimum(lim.position, np.minimum(lim.rate / w, lim.acceleration / w**2))   # A_i at the first limit
    if config.amplitude is None:
        return np.minimum(math.pi / 4, REFERENCE_SHARE * reach), harmonic
    amplitude = _per_joint(config.amplitude, n, "amplitude")
    beyond = np.flatnonzero(amplitude > reach)
    if beyond.size:
        warnings.warn("controller.amplitude: the joint reference passes the model's limits (position, rate or "
                      "acceleration) at " + "; ".join(f"joint {i + 1}: {amplitude[i]:.3g} rad at w = {w[i]:.3g} "
                                                      f"rad/s, within them up to {reach[i]:.3g} rad" for i in beyond),
                      InputWarning, stacklevel=3)
    return amplitude, harmonic


def _per_joint(values: tuple[float, ...], n: int, name: str) -> np.ndarray:
    """One number for every joint, or one per joint; ScenarioError for another count."""
    if len(values) not in (1, n):
        raise ScenarioError(f"controller.{name}: one number or {n} (one per joint of the model), got {len(values)}")
    return np.broadcast_to(np.asarray(values, dtype=float), n).copy()


def controller_parameters(model: Model, config: ControllerConfig, q_desired: np.ndarray, dt: float) -> np.ndarray:
    """The parameter vector p of the generated controller step for a scenario's controller section."""
    entries = model.manifest["layouts"]["controller_parameters"]
    values = {e["name"]: getattr(config, e["name"]) for e in entries if hasattr(config, e["name"])}
    amplitude, harmonic = joint_reference(model, config)
    values.update(dt=dt, q_d=q_desired, joint_feedback=float(config.joint_feedback), braking=config.qp_braking,
                  acceleration_limit=model.limits.acceleration, position_limit=model.limits.position,
                  rate_limit=model.limits.rate, amplitude=amplitude, harmonic=harmonic)
    return vector(entries, values)


class Controller:
    """Per-run controller state: the generated step's state vector and parameters, and Clarabel (if used)."""

    def __init__(self, model: Model, config: ControllerConfig, q_desired: np.ndarray, dt: float):
        self.config, self.n, self.dt = config, model.n, dt
        self.q_d = np.array(q_desired, dtype=float)
        qp = config.prioritization == "qp"
        self._generated_qp = qp and config.qp_solver == "generated"
        # the generated function each step calls, and the layout of its diagnostics (the C loop calls the same)
        self.function = "controller_qp_step" if self._generated_qp else "controller_step"
        self.diagnostics = "controller_qp_diagnostics" if self._generated_qp else "controller_diagnostics"
        layouts = model.manifest["layouts"]
        self._step = getattr(model.workspace(), self.function)
        self._state = field_slices(layouts["controller_state"])
        self._report = _report_offsets(layouts[self.diagnostics], self._generated_qp)
        inputs = self._step.inputs
        inputs[0][:] = 0.0
        inputs[7][:] = controller_parameters(model, config, self.q_d, dt)
        self._qp = BoundedQP(model.n, model.limits, dt, config.qp_slack_weight, config.qp_max_iter,
                             config.qp_braking) if qp and config.qp_solver == "clarabel" else None

    @property
    def state(self) -> np.ndarray:
        """The generated step's state vector (manifest.layouts.controller_state), read-only copy."""
        return self._step.inputs[0].copy()

    def step(self, t: float, sample: Sample | None, h_hat: np.ndarray) -> Command:
        """ddtheta_c at time t from a usable sample, or the held/braking command when `sample` is None."""
        fn = self._step
        state, time, qb, theta, nu, h, usable, _ = fn.inputs
        time[0] = t
        h[:] = h_hat
        usable[0] = sample is not None
        if sample is not None:
            qb[:], theta[:], nu[:] = sample.qb, sample.theta, sample.nu
        fn.call_unchecked()
        state_next, ddtheta, diag, Hbmo, b, bound = fn.outputs
        state[:] = state_next
        report = self._report(diag.tolist())
        sigma, damped, indefinite, non_finite = report[0], bool(report[1]), bool(report[2]), bool(report[3])
        if self._generated_qp:
            return Command(ddtheta.copy(), sigma, damped, indefinite, report[4], bool(report[5]), False,
                           bool(report[6]), non_finite)
        if self._qp is None or sample is None or non_finite:
            return Command(ddtheta.copy(), sigma, damped, indefinite, 0.0, False, False, False, non_finite)
        solved = self._qp.solve(Hbmo, b, bound, sample.theta, sample.nu[6:])
        command = self._qp.clip(ddtheta, sample.theta, sample.nu[6:]) if solved is None else solved.ddtheta
        state[self._state["last"]] = command            # Clarabel's command (or the clipped fallback) replaces the step's
        state[self._state["rates"]] = sample.nu[6:] + self.dt * command
        if solved is None:                              # as the generated QP step: the pseudoinverse command, clipped
            return Command(command, sigma, damped, indefinite, 0.0, True, False, False)
        return Command(solved.ddtheta, math.nan, False, indefinite, solved.slack, False, solved.almost,
                       solved.bound_conflict)


_REPORTED = ("sigma_min", "damped", "hbo_indefinite", "non_finite")     # the diagnostics every command reports
_REPORTED_QP = ("qp_slack", "qp_fallback", "qp_bound_conflict")   # and those of the generated QP step


def _report_offsets(layout: list[dict], qp: bool) -> itemgetter:
    """What picks the fields a command reports (`_REPORTED`, then `_REPORTED_QP`) from the step's diagnostics as a
    list."""
    offsets = {e["name"]: e["offset"] for e in layout}
    return itemgetter(*(offsets[name] for name in _REPORTED + (_REPORTED_QP if qp else ())))
