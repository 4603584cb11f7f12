"""What a run's rows say, as its summary: the parameter scales the errors are measured against, divergence, the
NEES and the identification verdict, the linear-momentum test, the limit excesses and the statistics gathered a
chunk of rows at a time (RunStatistics), and the SimulationResult of a run (make_result), for the stepwise loop
(runtime/simulation.py) and the C loop (runtime/engine.py) alike."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from spacecl.codegen.layout import COM_SCALE_FLOOR
from spacecl.runtime.estimates import unpack_symmetric
from spacecl.runtime.model import Model
from spacecl.runtime.results import SimulationResult
from spacecl.runtime.scenario import SENSOR_FIELDS, Scenario

ATTITUDE_THRESHOLD_DEG = 2e-4     # the paper's "less than 0.0002 deg most of the time"
# "outside a limit": the true joint beyond it by more, whatever the sensors (the QP's bounds lie bound_margin_sigma
# sigmas of the measurement inside the limits, so that the true joints keep them)
LIMIT_TOL = {"position": 1e-4, "rate": 1e-6, "acceleration": 1e-6}


def momentum_of_states(model: Model, x: np.ndarray, h_true: np.ndarray) -> np.ndarray:
    """(P, L) of every logged state with the true parameters (the momentum monitor)."""
    fn = model.workspace().momentum
    out = np.empty((len(x), 6))
    fn.inputs[3][:] = h_true
    state, momentum, call = fn.input_span("qb", "nu"), fn.output_span("P", "L"), fn.call_unchecked
    for k, row in enumerate(x):
        state[:] = row
        call()
        out[k] = momentum
    return out


def parameter_scale(h_true: np.ndarray) -> np.ndarray:
    """Per-parameter error scale: |1/m*|, |a*| for the CoM entries (at least COM_SCALE_FLOOR), trace(I*)/3 for
    the inertia entries."""
    trace = h_true[4] + h_true[7] + h_true[9]
    return np.array([abs(h_true[0])] + [max(np.linalg.norm(h_true[1:4]), COM_SCALE_FLOOR)] * 3 + [trace / 3] * 6)


DIVERGED_SCALES = 1e3      # an estimate this many scales of the initial guess away from it has diverged


def divergence_bound(scenario: Scenario, h0: np.ndarray) -> np.ndarray:
    """How far from the initial guess h0 each parameter of a law without a covariance (concurrent, gradient) may
    go before the run stops as diverged: DIVERGED_SCALES times parameter_scale(h0). The information law's
    estimate is the least-squares solution of its data and the prior, not a dynamical law that can run away: no
    bound (inf); an early outlier's pull on it is undone by the restart of codegen/estimation.py, step 2."""
    if scenario.estimator.law == "information":
        return np.full(10, np.inf)
    return DIVERGED_SCALES * np.abs(parameter_scale(h0))


def divergence(h: np.ndarray, h0: np.ndarray) -> str | None:
    """Why the estimate h (rows of them) has diverged, or None: some parameter is DIVERGED_SCALES times the
    initial guess's scale (parameter_scale(h0)) away from the guess h0 (the gradient law on the reduced form
    reached 3.8e15 in 200 s; the paper's runs stay within a few scales)."""
    away = np.abs(np.atleast_2d(h) - h0) / np.abs(parameter_scale(h0))
    beyond = np.argwhere(away > DIVERGED_SCALES)
    if not beyond.size:
        return None
    row, j = beyond[0]
    return f"the estimate diverged: parameter {j} at {np.atleast_2d(h)[row, j]:.3g}, {away[row, j]:.3g} scales " \
           f"of the initial guess away from it"


def nees(h: np.ndarray, h_true: np.ndarray, packed: np.ndarray) -> float | None:
    """The normalized estimation error squared (h - h*)^T C^-1 (h - h*) of the estimate against its covariance C
    (packed); chi-square with 10 degrees of freedom for a consistent estimator. None without a covariance or with a
    singular one."""
    if not np.all(np.isfinite(packed)):
        return None
    error = h - h_true
    try:
        return float(error @ np.linalg.solve(unpack_symmetric(packed, 10), error))
    except np.linalg.LinAlgError:          # a covariance that round-off made singular (noise-free data)
        return None


