"""An excitation designed for the arm: the Fourier coefficients of the joint reference (codegen.control.
fourier_series, added to Eq. 30's sinusoids) that make the target's parameters best known from the data of a run.

The criterion is the largest relative Cramer-Rao sigma, max_j h_crlb_sigma_j / scale_j (runtime/crlb.py; the
scales of parameter_scale, those `identified` measures against), of a predicted run: the scenario's closed loop
over `window` s (the generated steps, the C loop) with the target at the prior mean (initial x truth: what is
known before the capture's data), its sensors, seed, drive and prioritization. It is the minimax (E-type)
criterion in the scaled parameters: the aim is that every parameter reaches its 1 % soon. CMA-ES (the `cma`
package: a derivative-free optimiser, for a criterion with kinks that only a closed-loop run evaluates) minimises
it over the coefficients of `terms` harmonics per joint. Each candidate joint's series is scaled down, where
needed, to REFERENCE_SHARE of its room between theta_home and each position limit, of its rate and of its
acceleration limit (`series_extent`). A predicted run that passes a true limit (position, rate, acceleration,
effort), turns the base beyond the attitude bound after 10 s, makes the QP relax its attitude task (slack beyond
SLACK_BOUND) or stops is penalised by PENALTY plus its excess, each relative to its bound: an excitation that
costs the base its attitude is no design.

    design(model, scenario, window=40, period=window/2, terms=2, evaluations=800) -> Design
    write_design(source, target, design)      the scenario file with [controller] amplitude = 0, period, fourier_*
"""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

from spacecl.codegen.layout import FOURIER_TERMS
from spacecl.runtime.controller import REFERENCE_SHARE, series_extent
from spacecl.runtime.model import Model
from spacecl.runtime.scenario import Scenario, joint_poses, load_scenario, truth_parameters
from spacecl.runtime.run_summary import parameter_scale
from spacecl.runtime.simulation import simulate
from spacecl.errors import InputWarning, ScenarioError, SimulationDiverged

START_AMPLITUDE = 0.5   # rad: the start's amplitude on every joint
START_STEP = 0.1        # rad: CMA-ES's initial step (the closed loop's criterion is rugged: larger steps, tried at
                        # 0.3 and from amplitudes of 1 rad, found nothing better than the start in 600 runs)
SLACK_BOUND = 1e-6      # N m: the QP's attitude-task slack beyond which the reference asks what the base cannot give
COMMENT = "# excitation by `spacecl excite`"    # how write_design's comments begin (": predicted" ones replaced on
                                                # a rewrite, ": replaced" ones, the reference it replaced, kept)
PENALTY = 10.0          # added to the criterion's log10 for a predicted run that passes a true limit or stops
SPREAD = 1.5            # verification_scenarios: the targets h0, h0 x SPREAD, h0 / SPREAD a design must keep its bounds with
SPREAD_RANGE = (1.0, 10.0)
VERIFIED = 16           # the best designs over the window kept, the first of them within every bound over the whole
                        # duration chosen (a reference periodic over the window drifts in the null space: the
                        # Panda's best over 40 s turned the base 0.054 deg and made the QP relax its attitude task
                        # at 91 s)
PASSED = ("position limit", "rate limit", "acceleration limit", "effort limit", "attitude bound",
          "QP attitude task")
EXCESS_KEYS = ("joint_limit_violation_max_rad", "joint_rate_violation_max", "joint_accel_violation_max",
               "joint_effort_violation_max_nm")


class Design(NamedTuple):
    """A designed excitation and what it was designed against."""

    fourier_sin: np.ndarray     # n x terms, rad
    fourier_cos: np.ndarray
    period: float               # s: the series' base period
    window: float               # s: the predicted run's length
    result: Evaluation          # the predicted run with the design
    before: Evaluation          # the same with the scenario's own reference
    evaluations: int            # predicted runs
    whole: Evaluation           # the worst of the design's verification_scenarios (no excess)


def target_at(scenario: Scenario, model: Model, s: float) -> Scenario:
    """`scenario` with the target at h0 x s, h0 = initial x truth the prior mean, and the estimate starting at h0
    (initial = 1 / s)."""
    h = s * scenario.estimator.initial * truth_parameters(scenario, model.h_true)
    truth = {"mass": 1.0 / h[0], "com": list(h[1:4]), "inertia": list(h[4:10])}
    return scenario.replace(truth=truth, estimator={"initial": 1.0 / s})


