"""`spacecl`: one command line for the toolchain; each subcommand is a thin wrapper around a library call."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
import warnings
from pathlib import Path

from spacecl.codegen import command as codegen_command
from spacecl.errors import InputWarning, SpaceclError

DESCRIPTION = """\
spacecl: identification and reactionless control of a space manipulator after it captured an unknown
object. Model files (codegen/models/*.toml) become symbolic free-floating dynamics (CasADi), then
standalone C in generated/<model>/, which the Python runtime compiles and calls.

typical use:
  spacecl codegen              regenerate generated/ from every model file
  spacecl codegen --check      fail (exit 1) if generated/ is stale, naming the file
  spacecl build                compile the generated C into the cache and print the library path
  spacecl simulate scenarios/paper_80pct.toml --out out/paper   one closed-loop run, results and plots
  spacecl reproduce --out out/reproduce                          the paper's Section 5 runs and a report
  spacecl compare scenarios/paper_80pct.toml --out out/compare   pseudoinverse against bounded QP
                               (--solvers generated clarabel: the QP by both solvers)
  spacecl noise-study --out out/noise                            identification per sensor level (long)
  spacecl campaign campaigns/pinv_vs_qp.toml --out out/campaign  Monte Carlo over drawn targets (resumable)
  spacecl excite scenarios/ur5.toml --out scenarios/ur5_excited.toml   an excitation designed for the arm
  spacecl keys                 every key of the input files: type, unit, range, default
"""


_HELD = []     # the output folders' locks this command holds (runtime.preflight.lock_output), released at its end


def _output(out: Path) -> None:
    """--out checked (runtime.preflight.check_output) and locked for this command: a second run into it while
    this one writes is refused."""
    from spacecl.runtime.preflight import check_output, lock_output
    check_output(out)
    _HELD.append(lock_output(out))


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return 2
    previous = signal.signal(signal.SIGTERM, _terminated)     # SIGTERM stops a run as Ctrl-C does
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning(args.command, warnings.showwarning)
            return args.run(args)
    except SpaceclError as err:
        print(f"spacecl {args.command}: error: {err}", file=sys.stderr)
        return INTERRUPTED if isinstance(err, KeyboardInterrupt) else 1
    except KeyboardInterrupt:
        print(f"spacecl {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)
        while _HELD:
            handle = _HELD.pop()
            if handle is not None:       # the lock file goes with the command (an output folder keeps the results)
                Path(handle.name).unlink(missing_ok=True)
                handle.close()


INTERRUPTED = 130     # the shell's exit status of a command stopped by SIGINT


def _show_warning(command: str, default):
    """warnings.showwarning printing an InputWarning (a suspicious input file) as one line, others as before."""
    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, InputWarning):
            print(f"spacecl {command}: warning: {message}", file=sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)
    return show


def _terminated(signum, frame):
    raise KeyboardInterrupt


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("spacecl")
    except PackageNotFoundError:        # run from a checkout that was not installed
        return "(not installed)"


def _out_path(text: str) -> Path:
    """An --out argument: a path, not empty (Path('') is the working folder, which a run would fill)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path; name the output folder (e.g. out/run)")
    return Path(text)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spacecl", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"spacecl {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    gen = sub.add_parser("codegen", help="generate (or --check) the C of model files into generated/",
                         description="Build each model's symbolic dynamics with CasADi and write generated/<model>/: "
                                     "C source, header, manifest.json and README.md.")
    codegen_command.add_arguments(gen)
    gen.set_defaults(run=codegen_command.run)

    build = sub.add_parser("build", help="compile generated C into the build cache",
                           description="Compile the C of generated/<model>/ (its translation units, in parallel) into "
                                       "a shared library in the cache ($SPACECL_CACHE, default ~/.cache/spacecl) "
                                       "and print its path.")
    build.add_argument("models", nargs="*", metavar="MODEL", help="model names (default: every generated model)")
    build.add_argument("--generated", type=Path, default=None, metavar="DIR", help="generated folder (default: generated/)")
    build.set_defaults(run=_build)

    sim = sub.add_parser("simulate", help="run one scenario: summary, time series and plots",
                         description="Run the closed loop of a scenario file (every key: docs/inputs.md) "
                                     "and write DIR/summary.json, the time series as DIR/series/part-*.parquet (streamed "
                                     "while the run goes: its memory does not grow with the duration; one table "
                                     "to pandas, polars or DuckDB, units in the schema), and PNG plots.")
    sim.add_argument("scenario", type=Path, metavar="SCENARIO.toml")
    sim.add_argument("--out", type=_out_path, required=True, metavar="DIR", help="output folder (created)")
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.add_argument("--every", type=int, default=1, metavar="N",
                     help="keep every N-th step of the time series (and the last); the summary counts every step")
    csv = sim.add_mutually_exclusive_group()
    csv.add_argument("--csv", action="store_true",
                     help="also write the time series as DIR/series.csv ('name [unit]' headers; slower, larger)")
    csv.add_argument("--no-csv", action="store_true", help=argparse.SUPPRESS)   # the default; still accepted
    sim.add_argument("--engine", default="python", choices=("python", "c", "qemu-m7", "qemu-m4f"),
                     help="who runs the loop: python (default; Python reads the scenario, draws the noise and logs, "
                          "the generated steps run in C, by the C loop in this process when it covers the scenario), "
                          "c (the C loop as its own executable on this machine), qemu-m7 / qemu-m4f (cross-built, "
                          "under QEMU: double on mps2-an500, float on mps2-an386; use a short duration). The C loop "
                          "covers scenarios with sensor noise (the same noise sequence) and faults, either "
                          "drive and the generated estimators and QP (the paper's runs among them)")
    sim.add_argument("--stepwise", action="store_true",
                     help="python engine: step the loop in Python, one generated call per step and part, even where "
                          "the C loop covers the scenario (the same numbers, slower; per-step clocks include Python)")
    sim.set_defaults(run=_simulate)

    rep = sub.add_parser("reproduce", help="run the paper's Section 5 set and write a report",
                         description="Run scenarios/paper_80pct, paper_10pct, paper_no_feedback, paper_gradient, "
                                     "paper_max_min_eig and other_target; write each run to DIR/<name>/ and "
                                     "DIR/report.md with every claim of Section 5 beside what was measured "
                                     "(each judged on the run and on a twin whose initial estimate differs by "
                                     "1e-12: a verdict that differs rests on round-off).")
    rep.add_argument("--out", type=_out_path, required=True, metavar="DIR", help="output folder (created)")
    rep.add_argument("--no-series", action="store_true", help="write summaries and plots only (no time series parts)")
    rep.add_argument("--duration", type=float, default=None, metavar="S",
                     help="simulate S seconds instead of the scenarios' 200 (a quick look; the claims need 200)")
    rep.set_defaults(run=_reproduce)

    cmp_ = sub.add_parser("compare", help="run a scenario with the pseudoinverse and with the bounded QP",
                          description="Run SCENARIO with prioritization 'pinv' (Eq. 32-33) and 'qp' (bounded QP) by "
                                      "each solver of --solvers, same seed, truth and estimator; write DIR/pinv/, "
                                      "DIR/qp/ (generated solver), DIR/qp-clarabel/, DIR/comparison.md, "
                                      "DIR/comparison.json and overlay plots.")
    cmp_.add_argument("scenario", type=Path, metavar="SCENARIO.toml")
    cmp_.add_argument("--out", type=_out_path, required=True, metavar="DIR", help="output folder (created)")
    cmp_.add_argument("--solvers", nargs="+", default=["generated"], choices=["generated", "clarabel"],
                      help="the QP runs: 'generated' (controller_qp_step, the default) and/or 'clarabel' (Python)")
    cmp_.add_argument("--quiet", action="store_true", help="no progress bars")
    cmp_.set_defaults(run=_compare)

    from spacecl.runtime.study import ESTIMATORS, LEVELS, MAIN_ESTIMATORS, MAIN_LEVELS, PRIORITIZATIONS
    noise = sub.add_parser("noise-study", help="identification and attitude per sensor level, estimator and "
                                               "prioritization, over seeds",
                           description="Run the default scenario for every sensor preset, estimator (form/law) "
                                       "and prioritization over SEEDS seeds (a process pool), and write DIR/runs.csv "
                                       "(one row per run), DIR/study.json, DIR/report.md (tables and the issue's "
                                       "thresholds) and DIR/final_error.png. The full study (4 x 4 x 2 x 5 = 160 "
                                       "runs of 200 s) took 3 min on this 2-core machine.")
    noise.add_argument("--out", type=_out_path, required=True, metavar="DIR", help="output folder (created)")
    noise.add_argument("--seeds", type=int, default=5, metavar="N", help="seeds per cell (default 5)")
    noise.add_argument("--duration", type=float, default=200.0, metavar="S", help="seconds per run (default 200)")
    noise.add_argument("--levels", nargs="+", default=list(MAIN_LEVELS), choices=list(LEVELS),
                       help=f"sensor levels (default: {' '.join(MAIN_LEVELS)})")
    noise.add_argument("--estimators", nargs="+", default=list(MAIN_ESTIMATORS), choices=list(ESTIMATORS),
                       help=f"form/law pairs (default: {' '.join(MAIN_ESTIMATORS)})")
    noise.add_argument("--prioritizations", nargs="+", default=list(PRIORITIZATIONS), choices=PRIORITIZATIONS)
    noise.add_argument("--jobs", type=int, default=None, metavar="N", help="worker processes (default: all cores)")
    noise.add_argument("--quiet", action="store_true", help="no progress bar")
    noise.set_defaults(run=_noise_study)

    camp = sub.add_parser("campaign", help="Monte Carlo runs over drawn targets, guesses, sensors, crossed factors",
                          description="Run a campaign file (runtime/campaign_file.py): N draws of target, initial guess, "
                                      "sensors, capture rate and noise seed, each crossed with the factor levels "
                                      "(a process pool, or a Dask cluster with --scheduler). Writes DIR/runs.csv "
                                      "(one row per run, appended as each finishes), DIR/runs/<run>.json, DIR/report.md, DIR/campaign.json, DIR/cdf.png "
                                      "and DIR/replay/<run>.toml for the worst runs. Rerunning skips the runs "
                                      "recorded in DIR (resume after Ctrl-C).")
    camp.add_argument("campaign", type=Path, metavar="CAMPAIGN.toml")
    camp.add_argument("--out", type=_out_path, required=True, metavar="DIR", help="output folder (created; resumed)")
    camp.add_argument("--jobs", type=int, default=None, metavar="N",
                      help="worker processes of the pool or of --scheduler local (default: all cores)")
    camp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                      help="run on the dask.distributed scheduler at ADDRESS (e.g. tcp://host:8786), or `local`: a "
                           "LocalCluster of --jobs workers (needs the extra: pip install 'spacecl[campaign]')")
    camp.add_argument("--runs", type=int, default=None, metavar="N", help="draws instead of the file's `runs`")
    camp.add_argument("--duration", type=float, default=None, metavar="S",
                      help="seconds per run instead of the file's (a quick look)")
    camp.add_argument("--quiet", action="store_true", help="no progress bar")
    camp.set_defaults(run=_campaign)

    exc = sub.add_parser("excite", help="design the joint reference's Fourier series that best identifies the target",
                         description="Design for SCENARIO the Fourier series of the joint reference ([controller] "
                                     "fourier_sin, fourier_cos) whose predicted run (the closed loop at the prior "
                                     "mean, the scenario's sensors, drive and prioritization) gives the smallest "
                                     "largest relative Cramer-Rao sigma, within every true limit, the attitude "
                                     "bound and the QP's attitude task (CMA-ES, docs/excitation.md). Writes the "
                                     "scenario with the design to --out (comments kept) and prints what the design "
                                     "predicts against the reference it replaces.")
    exc.add_argument("scenario", type=Path, metavar="SCENARIO.toml")
    exc.add_argument("--out", type=_out_path, required=True, metavar="FILE.toml",
                     help="the scenario file written with the design (may be SCENARIO itself)")
    exc.add_argument("--window", type=float, default=40.0, metavar="S", help="the predicted run's length (40 s)")
    exc.add_argument("--period", type=float, default=None, metavar="S",
                     help="the series' base period (default: half the window)")
    exc.add_argument("--terms", type=int, default=2, metavar="K", help="harmonics per joint, 1..5 (2)")
    exc.add_argument("--evaluations", type=int, default=800, metavar="N",
                     help="the search's predicted runs (800; CMA-ES ends at a whole generation, up to ~15 more)")
    exc.add_argument("--attitude-bound", type=float, default=0.01, metavar="DEG",
                     help="the predicted run's base attitude bound (0.01 deg)")
    exc.add_argument("--spread", type=float, default=1.5, metavar="S",
                     help="the design must keep its bounds over the whole run with the target at the prior mean h0, "
                          "h0 x S and h0 / S, the estimate starting at h0 (1.5; 1: h0 alone)")
    exc.add_argument("--seed", type=int, default=0, help="CMA-ES's seed (0)")
    exc.add_argument("--jobs", type=int, default=None, metavar="N", help="worker processes (default: the CPUs)")
    exc.add_argument("--quiet", action="store_true", help="no progress bar")
    exc.set_defaults(run=_excite)

    keys = sub.add_parser("keys", help="print every key of the model, scenario and campaign files",
                          description="Print the key reference of docs/inputs.md (every key of the model file, of a "
                                      "model file naming a URDF, of the scenario and campaign files: type, unit, "
                                      "range, default, meaning), made from the schemas in the code.")
    keys.set_defaults(run=_keys)
    return parser


def _keys(args) -> int:
    from spacecl.runtime.inputs import keys_section
    print("\n".join(keys_section()))
    return 0


def _build(args) -> int:
    from spacecl.runtime.library import build_library
    from spacecl.paths import GENERATED_DIR
    generated = args.generated or GENERATED_DIR
    names = args.models or sorted(p.parent.name for p in generated.glob("*/manifest.json"))
    if not names:
        print(f"spacecl build: no generated models in {generated}; run `spacecl codegen`", file=sys.stderr)
        return 1
    for name in names:
        start = time.perf_counter()
        path = build_library(generated / name)
        print(f"{name}: {path} ({time.perf_counter() - start:.1f} s)")
    return 0


def _simulate(args) -> int:
    from spacecl.errors import ScenarioError, SimulationDiverged, SimulationInterrupted
    from spacecl.runtime.model import Model
    from spacecl.runtime.scenario import load_scenario
    from spacecl.runtime.preflight import check_every
    from spacecl.runtime.simulation import simulate
    if args.stepwise and args.engine != "python":
        raise ScenarioError(f"--stepwise: the {args.engine} engine runs the whole loop in C; drop one of the two")
    scenario = load_scenario(args.scenario)
    check_every(args.every)
    _output(args.out)
    model = Model.load(scenario.model)
    try:
        if args.engine == "python":
            result = simulate(model, scenario, progress=not args.quiet, out=args.out, every=args.every,
                              csv=args.csv, stepwise=args.stepwise)
        else:
            from spacecl.runtime.engine import simulate_engine
            result = simulate_engine(model, scenario, args.engine, out=args.out, every=args.every,
                                     csv=args.csv)
    except (SimulationDiverged, SimulationInterrupted) as err:
        if err.result is not None:
            err.result.save(args.out, csv=args.csv, every=args.every)
            print(f"spacecl simulate: what was logged until then is in {args.out}", file=sys.stderr)
        raise
    _save_and_plot(result, args.out, None if args.no_plots else args.scenario.stem, args.quiet, args.csv,
                   args.every)
    s = result.summary
    momentum = f", L error {s['L_error']:.1e} N m s" if s["L_error"] is not None else ""
    print(f"{args.scenario.stem} ({s['estimator']['form']}/{s['estimator']['law']}, sensors "
          f"{s['sensors']['preset']}): 1 % at {_seconds(s['t_converge'])}, error at {scenario.duration:g} s "
          f"{s['param_error_final_max']:.2e}{momentum}, attitude median {s['base_attitude_median_deg']:.2e} deg, "
          f"max |theta| {max(s['joint_abs_max_rad']):.2f} rad, {s['samples_rejected']} samples rejected, "
          f"{s['wall_time_s']:.1f} s; results in {args.out}")
    return 0


PLOT_ROWS = 50_000   # the plots of a longer run read every k-th row of its series


def _save_and_plot(result, out: Path, title: str | None, quiet: bool, csv: bool = False, every: int = 1) -> None:
    """result.save(out), then its plots unless `title` is None, with a progress bar (on a terminal only)."""
    from tqdm import tqdm
    from spacecl.runtime.results import FileSeries, SimulationResult
    with tqdm(total=2 if title is not None else 1, desc="saving", disable=True if quiet else None, leave=False) as bar:
        result.save(out, csv=csv, every=every)
        bar.update()
        if title is not None:
            from spacecl.runtime.report import plot_result
            bar.set_description("plotting")
            every_plotted = -(-FileSeries(out).rows // PLOT_ROWS)
            plot_result(SimulationResult.load(out, every=every_plotted), out, title=title)
            bar.update()


def _reproduce(args) -> int:
    _output(args.out)
    from spacecl.runtime.reproduce import reproduce, verdict
    claims = reproduce(args.out, write_series=not args.no_series, duration=args.duration)
    for claim in claims:
        print(f"[{verdict(claim, 'holds', 'does not hold')}] {claim.claim}: {claim.measured}")
    print(f"report: {args.out / 'report.md'}")
    return 0


def _compare(args) -> int:
    _output(args.out)
    from spacecl.runtime.reproduce import compare
    from spacecl.runtime.scenario import load_scenario
    compare(load_scenario(args.scenario), args.out, progress=not args.quiet, label=args.scenario.stem,
            solvers=tuple(dict.fromkeys(args.solvers)))
    print((args.out / "comparison.md").read_text())
    return 0


def _excite(args) -> int:
    from spacecl.runtime.excitation import design, write_design
    from spacecl.runtime.model import Model
    from spacecl.runtime.scenario import load_scenario
    from spacecl.runtime.excitation import SPREAD_RANGE
    from spacecl.codegen.layout import FOURIER_TERMS
    spans = [args.window] + ([] if args.period is None else [args.period])
    problems = [text for bad, text in (
        (not all(v > 0 and math.isfinite(v) for v in spans), "--window and --period must be positive and finite"),
        (not args.attitude_bound > 0, "--attitude-bound must be positive"),
        (not 1 <= args.terms <= FOURIER_TERMS, f"--terms must be 1..{FOURIER_TERMS}"),
        (not SPREAD_RANGE[0] <= args.spread <= SPREAD_RANGE[1], f"--spread must be {SPREAD_RANGE[0]:g}.."
         f"{SPREAD_RANGE[1]:g}"),
        (args.evaluations < 1 or (args.jobs is not None and args.jobs < 1), "--evaluations and --jobs must be at "
         "least 1"),
        (args.out.suffix != ".toml", f"--out {args.out}: a scenario file (.toml)"),
        (not args.out.parent.is_dir() or not os.access(args.out.parent, os.W_OK),
         f"--out {args.out}: its folder {args.out.parent} is not a folder this user can write to")) if bad]
    if problems:
        print(f"spacecl excite: error: {problems[0]}", file=sys.stderr)
        return 2
    scenario = load_scenario(args.scenario)
    model = Model.load(scenario.model)
    result = design(model, scenario, window=args.window, period=args.period, terms=args.terms,
                    evaluations=args.evaluations, attitude_bound=args.attitude_bound, spread=args.spread,
                    seed=args.seed,
                    workers=args.jobs, progress=not args.quiet)
    write_design(args.scenario, args.out, result)
    for label, e in (("the scenario's reference", result.before), ("the design", result.result)):
        passes = "within every bound" if e.excess == 0 else f"passes the {', '.join(e.passed)}"
        print(f"{label}: largest relative Cramer-Rao sigma {e.sigma:.3g} at {result.window:g} s, {passes}")
    print(f"over the whole {scenario.duration:g} s with the target at h0 and h0 x {args.spread:g}^+-1: largest "
          f"relative Cramer-Rao sigma {result.whole.sigma:.3g}, within every bound")
    print(f"wrote {args.out} ({result.evaluations} predicted runs)")
    return 0


def _noise_study(args) -> int:
    _output(args.out)
    from spacecl.runtime.study import noise_study
    if args.seeds < 1 or args.duration <= 0:
        print("spacecl noise-study: error: --seeds must be >= 1 and --duration positive", file=sys.stderr)
        return 2
    study = noise_study(args.out, seeds=args.seeds, duration=args.duration, levels=args.levels,
                        estimators=args.estimators, prioritizations=args.prioritizations, jobs=args.jobs,
                        progress=not args.quiet)
    for check in study["threshold_checks"]:
        print(f"[{'holds' if check['holds'] else 'does not hold'}] {check['level']}: {check['what']} "
              f"{check['worst']} (bound {check['bound']:g})")
    print(f"report: {args.out / 'report.md'}")
    return 0


def _campaign(args) -> int:
    from spacecl.runtime.campaign import run_campaign
    from spacecl.runtime.campaign_file import load_campaign
    campaign = load_campaign(args.campaign, runs=args.runs, duration=args.duration)
    _output(args.out)
    try:
        report = run_campaign(campaign, args.out, jobs=args.jobs, progress=not args.quiet,
                              scheduler=args.scheduler)
    except KeyboardInterrupt:
        print(f"spacecl campaign: interrupted; the finished runs are in {args.out / 'runs.csv'}: rerun the same "
              "command to resume", file=sys.stderr)
        return INTERRUPTED
    for cell in report["cells"]:
        rates = {k: f"{100 * v:.0f} %" for k, v in cell["rates"].items()}
        print(f"{cell['label']}: {cell['runs']} runs, success {rates['success']} (1 % reached {rates['converged']}, "
              f"limits held: position {rates['position']}, rate {rates['rate']}, acceleration {rates['acceleration']}; "
              f"attitude bound {rates['attitude']}), {len(cell['failures'])} failed")
    print(f"report: {args.out / 'report.md'}")
    return 0


def _seconds(t) -> str:
    return "never" if t is None else f"{t:.1f} s"


if __name__ == "__main__":
    sys.exit(main())