IDENTIFIED_SHARE = 0.01     # identified: every parameter's 1-sigma within this share of its scale


def identification_verdict(h: np.ndarray, h_sigma: np.ndarray) -> dict:
    """h_sigma, its share of each parameter's scale (the scales of parameter_scale at the estimate h, which a
    mission has: |1/m|, |a| for the CoM entries, |tr(I)|/3 for the inertia), and `identified`: every share within
    IDENTIFIED_SHARE (false when the law gives no covariance)."""
    scale = np.abs(parameter_scale(h))
    share = h_sigma / scale
    return {"h_sigma": [None if not math.isfinite(v) else float(v) for v in h_sigma],
            "h_sigma_relative": [None if not math.isfinite(v) else float(v) for v in share],
            "identification_scale": scale.tolist(),
            "identified": bool(np.all(share <= IDENTIFIED_SHARE))}


class EstimatorEnd(NamedTuple):
    """What the summary reads of an estimator at the end of a run."""

    h_control: np.ndarray          # the consistent estimate the controller used last
    L: np.ndarray | None           # the estimated angular momentum (None: the form has none)
    projections: int               # updates whose h needed the consistency projection
    residual_alarms: int           # samples used although beyond the outlier test (bursts)


def estimator_end(estimator) -> EstimatorEnd:
    return EstimatorEnd(estimator.h_control, estimator.L, int(estimator.projections), int(estimator.residual_alarms))


def make_result(model: Model, scenario: Scenario, h_true, recorder, series, wall: float,
                estimator: EstimatorEnd, rejected: dict, L0: np.ndarray, P0: np.ndarray) -> SimulationResult:
    """The SimulationResult of a run whose rows have all passed through `recorder` (runtime.recording.Recorder: the
    stepwise loop's or a C engine's), its series kept by the recorder's sink."""
    limits = model.limits.to_dict()
    summary = recorder.stats.summary(wall)
    summary["h_nees"] = nees(np.array(summary["h_final"]), h_true, recorder.stats.sigma["h_covariance"])
    summary["param_error_scale"] = parameter_scale(h_true).tolist()    # param_error = |h - h*| / this, per entry
    summary["h_crlb_sigma"] = None if recorder.fisher is None else recorder.fisher.h_sigma()
    summary.update(_identification_summary(series, model, scenario, estimator, rejected, L0, P0, recorder.sink.every))
    return SimulationResult(series, summary, scenario.to_dict(), h_true, model.parameter_names, limits)


def _identification_summary(series, model: Model, scenario: Scenario, estimator: EstimatorEnd, rejected: dict,
                            L0: np.ndarray, P0: np.ndarray, every: int) -> dict:
    """Sensors, screening, the momentum constants and the linear-momentum residual test."""
    sensors = scenario.sensors
    L_est = estimator.L
    P_est, P_sigma = _linear_momentum_test(series, model, scenario, estimator.h_control, every)
    return {
        "estimator": {"form": scenario.estimator.form, "law": scenario.estimator.law,
                      "accelerations": scenario.estimator.accelerations if scenario.estimator.form == "derivative"
                      else "none"},
        "sensors": {"preset": sensors.preset, "noise_free": sensors.noise_free,
                    "joint_rate_source": sensors.joint_rate_source,
                    **{name: sensors.sigma(name) for name in SENSOR_FIELDS}},
        "samples_rejected": int(sum(rejected.values())),
        "samples_rejected_by_reason": rejected,
        "projections": int(estimator.projections),
        "residual_alarms": int(estimator.residual_alarms),
        "L_true": L0.tolist(),
        "L_estimate": None if L_est is None else L_est.tolist(),
        "L_error": None if L_est is None else float(np.linalg.norm(L_est - L0)),
        "P_true": P0.tolist(),
        "P_estimate": P_est.tolist(),
        "P_estimate_sigma": P_sigma,
        "linear_momentum_detected": bool(np.any(np.abs(P_est) > 3.0 * P_sigma)),
    }


