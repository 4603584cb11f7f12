"""The statistics and the report of a `spacecl campaign`: per cell of factor levels, the success rates (finished,
within 1 %, joint limits held, base attitude bound), the distributions of the METRICS (median, 90th percentile,
worst) and the estimate's uncertainty; the paired comparisons between levels on the same draws, with a bootstrap
95 % interval; the worst runs, each with a replay file (a full scenario). `write_report` writes DIR/campaign.json,
DIR/report.md, DIR/cdf.png and DIR/replay/<run>.toml from the rows of the runs table (`runtime/campaign.py`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from spacecl.runtime.campaign_file import Campaign, run_name
from spacecl.runtime.results import write_atomically
from spacecl.errors import MissingDependency

BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED = 2000, 20240601   # the paired comparison's confidence interval
LIMIT_KEYS = ("joint_time_outside_position_s", "joint_time_outside_rate_s", "joint_time_outside_accel_s")
LIMITS = ("position", "rate", "acceleration")     # success: no time outside that joint limit
CRITERIA = ("finished", "converged", *LIMITS, "attitude", "success")
NEES_BOUND = 23.209     # chi-square(10) 99 % quantile: a consistent h_sigma keeps h_nees below it in 99 % of runs


def successes(row: dict, bound_deg: float) -> dict[str, bool]:
    """The success criteria of one run: it finished; every parameter within 1 % before the end (and after);
    no joint beyond a position, rate or acceleration limit; base attitude after 10 s below the bound (a run of
    10 s or less has no such attitude: held)."""
    ok = row["status"] == "ok"
    checks = {"finished": ok, "converged": ok and row["t_1pct"] is not None,
              **{name: ok and row[k] == 0 for name, k in zip(LIMITS, LIMIT_KEYS)},
              "attitude": ok and (row["attitude_max_after_10s_deg"] is None      # None: a run of 10 s or less
                                  or row["attitude_max_after_10s_deg"] < bound_deg)}
    return {**checks, "success": all(checks.values())}


def _quantiles(values: list) -> dict:
    """median, 90th percentile and worst of the finite values (None: 'never' for a time, counted as missing)."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return {"median": None, "p90": None, "worst": None, "n": 0}
    return {"median": float(np.median(finite)), "p90": float(np.percentile(finite, 90)), "worst": float(max(finite)),
            "n": len(finite)}


METRICS = {"t_1pct": "time to 1 % (s)", "error_final_max": "largest parameter error at the end",
           "attitude_max_after_10s_deg": "base attitude max after 10 s (deg)",
           "joint_limit_excess_rad": "joint position limit excess (rad)",
           "controller_step_us_median": "controller step, median of the run (us)"}


def _label(campaign: Campaign, levels: tuple) -> str:
    return " ".join(f"{f}={v}" for f, v in zip(campaign.factors, levels)) or "all runs"


def _cell_rows(campaign: Campaign, rows: list[dict], levels: tuple) -> list[dict]:
    """The rows of the cell `levels`."""
    factors = tuple(campaign.factors)
    return [r for r in rows if tuple(r[f] for f in factors) == levels]


def _worst_key(bound_deg: float):
    """Worse first: failed, then never within 1 % (largest final error first), then more success criteria
    missed, then slower to 1 %."""
    def rank(row: dict):
        if row["status"] != "ok":
            return (0, 0, 0.0)
        if row["t_1pct"] is None:
            return (1, 0, -(row["error_final_max"] or 0.0))
        return (2, -len(_missed(row, bound_deg)), -row["t_1pct"])
    return rank


def _missed(row: dict, bound_deg: float) -> list[str]:
    """The success criteria a run missed."""
    return [k for k, held in successes(row, bound_deg).items() if not held and k != "success"]


def paired(campaign: Campaign, rows: list[dict]) -> list[dict]:
    """For each factor with two or more levels, every other level against the first on the same draws (same
    run index and other levels, both runs finished): median paired difference (other - first) of time to 1 %
    (pairs where both reach it) and of base attitude max after 10 s, with a bootstrap 95 % interval."""
    factors, attitude = tuple(campaign.factors), "attitude_max_after_10s_deg"
    by_key = {(r["index"], tuple(r[f] for f in factors)): r for r in rows}
    out = []
    for factor, levels in campaign.factors.items():
        for level in levels[1:]:
            pairs = [(a, by_key.get((a["index"], tuple(level if f == factor else a[f] for f in factors))))
                     for a in rows if a[factor] == levels[0]]
            pairs = [(a, b) for a, b in pairs if b is not None and a["status"] == b["status"] == "ok"]
            times = [(a["t_1pct"], b["t_1pct"]) for a, b in pairs]
            angles = [(a[attitude], b[attitude]) for a, b in pairs]
            out.append({"factor": factor, "first": levels[0], "other": level, "pairs": len(pairs),
                        "t_1pct": {**_difference(times),
                                   "only_first_reaches": sum(x is not None and y is None for x, y in times),
                                   "only_other_reaches": sum(x is None and y is not None for x, y in times)},
                        attitude: {**_difference(angles), "other_lower": sum(
                            x is not None and y is not None and y < x for x, y in angles)}})
    return out


