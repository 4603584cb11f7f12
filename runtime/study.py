"""`spacecl noise-study`: identification and base attitude per sensor level, estimator and prioritization,
over several seeds, with the issue's thresholds checked for the default estimator.

Every run is the default scenario (200 s, Table 1's target, 80 % start) with one sensor preset, one
estimator (form and law) and one prioritization; the seed draws the sensor noise and the gyro bias. Runs go
to a process pool; each row of DIR/runs.csv is one run; DIR/report.md and DIR/study.json hold the tables,
DIR/final_error.png the spread. A run that diverges is recorded as such and does not stop the study.
"""

from __future__ import annotations

import csv
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from spacecl.errors import MissingDependency, SimulationDiverged

LEVELS = {   # label -> [sensors] of the scenario
    "none": {"preset": "none"}, "low": {"preset": "low"}, "nominal": {"preset": "nominal"}, "high": {"preset": "high"},
    "nominal+encoders": {"preset": "nominal", "joint_rate_source": "encoders"},   # rates differenced from encoders
    "high+encoders": {"preset": "high", "joint_rate_source": "encoders"},
}
MAIN_LEVELS = ("none", "low", "nominal", "high")
ESTIMATORS = {   # label -> [estimator] of the scenario
    "reduced/information": {"form": "reduced", "law": "information"},
    "reduced/information-plain": {"form": "reduced", "law": "information", "bias_compensation": False},
    "momentum/information": {"form": "momentum", "law": "information"},
    "derivative/information": {"form": "derivative", "law": "information"},
    "derivative/concurrent": {"form": "derivative", "law": "concurrent"},
}
MAIN_ESTIMATORS = ("reduced/information", "momentum/information", "derivative/information", "derivative/concurrent")
DEFAULT_ESTIMATOR = "reduced/information"
PRIORITIZATIONS = ("pinv", "qp")
# per level: largest error at the end, below 5 % from (s), below 1 % from (s), L error (N m s); None: no bound
THRESHOLDS = {"none": (1e-6, None, 5.0, None), "low": (1e-4, None, 20.0, None),
              "nominal": (1e-3, 10.0, 20.0, 1e-3), "high": (1e-2, None, 60.0, None),
              "nominal+encoders": (1e-3, None, 20.0, None), "high+encoders": (1e-2, None, 60.0, None)}   # as tachometers
COLUMNS = ("level", "estimator", "prioritization", "seed", "status", "error_final_max", "t_5pct", "t_1pct",
           "t_01pct", "L_error", "attitude_median_deg", "attitude_max_after_10s_deg", "joint_abs_max_rad",
           "samples_rejected", "projections", "wall_time_s")
UNITS = {"error_final_max": "1", "t_5pct": "s", "t_1pct": "s", "t_01pct": "s", "L_error": "N m s",
         "attitude_median_deg": "deg", "attitude_max_after_10s_deg": "deg", "joint_abs_max_rad": "rad",
         "wall_time_s": "s"}


def cases(levels=MAIN_LEVELS, estimators=MAIN_ESTIMATORS, prioritizations=PRIORITIZATIONS, seeds: int = 5) -> list:
    """Every (level, estimator, prioritization, seed) of the study."""
    return [(level, est, prio, seed) for level in levels for est in estimators for prio in prioritizations
            for seed in range(seeds)]


def run_case(case: tuple, duration: float) -> dict:
    """One run of the study as a row of COLUMNS."""
    from spacecl.runtime.model import load_cached
    from spacecl.runtime.scenario import Scenario
    from spacecl.runtime.simulation import simulate
    level, estimator, prioritization, seed = case
    scenario = Scenario(duration=duration, seed=seed).replace(
        sensors=LEVELS[level], estimator=ESTIMATORS[estimator], controller={"prioritization": prioritization})
    row = {"level": level, "estimator": estimator, "prioritization": prioritization, "seed": seed}
    try:
        s = simulate(load_cached(scenario.model), scenario).summary
        row["status"] = "ok"
    except SimulationDiverged as err:
        s = err.result.summary if err.result is not None else {}
        row["status"] = "diverged"
    row.update(error_final_max=s.get("param_error_final_max"), t_5pct=s.get("t_converge_5pct"),
               t_1pct=s.get("t_converge"), t_01pct=s.get("t_converge_01pct"), L_error=s.get("L_error"),
               attitude_median_deg=s.get("base_attitude_median_deg"),
               attitude_max_after_10s_deg=s.get("base_attitude_max_after_10s_deg"),
               joint_abs_max_rad=max(s["joint_abs_max_rad"]) if "joint_abs_max_rad" in s else None,
               samples_rejected=s.get("samples_rejected"), projections=s.get("projections"),
               wall_time_s=s.get("wall_time_s"))
    return row


