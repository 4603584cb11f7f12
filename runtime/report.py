"""Plots of a SimulationResult, and the Markdown report of `spacecl reproduce` (Section 5 of the paper).

Everything here reads results; nothing runs a simulation except `reproduce`, which calls simulate().
"""

from __future__ import annotations

from pathlib import Path

from spacecl.errors import MissingDependency

try:
    import matplotlib
except ImportError:      # an optional dependency: the core installs without it
    raise MissingDependency("the plots need matplotlib: pip install 'spacecl[plots]' (or run with --no-plots)") \
        from None

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from spacecl.runtime.results import SimulationResult  # noqa: E402
from spacecl.runtime.run_summary import ATTITUDE_THRESHOLD_DEG  # noqa: E402

LABELS = ("1/m", "a_x", "a_y", "a_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz")
UNITS = ("1/kg", "m", "m", "m", "kg m²", "kg m²", "kg m²", "kg m²", "kg m²", "kg m²")


def plot_result(result: SimulationResult, out_dir: str | Path, title: str = "") -> list[Path]:
    """Write the PNG plots of one run (see PLOTS) into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (paint, caption) in plots_for(result).items():
        fig = paint(result)
        fig.suptitle(f"{title}: {caption}" if title else caption)
        paths.append(_save(fig, out / f"{name}.png"))
    return paths


def _figure(rows: int = 1, cols: int = 1, size=(9, 4.5), **kw):
    return plt.subplots(rows, cols, figsize=size, constrained_layout=True, **kw)


def _parameters(r: SimulationResult):
    fig, axes = _figure(2, 5, size=(14, 5.5), sharex=True)
    t = r.series["t"]
    for j, ax in enumerate(axes.flat):
        ax.plot(t, r.series["h"][:, j], lw=1.2)
        ax.axhline(r.h_true[j], color="k", ls="--", lw=0.8)
        ax.set_title(f"{LABELS[j]} [{UNITS[j]}]", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    return fig


def _parameter_errors(r: SimulationResult):
    fig, ax = _figure()
    t = r.series["t"]
    for j in range(10):
        ax.semilogy(t, np.maximum(r.series["param_error"][:, j], 1e-12), lw=1, label=LABELS[j])
    ax.axhline(0.01, color="k", ls="--", lw=0.8, label="1 %")
    ax.set(xlabel="t [s]", ylabel="|h_j - h*_j| / scale_j")
    ax.legend(ncol=6, fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return fig


def _auxiliary(r: SimulationResult):
    fig, ax = _figure()
    t = r.series["t"]
    for j in range(10):
        ax.plot(t, r.series["h_bar"][:, j], lw=1, label=LABELS[j])
    ax.set(xlabel="t [s]", ylabel="h_bar [1]")
    ax.legend(ncol=5, fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def _lambda_min(r: SimulationResult):
    fig, ax = _figure()
    ax.semilogy(r.series["t"], np.maximum(r.series["lambda_min"], 1e-16), lw=1)
    ax.set(xlabel="t [s]", ylabel="lambda_min(Theta_bar)")
    ax.grid(alpha=0.3, which="both")
    return fig


def _base_attitude(r: SimulationResult):
    fig, ax = _figure()
    ax.semilogy(r.series["t"], np.maximum(r.series["attitude_deg"], 1e-9), lw=0.8)
    ax.axhline(ATTITUDE_THRESHOLD_DEG, color="k", ls="--", lw=0.8, label="2e-4 deg")
    ax.set(xlabel="t [s]", ylabel="deviation [deg]")
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return fig


def limit_lines(limits: dict, key: str) -> list[float]:
    """The distinct finite levels to draw for a result's limits: "position", the lower and upper limits (a
    result written before format 2: +-position); "rate", +-rate (None, an unbounded joint: no line)."""
    if key == "position" and "lower" in limits:
        values = [v for v in (*limits["lower"], *limits["upper"]) if v is not None]
    else:
        values = [s * v for v in limits.get(key, []) if v is not None for s in (1.0, -1.0)]
    return sorted(set(values))


def _joints(r: SimulationResult):
    fig, ax = _figure()
    t = r.series["t"]
    for i in range(r.series["theta"].shape[1]):
        ax.plot(t, r.series["theta"][:, i], lw=1, label=f"theta_{i + 1}")
    for limit in limit_lines(r.limits, "position"):
        ax.axhline(limit, color="k", ls="--", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="theta [rad]")
    ax.legend(ncol=6, fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def _momentum_estimate(r: SimulationResult):
    fig, ax = _figure()
    t, L = r.series["t"], r.series["L_estimate"]
    truth = r.summary.get("L_true", [np.nan] * 3)
    for i, axis in enumerate("xyz"):
        line, = ax.plot(t, L[:, i], lw=1, label=f"L_{axis}")
        ax.axhline(truth[i], color=line.get_color(), ls="--", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="angular momentum about the system CoM [N m s]")
    ax.legend(ncol=3, fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def _screening(r: SimulationResult):
    fig, ax = _figure()
    t, distance, rejected = r.series["t"], r.series["outlier_distance"], r.series["rejected"]
    ax.semilogy(t, np.maximum(distance, 1e-3), lw=0.6, label="residual (Mahalanobis, sigma)")
    threshold = r.scenario["estimator"]["outlier_sigma"]
    ax.axhline(threshold, color="k", ls="--", lw=0.8, label=f"outlier threshold {threshold:g} sigma")
    bad = rejected >= 0
    if bad.any():
        ax.plot(t[bad], np.full(bad.sum(), threshold * 2), "rv", ms=4, label="rejected samples")
    ax.set(xlabel="t [s]", ylabel="sigma")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return fig


PLOTS = {
    "parameters": (_parameters, "identified parameters (solid) and true values (dashed)"),
    "parameter_errors": (_parameter_errors, "parameter errors |h - h*| / param_error_scale (summary.json: |1/m*|, |a*| at least 1 mm, tr(I*)/3)"),
    "auxiliary": (_auxiliary, "auxiliary (scaled) parameters h_bar = D^-1 h, Eq. (17)"),
    "lambda_min": (_lambda_min, "minimum eigenvalue of Theta_bar (Condition 1)"),
    "momentum": (_momentum_estimate, "estimated angular momentum (solid) and its true value (dashed)"),
    "screening": (_screening, "sample screening: residual against the outlier threshold"),
    "base_attitude": (_base_attitude, "base attitude deviation from the initial attitude"),
    "joints": (_joints, "joint angles and the position limits (dashed)"),
}
LAW_PLOTS = {"information": ("auxiliary", "lambda_min"), "concurrent": ("momentum", "screening"),
             "gradient": ("momentum", "screening")}     # the plots a law has no data for


def plots_for(result: SimulationResult) -> dict:
    """The plots of PLOTS that a run has data for: the concurrent law's scaling and lambda_min, or the
    information law's momentum estimate and screening."""
    estimator = result.scenario["estimator"]
    skip = set(LAW_PLOTS[estimator["law"]])
    if estimator["form"] == "derivative":
        skip.add("momentum")
    return {name: entry for name, entry in PLOTS.items() if name not in skip}


