"""Plots of a SimulationResult, and the Markdown report of `spacecl reproduce` (Section 5 of the paper).

Everything here reads results; nothing runs a simulation except `reproduce`, which calls simulate().
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from runtime.simulation import ATTITUDE_THRESHOLD_DEG, SimulationResult  # noqa: E402

LABELS = ("1/m", "a_x", "a_y", "a_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz")
UNITS = ("1/kg", "m", "m", "m", "kg m²", "kg m²", "kg m²", "kg m²", "kg m²", "kg m²")


def plot_result(result: SimulationResult, out_dir: str | Path, title: str = "") -> list[Path]:
    """Write the PNG plots of one run (see PLOTS) into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (paint, caption) in PLOTS.items():
        fig = paint(result)
        fig.suptitle(f"{title}: {caption}" if title else caption)
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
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


def _joints(r: SimulationResult):
    fig, ax = _figure()
    t = r.series["t"]
    for i in range(r.series["theta"].shape[1]):
        ax.plot(t, r.series["theta"][:, i], lw=1, label=f"theta_{i + 1}")
    for limit in sorted(set(r.limits.get("position", []))):
        ax.axhline(limit, color="k", ls="--", lw=0.8)
        ax.axhline(-limit, color="k", ls="--", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="theta [rad]")
    ax.legend(ncol=6, fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


PLOTS = {
    "parameters": (_parameters, "identified parameters (solid) and true values (dashed)"),
    "parameter_errors": (_parameter_errors, "parameter errors, normalized as in summary.json"),
    "auxiliary": (_auxiliary, "auxiliary (scaled) parameters h_bar = D^-1 h, Eq. (17)"),
    "lambda_min": (_lambda_min, "minimum eigenvalue of Theta_bar (Condition 1)"),
    "base_attitude": (_base_attitude, "base attitude deviation from the initial attitude"),
    "joints": (_joints, "joint angles and the position limits (dashed)"),
}
