"""One closed-loop run: plant -> sensors -> screening -> controller and estimator -> plant, and its result.

Step k (t_k = k dt): the sensors sample x_k (runtime/sensors.py, faults applied); the sample is screened
(dropout, NaN, quaternion, stale time stamp, then the estimator's outlier test); the controller computes
ddtheta_k from the sample and the consistent estimate h_k (Eq. 32 or the QP), or holds without a usable
sample; the actuators apply it (saturation and joint lock faults); the plant advances to x_{k+1}; the
estimator turns the accepted sample into rows and updates h_k -> h_{k+1} (with `exact_plant` accelerations,
the plant's dnu_k too). Row k of the result holds the true x_k, the measured x_k, h_k and what step k
produced; the last row (t = duration) holds the final state and estimate and NaN for the per-step channels.
A run that diverges (SimulationDiverged) or is interrupted (Ctrl-C: SimulationInterrupted) hands on what it
logged, with summary["stopped"] = "diverged" or "interrupted" (None for a complete run).

`SimulationResult` is the only thing the run hands on: named arrays with units, the summary, and
save/load as NPZ + CSV (`name [unit]` headers) + summary.json. Plotting takes a result (runtime/report.py);
nothing here imports matplotlib.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from codegen.spec import PARAMETER_UNITS
from runtime.controller import Command, Controller, attitude_error_deg
from spacecl.errors import ScenarioError, SimulationDiverged, SimulationInterrupted
from runtime.estimator import EstimatorStep, make_estimator
from runtime.model import Model
from runtime.plant import Plant, capture_velocity, momentum_about_com
from runtime.preflight import check_run
from runtime.scenario import SENSOR_FIELDS, Scenario, truth_parameters
from runtime.sensors import REJECTION_REASONS, SensorSuite, screen

ATTITUDE_THRESHOLD_DEG = 2e-4     # the paper's "less than 0.0002 deg most of the time"
LIMIT_TOL = {"position": 1e-4, "rate": 1e-6, "acceleration": 1e-6}   # "outside a limit" means beyond it by more
LIMIT_NOISE_SIGMAS = 5.0   # and, under sensor noise, by more than this many sigma of the joint's measurement


def limit_tolerance(scenario: Scenario) -> dict[str, float]:
    """How far beyond a joint limit counts as outside it: LIMIT_TOL, plus LIMIT_NOISE_SIGMAS sigma of what the
    controller measures of that joint (its bounds act on the measured state, so the true joint passes a limit by
    the measurement's noise: encoders for the angle; tachometers, or differenced encoders sqrt(2) sigma_e / dt,
    for the rate). Commanded accelerations are not measured: round-off only."""
    sensors = scenario.sensors
    encoder = sensors.sigma("encoder")
    rate = (math.sqrt(2.0) * encoder / scenario.dt if sensors.joint_rate_source == "encoders"
            else sensors.sigma("joint_rate"))
    return {"position": LIMIT_TOL["position"] + LIMIT_NOISE_SIGMAS * encoder,
            "rate": LIMIT_TOL["rate"] + LIMIT_NOISE_SIGMAS * rate, "acceleration": LIMIT_TOL["acceleration"]}

UNITS = {
    "t": "s", "h": "parameter_units", "h_bar": "1", "d": "parameter_units", "param_error": "1",
    "L_estimate": "N m s", "measured_qb": "m | 1", "measured_theta": "rad", "measured_nu": "m/s | rad/s",
    "ddtheta_applied": "rad/s^2", "rejected": "index in rejection_reasons (-1: accepted)", "outlier_distance": "sigma",
    "projected": "1", "well_posed": "1",
    "lambda_min": "1", "p_used": "1", "xi2": "units of z (absolute) or 1 (relative)", "attitude_deg": "deg", "qb": "m | 1", "theta": "rad",
    "dtheta": "rad/s", "ddtheta_cmd": "rad/s^2", "dw_b": "rad/s^2", "momentum": "N s | N m s",
    "regressor_residual": "1", "sigma_min": "kg m^2", "damped": "1", "hbo_indefinite": "1",
    "qp_slack": "N m", "qp_fallback": "1", "qp_almost": "1", "qp_bound_conflict": "1", "non_finite": "1",
    "controller_us": "us", "estimator_us": "us", "plant_us": "us",
}


@dataclass
class SimulationResult:
    """Time series (name -> array, first axis time), their units, the summary and the run's inputs."""

    series: dict[str, np.ndarray]
    summary: dict
    scenario: dict
    h_true: np.ndarray
    parameter_names: tuple[str, ...]
    limits: dict = field(default_factory=dict)

    def save(self, out_dir: str | Path, series: bool = True) -> Path:
        """Write summary.json (with the scenario and units) and, with `series`, series.npz and series.csv."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if series:
            np.savez_compressed(out / "series.npz", h_true=self.h_true, **self.series)
            headers, columns = [], []
            for name, array in self.series.items():
                flat = array.reshape(len(array), -1)
                single = array.ndim == 1
                headers += [f"{name if single else f'{name}[{self._label(name, j)}]'} [{self._unit(name, j)}]"
                            for j in range(flat.shape[1])]
                columns.append(flat)
            np.savetxt(out / "series.csv", np.hstack(columns), fmt="%.10g", delimiter=",",
                       header=",".join(headers), comments="")
        meta = {"summary": self.summary, "scenario": self.scenario, "h_true": self.h_true.tolist(),
                "parameter_units": dict(zip(self.parameter_names, PARAMETER_UNITS)),
                "parameter_names": list(self.parameter_names), "limits": self.limits, "units": UNITS}
        (out / "summary.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        return out

    @staticmethod
    def _unit(name: str, j: int) -> str:
        """The unit of column j of a series: h and d (h = D h_bar) per parameter, the others from UNITS."""
        unit = UNITS.get(name, "")
        return PARAMETER_UNITS[j] if unit == "parameter_units" else unit

    def _label(self, name: str, j: int) -> str:
        return self.parameter_names[j] if name in ("h", "h_bar", "d", "param_error") else str(j)

    @staticmethod
    def load(out_dir: str | Path) -> "SimulationResult":
        out = Path(out_dir)
        meta = json.loads((out / "summary.json").read_text())
        with np.load(out / "series.npz") as data:
            series = {k: data[k] for k in data.files if k != "h_true"}
        return SimulationResult(series, meta["summary"], meta["scenario"], np.array(meta["h_true"]),
                                tuple(meta["parameter_names"]), meta.get("limits", {}))


def simulate(model: Model, scenario: Scenario, progress: bool = False) -> SimulationResult:
    """Run `scenario` on `model`; raises SimulationDiverged (with the partial result) on a non-finite state."""
    if scenario.model != model.name:
        raise ScenarioError(f"scenario is for model {scenario.model!r}, but model {model.name!r} was given")
    check_run(scenario, model.n)
    n, dt, steps = model.n, scenario.dt, scenario.steps
    h_true = truth_parameters(scenario, model.h_true)
    rng = np.random.default_rng(scenario.seed)
    plant = Plant(model, h_true, dt, scenario.drive, nu0=initial_velocity(model, scenario, h_true))
    sensors = SensorSuite(model, scenario.sensors, scenario.faults, dt, rng, plant.nu[6:].copy())
    controller = Controller(model, scenario.controller, plant.qb[3:7].copy(), dt)
    estimator = make_estimator(model, scenario.estimator, sensors.error_covariance(),
                               scenario.estimator.initial * h_true, dt, scenario.controller.inv_mass_floor,
                               sensors.weight_covariance())
    form = estimator.form
    P0, L0 = momentum_about_com(model, h_true, plant.qb, plant.theta, plant.nu)
    x_true = form.from_h(h_true)
    x_true[10:] = L0[:len(x_true) - 10]      # the constants of the form: L about the system CoM
    inverse = model.workspace().base_response
    actuators = _Actuators(scenario, n, dt)
    log = RawLog(steps + 1, n, (form.row_count, form.size))
    bar = _progress(steps, progress)
    clock = time.perf_counter
    t0 = clock()
    k = 0
    accepted = None           # the last accepted sample
    rejected = dict.fromkeys(REJECTION_REASONS, 0)
    noisy = not scenario.sensors.noise_free
    torque = scenario.drive == "torque"
    state = plant.state       # (qb, theta, nu), a view of the plant's C inputs
    qb, theta, nu, dtheta = plant.qb, plant.theta, plant.nu, plant.nu[6:]     # views of the same
    measure = sensors.measure

    def finish(rows: int, stopped: str | None = None) -> SimulationResult:
        log.regressor_residual(rows, x_true)
        result = make_result(model, scenario, h_true, log, rows, controller.q_d, clock() - t0,
                             estimator_end(estimator), rejected, L0, P0)
        result.summary["stopped"] = stopped
        return result

    try:
        for k in range(steps + 1):
            t = k * dt
            log.x[k] = state      # the truth
            log.h[k] = estimator.h
            if estimator.L is not None:
                log.L[k] = estimator.L
            sample = measure(t, qb, theta, nu, out=log.meas[k])
            if k == steps:
                break
            reason = screen(sample, accepted, noisy)
            c0 = clock()
            outlier, distance = estimator.screen(sample, accepted, reason is None)
            if outlier:
                reason = "outlier"
            c1 = clock()
            cmd = controller.step(t, sample if reason is None else None, estimator.h_control)
            if reason is not None:
                rejected[reason] += 1
            c2 = clock()
            u = log.applied[k] = actuators.apply(t, cmd.ddtheta, dtheta)
            if torque:
                last = sample if reason is None else accepted
                u = _torque(inverse, last, u, estimator.h_control) if last is not None else np.zeros(n)
            dnu = plant.step(u)
            c3 = clock()
            info = estimator.commit(dnu)
            c4 = clock()
            rows = estimator.rows_used
            if rows is not None:      # kept for the regressor residual, computed after the run
                log.A[k], log.b[k] = rows.A, rows.b
            if reason is None:
                accepted = sample
            log.ddtheta[k], log.dnu[k] = cmd.ddtheta, dnu
            if info is None:
                update = _NO_UPDATE
            else:
                log.d[k] = info.d[:10]
                update = info[:3]
            log.per_step[k] = (*update, *cmd[1:], c2 - c1, c1 - c0 + c4 - c3, c3 - c2, _REJECTED[reason], distance,
                               estimator.projected, math.nan if info is None else info.well_posed)
            if not math.isfinite(sum(estimator.h.tolist()) + sum(nu.tolist())):   # a NaN anywhere reaches nu
                raise FloatingPointError(f"non-finite state or estimate at t = {(k + 1) * dt:.4g} s")
            if bar is not None and k % 100 == 0:
                bar.update(min(100, steps - k))
    except (FloatingPointError, np.linalg.LinAlgError) as err:
        result = finish(k + 1, "diverged")
        raise SimulationDiverged(f"{scenario.model}: the run diverged ({err}); {k + 1} rows kept", result) from None
    except KeyboardInterrupt:     # the steps before k are complete; step k may be half done
        result = finish(max(k, 1), "interrupted")
        raise SimulationInterrupted(f"{scenario.model}: interrupted at t = {k * dt:.4g} s; {max(k, 1)} rows kept",
                                    result) from None
    finally:
        if bar is not None:
            bar.close()
    return finish(steps + 1)


def initial_velocity(model: Model, scenario: Scenario, h_true: np.ndarray) -> np.ndarray:
    """nu at the capture: the scenario's base and joint rates, v_b solved for the linear momentum."""
    capture = scenario.capture
    rates = np.zeros(model.n) if capture.joint_rates is None else np.array(capture.joint_rates)
    if rates.shape != (model.n,):
        raise ScenarioError(f"capture.joint_rates: model {model.name} has {model.n} joints, got {len(rates)} rates")
    qb = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    return capture_velocity(model, h_true, qb, np.zeros(model.n), np.array(capture.base_angular_velocity), rates,
                            capture.linear_momentum)