def prior_scenario(scenario: Scenario, model: Model, window: float) -> Scenario:
    """The predicted run: `scenario` over `window` s with the target at the prior mean h0 = initial x truth, so that
    the estimator starts at the truth and the loop moves as it would with the prior's model."""
    steps = max(1, round(window / scenario.dt))
    return target_at(scenario, model, 1.0).replace(duration=steps * scenario.dt)


class Evaluation(NamedTuple):
    """A predicted run judged: its largest relative Cramer-Rao sigma and what it passes (0: nothing)."""

    sigma: float                # max_j h_crlb_sigma_j / scale_j at the window's end (inf: not finished)
    excess: float               # the true limits' excesses, the attitude's and the slack's beyond their bounds,
                                # each relative to its bound, summed
    passed: tuple = ()          # what was passed: names of PASSED

    @property
    def objective(self) -> float:
        """log10(sigma), plus PENALTY and the excess (at most 1e3) where anything was passed."""
        return math.log10(self.sigma) + (PENALTY + min(self.excess, 1e3) if self.excess > 0 else 0.0)


def evaluate(model: Model, predicted: Scenario, attitude_bound: float = math.inf, slack: bool = True) -> Evaluation:
    """The predicted run's Evaluation: it passes a true limit (position, rate, acceleration, effort), turns the base
    beyond attitude_bound (deg) after its first 10 s (the estimate's transient), makes the QP relax its attitude
    task (slack beyond SLACK_BOUND; with `slack`: a verification run's estimate starts off the truth, and the QP
    relaxes the task while it is) or does not finish."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InputWarning)
            summary = simulate(model, predicted).summary
    except SimulationDiverged:
        return Evaluation(math.inf, math.inf, ("the run (diverged)",))
    sigma = summary.get("h_crlb_sigma")
    if summary.get("stopped") or sigma is None:
        return Evaluation(math.inf, math.inf, (f"the run ({summary.get('stopped') or 'no Cramer-Rao bound'})",))
    h0 = truth_parameters(predicted, model.h_true)          # the prior mean: the predicted run's truth
    worst = float(np.max(np.asarray(sigma) / np.abs(parameter_scale(h0))))
    lim = model.limits
    span = lim.upper - lim.lower
    scales = (np.max(span, initial=1.0, where=np.isfinite(span)), np.max(lim.rate), np.max(lim.acceleration),
              np.max(lim.effort, initial=1.0, where=np.isfinite(lim.effort)))
    attitude = summary["base_attitude_max_after_10s_deg"]           # None for a run of 10 s or less
    attitude = summary["base_attitude_max_deg"] if attitude is None else attitude
    shares = [float(summary.get(k) or 0.0) / s for k, s in zip(EXCESS_KEYS, scales)]
    shares += [max(attitude / attitude_bound - 1.0, 0.0),
               max(float(summary.get("qp_slack_max") or 0.0) / SLACK_BOUND - 1.0, 0.0) if slack else 0.0]
    return Evaluation(worst, sum(shares), tuple(name for name, share in zip(PASSED, shares) if share > 0))


class _Space:
    """The design variables z (n x 2 terms) and the coefficients they stand for, each joint's series scaled into
    REFERENCE_SHARE of its limits (`series_extent`)."""

    def __init__(self, model: Model, scenario: Scenario, period: float, terms: int, attitude_bound: float):
        lim, self.n, self.terms, self.period = model.limits, model.n, terms, period
        self.attitude_bound = attitude_bound
        home, _ = joint_poses(scenario, lim.lower, lim.upper)
        room = np.minimum(lim.upper - home, home - lim.lower)
        self.limits = REFERENCE_SHARE * np.vstack([room, lim.rate, lim.acceleration])     # 3 x n

    def coefficients(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = np.reshape(z, (self.n, 2, self.terms))
        a, b = np.zeros((self.n, FOURIER_TERMS)), np.zeros((self.n, FOURIER_TERMS))
        a[:, :self.terms], b[:, :self.terms] = z[:, 0], z[:, 1]
        extent = np.vstack(series_extent(a, b, self.period))
        ratio = np.max(extent / self.limits, axis=0)
        shrink = np.where(ratio > 1.0, 1.0 / np.maximum(ratio, 1e-300), 1.0)[:, None]
        return a * shrink, b * shrink

    def start(self) -> np.ndarray:
        """Every joint on the first harmonic alone, a sine of START_AMPLITUDE rad (or less, at its limits)."""
        z = np.zeros((self.n, 2, self.terms))
        z[:, 0, 0] = START_AMPLITUDE
        return z.ravel()


def _with(scenario: Scenario, a: np.ndarray, b: np.ndarray, period: float) -> Scenario:
    return scenario.replace(controller={"amplitude": 0.0, "period": period, "fourier_sin": a.tolist(),
                                        "fourier_cos": b.tolist()})


def design(model: Model, scenario: Scenario, window: float = 40.0, period: float | None = None, terms: int = 2,
           evaluations: int = 800, attitude_bound: float = 0.01, spread: float = SPREAD, seed: int = 0,
           workers: int | None = None, progress: bool = False) -> Design:
    """The Fourier coefficients that minimise the criterion (module docstring) over a predicted run of `window` s,
    with the base within attitude_bound deg: the series' base period `period` (default: half the window, so that
    the predicted run holds the blend from the capture pose and then whole periods), `terms` harmonics per joint,
    at most `evaluations` predicted runs of CMA-ES from `_Space.start`, in `workers` processes (default: the
    CPUs). Of the VERIFIED best designs over the window (the start competes with the search's) within every bound
    there, the first whose verification_scenarios (the whole duration, targets about the prior mean) keep the true
    limits and the attitude bound is chosen; DesignFailed when none does. CMA-ES stops after a whole generation: the search's runs may pass
    `evaluations` by up to a population."""
    import cma
    if not 1 <= terms <= FOURIER_TERMS:
        raise ScenarioError(f"excite: terms must be 1..{FOURIER_TERMS}, got {terms}")
    if not SPREAD_RANGE[0] <= spread <= SPREAD_RANGE[1]:
        raise ScenarioError(f"excite: spread must be {SPREAD_RANGE[0]:g}..{SPREAD_RANGE[1]:g}, got {spread:g}")
    period = float(window / 2.0 if period is None else period)
    predicted = prior_scenario(scenario, model, window)
    space = _Space(model, predicted, period, terms, attitude_bound)
    before = evaluate(model, predicted, attitude_bound)
    start = space.start()
    options = {"seed": seed + 1, "maxfevals": evaluations, "verbose": -9, "bounds": [-2 * math.pi, 2 * math.pi]}
    es = cma.CMAEvolutionStrategy(start, START_STEP, options)
    bar = _bar(evaluations, progress)
    with _evaluator(model, predicted, space, workers or os.cpu_count() or 1) as judge:
        ranked = [(judge([start])[0], 0, start)]           # (evaluation, order, z), the best VERIFIED kept
        while not es.stop():
            candidates = es.ask()
            results = judge(candidates)
            es.tell(candidates, [r.objective for r in results])
            order = es.countevals
            ranked = sorted(ranked + [(r, order + i, z) for i, (r, z) in enumerate(zip(results, candidates))],
                            key=lambda entry: (entry[0].objective, entry[1]))[:VERIFIED]
            if bar is not None:
                bar.update(len(candidates))
                bar.set_postfix(best=f"{ranked[0][0].sigma:.3g}")
        if bar is not None:
            bar.close()
        ranked = [entry for entry in ranked if entry[0].excess == 0] or ranked[:1]    # within the window's bounds
        checks = judge_whole(model, [space.coefficients(z) for _, _, z in ranked],
                             verification_scenarios(scenario, model, spread), space, judge.runs)
    chosen = next((i for i, check in enumerate(checks) if check.excess == 0 and ranked[i][0].excess == 0), None)
    if chosen is None:
        raise DesignFailed(f"excite: none of the {len(ranked)} best designs over {window:g} s keeps every bound over "
                           f"the scenario's {scenario.duration:g} s with the targets h0 and h0 x {spread:g}^+-1 (the least excess: "
                           f"{min(c.excess for c in checks):.3g}, passing the "
                           f"{', '.join(min(checks, key=lambda c: c.excess).passed)}); try a larger --attitude-bound "
                           f"or a smaller --spread")
    a, b = space.coefficients(ranked[chosen][2])
    return Design(a[:, :terms], b[:, :terms], period, window, ranked[chosen][0], before,
                  int(es.result.evaluations) + 1, checks[chosen])



_JOB = None      # (model, predicted, space) of the design a worker process evaluates for (set before the fork)


def _value(z: np.ndarray) -> Evaluation:
    model, predicted, space = _JOB
    a, b = space.coefficients(z)
    return evaluate(model, _with(predicted, a, b, space.period), space.attitude_bound)


class DesignFailed(ScenarioError):
    """No design keeps every bound over the scenario's duration."""


def verification_scenarios(scenario: Scenario, model: Model, spread: float = SPREAD) -> list[Scenario]:
    """The runs a design must keep every bound in: the scenario's whole duration with the estimate starting at the
    prior mean h0 and the target at h0, h0 x spread and h0 / spread (a truth the prior misjudges, as the initial
    estimate's factor does; spread = 1: the prior mean alone)."""
    return [target_at(scenario, model, s) for s in dict.fromkeys((1.0, spread, 1.0 / spread))]


def judge_whole(model: Model, coefficients: list, runs: list[Scenario], space: "_Space", judge_runs
                ) -> list[Evaluation]:
    """For designs (a, b), in order, the worst Evaluation of their `runs` (verification_scenarios), each design
    until the first within every bound in all of them (the rest: not judged, inf)."""
    out = []
    for a, b in coefficients:
        results = judge_runs([_with(run, a, b, space.period) for run in runs])
        out.append(Evaluation(max(r.sigma for r in results), sum(r.excess for r in results),
                              tuple(dict.fromkeys(name for r in results for name in r.passed))))
        if out[-1].excess == 0:
            break
    return out + [Evaluation(math.inf, math.inf, ("not run",))] * (len(coefficients) - len(out))


def _run_value(run: Scenario) -> Evaluation:
    """A verification run: its true limits and its base attitude after 10 s are judged, not the QP's slack (what
    the slack costs is the attitude; the search's window already keeps the task unrelaxed at the prior)."""
    model, _, space = _JOB
    return evaluate(model, run, space.attitude_bound, slack=False)


@contextmanager
def _evaluator(model: Model, predicted: Scenario, space: "_Space", workers: int):
    """A function that maps candidates to their Evaluation: in this process, or in `workers` forked ones."""
    global _JOB
    _JOB = (model, predicted, space)
    if workers <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        yield _Judge(lambda candidates: [_value(z) for z in candidates],
                     lambda runs: [_run_value(run) for run in runs])
        return
    with multiprocessing.get_context("fork").Pool(workers, initializer=_worker_signals) as pool:
        yield _Judge(lambda candidates: pool.map(_value, candidates), lambda runs: pool.map(_run_value, runs))


def _worker_signals() -> None:
    """A worker leaves Ctrl-C to the parent and ends quietly on the SIGTERM of the pool's close (the command line's
    SIGTERM handler, inherited by the fork, would print a traceback from every worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class _Judge(NamedTuple):
    """Evaluations of candidates z (`__call__`) and of whole scenarios (`runs`), here or in worker processes."""

    candidates: object
    runs: object

    def __call__(self, candidates):
        return self.candidates(candidates)


def _bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit="run", desc="excite", leave=False, disable=None)


def write_design(source: str | Path, target: str | Path, design: Design) -> None:
    """The scenario file `source` written to `target` (comments and layout kept: tomlkit) with the design in its
    [controller]: amplitude = 0, period, fourier_sin, fourier_cos, and a comment saying what it was designed for.
    The result is read back (load_scenario) before it replaces `target`."""
    import tomlkit
    source, target = Path(source), Path(target)
    lines = source.read_text(encoding="utf-8-sig").splitlines(keepends=True)
    document = tomlkit.parse("".join(line for line in lines if not line.lstrip().startswith(COMMENT + ": predicted")))
    table = document.get("controller")
    if table is None:
        table = tomlkit.table()
        document["controller"] = table
    replaced = []
    for name in ("amplitude", "harmonics", "period", "fourier_sin", "fourier_cos"):
        if name in table:
            replaced.append(f"{name} = {' '.join(tomlkit.dumps({name: table[name]}).split())[len(name) + 3:]}")
            del table[name]
    table.add(tomlkit.comment(
        f"{COMMENT[2:]}: predicted over {design.window:g} s at the prior, largest relative Cramer-Rao sigma "
        f"{design.result.sigma:.3g} ({design.before.sigma:.3g} with the reference it replaced)"))
    for entry in replaced if not any("fourier" in r for r in replaced) else ():
        table.add(tomlkit.comment(f"{COMMENT[2:]}: replaced {entry}"))
    table["amplitude"] = 0.0
    table["period"] = design.period
    for name, values in (("fourier_sin", design.fourier_sin), ("fourier_cos", design.fourier_cos)):
        rows = tomlkit.array()
        for row in values:
            rows.append([float(f"{v:.6g}") for v in row])
        rows.multiline(True)
        table[name] = rows
    text = tomlkit.dumps(document)
    partial = target.with_name(target.stem + ".partial.toml")
    partial.write_text(text, encoding="utf-8")
    try:
        load_scenario(partial)
    except Exception:
        partial.unlink()
        raise
    partial.replace(target)
