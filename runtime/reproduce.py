"""`spacecl reproduce`: the paper's Section 5 runs, and a report that puts each claim beside what we measured.

The runs are the scenario files of scenarios/ (80 % start, 10 % start, no joint feedback, gradient law,
the max-lambda_min stack, a target other than Table 1's). Each run's result and plots go to DIR/<name>/,
the report to DIR/report.md (with relative links to the plots) and DIR/claims.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.model import Model
from runtime.report import LABELS, plot_result
from runtime.scenario import load_scenario
from runtime.simulation import SimulationResult, simulate

SCENARIOS_DIR = Path(__file__).resolve().parents[1] / "scenarios"
LAMBDA_FLOOR = 1e-10   # below this, Thetabar (eigenvalues up to ~10) is singular to working accuracy
RUNS = ("paper_80pct", "paper_10pct", "paper_no_feedback", "paper_gradient", "paper_max_min_eig", "other_target")


@dataclass
class Claim:
    source: str      # where the claim comes from
    claim: str
    measured: str
    holds: bool


def reproduce(out_dir: str | Path, progress: bool = True, write_series: bool = True,
              duration: float | None = None) -> list[Claim]:
    """Run every scenario of RUNS (for `duration` s instead of the files' when given), write results, plots
    and the report; returns the claims."""
    out = Path(out_dir)
    results = {}
    for name in RUNS:
        scenario = load_scenario(SCENARIOS_DIR / f"{name}.toml")
        if duration is not None:
            scenario = scenario.replace(duration=duration)
        model = Model.load(scenario.model)
        if progress:
            print(f"reproduce: {name}")
        result = simulate(model, scenario, progress=progress)
        folder = out / name
        result.save(folder, series=write_series)
        plot_result(result, folder, title=name)
        results[name] = result
    claims = assess(results)
    (out / "claims.json").write_text(json.dumps([vars(c) for c in claims], indent=2) + "\n")
    (out / "report.md").write_text(render(results, claims))
    return claims


def assess(results: dict[str, SimulationResult]) -> list[Claim]:
    """Each claim of Section 5 (and the project's own targets) against the measured summaries."""
    claims = []
    main = results["paper_80pct"].summary
    end = f"{results['paper_80pct'].scenario['duration']:g} s"

    def add(source, claim, measured, holds):
        claims.append(Claim(source, claim, measured, bool(holds)))

    t = main["t_converge"]
    add("Sec. 5, Figs. 2-4", "From 80 %, every parameter converges to its true value after about 100 s",
        f"every error below 1 % from t = {_s(t)}, below 0.1 % from {_s(main['t_converge_01pct'])}; "
        f"largest error at {end} {main['param_error_final_max']:.2e}", t is not None and t <= 100)
    aux = _aux_range(results["paper_80pct"])
    add("Sec. 5, Fig. 5", "The auxiliary parameters all have magnitudes between 0 and 1",
        f"|h_bar| spans {aux[0]:.2g} .. {aux[1]:.2g} after the first second", aux[1] <= 1.0)
    lam80, lam_stack = _lambda_stats(results["paper_80pct"]), _lambda_stats(results["paper_max_min_eig"])
    add("Sec. 5, Fig. 6", "lambda_min(Theta) is always above 0: Condition 1 always holds",
        f"after the first second, fifo stack: min {lam80[0]:.1e}, below {LAMBDA_FLOOR:g} in {lam80[1]} steps, all "
        f"with p = 1 (Eq. 14 once xi2 <= 0.001); median {lam80[2]:.1e} while p > 1. Max-lambda_min stack: min "
        f"{lam_stack[0]:.1e}, {lam_stack[1]} steps below, median {lam_stack[2]:.1e} while p > 1",
        lam80[0] > LAMBDA_FLOOR)
    add("Sec. 5, Fig. 7", "Base attitude disturbances below 0.0002 deg most of the time",
        f"below 2e-4 deg {100 * main['base_attitude_frac_below_2e-4deg']:.0f} % of the time, median "
        f"{main['base_attitude_median_deg']:.2e} deg, max {main['base_attitude_max_deg']:.3f} deg "
        f"(after 10 s {_f(main['base_attitude_max_after_10s_deg'], '.3f')} deg)", main["base_attitude_frac_below_2e-4deg"] > 0.5)
    joints = main["joint_abs_max_rad"]
    add("Sec. 4.2, 5, Fig. 8", "Joint motions are restricted to the limited ranges",
        f"max |theta| {max(joints):.2f} rad (joint {int(np.argmax(joints)) + 1}); beyond MODEL.md's limits by "
        f"{main['joint_limit_violation_max_rad']:.2f} rad in position, {main['joint_rate_violation_max']:.2f} rad/s in "
        f"rate, {main['joint_accel_violation_max']:.2f} rad/s^2 in acceleration",
        main["joint_limit_violation_max_rad"] <= 1e-4)
    drift = results["paper_no_feedback"].summary
    add("Sec. 5, Fig. 9", "Without joint feedback some joints drift far (joint 6 almost 20 rad)",
        f"max |theta| {max(drift['joint_abs_max_rad']):.1f} rad (joint "
        f"{int(np.argmax(drift['joint_abs_max_rad'])) + 1})", max(drift["joint_abs_max_rad"]) > 5.0)
    add("Sec. 5, Fig. 10", "Without joint feedback the parameters still converge (Condition 1 without PE)",
        f"below 1 % from t = {_s(drift['t_converge'])}, largest error at {end} {drift['param_error_final_max']:.2e}",
        drift["t_converge"] is not None)
    low = results["paper_10pct"].summary
    add("Sec. 5, Fig. 11", "From 10 %, every parameter converges (global convergence)",
        f"below 1 % from t = {_s(low['t_converge'])}, largest error at {end} {low['param_error_final_max']:.2e}",
        low["t_converge"] is not None and low["t_converge"] <= 100)
    grad = results["paper_gradient"].summary
    converged = [LABELS[j] for j, e in enumerate(grad["param_error_final"]) if e < 0.01]
    add("Sec. 5, Fig. 12", "Instantaneous data only: by 200 s only some parameters (the mass) have converged",
        f"below 1 % at {end}: {', '.join(converged) or 'none'}; largest error {grad['param_error_final_max']:.2e} "
        f"({grad['param_error_final_max'] / max(main['param_error_final_max'], 1e-300):.0f}x concurrent learning's)",
        0 < len(converged) < 10)
    add("Sec. 6 (1)", "Concurrent learning converges faster than the gradient law",
        f"1 %: {_s(t)} against {_s(grad['t_converge'])} (gradient)",
        t is not None and (grad["t_converge"] is None or t <= grad["t_converge"] / 2))
    stack = results["paper_max_min_eig"].summary
    add("project", "The max-lambda_min stack reaches 1 % within 20 s",
        f"below 1 % from t = {_s(stack['t_converge'])}, largest error at {end} {stack['param_error_final_max']:.2e}",
        stack["t_converge"] is not None and stack["t_converge"] <= 20)
    other = results["other_target"].summary
    add("project", "A target other than Table 1's (80 kg, 50 % start) is identified as well",
        f"below 1 % from t = {_s(other['t_converge'])}, largest error at {end} {other['param_error_final_max']:.2e}",
        other["t_converge"] is not None)
    return claims


def render(results: dict[str, SimulationResult], claims: list[Claim]) -> str:
    """The Markdown report."""
    duration = next(iter(results.values())).scenario["duration"]
    lines = ["# Section 5 of the paper, reproduced on `paper6dof`", "",
             "Generated by `spacecl reproduce`; every number below comes from the runs in this folder "
             f"(noise-free, dt = 0.01 s, {duration:g} s, the scenario files of `scenarios/`).", "",
             "| source | claim | measured | holds |", "|---|---|---|---|"]
    lines += [f"| {c.source} | {c.claim} | {c.measured} | {'yes' if c.holds else '**no**'} |" for c in claims]
    lines += ["", "## Runs", "", "| run | 1 % at | 0.1 % at | error at the end | attitude median (deg) | "
              "below 2e-4 deg | max after 10 s (deg) | max abs joint (rad) | wall (s) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        s = r.summary
        lines.append(f"| {name} | {_s(s['t_converge'])} | {_s(s['t_converge_01pct'])} | "
                     f"{s['param_error_final_max']:.2e} | {s['base_attitude_median_deg']:.2e} | "
                     f"{100 * s['base_attitude_frac_below_2e-4deg']:.0f} % | {_f(s['base_attitude_max_after_10s_deg'], '.4f')} | "
                     f"{max(s['joint_abs_max_rad']):.2f} | {s['wall_time_s']:.1f} |")
    for name in results:
        lines += ["", f"## {name}", ""]
        lines += [f"![{plot}]({name}/{plot}.png)" for plot in
                  ("parameter_errors", "parameters", "auxiliary", "lambda_min", "base_attitude", "joints")]
    return "\n".join(lines) + "\n"


def _f(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _s(t) -> str:
    return "never" if t is None else f"{t:.1f} s"


def _aux_range(result: SimulationResult) -> tuple[float, float]:
    after = result.series["t"] >= 1.0
    values = np.abs(result.series["h_bar"][after])
    return float(np.nanmin(values)), float(np.nanmax(values))


def _lambda_stats(result: SimulationResult) -> tuple[float, int, float]:
    """After the first second: min lambda_min(Thetabar), steps below LAMBDA_FLOOR, median while p > 1."""
    keep = result.series["t"] >= 1.0
    lam, p = result.series["lambda_min"][keep][:-1], result.series["p_used"][keep][:-1]
    return float(np.min(lam)), int(np.sum(lam < LAMBDA_FLOOR)), float(np.median(lam[p > 1]))