COMPARISON_ROWS = (   # (label, summary key, format); a list-valued key shows its maximum
    ("position limit: max excess (rad)", "joint_limit_violation_max_rad", ".2e"),
    ("position limit: time outside (s)", "joint_time_outside_position_s", ".2f"),
    ("rate limit: max excess (rad/s)", "joint_rate_violation_max", ".2e"),
    ("rate limit: time outside (s)", "joint_time_outside_rate_s", ".2f"),
    ("acceleration limit: max excess (rad/s^2)", "joint_accel_violation_max", ".2e"),
    ("acceleration limit: time outside (s)", "joint_time_outside_accel_s", ".2f"),
    ("joint range: max abs angle (rad)", "joint_abs_max_rad", ".3f"),
    ("base attitude: max (deg)", "base_attitude_max_deg", ".2e"),
    ("base attitude: max after 10 s (deg)", "base_attitude_max_after_10s_deg", ".2e"),
    ("base attitude: median (deg)", "base_attitude_median_deg", ".2e"),
    ("base attitude: fraction below 2e-4 deg", "base_attitude_frac_below_2e-4deg", ".3f"),
    ("identification: all errors below 5 % from (s)", "t_converge_5pct", ".1f"),
    ("identification: all errors below 1 % from (s)", "t_converge", ".1f"),
    ("identification: all errors below 0.1 % from (s)", "t_converge_01pct", ".1f"),
    ("identification: largest final error", "param_error_final_max", ".2e"),
    ("QP slack: max", "qp_slack_max", ".2e"),
    ("QP fallbacks to the pseudoinverse", "qp_fallbacks", "d"),
    ("controller step: median (us)", "controller_step_us_median", ".0f"),
    ("controller step: p99 (us)", "controller_step_us_p99", ".0f"),
    ("wall time (s)", "wall_time_s", ".1f"),
)