def _difference(pairs: list[tuple]) -> dict:
    """n, median of (other - first) over the pairs that have both, and a percentile-bootstrap 95 % interval of
    that median (fixed seed: the report is reproducible)."""
    d = np.array([y - x for x, y in pairs if x is not None and y is not None])
    if d.size == 0:
        return {"n": 0, "median": None, "ci95": None}
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    medians = np.median(d[rng.integers(0, d.size, size=(BOOTSTRAP_SAMPLES, d.size))], axis=1)
    return {"n": int(d.size), "median": float(np.median(d)),
            "ci95": [float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))]}


def write_report(campaign: Campaign, rows: list[dict], out: Path) -> dict:
    """DIR/campaign.json, DIR/report.md, DIR/cdf.png and DIR/replay/<run>.toml of the worst runs."""
    cells = [_cell_report(campaign, rows, levels, out) for levels in campaign.cells()]
    report = {"campaign": campaign.to_dict(), "source": campaign.source, "runs": len(rows),
              "duration_s": campaign.base.duration, "cells": cells, "paired": paired(campaign, rows),
              "units": {**{m: label for m, label in METRICS.items()}, "rates": "fraction of the cell's runs"},
              "bootstrap": {"samples": BOOTSTRAP_SAMPLES, "seed": BOOTSTRAP_SEED}}
    write_atomically(out / "campaign.json", json.dumps(report, indent=2, sort_keys=True) + "\n")
    _plot_cdf(campaign, rows, out / "cdf.png")
    (out / "report.md").write_text(render(report))
    return report


def _cell_report(campaign: Campaign, rows: list[dict], levels: tuple, out: Path) -> dict:
    """One cell of the report: its runs' success rates, failures, distributions and uncertainty, and its worst
    runs (their replay files written)."""
    factors, bound = tuple(campaign.factors), campaign.spec.attitude_bound_deg
    group = _cell_rows(campaign, rows, levels)
    checks = [successes(r, bound) for r in group]
    worst = sorted(group, key=_worst_key(bound))[:campaign.spec.worst]
    replays = [_replay(campaign, r, levels, out) for r in worst]
    return {"levels": dict(zip(factors, levels)), "label": _label(campaign, levels), "runs": len(group),
            "rates": {k: (sum(c[k] for c in checks) / len(group) if group else None) for k in CRITERIA},
            "failures": [{"run": run_name(r["index"], levels), "status": r["status"], "reason": r["reason"]}
                         for r in group if r["status"] != "ok"],
            **{m: _quantiles([r[m] for r in group if r["status"] == "ok"]) for m in METRICS},
            "uncertainty": _uncertainty(group), "worst": replays}


def _replay(campaign: Campaign, row: dict, levels: tuple, out: Path) -> dict:
    """Write DIR/replay/<run>.toml, the full scenario of a worst run; its entry in the report."""
    name = run_name(row["index"], levels)
    replay = out / "replay" / f"{name}.toml"
    replay.parent.mkdir(exist_ok=True)
    replay.write_text(f"# {campaign.source}: run {row['index']} ({_label(campaign, levels)}), written by "
                      "spacecl campaign\n" + to_toml(campaign.scenario(row["index"], levels).to_dict()))
    return {"run": name, "status": row["status"], "reason": row["reason"],
            "missed": _missed(row, campaign.spec.attitude_bound_deg), "t_1pct": row["t_1pct"],
            "error_final_max": row["error_final_max"],
            "attitude_max_after_10s_deg": row["attitude_max_after_10s_deg"],
            "command": f"spacecl simulate {replay} --out {out / 'replay' / name}"}