def _linear_momentum_test(series, model: Model, scenario: Scenario, h_hat: np.ndarray,
                          every: int) -> tuple[np.ndarray, float]:
    """P from the measured states of the second half of the run at the final estimate (Eq. 1), averaged over the
    kept rows (every every-th step), and its 1-sigma: the base-velocity error (Gauss-Markov, sigma_v, tau) averaged over the window,
    times the total mass, plus 1e-6 N s for round-off. The identification forms assume P = 0 (the reduced one
    holds for any P); this says whether it was."""
    t_end = max(chunk["t"][-1] for chunk in series.chunks(["t"]) if len(chunk["t"]))
    total, count = np.zeros(3), 0
    for chunk in series.chunks(["t", "measured_qb", "measured_theta", "measured_nu"]):
        measured = np.hstack([chunk["measured_qb"], chunk["measured_theta"], chunk["measured_nu"]])
        ok = np.isfinite(measured).all(axis=1) & (chunk["t"] >= t_end / 2)
        total += momentum_of_states(model, measured[ok], h_hat)[:, :3].sum(axis=0)
        count += int(ok.sum())
    count = max(count, 1)
    mass = 1.0 / h_hat[0] + model.manifest["parameters"]["known_mass"]
    window = max(min(count * every, t_end / 2 / scenario.dt + 1) * scenario.dt, scenario.dt)   # <= the half run
    sensors = scenario.sensors
    sigma_v = sensors.sigma("base_velocity") * math.sqrt(min(1.0, 2.0 * sensors.sigma("base_velocity_tau") / window))
    return total / count, mass * sigma_v + 1e-6