def _run_case(args):
    return run_case(*args)


def noise_study(out_dir: str | Path, seeds: int = 5, duration: float = 200.0, levels=MAIN_LEVELS,
                estimators=MAIN_ESTIMATORS, prioritizations=PRIORITIZATIONS, jobs: int | None = None,
                progress: bool = True) -> dict:
    """Run the study, write DIR/runs.csv, DIR/study.json, DIR/report.md and DIR/final_error.png; returns the
    study's JSON content."""
    from spacecl.runtime.model import Model
    Model.load()                      # build the library once, before the workers load it
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    todo = cases(levels, estimators, prioritizations, seeds)
    jobs = jobs or os.cpu_count() or 1
    rows = []
    bar = _progress(len(todo), progress)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for row in pool.map(_run_case, [(case, duration) for case in todo]):
            rows.append(row)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    with open(out / "runs.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([f"{c} [{UNITS[c]}]" if c in UNITS else c for c in COLUMNS])
        writer.writerows([[_csv(row[c]) for c in COLUMNS] for row in rows])
    groups = _groups(rows)
    checks = _threshold_checks(rows, duration)
    study = {"duration_s": duration, "seeds": seeds, "levels": list(levels), "estimators": list(estimators),
             "prioritizations": list(prioritizations), "groups": groups, "threshold_checks": checks,
             "units": UNITS}
    (out / "study.json").write_text(json.dumps(study, indent=2, sort_keys=True) + "\n")
    (out / "report.md").write_text(render(study))
    _plot(rows, out / "final_error.png", levels, estimators, prioritizations)
    return study


def _groups(rows: list[dict]) -> list[dict]:
    """Per (level, estimator, prioritization): median and worst over the seeds (a None time is 'never')."""
    keys = sorted({(r["level"], r["estimator"], r["prioritization"]) for r in rows},
                  key=lambda k: (list(LEVELS).index(k[0]), list(ESTIMATORS).index(k[1]), k[2]))
    out = []
    for level, est, prio in keys:
        group = [r for r in rows if (r["level"], r["estimator"], r["prioritization"]) == (level, est, prio)]
        entry = {"level": level, "estimator": est, "prioritization": prio, "runs": len(group),
                 "diverged": sum(r["status"] != "ok" for r in group)}
        for key in ("error_final_max", "t_5pct", "t_1pct", "L_error", "attitude_median_deg",
                    "attitude_max_after_10s_deg"):
            if all(r[key] is None for r in group) and not key.startswith("t_"):
                entry[f"{key}_median"] = entry[f"{key}_worst"] = None      # not measured (no L, short run)
                continue
            values = [math.inf if r[key] is None else r[key] for r in group]
            entry[f"{key}_median"] = _finite(float(np.median(values)))
            entry[f"{key}_worst"] = _finite(float(np.max(values)))
        out.append(entry)
    return out


def _threshold_checks(rows: list[dict], duration: float) -> list[dict]:
    """The issue's thresholds for the default estimator at each level, over every seed and prioritization."""
    checks = []
    for level, (err_max, t5_max, t1_max, l_max) in THRESHOLDS.items():
        group = [r for r in rows if r["level"] == level and r["estimator"] == DEFAULT_ESTIMATOR]
        if not group:
            continue

        def worst(key):
            return max(math.inf if r[key] is None else r[key] for r in group)

        items = [("largest error at the end", worst("error_final_max"), err_max),
                 ("below 5 % from (s)", worst("t_5pct"), t5_max), ("below 1 % from (s)", worst("t_1pct"), t1_max),
                 ("L error (N m s)", worst("L_error"), l_max)]
        for what, value, bound in items:
            if bound is not None:
                checks.append({"level": level, "what": what, "worst": _finite(value), "bound": bound,
                               "holds": value < bound and all(r["status"] == "ok" for r in group),
                               "runs": len(group), "duration_s": duration})
    return checks


def render(study: dict) -> str:
    """The Markdown report."""
    lines = ["# Identification and base attitude under sensor noise", "",
             f"Generated by `spacecl noise-study`: {study['seeds']} seeds per cell, {study['duration_s']:g} s runs "
             "of the default scenario (Table 1's target, 80 % start, dt = 0.01 s), sensor presets of the README. "
             "Errors are the largest normalized parameter error (summary.json's `param_error_final_max`); "
             "times are when every error stays below the bound (`never`: not within the run). Median and worst "
             "over the seeds.", "",
             f"## Thresholds ({DEFAULT_ESTIMATOR}, every seed and prioritization)", "",
             "| level | what | worst | bound | holds |", "|---|---|---|---|---|"]
    lines += [f"| {c['level']} | {c['what']} | {_fmt(c['worst'])} | {c['bound']:g} | {'yes' if c['holds'] else '**no**'} |"
              for c in study["threshold_checks"]]
    lines += ["", "## Every cell", "",
              "| level | estimator | prioritization | error at end: median / worst | 5 % from (s) | 1 % from (s) | "
              "L error (N m s) | attitude median (deg) | attitude max after 10 s (deg): median / worst | diverged |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for g in study["groups"]:
        lines.append(
            f"| {g['level']} | {g['estimator']} | {g['prioritization']} | {_fmt(g['error_final_max_median'])} / "
            f"{_fmt(g['error_final_max_worst'])} | {_t(g['t_5pct_median'])} / {_t(g['t_5pct_worst'])} | "
            f"{_t(g['t_1pct_median'])} / {_t(g['t_1pct_worst'])} | {_fmt(g['L_error_worst'], 'n/a')} | "
            f"{_fmt(g['attitude_median_deg_median'], 'n/a')} | {_fmt(g['attitude_max_after_10s_deg_median'], 'n/a')} / "
            f"{_fmt(g['attitude_max_after_10s_deg_worst'], 'n/a')} | {g['diverged']} of {g['runs']} |")
    lines += ["", "![final error](final_error.png)", "",
              "Estimators: `reduced` rows (no v_b, no accelerations) or `momentum` rows (y = Phi h, measured v_b) "
              "or the `derivative` form (Eq. 3, accelerations differenced from the measured velocities), with the "
              "`information` law (weighted recursive least squares with errors-in-variables compensation) or the "
              "paper's `concurrent` law (20-point FIFO stack). Runs: `runs.csv`."]
    return "\n".join(lines) + "\n"


def _plot(rows, path: Path, levels, estimators, prioritizations) -> None:
    try:
        import matplotlib
    except ImportError:
        raise MissingDependency("the study's plot needs matplotlib: pip install 'spacecl[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(prioritizations), figsize=(6 * len(prioritizations), 4.5), sharey=True,
                             constrained_layout=True, squeeze=False)
    for ax, prio in zip(axes[0], prioritizations):
        for j, est in enumerate(estimators):
            for i, level in enumerate(levels):
                values = [r["error_final_max"] for r in rows if (r["level"], r["estimator"], r["prioritization"])
                          == (level, est, prio) and r["error_final_max"] is not None]
                x = i + (j - (len(estimators) - 1) / 2) * 0.18
                ax.semilogy([x] * len(values), np.maximum(values, 1e-12), "o", ms=3, alpha=0.7,
                            color=f"C{j}", label=est if i == 0 else None)
        ax.set_xticks(range(len(levels)), levels)
        ax.set(title=f"prioritization {prio}", xlabel="sensor preset", ylabel="largest parameter error at the end")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit="run", desc="noise-study", disable=None)      # None: off unless a terminal


def _finite(value: float):
    return None if not math.isfinite(value) else value


def _csv(value):
    return "" if value is None else value


def _fmt(value, missing: str = "never") -> str:
    return missing if value is None else f"{value:.2e}"


def _t(value) -> str:
    return "never" if value is None else f"{value:.1f}"
