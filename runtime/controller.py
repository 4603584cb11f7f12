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

from spacecl.codegen.layout import FOURIER_TERMS, NO_EFFORT, field_slices, joint_limit_parameters, vector
from spacecl.runtime.model import Model
from spacecl.runtime.qp import BoundedQP
from spacecl.runtime.scenario import ControllerConfig, Scenario, Sensors, fourier_coefficients, joint_poses
from spacecl.runtime.sensors import Sample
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
HOME_SHARE = 0.9         # the automatic home_time keeps the blended reference within this share of them


class JointReference(NamedTuple):
    """The joint task's reference (codegen.control.joint_task_reference): its centre, the capture pose it starts
    from, the blend time between them, the sinusoids' amplitudes and harmonics, and the Fourier series'
    coefficients (n x FOURIER_TERMS each, zeros without one)."""

    home: np.ndarray
    capture: np.ndarray
    home_time: float
    amplitude: np.ndarray
    harmonic: np.ndarray
    fourier_sin: np.ndarray
    fourier_cos: np.ndarray


def joint_reference(model: Model, scenario: Scenario) -> JointReference:
    """The joint reference of a run (Eq. 30 about theta_home, from the capture pose: codegen/control.py) for the
    model's joints. The automatic amplitude (`amplitude` none) is pi/4, less where a joint's limits need it: at
    most REFERENCE_SHARE of the room left by the Fourier series (its extent over a period, `series_extent`)
    between theta_home and each position limit, of its rate limit / w_i and of its acceleration limit / w_i^2;
    with a Fourier series (`spacecl excite`) the file gives amplitude = 0. A reference that passes a limit is
    legal (the QP bounds the joints, the pseudoinverse does not) and warned about, naming the joint. The automatic
    home_time (`home_time_for`) is 0 when the capture pose is theta_home."""
    config, n, lim = scenario.controller, model.n, model.limits
    home, capture = joint_poses(scenario, lim.lower, lim.upper)
    harmonic = np.arange(1.0, n + 1.0) if config.harmonics is None else _per_joint(config.harmonics, n, "harmonics")
    a, b = (fourier_coefficients(getattr(config, name), n, name) for name in ("fourier_sin", "fourier_cos"))
    extent = series_extent(a, b, config.period)           # (position, rate, acceleration) of the series, n each
    w = 2 * math.pi * harmonic / config.period
    room = np.minimum(lim.upper - home, home - lim.lower)
    reach = np.maximum(np.minimum(room - extent[0], np.minimum((lim.rate - extent[1]) / w,
                                                               (lim.acceleration - extent[2]) / w**2)), 0.0)
    if config.amplitude is None:
        amplitude = np.minimum(math.pi / 4, REFERENCE_SHARE * reach)
    else:
        amplitude = _per_joint(config.amplitude, n, "amplitude")
    span = (amplitude + extent[0], amplitude * w + extent[1], amplitude * w**2 + extent[2])
    beyond = np.flatnonzero((span[0] > room) | (span[1] > lim.rate) | (span[2] > lim.acceleration))
    if beyond.size:
        warnings.warn("controller: the joint reference (amplitude, fourier_sin, fourier_cos) passes the model's "
                      "limits at " + "; ".join(f"joint {i + 1}: {span[0][i]:.3g} rad, {span[1][i]:.3g} rad/s, "
                                               f"{span[2][i]:.3g} rad/s^2 against {room[i]:.3g}, {lim.rate[i]:.3g}, "
                                               f"{lim.acceleration[i]:.3g}" for i in beyond), InputWarning,
                      stacklevel=3)
    home_time = config.home_time
    if home_time is None:
        home_time = home_time_for(np.abs(capture - home), *span, lim.rate, lim.acceleration)
    return JointReference(home, capture, float(home_time), amplitude, harmonic, a, b)


def fourier_basis(period: float, t: np.ndarray, derivative: int = 0) -> np.ndarray:
    """The basis of the reference's Fourier series (codegen.control.fourier_series) at the times t: rows t, columns
    (a_1..a_K, b_1..b_K) of the series' `derivative`-th derivative (0, 1 or 2), sin(k w_0 t) and cos(k w_0 t) - 1 and
    their derivatives, w_0 = 2 pi / period."""
    w = 2 * math.pi * np.arange(1, FOURIER_TERMS + 1) / period
    x = np.outer(t, w)
    s, c = np.sin(x), np.cos(x)
    if derivative == 0:
        return np.hstack([s, c - 1.0])
    if derivative == 1:
        return np.hstack([w * c, -w * s])
    return np.hstack([-w**2 * s, -w**2 * c])


SERIES_GRID = 64        # points per period of the highest harmonic at which series_extent evaluates a series