def position_excess(theta: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """How far each joint angle lies beyond [lower, upper] (0 inside; NaN stays NaN)."""
    return np.maximum(np.maximum(theta - upper, lower - theta), 0.0)


class RunStatistics:
    """The run's summary statistics, gathered a chunk of rows at a time (`add`), so that a streamed run needs no
    row kept but the columns of its three quantiles (attitude median, controller median and p99: 16 bytes a
    step). `summary(wall)` gives what the rows say."""

    THRESHOLDS = {"t_converge": 0.01, "t_converge_5pct": 0.05, "t_converge_01pct": 0.001}
    COUNTS = {"pinv_damped_steps": "damped", "qp_fallbacks": "qp_fallback", "qp_almost_solved_steps": "qp_almost",
              "qp_bound_conflict_steps": "qp_bound_conflict", "hbo_indefinite_steps": "hbo_indefinite",
              "non_finite_commands": "non_finite"}

    def __init__(self, model: Model, scenario: Scenario):
        lim = model.limits
        self.limits = (lim.lower, lim.upper, lim.rate, lim.acceleration)
        self.effort, self.torque = lim.effort, False    # torque: the rows carry the torque drive's torques
        self.tol, self.dt = dict(LIMIT_TOL), scenario.dt
        self.rows = 0
        self.last_above = dict.fromkeys(self.THRESHOLDS, -1)   # the last row with an error above the threshold
        self.last = None                                       # the last row's (param_error, h)
        self.sigma = {"h_sigma": np.full(10, math.nan), "L_sigma": np.full(3, math.nan),    # NaN: no covariance
                      "h_covariance": np.full(55, math.nan)}
        self.maxima = {}                                       # name -> running maximum (NaN ignored)
        self.sums = dict.fromkeys(list(self.COUNTS) + ["outside_position", "outside_rate", "outside_accel", "below",
                                                       "steps", "plant", "estimator", "controller", "clipped"], 0.0)
        self.momentum0 = None
        self.attitude, self.controller_us = [], []

    def _max(self, name: str, values: np.ndarray, nan: bool = False) -> None:
        """Running maximum of the finite `values` (none: the entry stays absent); with `nan`, a NaN among them
        makes it NaN for good (a state that went NaN has no maximum)."""
        if nan and np.isnan(values).any():
            self.maxima[name] = math.nan
            return
        finite = values[np.isfinite(values)]
        if finite.size:
            self.maxima[name] = max(self.maxima.get(name, -math.inf), float(finite.max()))

    def add(self, s: dict) -> None:
        rows = len(s["t"])
        if rows == 0:
            return
        err, att, step = s["param_error"], s["attitude_deg"], ~np.isnan(s["damped"])    # the rows of a step
        worst = err.max(axis=1)
        for name, threshold in self.THRESHOLDS.items():
            above = np.flatnonzero(~(worst < threshold))       # a NaN error counts as not converged
            if above.size:
                self.last_above[name] = self.rows + int(above[-1])
        self.last = (err[-1], s["h"][-1])
        for name in ("h_sigma", "L_sigma", "h_covariance"):       # (rows read back from a result: no covariance)
            if name not in s:
                continue
            known = np.flatnonzero(np.isfinite(s[name]).all(axis=1))
            if known.size:
                self.sigma[name] = s[name][known[-1]]      # of the estimate after the last step: h_final's
        lower, upper, rate, accel = self.limits
        cmd = s["ddtheta_cmd"][step]
        self._max("attitude", att, nan=True)
        self._max("attitude_after_10s", att[s["t"] >= 10.0], nan=True)
        theta_abs = np.abs(s["theta"]).max(axis=0)             # NaN for a joint that went NaN, as np.max gives
        self.maxima["theta_abs"] = np.maximum(self.maxima.get("theta_abs", theta_abs), theta_abs)
        self.maxima["theta_min"] = np.minimum(self.maxima.get("theta_min", np.inf), s["theta"].min(axis=0))
        self.maxima["theta_max"] = np.maximum(self.maxima.get("theta_max", -np.inf), s["theta"].max(axis=0))
        excess = {"position": position_excess(s["theta"], lower, upper),
                  "rate": np.maximum(np.abs(s["dtheta"]) - rate, 0.0), "accel": np.maximum(np.abs(cmd) - accel, 0.0)}
        for name, values in excess.items():
            self._max(f"excess_{name}", values.ravel())
        sample = np.isfinite(s["measured_theta"]).all(axis=1)      # the samples that came (a dropout: NaN)
        self._max("measured_excess_position", position_excess(s["measured_theta"][sample], lower, upper).ravel())
        self._max("measured_excess_rate", np.maximum(np.abs(s["measured_nu"][sample, 6:]) - rate, 0.0).ravel())
        self._max("minus_lambda_min", -s["lambda_min"])
        self._max("regressor_residual", s["regressor_residual"])
        self._max("qp_slack", s["qp_slack"])
        if self.momentum0 is None:
            self.momentum0 = s["momentum"][0]
        self._max("momentum_drift", np.abs(s["momentum"] - self.momentum0).ravel(), nan=True)
        if "tau_cmd" in s:
            self._add_torques(s["tau_cmd"][step])
        sums = self.sums
        for key, name in self.COUNTS.items():
            sums[key] += float(np.nansum(s[name]))
        for name, key in (("position", "position"), ("rate", "rate"), ("accel", "acceleration")):
            sums[f"outside_{name}"] += int(np.sum((excess[name] > self.tol[key]).any(axis=1)))
        sums["below"] += int(np.sum(att < ATTITUDE_THRESHOLD_DEG))
        sums["steps"] += int(step.sum())
        for name in ("plant", "estimator", "controller"):
            sums[name] += float(np.nansum(s[f"{name}_us"]))
        self.attitude.append(np.array(att))
        timed = s["controller_us"][step]
        self.controller_us.append(timed[~np.isnan(timed)])        # the C executables have no clock: none
        self.rows += rows

    def _add_torques(self, tau: np.ndarray) -> None:
        """The torque drive's commanded torques of the chunk's steps: per-joint maxima of |tau_cmd|, the largest
        excess over the effort limits, the steps clipped (some |tau_cmd_i| > effort_i: its applied torque differs)."""
        self.torque = True
        if not len(tau):
            return
        magnitude = np.abs(tau)
        peak = magnitude.max(axis=0)          # NaN for a joint whose torque went NaN
        self.maxima["torque"] = np.maximum(self.maxima.get("torque", peak), peak)
        self._max("excess_effort", np.maximum(magnitude - self.effort, 0.0).ravel())
        self.sums["clipped"] += int(np.sum((magnitude > self.effort).any(axis=1)))

    def torque_summary(self) -> dict:
        """The torque drive's figures (none under the acceleration drive)."""
        if not self.torque:
            return {}
        m = self.maxima
        return {"joint_torque_max_nm": np.asarray(m.get("torque", np.full(len(self.effort), math.nan))).tolist(),
                "joint_effort_violation_max_nm": m.get("excess_effort", 0.0),
                "joint_effort_clipped_s": self.sums["clipped"] * self.dt}

    def _time_within(self, name: str) -> float | None:
        """The first time after which every parameter error stays below the threshold (None if it never does)."""
        last = self.last_above[name]
        return 0.0 if last < 0 else None if last == self.rows - 1 else (last + 1) * self.dt

    def summary(self, wall: float) -> dict:
        if self.rows == 0:
            raise ValueError("RunStatistics.summary: no rows were added")
        m, sums, dt = self.maxima, self.sums, self.dt
        err, h = self.last
        att, cus = np.concatenate(self.attitude), np.concatenate(self.controller_us)
        self.attitude, self.controller_us = [att], [cus]   # the chunks' copies freed (the quantiles reorder these)
        steps = bool(sums["steps"])
        return {
            **{name: self._time_within(name) for name in self.THRESHOLDS},
            "param_error_final": err.tolist(),
            "param_error_final_max": float(err.max()),
            "h_final": h.tolist(),
            **identification_verdict(h, self.sigma["h_sigma"]),
            "L_sigma": [None if not math.isfinite(v) else float(v) for v in self.sigma["L_sigma"]],
            "base_attitude_max_deg": m.get("attitude", math.nan),
            "base_attitude_max_after_10s_deg": m.get("attitude_after_10s"),
            "base_attitude_median_deg": float(np.median(att, overwrite_input=True)),   # att is our copy
            "base_attitude_frac_below_2e-4deg": sums["below"] / self.rows,
            "joint_abs_max_rad": np.asarray(m["theta_abs"]).tolist(),
            "joint_min_rad": np.asarray(m["theta_min"]).tolist(),
            "joint_max_rad": np.asarray(m["theta_max"]).tolist(),
            "joint_limit_violation_max_rad": m.get("excess_position", 0.0),
            "joint_rate_violation_max": m.get("excess_rate", 0.0),
            "joint_limit_violation_measured_max_rad": m.get("measured_excess_position", 0.0),
            "joint_rate_violation_measured_max": m.get("measured_excess_rate", 0.0),
            "joint_accel_violation_max": m.get("excess_accel", 0.0),
            "joint_time_outside_position_s": sums["outside_position"] * dt,
            "joint_time_outside_rate_s": sums["outside_rate"] * dt,
            "joint_time_outside_accel_s": sums["outside_accel"] * dt,
            **self.torque_summary(),
            "limit_tolerance": self.tol,
            "lambda_min_theta_min": -m["minus_lambda_min"] if "minus_lambda_min" in m else None,
            "momentum_drift_max": m.get("momentum_drift", math.nan),
            "regressor_residual_max": m.get("regressor_residual"),
            **{key: int(sums[key]) for key in self.COUNTS},
            "qp_slack_max": m.get("qp_slack", math.nan) if steps else None,
            "controller_step_us_median": float(np.median(cus, overwrite_input=True)) if cus.size else None,
            "controller_step_us_p99": float(np.percentile(cus, 99, overwrite_input=True)) if cus.size else None,
            "time_share": {name: {"total_s": sums[name] / 1e6} for name in ("plant", "estimator", "controller")},
            "steps": int(sums["steps"]),
            "wall_time_s": wall,
        }