def comparison(results: dict[str, SimulationResult]) -> tuple[str, dict]:
    """(Markdown table, JSON-ready dict) of the same scenario run with each prioritization."""
    names = list(results)
    data = {label: {name: _value(results[name].summary.get(key)) for name in names}
            for label, key, _ in COMPARISON_ROWS}
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key, spec in COMPARISON_ROWS:
        cells = ["never" if data[label][n] is None and key.startswith("t_converge") else
                 "n/a" if data[label][n] is None else format(data[label][n], spec) for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", data


def _value(v):
    return max(v) if isinstance(v, list) else v


def plot_comparison(results: dict[str, SimulationResult], out_dir: str | Path) -> list[Path]:
    """Overlay plots of the runs: joint angles and rates against their limits, base attitude, largest error."""
    out = Path(out_dir)
    paths = []
    for name, channel, limit_key, ylabel in (("joints_overlay", "theta", "position", "theta [rad]"),
                                             ("rates_overlay", "dtheta", "rate", "dtheta [rad/s]")):
        fig, axes = _figure(1, len(results), size=(7 * len(results), 4.5), sharey=True, squeeze=False)
        for ax, (run, r) in zip(axes[0], results.items()):
            for i in range(r.series[channel].shape[1]):
                ax.plot(r.series["t"], r.series[channel][:, i], lw=0.9, label=f"joint {i + 1}")
            for limit in limit_lines(r.limits, limit_key):
                ax.axhline(limit, color="k", ls="--", lw=0.8)
            ax.set(title=run, xlabel="t [s]", ylabel=ylabel)
            ax.grid(alpha=0.3)
        axes[0][0].legend(ncol=3, fontsize=8)
        fig.suptitle(f"{ylabel.split()[0]} and the limits (dashed)")
        paths.append(_save(fig, out / f"{name}.png"))
    for name, channel, ylabel, reduce in (("attitude_overlay", "attitude_deg", "base attitude deviation [deg]", None),
                                          ("error_overlay", "param_error", "largest parameter error", np.max)):
        fig, ax = _figure()
        for run, r in results.items():
            values = r.series[channel] if reduce is None else reduce(r.series[channel], axis=1)
            ax.semilogy(r.series["t"], np.maximum(values, 1e-12), lw=0.9, label=run)
        ax.axhline(ATTITUDE_THRESHOLD_DEG if reduce is None else 0.01, color="k", ls="--", lw=0.8)
        ax.set(xlabel="t [s]", ylabel=ylabel)
        ax.legend()
        ax.grid(alpha=0.3, which="both")
        fig.suptitle(ylabel)
        paths.append(_save(fig, out / f"{name}.png"))
    return paths


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