def series_extent(a: np.ndarray, b: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The largest |f_i|, |f_i'|, |f_i''| over a period of each joint's series (rows of a and b), on a grid of
    SERIES_GRID points per period of its highest harmonic (within 0.5 % of the maxima, which lie between grid
    points)."""
    t = np.linspace(0.0, period, SERIES_GRID * FOURIER_TERMS, endpoint=False)
    c = np.hstack([a, b]).T
    return tuple(np.abs(fourier_basis(period, t, d) @ c).max(axis=0) for d in range(3))


def home_time_for(distance, position, rate_span, accel_span, rate, acceleration) -> float:
    """The shortest blend time T whose reference keeps HOME_SHARE of every joint's rate and acceleration limits
    (0 when no joint moves between the capture pose and theta_home). With the quintic blend beta (max |beta'| =
    1.875 / T, max |beta''| = 5.7735 / T^2) and the reference s about home bounded by |s| <= P, |s'| <= V, |s''| <= A
    (position, rate_span, accel_span), the reference of codegen.control.joint_task_reference is bounded by
    |dtheta_d| <= 1.875 (d + P) / T + V and |ddtheta_d| <= 5.7735 (d + P) / T^2 + 3.75 V / T + A; the share left to
    the blend is at least a tenth of each limit."""
    if not np.any(distance > 0.0):
        return 0.0
    span = distance + position
    rate_room = np.maximum(HOME_SHARE * rate - rate_span, 0.1 * rate)
    accel_room = np.maximum(HOME_SHARE * acceleration - accel_span, 0.1 * acceleration)
    a2, a1 = 5.7735 * span, 3.75 * rate_span                 # a2 u^2 + a1 u <= accel_room, u = 1 / T
    u = 2.0 * accel_room / (a1 + np.sqrt(a1 * a1 + 4.0 * a2 * accel_room))
    return float(np.max(np.maximum(1.875 * span / rate_room, 1.0 / u)))


def _per_joint(values: tuple[float, ...], n: int, name: str) -> np.ndarray:
    """One number for every joint, or one per joint; ScenarioError for another count."""
    if len(values) not in (1, n):
        raise ScenarioError(f"controller.{name}: one number or {n} (one per joint of the model), got {len(values)}")
    return np.broadcast_to(np.asarray(values, dtype=float), n).copy()


def bound_margins(model: Model, config: ControllerConfig, sensors: Sensors, dt: float) -> tuple[np.ndarray,
                                                                                                  np.ndarray]:
    """(position_margin, rate_margin) of the QP's joint bounds: bound_margin_sigma times the sigma of the measured
    joint angle one step ahead (sigma_theta + dt sigma_dtheta) and of the measured rate (sigma_dtheta: the
    tachometer's, or sqrt(2) sigma_theta / dt for differenced encoders); at most a third of each range and rate
    limit. Zero with noise-free sensors (the paper's runs)."""
    if sensors.noise_free:
        return np.zeros(model.n), np.zeros(model.n)
    s_theta = sensors.sigma("encoder")
    s_rate = math.sqrt(2.0) * s_theta / dt if sensors.joint_rate_source == "encoders" else sensors.sigma("joint_rate")
    lim, k = model.limits, config.bound_margin_sigma
    position = np.minimum(np.full(model.n, k * (s_theta + dt * s_rate)), (lim.upper - lim.lower) / 3.0)
    return position, np.minimum(np.full(model.n, k * s_rate), lim.rate / 3.0)


def controller_parameters(model: Model, scenario: Scenario, q_desired: np.ndarray) -> np.ndarray:
    """The parameter vector p of the generated controller step for a scenario (its controller section, joint
    reference and sensors)."""
    config, dt = scenario.controller, scenario.dt
    entries = model.manifest["layouts"]["controller_parameters"]
    values = {e["name"]: getattr(config, e["name"]) for e in entries if hasattr(config, e["name"])}
    ref = joint_reference(model, scenario)
    position_margin, rate_margin = bound_margins(model, config, scenario.sensors, dt)
    values.update(dt=dt, q_d=q_desired, joint_feedback=float(config.joint_feedback), braking=config.qp_braking,
                  acceleration_limit=model.limits.acceleration, rate_limit=model.limits.rate,
                  **joint_limit_parameters(model.limits.lower, model.limits.upper), position_margin=position_margin,
                  rate_margin=rate_margin, amplitude=ref.amplitude, harmonic=ref.harmonic, theta_home=ref.home,
                  theta_capture=ref.capture, home_time=ref.home_time, fourier_sin=ref.fourier_sin.ravel(),
                  fourier_cos=ref.fourier_cos.ravel(), effort_limit=np.where(np.isfinite(model.limits.effort), model.limits.effort, NO_EFFORT),
                  qp_effort=float(config.qp_effort), hold_reactionless=float(config.hold_reactionless))
    return vector(entries, values)


def qp_limits(model: Model, scenario: Scenario) -> tuple[list[float], ...]:
    """(lower, upper, rate, acceleration) of the QP's bounds, the margins inside the model's limits, as
    codegen.control.controller_qp_step forms them from p (the same additions)."""
    position, rate = bound_margins(model, scenario.controller, scenario.sensors, scenario.dt)
    bounds = joint_limit_parameters(model.limits.lower, model.limits.upper)
    return ((bounds["position_lower"] + position).tolist(), (bounds["position_upper"] - position).tolist(),
            (model.limits.rate - rate).tolist(), model.limits.acceleration.tolist())


class Controller:
    """Per-run controller state: the generated step's state vector and parameters, and Clarabel (if used)."""

    def __init__(self, model: Model, scenario: Scenario, q_desired: np.ndarray):
        config, dt = scenario.controller, scenario.dt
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
        inputs[7][:] = controller_parameters(model, scenario, self.q_d)
        self._qp = BoundedQP(model.n, qp_limits(model, scenario), dt, config.qp_slack_weight, config.qp_max_iter,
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