def _uncertainty(group: list[dict]) -> dict:
    """The cell's runs with a covariance: how many identified, how many with h_nees within NEES_BOUND, and the
    median and worst h_nees (None without such runs)."""
    known = [r for r in group if r.get("h_nees") is not None]
    nees = sorted(r["h_nees"] for r in known)
    return {"runs": len(known), "identified": sum(bool(r["identified"]) for r in known),
            "nees_within": sum(v <= NEES_BOUND for v in nees), "nees_bound": NEES_BOUND,
            "nees_median": nees[len(nees) // 2] if nees else None, "nees_worst": nees[-1] if nees else None}


def render(report: dict) -> str:
    """The Markdown report."""
    return "\n".join(_intro(report) + _rates_section(report) + _uncertainty_section(report)
                     + _distributions_section(report) + _paired_section(report) + _worst_section(report))


def _intro(report: dict) -> list[str]:
    """The title, what each draw varies, and the success criteria."""
    c = report["campaign"]
    d = c["draws"]
    varied = [f"targets ({_target_text(c['targets'])})" if c["targets"] else None,
              f"initial estimate x [{d['initial'][0]:g}, {d['initial'][1]:g}]" if d["initial"] else None,
              f"sensors in {{{', '.join(d['sensors'])}}}" if d["sensors"] else None,
              f"capture base rate [{d['base_rate'][0]:g}, {d['base_rate'][1]:g}] rad/s, random direction"
              if d["base_rate"] else None,
              f"capture linear momentum [{d['linear_momentum'][0]:g}, {d['linear_momentum'][1]:g}] N s, random "
              "direction" if d.get("linear_momentum") else None, "sensor-noise seed"]
    return [f"# Campaign `{report['source']}`", "",
            f"Generated by `spacecl campaign`: {c['runs']} draws (campaign seed {c['seed']}) x "
            f"{len(report['cells'])} cell(s), {report['runs']} runs of {report['duration_s']:g} s. Each draw: "
            + ", ".join(v for v in varied if v) + "; every cell runs the same draws (paired). "
            f"Base scenario: the sensors preset `{c['base']['sensors']['preset']}` unless drawn, estimator "
            f"{c['base']['estimator']['form']}/{c['base']['estimator']['law']}, controller "
            f"{c['base']['controller']['prioritization']} unless crossed.", "",
            f"Success: the run finished; every parameter within 1 % before the end (`t_1pct`); no joint beyond a "
            f"position, rate or acceleration limit; base attitude max after 10 s below {c['attitude_bound_deg']:g} "
            "deg. Runs: `runs.csv` (one row per run, units in the header), `runs/<run>.json`; tables: "
            "`campaign.json`.", ""]


def _rates_section(report: dict) -> list[str]:
    lines = ["## Success rates", "",
             "| cell | runs | finished | 1 % reached | position limits held | rate limits held | acceleration "
             "limits held | attitude bound held | all |", "|---|---|---|---|---|---|---|---|---|"]
    for cell in report["cells"]:
        lines.append(f"| {cell['label']} | {cell['runs']} | " + " | ".join(_pct(cell["rates"][k]) for k in CRITERIA)
                     + " |")
    return lines + [""]


def _uncertainty_section(report: dict) -> list[str]:
    lines = ["## Estimate uncertainty", "", f"`identified` (every h_sigma within 1 % of its scale) and the "
             f"consistency of h_sigma: h_nees = (h - h*)^T C^-1 (h - h*) at the end, within the chi-square(10) 99 % "
             f"bound {NEES_BOUND} (a consistent covariance: 99 % of the runs).", "",
             "| cell | runs with a covariance | identified | h_nees within the bound | h_nees median / worst |",
             "|---|---|---|---|---|"]
    for cell in report["cells"]:
        u = cell["uncertainty"]
        lines.append(f"| {cell['label']} | {u['runs']} | {u['identified']} | {u['nees_within']} | "
                     f"{_fmt(u['nees_median'])} / {_fmt(u['nees_worst'])} |")
    return lines + [""]


def _distributions_section(report: dict) -> list[str]:
    lines = ["## Distributions (finished runs: median / 90th percentile / worst)", "",
             "| cell | " + " | ".join(METRICS.values()) + " |", "|---|" + "---|" * len(METRICS)]
    for cell in report["cells"]:
        lines.append(f"| {cell['label']} | " + " | ".join(
            f"{_fmt(cell[m]['median'])} / {_fmt(cell[m]['p90'])} / {_fmt(cell[m]['worst'])}"
            + (f" ({cell['runs'] - cell[m]['n']} never)" if m == "t_1pct" and cell[m]["n"] < cell["runs"] else "")
            for m in METRICS) + " |")
    return lines + ["", "![CDFs](cdf.png)", ""]


def _paired_section(report: dict) -> list[str]:
    if not report["paired"]:
        return []
    lines = ["## Paired comparisons (same draw: target, initial guess, sensors, noise seed)", "",
             "Median of (other - first) over the pairs where both runs finished, with a bootstrap 95 % interval "
             f"of that median ({report['bootstrap']['samples']} resamples, seed {report['bootstrap']['seed']}); "
             "time to 1 % over the pairs where both reach it.", "",
             "| factor | first -> other | pairs | time to 1 %: median difference (s) [95 % CI] | reached by one "
             "only (first / other) | attitude max after 10 s: median difference (deg) [95 % CI] | other lower |",
             "|---|---|---|---|---|---|---|"]
    for p in report["paired"]:
        t, a = p["t_1pct"], p["attitude_max_after_10s_deg"]
        lines.append(f"| {p['factor']} | {p['first']} -> {p['other']} | {p['pairs']} | {_ci(t)} (n = {t['n']}) | "
                     f"{t['only_first_reaches']} / {t['only_other_reaches']} | {_ci(a)} (n = {a['n']}) | "
                     f"{a['other_lower']} of {a['n']} |")
    return lines + [""]


def _worst_section(report: dict) -> list[str]:
    lines = ["## Worst runs", "", "Failed first, then never within 1 % (largest final error first), then more "
             "success criteria missed, then slower to 1 %. Each replays alone with its command (the scenario file "
             "is complete).", ""]
    for cell in report["cells"]:
        lines += [f"### {cell['label']}", "", "| run | status | missed | time to 1 % (s) | final error | attitude max "
                  "after 10 s (deg) | replay |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {w['run']} | {w['status']}{': ' + w['reason'] if w['reason'] else ''} | "
                  f"{', '.join(w['missed']) or '-'} | {_fmt(w['t_1pct'], 'never')} | "
                  f"{_fmt(w['error_final_max'])} | {_fmt(w['attitude_max_after_10s_deg'])} | `{w['command']}` |"
                  for w in cell["worst"]]
        lines.append("")
    return lines


def _target_text(t: dict) -> str:
    return (f"mass [{t['mass'][0]:g}, {t['mass'][1]:g}] kg, CoM in the box {list(t['com_low'])} .. "
            f"{list(t['com_high'])} m, principal moments [{t['principal_moments'][0]:g}, "
            f"{t['principal_moments'][1]:g}] kg m^2 on random axes")


def _pct(rate) -> str:
    return "n/a" if rate is None else f"{100 * rate:.0f} %"


def _fmt(value, missing: str = "n/a") -> str:
    return missing if value is None else f"{value:.3g}"


def _ci(entry: dict) -> str:
    if entry["median"] is None:
        return "n/a"
    low, high = entry["ci95"]
    return f"{entry['median']:+.3g} [{low:+.3g}, {high:+.3g}]"


def _plot_cdf(campaign: Campaign, rows: list[dict], path: Path) -> None:
    """Empirical CDFs per cell of the METRICS (a run that never reached 1 % keeps its CDF below 1)."""
    try:
        import matplotlib
    except ImportError:
        raise MissingDependency("the campaign's plot needs matplotlib: pip install 'spacecl[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), constrained_layout=True)
    axes.flat[-1].set_visible(False)
    for ax, (metric, label) in zip(axes.flat, METRICS.items()):
        for j, levels in enumerate(campaign.cells()):
            group = _cell_rows(campaign, rows, levels)
            values = np.sort([r[metric] for r in group if r["status"] == "ok" and r[metric] is not None])
            if group and values.size:
                ax.step(values, np.arange(1, values.size + 1) / len(group), where="post", color=f"C{j}",
                        linestyle=("-", "--", ":", "-.")[j % 4], label=_label(campaign, levels))
        positive = metric in ("error_final_max", "attitude_max_after_10s_deg", "controller_step_us_median")
        ax.set(xlabel=label, ylabel="fraction of runs", ylim=(0, 1.02), xscale="log" if positive else "linear")
        ax.grid(alpha=0.3, which="both")
    if axes.flat[1].get_legend_handles_labels()[0]:       # final errors: every finished run has one
        axes.flat[1].legend(fontsize=8)
    fig.suptitle(f"{campaign.source}: {campaign.spec.runs} draws, {campaign.base.duration:g} s")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def to_toml(data: dict) -> str:
    """A scenario's plain data (Scenario.to_dict) as TOML: top-level keys, then one table per section; None is
    left out (the key's default)."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        return "[" + ", ".join(value(x) for x in v) + "]"
    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict) and v is not None]
    for name, section in data.items():
        if isinstance(section, dict):
            lines += ["", f"[{name}]"] + [f"{k} = {value(v)}" for k, v in section.items() if v is not None]
    return "\n".join(lines) + "\n"
