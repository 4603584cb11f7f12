"""Multi-run experiments: `spacecl reproduce` (the paper's Section 5 runs, and a report that puts each claim
beside what we measured) and `spacecl compare` (one scenario with the pseudoinverse and with the QP, by the
generated solver and, if asked, by Clarabel).

The runs are the scenario files of scenarios/ (80 % start, 10 % start, no joint feedback, gradient law,
the max-lambda_min stack, a target other than Table 1's). Each run's result and plots go to DIR/<name>/,
the report to DIR/report.md (with relative links to the plots) and DIR/claims.json.

Each run has a twin: the same scenario with its initial estimate multiplied by 1 + TWIN (a change no experiment
could resolve, a few hundred times round-off). A claim is judged on both; where the verdicts differ, the claim
rests on a run that round-off steers (measured: the gradient law's run, where a change of 1e-14 in the initial
estimate or in the plant's arithmetic moves the estimate by 0.6 within 5 s and 1 % from never to 175-186 s), and
the report says so instead of giving one run's verdict.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spacecl.runtime.model import Model
from spacecl.runtime.report import LABELS, comparison, plot_comparison, plot_result
from spacecl.runtime.scenario import Scenario, load_scenario
from spacecl.runtime.results import SimulationResult
from spacecl.runtime.simulation import simulate
from spacecl.paths import SCENARIOS_DIR

LAMBDA_FLOOR = 1e-10   # below this Thetabar is singular to working accuracy (its largest eigenvalues: ~1 to 1e7)
RUNS = ("paper_80pct", "paper_10pct", "paper_no_feedback", "paper_gradient", "paper_max_min_eig", "other_target")
TWIN = 1e-12           # the twin runs' relative change of the initial estimate


@dataclass
class Claim:
    source: str      # where the claim comes from
    claim: str
    measured: str
    holds: bool
    twin_measured: str = ""      # the same measurement on the twin runs
    twin_holds: bool = True


def reproduce(out_dir: str | Path, progress: bool = True, write_series: bool = True,
              duration: float | None = None) -> list[Claim]:
    """Run every scenario of RUNS (for `duration` s instead of the files' when given), write results, plots
    and the report; returns the claims."""
    out = Path(out_dir)
    results, twins = {}, {}
    for name in RUNS:
        scenario = load_scenario(SCENARIOS_DIR / f"{name}.toml")
        if duration is not None:
            scenario = scenario.replace(duration=duration)
        model = Model.load(scenario.model)
        if progress:
            print(f"reproduce: {name} and its twin")
        result = simulate(model, scenario, progress=progress)
        folder = out / name
        result.save(folder, series=write_series)
        plot_result(result, folder, title=name)
        results[name] = result
        twins[name] = simulate(model, scenario.replace(estimator={"initial": scenario.estimator.initial * (1 + TWIN)}))
    claims = [Claim(c.source, c.claim, c.measured, c.holds, twin.measured, twin.holds)
              for c, twin in zip(assess(results), assess(twins))]
    (out / "claims.json").write_text(json.dumps([vars(c) for c in claims], indent=2) + "\n")
    (out / "report.md").write_text(render(results, claims, twins))
    return claims


QP_RUNS = {"generated": ("qp", "qp"), "clarabel": ("qp (clarabel)", "qp-clarabel")}   # solver -> (column, folder)
SOLVER_NAMES = {"generated": "the generated solver, `<model>_controller_qp_step`",
                "clarabel": "Clarabel in Python, runtime/qp.py"}


def compare(scenario: Scenario, out_dir: str | Path, progress: bool = True, label: str = "scenario",
            solvers: tuple[str, ...] = ("generated",)) -> dict:
    """Run `scenario` with prioritization "pinv" and with "qp" by each of `solvers` (controller.qp_solver:
    "generated", "clarabel"; same seed, truth, estimator); write the runs, comparison.md, comparison.json and
    overlay plots into out_dir; returns the comparison data."""
    out = Path(out_dir)
    model = Model.load(scenario.model)
    runs = {"pinv": ("pinv", {"prioritization": "pinv"})}
    runs.update({QP_RUNS[s][0]: (QP_RUNS[s][1], {"prioritization": "qp", "qp_solver": s}) for s in solvers})
    results = {}
    for name, (folder, controller) in runs.items():
        if progress:
            print(f"compare: {name}")
        result = simulate(model, scenario.replace(controller=controller), progress=progress)
        result.save(out / folder)
        plot_result(result, out / folder, title=f"{label} ({name})")
        results[name] = result
    table, data = comparison(results)
    plot_comparison(results, out)
    (out / "comparison.json").write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    plots = "\n".join(f"![{p}]({p}.png)" for p in ("joints_overlay", "rates_overlay", "attitude_overlay",
                                                     "error_overlay"))
    columns = "; ".join(f"`{QP_RUNS[s][0]}`: {SOLVER_NAMES[s]}" for s in solvers)
    (out / "comparison.md").write_text(f"# {label}: pseudoinverse (Eq. 32-33) against the bounded QP\n\n"
                                       f"Same scenario, seed, truth and estimator; {scenario.duration:g} s at dt = "
                                       f"{scenario.dt:g} s. {columns}. Generated by `spacecl compare`.\n\n{table}\n"
                                       f"{_solver_difference(results)}{plots}\n")
    return data


def _solver_difference(results: dict[str, SimulationResult]) -> str:
    """With both QP runs: how far apart their trajectories are (a paragraph), else nothing."""
    if not {"qp", "qp (clarabel)"} <= set(results):
        return ""
    a, b = results["qp"].series, results["qp (clarabel)"].series
    return (f"The two QP solvers, run against each other: joint angles at most "
            f"{np.abs(a['theta'] - b['theta']).max():.1e} rad apart, base attitude deviations "
            f"{np.abs(a['attitude_deg'] - b['attitude_deg']).max():.1e} deg, commands "
            f"{np.nanmax(np.abs(a['ddtheta_cmd'] - b['ddtheta_cmd'])):.1e} rad/s^2. Clarabel stops at its default "
            f"tolerances (about 1e-8 in the command); the closed loop carries such differences on, and amplifies them "
            f"where the identification is chaotic, as in the paper's runs.\n\n")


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
        f"after the first second, fifo stack: min {lam80[0]:.1e}, below {LAMBDA_FLOOR:g} in {lam80[1]} steps "
        f"({lam80[3]} of them with p = 1, Eq. 14 once xi2 <= 0.001); median {lam80[2]:.1e} while p > 1. "
        f"Max-lambda_min stack: min {lam_stack[0]:.1e}, {lam_stack[1]} steps below ({lam_stack[3]} with p = 1), "
        f"median {lam_stack[2]:.1e} while p > 1", lam80[0] > LAMBDA_FLOOR)
    add("Sec. 5, Fig. 7", "Base attitude disturbances below 0.0002 deg most of the time",
        f"below 2e-4 deg {100 * main['base_attitude_frac_below_2e-4deg']:.0f} % of the time, median "
        f"{main['base_attitude_median_deg']:.2e} deg, max {main['base_attitude_max_deg']:.3f} deg "
        f"(after 10 s {_f(main['base_attitude_max_after_10s_deg'], '.3f')} deg)", main["base_attitude_frac_below_2e-4deg"] > 0.5)
    joints = main["joint_abs_max_rad"]
    add("Sec. 4.2, 5, Fig. 8", "Joint motions are restricted to the limited ranges",
        f"max |theta| {max(joints):.2f} rad (joint {int(np.argmax(joints)) + 1}); beyond the model's limits by "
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
        0 < len(converged) < 10 and LABELS[0] in converged)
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


def render(results: dict[str, SimulationResult], claims: list[Claim], twins: dict[str, SimulationResult]) -> str:
    """The Markdown report."""
    first = next(iter(results.values())).scenario
    noisy = not all(r.summary["sensors"]["noise_free"] for r in results.values())
    lines = ["# Section 5 of the paper, reproduced on `paper6dof`", "",
             "Generated by `spacecl reproduce`; every number below comes from the runs in this folder "
             f"({'with' if noisy else 'no'} sensor noise, dt = {first['dt']:g} s, "
             f"{first['duration']:g} s, the scenario files of `scenarios/`).", "",
             f"Each run has a twin, its initial estimate multiplied by 1 + {TWIN:g} (a change no experiment "
             "could resolve); a verdict that differs between the two rests on a run that round-off steers, and "
             "says so.", "",
             "| source | claim | measured | holds |", "|---|---|---|---|"]
    lines += [f"| {c.source} | {_cell(c.claim)} | {_cell(c.measured)} | {verdict(c)} |" for c in claims]
    steered = [c for c in claims if c.holds != c.twin_holds]
    if steered:
        lines += ["", "Steered by round-off, the twins measured:", ""]
        lines += [f"- {c.source}: {_cell(c.twin_measured)}" for c in steered]
    ends = {name: _steered(results[name].summary, twins[name].summary) for name in results}
    if any(ends.values()):
        lines += ["", "Runs whose twin ends elsewhere (the claims that rest on them are one sample of what round-off "
                  "allows, whatever their verdict): " + "; ".join(f"{name} ({why})" for name, why in ends.items()
                                                                if why) + "."]
    lines += ["", "## Runs", "", "| run | 1 % at | 0.1 % at | error at the end | attitude median (deg) | "
              "below 2e-4 deg | max after 10 s (deg) | max abs joint (rad) | wall (s) | twin: 1 % at | "
              "twin: error at the end | twin: max abs joint (rad) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        s, t = r.summary, twins[name].summary
        lines.append(f"| {name} | {_s(s['t_converge'])} | {_s(s['t_converge_01pct'])} | "
                     f"{s['param_error_final_max']:.2e} | {s['base_attitude_median_deg']:.2e} | "
                     f"{100 * s['base_attitude_frac_below_2e-4deg']:.0f} % | {_f(s['base_attitude_max_after_10s_deg'], '.4f')} | "
                     f"{max(s['joint_abs_max_rad']):.2f} | {s['wall_time_s']:.1f} | {_s(t['t_converge'])} | "
                     f"{t['param_error_final_max']:.2e} | {max(t['joint_abs_max_rad']):.2f} |")
    for name in results:
        lines += ["", f"## {name}", ""]
        lines += [f"![{plot}]({name}/{plot}.png)" for plot in
                  ("parameter_errors", "parameters", "auxiliary", "lambda_min", "base_attitude", "joints")]
    return "\n".join(lines) + "\n"


def _steered(run: dict, twin: dict) -> str:
    """Why the twin's run ends elsewhere than the run (final largest error beyond 2x apart, 1 % reached more than
    1 s apart or by one of them only, largest joint angle more than 10 % apart), or ''."""
    why = []
    error, other = run["param_error_final_max"], twin["param_error_final_max"]
    if max(error, other) > 2 * min(error, other):
        why.append(f"largest final error {error:.2e} against {other:.2e}")
    t, u = run["t_converge"], twin["t_converge"]
    if (t is None) != (u is None) or (t is not None and abs(t - u) > 1.0):
        why.append(f"1 % at {_s(t)} against {_s(u)}")
    joint, twin_joint = max(run["joint_abs_max_rad"]), max(twin["joint_abs_max_rad"])
    if abs(joint - twin_joint) > 0.1 * max(joint, twin_joint):
        why.append(f"max |theta| {joint:.2f} rad against {twin_joint:.2f} rad")
    return ", ".join(why)


def verdict(claim: Claim, yes: str = "yes", no: str = "**no**") -> str:
    """The claim's verdict in these words, with the twin's when it differs (then steered by round-off)."""
    def word(holds: bool) -> str:
        return yes if holds else no
    if claim.holds == claim.twin_holds:
        return word(claim.holds)
    return f"{word(claim.holds)}; {word(claim.twin_holds)} in the twin: steered by round-off"


def _cell(text: str) -> str:
    """Text for a Markdown table cell (a bare | would end the cell)."""
    return text.replace("|", "\\|")


def _f(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _s(t) -> str:
    return "never" if t is None else f"{t:.1f} s"


def _aux_range(result: SimulationResult) -> tuple[float, float]:
    values = np.abs(result.series["h_bar"][_after_first_second(result)])
    return float(np.nanmin(values)), float(np.nanmax(values))


def _after_first_second(result: SimulationResult) -> np.ndarray:
    """Rows after the first second (after the first half of a shorter run), without the final row."""
    t = result.series["t"]
    return np.flatnonzero(t >= min(1.0, t[-1] / 2))[:-1]


def _lambda_stats(result: SimulationResult) -> tuple[float, int, float, int]:
    """After the first second: min lambda_min(Thetabar), steps below LAMBDA_FLOOR, median while p > 1, and
    how many of the steps below had p = 1."""
    rows = _after_first_second(result)
    lam, p = result.series["lambda_min"][rows], result.series["p_used"][rows]
    low = lam < LAMBDA_FLOOR
    median = float(np.median(lam[p > 1])) if np.any(p > 1) else float("nan")
    return float(np.min(lam)), int(low.sum()), median, int(np.sum(low & (p == 1)))