class _Actuators:
    """What the joints do with a command: the saturation and joint-lock faults (acceleration drive)."""

    def __init__(self, scenario: Scenario, n: int, dt: float):
        faults = scenario.faults
        self.dt, self.limit = dt, faults.accel_limit
        self.lock = None if faults.joint_lock is None else (int(faults.joint_lock[0]) - 1, faults.joint_lock[1])
        if self.lock is not None and self.lock[0] >= n:
            raise ScenarioError(f"faults.joint_lock: joint {self.lock[0] + 1} does not exist (the model has {n})")

    def apply(self, t: float, command: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
        u = command if self.limit is None else np.clip(command, -self.limit, self.limit)
        if self.lock is not None and t >= self.lock[1] - 0.5 * self.dt:
            u = u.copy()
            u[self.lock[0]] = -dtheta[self.lock[0]] / self.dt     # RK4 with u held: the rate is exactly 0 after the step
        return u


def _torque(inverse, sample, ddtheta, h_hat) -> np.ndarray:
    """Computed torque for the accelerations u with the consistent estimate at the last accepted sample."""
    for buffer, value in zip(inverse.inputs, (sample.qb, sample.theta, sample.nu, ddtheta, h_hat)):
        buffer[:] = value
    inverse.call_unchecked()
    return inverse.outputs[1].copy()


def _progress(steps: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=steps, unit="step", unit_scale=True, desc="simulate", leave=False, disable=None)   # None: off unless a terminal


SCALARS = ("lambda_min", "p_used", "xi2", "sigma_min", "damped", "hbo_indefinite", "qp_slack", "qp_fallback",
            "qp_almost", "qp_bound_conflict", "non_finite", "controller_us", "estimator_us", "plant_us", "rejected",
            "outlier_distance", "projected", "well_posed", "regressor_residual")
_RESIDUAL = SCALARS.index("regressor_residual")    # the last: filled after the run from the logged rows
_REJECTED = {None: -1, **{reason: j for j, reason in enumerate(REJECTION_REASONS)}}    # the "rejected" channel
_NO_UPDATE = (np.nan, np.nan, np.nan)    # a step without an update: its report's lambda_min, p_used, xi2
# One step's SCALARS up to the residual: the update's report (its first three fields), the command's (all but
# ddtheta), the three times, the screening, the consistency projection, well_posed.
assert EstimatorStep._fields[:3] == SCALARS[:3]
assert Command._fields[1:] == tuple(name.removeprefix("qp_") for name in SCALARS[3:SCALARS.index("controller_us")])


class RawLog:
    """Preallocated raw logs; the per-step channels start as NaN so that the final row stays NaN. With `row_shape`
    (rows, unknowns of the form) it keeps each step's identification rows A x = b (NaN: no rows that step)."""

    def __init__(self, rows: int, n: int, row_shape: tuple[int, int] | None = None):
        self.x = np.zeros((rows, 13 + 2 * n))       # (qb, theta, nu)
        self.meas = np.full((rows, 13 + 2 * n), np.nan)   # the measured (qb, theta, nu); NaN: no sample
        self.h = np.zeros((rows, 10))
        self.L = np.full((rows, 3), np.nan)
        self.applied = np.full((rows, n), np.nan)
        self.ddtheta = np.full((rows, n), np.nan)
        self.dnu = np.full((rows, 6 + n), np.nan)
        self.d = np.full((rows, 10), np.nan)
        self.scalars = np.full((rows, len(SCALARS)), np.nan)
        self.per_step = self.scalars[:, :_RESIDUAL]      # what the loop writes each step (a view)
        self.A = self.b = None
        if row_shape is not None:     # each A column-major, as the generated steps give it
            self.A = np.full((rows, row_shape[1], row_shape[0]), np.nan).transpose(0, 2, 1)
            self.b = np.full((rows, row_shape[0]), np.nan)

    def regressor_residual(self, rows: int, x_true: np.ndarray) -> None:
        """The regressor_residual channel of the first `rows` rows: ||A x* - b|| / ||b|| of the identification rows
        each step used (x* the truth in the form's unknowns), NaN where it used none; every step's product and dot
        is the BLAS call one step would make."""
        A, b = self.A[:rows], self.b[:rows]
        residual = A @ x_true - b
        self.scalars[:rows, _RESIDUAL] = np.sqrt(_dots(residual) / np.maximum(_dots(b), 1e-300))

    def series(self, model: Model, rows: int, h_true: np.ndarray, q_d: np.ndarray, dt: float) -> dict:
        """The named time series of the first `rows` rows, with the derived channels computed at once."""
        n = model.n
        x = self.x[:rows]
        qb, nu = x[:, 0:7], x[:, 7 + n:]
        meas = self.meas[:rows]
        series = {
            "t": np.arange(rows) * dt, "h": self.h[:rows], "h_bar": self.h[:rows] / self.d[:rows], "d": self.d[:rows],
            "param_error": np.abs(self.h[:rows] - h_true) / parameter_scale(h_true),
            "attitude_deg": attitude_error_deg(qb[:, 3:7], q_d), "qb": qb, "theta": x[:, 7:7 + n], "dtheta": nu[:, 6:],
            "ddtheta_cmd": self.ddtheta[:rows], "ddtheta_applied": self.applied[:rows], "dw_b": self.dnu[:rows, 3:6],
            "momentum": _momentum(model, x, h_true), "L_estimate": self.L[:rows],
            "measured_qb": meas[:, 0:7], "measured_theta": meas[:, 7:7 + n], "measured_nu": meas[:, 7 + n:],
        }
        for j, name in enumerate(SCALARS):
            series[name] = self.scalars[:rows, j] * (1e6 if name.endswith("_us") else 1.0)
        return series


def _dots(rows: np.ndarray) -> np.ndarray:
    """v . v of every row v."""
    return (rows[:, None, :] @ rows[:, :, None])[:, 0, 0]


def _momentum(model: Model, x: np.ndarray, h_true: np.ndarray) -> np.ndarray:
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


COM_SCALE_FLOOR = 1e-3   # m: a CoM at the joint (|a*| = 0) measures the CoM errors against 1 mm


def parameter_scale(h_true: np.ndarray) -> np.ndarray:
    """Per-parameter error scale: |1/m*|, |a*| for the CoM entries (at least COM_SCALE_FLOOR), trace(I*)/3 for
    the inertia entries."""
    trace = h_true[4] + h_true[7] + h_true[9]
    return np.array([abs(h_true[0])] + [max(np.linalg.norm(h_true[1:4]), COM_SCALE_FLOOR)] * 3 + [trace / 3] * 6)


def time_within(t: np.ndarray, error: np.ndarray, threshold: float) -> float | None:
    """The first time after which every parameter error stays below threshold (None if it never does)."""
    above = np.flatnonzero(~(error.max(axis=1) < threshold))    # a NaN error counts as not converged
    if above.size == 0:
        return float(t[0])
    return None if above[-1] == len(t) - 1 else float(t[above[-1] + 1])


class EstimatorEnd(NamedTuple):
    """What the summary reads of an estimator at the end of a run."""

    h_control: np.ndarray          # the consistent estimate the controller used last
    L: np.ndarray | None           # the estimated angular momentum (None: the form has none)
    projections: int               # updates whose h needed the consistency projection
    residual_alarms: int           # samples used although beyond the outlier test (bursts)


def estimator_end(estimator) -> EstimatorEnd:
    return EstimatorEnd(estimator.h_control, estimator.L, int(estimator.projections), int(estimator.residual_alarms))


def make_result(model: Model, scenario: Scenario, h_true, log: RawLog, rows: int, q_d, wall: float,
                estimator: EstimatorEnd, rejected: dict, L0: np.ndarray, P0: np.ndarray) -> SimulationResult:
    """The SimulationResult of the first `rows` rows of a run's raw logs (this module's loop or a C engine's)."""
    s = log.series(model, rows, h_true, q_d, scenario.dt)
    limits = {"position": model.limits.position.tolist(), "rate": model.limits.rate.tolist(),
              "acceleration": model.limits.acceleration.tolist()}
    summary = _summary(s, model, scenario, wall)
    summary.update(_identification_summary(s, model, scenario, estimator, rejected, L0, P0))
    return SimulationResult(s, summary, scenario.to_dict(), h_true, model.parameter_names, limits)


def _identification_summary(s: dict, model: Model, scenario: Scenario, estimator: EstimatorEnd, rejected: dict,
                            L0: np.ndarray, P0: np.ndarray) -> dict:
    """Sensors, screening, the momentum constants and the linear-momentum residual test."""
    sensors = scenario.sensors
    L_est = estimator.L
    P_est, P_sigma = _linear_momentum_test(s, model, scenario, estimator.h_control)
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


def _linear_momentum_test(s: dict, model: Model, scenario: Scenario, h_hat: np.ndarray) -> tuple[np.ndarray, float]:
    """P from the measured states of the second half of the run at the final estimate (Eq. 1), averaged, and
    its 1-sigma: the base-velocity error (Gauss-Markov, sigma_v, tau) averaged over the window, times the
    total mass, plus 1e-6 N s for round-off. The identification forms assume P = 0 (the reduced one holds
    for any P); this says whether it was."""
    t = s["t"]
    measured = np.hstack([s["measured_qb"], s["measured_theta"], s["measured_nu"]])
    ok = np.isfinite(measured).all(axis=1) & (t >= t[-1] / 2)
    count = max(int(ok.sum()), 1)
    total = _momentum(model, measured[ok], h_hat)[:, :3].sum(axis=0)
    mass = 1.0 / h_hat[0] + model.manifest["parameters"]["known_mass"]
    window = max(count * scenario.dt, scenario.dt)
    sensors = scenario.sensors
    sigma_v = sensors.sigma("base_velocity") * math.sqrt(min(1.0, 2.0 * sensors.sigma("base_velocity_tau") / window))
    return total / count, mass * sigma_v + 1e-6


def _summary(s: dict, model: Model, scenario: Scenario, wall: float) -> dict:
    t, err, att = s["t"], s["param_error"], s["attitude_deg"]
    lim = model.limits
    after = att[t >= 10.0]

    def excess(values, limit):
        return float(np.nanmax(np.maximum(np.abs(values) - limit, 0.0))) if len(values) else 0.0

    def outside(values, limit, tol):
        """Seconds during which some joint is beyond its limit by more than tol."""
        return float(np.sum((np.abs(values) > limit + tol).any(axis=1)) * scenario.dt)

    step_rows = ~np.isnan(s["controller_us"])
    tol = limit_tolerance(scenario)
    return {
        "t_converge": time_within(t, err, 0.01),
        "t_converge_5pct": time_within(t, err, 0.05),
        "t_converge_01pct": time_within(t, err, 0.001),
        "param_error_final": err[-1].tolist(),
        "param_error_final_max": float(err[-1].max()),
        "h_final": s["h"][-1].tolist(),
        "base_attitude_max_deg": float(att.max()),
        "base_attitude_max_after_10s_deg": float(after.max()) if after.size else None,
        "base_attitude_median_deg": float(np.median(att)),
        "base_attitude_frac_below_2e-4deg": float(np.mean(att < ATTITUDE_THRESHOLD_DEG)),
        "joint_abs_max_rad": np.abs(s["theta"]).max(axis=0).tolist(),
        "joint_limit_violation_max_rad": excess(s["theta"], lim.position),
        "joint_rate_violation_max": excess(s["dtheta"], lim.rate),
        "joint_accel_violation_max": excess(s["ddtheta_cmd"][step_rows], lim.acceleration),
        "joint_time_outside_position_s": outside(s["theta"], lim.position, tol["position"]),
        "joint_time_outside_rate_s": outside(s["dtheta"], lim.rate, tol["rate"]),
        "joint_time_outside_accel_s": outside(s["ddtheta_cmd"][step_rows], lim.acceleration, tol["acceleration"]),
        "limit_tolerance": tol,
        "lambda_min_theta_min": _nan_reduce(np.nanmin, s["lambda_min"]),
        "momentum_drift_max": float(np.abs(s["momentum"] - s["momentum"][0]).max()),
        "regressor_residual_max": _nan_reduce(np.nanmax, s["regressor_residual"]),
        "pinv_damped_steps": int(np.nansum(s["damped"])),
        "qp_slack_max": float(np.nanmax(s["qp_slack"])) if step_rows.any() else None,
        "qp_fallbacks": int(np.nansum(s["qp_fallback"])),
        "qp_almost_solved_steps": int(np.nansum(s["qp_almost"])),
        "qp_bound_conflict_steps": int(np.nansum(s["qp_bound_conflict"])),
        "hbo_indefinite_steps": int(np.nansum(s["hbo_indefinite"])),
        "non_finite_commands": int(np.nansum(s["non_finite"])),
        "controller_step_us_median": float(np.nanmedian(s["controller_us"])) if step_rows.any() else None,
        "controller_step_us_p99": float(np.nanpercentile(s["controller_us"], 99)) if step_rows.any() else None,
        "time_share": _time_share(s),
        "steps": int(step_rows.sum()),
        "wall_time_s": wall,
    }


def _nan_reduce(reduce, values: np.ndarray) -> float | None:
    """reduce over the finite entries, None when there is none (e.g. lambda_min of the information law)."""
    finite = values[np.isfinite(values)]
    return float(reduce(finite)) if finite.size else None


def _time_share(s: dict) -> dict:
    totals = {name: float(np.nansum(s[f"{name}_us"])) for name in ("plant", "estimator", "controller")}
    return {name: {"total_s": value / 1e6} for name, value in totals.items()}
