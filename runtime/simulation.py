"""One closed-loop run: plant -> measurements -> controller and estimator -> plant, and its result.

Step k (t_k = k dt): measure x_k (with optional noise); the controller computes ddtheta_k from x_k and
h_k (Eq. 32); the plant advances to x_{k+1} and reports dnu_k, the accelerations at t_k under ddtheta_k;
the estimator turns (x_k, dnu_k) into z_k, Psi_k and updates h_k -> h_{k+1}. Row k of the result holds
the true x_k, h_k and what step k produced (the controller and estimator saw x_k through the measurement
noise); the last row (t = duration) holds the final state and estimate and NaN for the per-step channels.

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

import numpy as np

from runtime.controller import ReactionlessController, attitude_error_deg
from runtime.errors import ScenarioError, SimulationDiverged
from runtime.estimator import Estimator
from runtime.model import Model
from runtime.plant import Plant
from runtime.scenario import Scenario, truth_parameters

ATTITUDE_THRESHOLD_DEG = 2e-4     # the paper's "less than 0.0002 deg most of the time"
LIMIT_TOL = {"position": 1e-4, "rate": 1e-6, "acceleration": 1e-6}   # "outside a limit" means beyond it by more

UNITS = {
    "t": "s", "h": "mixed (see parameter_units)", "h_bar": "1", "d": "mixed", "param_error": "1",
    "lambda_min": "1", "p_used": "1", "xi2": "units of z (absolute) or 1 (relative)", "attitude_deg": "deg", "qb": "m | 1", "theta": "rad",
    "dtheta": "rad/s", "ddtheta_cmd": "rad/s^2", "dw_b": "rad/s^2", "momentum": "N s | N m s",
    "regressor_residual": "1", "sigma_min": "kg m^2", "damped": "1", "hbo_indefinite": "1",
    "qp_slack": "N m", "qp_fallback": "1", "qp_almost": "1", "qp_bound_conflict": "1",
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
                headers += [f"{name if single else f'{name}[{self._label(name, j)}]'} [{UNITS.get(name, '')}]"
                            for j in range(flat.shape[1])]
                columns.append(flat)
            np.savetxt(out / "series.csv", np.hstack(columns), fmt="%.10g", delimiter=",",
                       header=",".join(headers), comments="")
        meta = {"summary": self.summary, "scenario": self.scenario, "h_true": self.h_true.tolist(),
                "parameter_names": list(self.parameter_names), "limits": self.limits, "units": UNITS}
        (out / "summary.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        return out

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
    n, dt, steps = model.n, scenario.dt, scenario.steps
    h_true = truth_parameters(scenario, model.h_true)
    rng = np.random.default_rng(scenario.seed)
    plant = Plant(model, h_true, dt, scenario.drive)
    estimator = Estimator(scenario.estimator, scenario.estimator.initial * h_true, dt)
    controller = ReactionlessController(model, scenario.controller, plant.qb[3:7].copy(), dt, steps)
    ws = model.workspace()
    regressor, inverse = ws.regressor, ws.base_response
    log = _Log(steps + 1, n)
    noise = scenario.measurement
    bar = _progress(steps, progress)
    clock = time.perf_counter
    t0 = clock()
    k = 0
    try:
        for k in range(steps + 1):
            log.x[k, 0:7], log.x[k, 7:7 + n], log.x[k, 7 + n:] = plant.qb, plant.theta, plant.nu   # the truth
            qb, theta, nu = _measure(plant, noise.state_noise, rng)
            log.h[k] = estimator.h
            if k == steps:
                break
            tic = clock()
            cmd = controller.command(k, qb, theta, nu, estimator.h)
            toc = clock()
            u = cmd.ddtheta if scenario.drive == "acceleration" else _torque(inverse, qb, theta, nu, cmd.ddtheta,
                                                                               estimator.h, controller)
            dnu = plant.step(u)
            tac = clock()
            if noise.accel_noise:
                dnu = dnu + rng.normal(scale=noise.accel_noise, size=dnu.shape)
            controller.observe(dnu)
            inputs = regressor.inputs
            inputs[0][:], inputs[1][:], inputs[2][:], inputs[3][:] = qb, theta, nu, dnu
            regressor.call_unchecked()
            z, Psi = regressor.outputs
            info = estimator.update(z, Psi)
            log.ddtheta[k], log.dnu[k], log.d[k], log.z[k], log.Psi[k] = cmd.ddtheta, dnu, info.d, z, Psi
            log.scalars[k] = (info.lambda_min, info.p_used, info.xi2, cmd.sigma_min, cmd.damped, cmd.hbo_indefinite,
                              cmd.slack, cmd.fallback, cmd.almost, cmd.bound_conflict, toc - tic, clock() - tac,
                              tac - toc)
            if not math.isfinite(float(estimator.h.sum()) + float(plant.nu.sum())):   # a NaN anywhere reaches nu
                raise FloatingPointError(f"non-finite state or estimate at t = {(k + 1) * dt:.4g} s")
            if bar is not None and k % 100 == 0:
                bar.update(min(100, steps - k))
    except (FloatingPointError, np.linalg.LinAlgError) as err:
        result = _result(model, scenario, h_true, log, k + 1, controller.q_d, clock() - t0)
        raise SimulationDiverged(f"{scenario.model}: the run diverged ({err}); {k + 1} rows kept", result) from None
    finally:
        if bar is not None:
            bar.close()
    return _result(model, scenario, h_true, log, steps + 1, controller.q_d, clock() - t0)


def _measure(plant: Plant, std: float, rng: np.random.Generator):
    """What the sensors report: the state, with Gaussian noise of `std` and the quaternion renormalized."""
    if not std:
        return plant.qb.copy(), plant.theta.copy(), plant.nu.copy()
    qb = plant.qb + rng.normal(scale=std, size=7)
    qb[3:7] /= np.linalg.norm(qb[3:7])
    return qb, plant.theta + rng.normal(scale=std, size=plant.n), plant.nu + rng.normal(scale=std, size=6 + plant.n)


def _torque(inverse, qb, theta, nu, ddtheta, h_hat, controller) -> np.ndarray:
    """Computed torque for the commanded accelerations with the estimated model (torque-driven plant)."""
    for buffer, value in zip(inverse.inputs, (qb, theta, nu, ddtheta, h_hat)):
        buffer[:] = value
    inverse.inputs[4][0] = max(h_hat[0], controller.config.inv_mass_floor)
    inverse.call_unchecked()
    return inverse.outputs[1].copy()


def _progress(steps: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=steps, unit="step", unit_scale=True, desc="simulate", leave=False)


_SCALARS = ("lambda_min", "p_used", "xi2", "sigma_min", "damped", "hbo_indefinite", "qp_slack", "qp_fallback",
            "qp_almost", "qp_bound_conflict", "controller_us", "estimator_us", "plant_us")


class _Log:
    """Preallocated raw logs; the per-step channels start as NaN so that the final row stays NaN."""

    def __init__(self, rows: int, n: int):
        self.x = np.zeros((rows, 13 + 2 * n))       # (qb, theta, nu)
        self.h = np.zeros((rows, 10))
        self.ddtheta = np.full((rows, n), np.nan)
        self.dnu = np.full((rows, 6 + n), np.nan)
        self.d = np.full((rows, 10), np.nan)
        self.z = np.full((rows, 6), np.nan)
        self.Psi = np.full((rows, 6, 10), np.nan)
        self.scalars = np.full((rows, len(_SCALARS)), np.nan)

    def series(self, model: Model, rows: int, h_true: np.ndarray, q_d: np.ndarray, dt: float) -> dict:
        """The named time series of the first `rows` rows, with the derived channels computed at once."""
        n = model.n
        x = self.x[:rows]
        qb, nu = x[:, 0:7], x[:, 7 + n:]
        z, Psi = self.z[:rows], self.Psi[:rows]
        residual = Psi @ h_true - z
        z2 = np.einsum("ij,ij->i", z, z)
        series = {
            "t": np.arange(rows) * dt, "h": self.h[:rows], "h_bar": self.h[:rows] / self.d[:rows], "d": self.d[:rows],
            "param_error": np.abs(self.h[:rows] - h_true) / parameter_scale(h_true),
            "attitude_deg": attitude_error_deg(qb[:, 3:7], q_d), "qb": qb, "theta": x[:, 7:7 + n], "dtheta": nu[:, 6:],
            "ddtheta_cmd": self.ddtheta[:rows], "dw_b": self.dnu[:rows, 3:6], "momentum": _momentum(model, x, h_true),
            # relative ||Psi h* - z|| / ||z||; 0 where z = 0 exactly (at rest with no command), NaN on the last row
            "regressor_residual": np.sqrt(np.divide(np.einsum("ij,ij->i", residual, residual), z2,
                                                    out=np.where(np.isnan(z2), np.nan, 0.0), where=z2 > 0)),
        }
        for j, name in enumerate(_SCALARS):
            series[name] = self.scalars[:rows, j] * (1e6 if name.endswith("_us") else 1.0)
        return series


def _momentum(model: Model, x: np.ndarray, h_true: np.ndarray) -> np.ndarray:
    """(P, L) of every logged state with the true parameters (the momentum monitor)."""
    fn = model.workspace().momentum
    n = model.n
    out = np.empty((len(x), 6))
    fn.inputs[3][:] = h_true
    for k, row in enumerate(x):
        fn.inputs[0][:], fn.inputs[1][:], fn.inputs[2][:] = row[0:7], row[7:7 + n], row[7 + n:]
        fn.call_unchecked()
        out[k, :3], out[k, 3:] = fn.outputs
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


def _result(model: Model, scenario: Scenario, h_true, log: _Log, rows: int, q_d, wall: float) -> SimulationResult:
    s = log.series(model, rows, h_true, q_d, scenario.dt)
    limits = {"position": model.limits.position.tolist(), "rate": model.limits.rate.tolist(),
              "acceleration": model.limits.acceleration.tolist()}
    return SimulationResult(s, _summary(s, model, scenario, wall), scenario.to_dict(), h_true,
                            model.parameter_names, limits)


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
        "joint_time_outside_position_s": outside(s["theta"], lim.position, LIMIT_TOL["position"]),
        "joint_time_outside_rate_s": outside(s["dtheta"], lim.rate, LIMIT_TOL["rate"]),
        "joint_time_outside_accel_s": outside(s["ddtheta_cmd"][step_rows], lim.acceleration, LIMIT_TOL["acceleration"]),
        "lambda_min_theta_min": float(np.nanmin(s["lambda_min"])) if step_rows.any() else None,
        "momentum_drift_max": float(np.abs(s["momentum"] - s["momentum"][0]).max()),
        "regressor_residual_max": float(np.nanmax(s["regressor_residual"])) if step_rows.any() else None,
        "pinv_damped_steps": int(np.nansum(s["damped"])),
        "qp_slack_max": float(np.nanmax(s["qp_slack"])) if step_rows.any() else None,
        "qp_fallbacks": int(np.nansum(s["qp_fallback"])),
        "qp_almost_solved_steps": int(np.nansum(s["qp_almost"])),
        "qp_bound_conflict_steps": int(np.nansum(s["qp_bound_conflict"])),
        "hbo_indefinite_steps": int(np.nansum(s["hbo_indefinite"])),
        "controller_step_us_median": float(np.nanmedian(s["controller_us"])) if step_rows.any() else None,
        "controller_step_us_p99": float(np.nanpercentile(s["controller_us"], 99)) if step_rows.any() else None,
        "time_share": _time_share(s),
        "steps": int(step_rows.sum()),
        "wall_time_s": wall,
    }


def _time_share(s: dict) -> dict:
    totals = {name: float(np.nansum(s[f"{name}_us"])) for name in ("plant", "estimator", "controller")}
    return {name: {"total_s": value / 1e6} for name, value in totals.items()}
