"""`spacecl campaign`: Monte Carlo runs of one base scenario over drawn targets, initial guesses, sensor presets
and capture rates, crossed with factors (prioritization, QP solver, stack rule, estimator form and law).

Run i's draw comes from (campaign seed, i) alone: numpy SeedSequence(seed, spawn_key=(i, k)), stream k (noise
seed, target, ...) of the i-th child of the campaign's sequence. Every combination of factor levels of run i
shares that draw (target, initial guess, sensors, capture rate and noise seed), so comparisons between levels
are paired. Runs go to a process pool or to a dask.distributed cluster (the same per-run function);
each finished run appends its row to DIR/runs.csv (flushed) and writes DIR/runs/<run>.json, so a rerun skips
what is recorded and an interrupted campaign resumes; a run that diverges or raises is recorded with its status
and reason. At the end DIR/runs.csv is rewritten sorted by run, and DIR/report.md, DIR/campaign.json, DIR/cdf.png
and DIR/replay/<run>.toml (the worst runs, each a full scenario file) are written.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import itertools
import json
import logging
import math
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import model_validator

from spacecl.codegen.schema import FieldError, Int, Real, Text, key, read_toml, table, validate, vector
from spacecl.codegen.model_file import load_model
from spacecl.codegen.spec import MASS_RANGE, body_problem
from spacecl.runtime.scenario import (MAX_RATE, SENSOR_PRESETS, ControllerConfig, EstimatorConfig, Scenario, check_model,
                              load_scenario, scenario_from_dict)
from spacecl.runtime.results import write_atomically
from spacecl.errors import MissingDependency, ScenarioError, SimulationDiverged
from spacecl.paths import MODELS_DIR

MAX_RUNS = 10**6
BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED = 2000, 20240601   # the paired comparison's confidence interval
LIMIT_KEYS = ("joint_time_outside_position_s", "joint_time_outside_rate_s", "joint_time_outside_accel_s")
LIMITS = ("position", "rate", "acceleration")     # success: no time outside that joint limit
CRITERIA = ("finished", "converged", *LIMITS, "attitude", "success")
_LEVELS = {name: cls.__pydantic_fields__[name].annotation for cls, names in
           ((ControllerConfig, ("prioritization", "qp_solver")), (EstimatorConfig, ("stack", "form", "law")))
           for name in names}
STREAMS = ("noise", "target", "initial", "sensors", "base_rate", "linear_momentum")   # a draw's streams, in order
MAX_MOMENTUM = 1e3      # N s: the largest linear momentum a campaign draws (a scenario takes up to 1e6)
FACTOR_KEYS = {"prioritization": "controller", "qp_solver": "controller", "stack": "estimator",
               "form": "estimator", "law": "estimator"}    # factor -> its scenario section


def _ordered(loc: tuple, pair) -> None:
    """Refuse a [low, high] range with low > high."""
    if pair is not None and pair[0] > pair[1]:
        raise FieldError(loc, f"must be [low, high] with low <= high, got {list(pair)}")


@table(ScenarioError, "targets")
class Targets:
    """[targets]: the captured body of each run (the scenario's truth), drawn once per run index."""

    mass: vector(2, ge=MASS_RANGE[0], le=MASS_RANGE[1]) = key(..., "kg", "[low, high]: mass, uniform")
    com_low: vector(3) = key(..., "m", "lower corner of the box the CoM a_n (joint n -> CoM, frame n) is uniform in")
    com_high: vector(3) = key(..., "m", "upper corner of that box")
    principal_moments: vector(2, gt=0) = key(
        ..., "kg m^2", "[low, high]: principal moments about the CoM, each uniform, the three redrawn until they "
                       "satisfy the triangle inequality; principal axes: a uniformly random rotation")

    @model_validator(mode="after")
    def _consistent(self):
        _ordered(("mass",), self.mass)
        _ordered(("principal_moments",), self.principal_moments)
        if any(low > high for low, high in zip(self.com_low, self.com_high)):
            raise FieldError(("com_high",), f"must be >= com_low in every axis, got {list(self.com_high)}")
        corner = [max(abs(a), abs(b)) for a, b in zip(self.com_low, self.com_high)]
        for mass, moment in ((self.mass[1], self.principal_moments[0]), (self.mass[0], self.principal_moments[1])):
            problem = body_problem(mass, np.eye(3) * moment, {"com": corner})   # the extreme bodies of the ranges
            if problem:
                name = "com_high" if problem[0] == "com" else "principal_moments"
                raise FieldError((name,), f"the range allows a body that is not physical ({mass:g} kg, moments "
                                          f"{moment:g} kg m^2, CoM {corner} m): {problem[1]}")
        return self


@table(ScenarioError, "draws")
class Draws:
    """[draws]: what else each run draws (a key left out keeps the base scenario's value)."""

    initial: vector(2, gt=0, le=10.0) | None = key(None, "1", "[low, high]: initial estimate factor, uniform")
    sensors: tuple[Literal[tuple(SENSOR_PRESETS)], ...] | None = key(
        None, "", "sensor presets, one chosen uniformly per run")
    base_rate: vector(2, ge=0, le=MAX_RATE) | None = key(
        None, "rad/s", "[low, high]: capture base angular rate, magnitude uniform, direction uniform on the sphere")
    linear_momentum: vector(2, ge=0, le=MAX_MOMENTUM) | None = key(
        None, "N s", "[low, high]: capture linear momentum P, magnitude uniform, direction uniform on the sphere")

    @model_validator(mode="after")
    def _consistent(self):
        _ordered(("initial",), self.initial)
        _ordered(("base_rate",), self.base_rate)
        _ordered(("linear_momentum",), self.linear_momentum)
        if self.sensors is not None and not self.sensors:
            raise FieldError(("sensors",), "must name at least one preset")
        return self


@table(ScenarioError, "factors")
class Factors:
    """[factors]: levels crossed with every draw (each run index runs once per combination)."""

    prioritization: tuple[_LEVELS["prioritization"], ...] = key((), "", "controller.prioritization levels")
    qp_solver: tuple[_LEVELS["qp_solver"], ...] = key((), "", "controller.qp_solver levels")
    stack: tuple[_LEVELS["stack"], ...] = key((), "", "estimator.stack levels")
    form: tuple[_LEVELS["form"], ...] = key((), "", "estimator.form levels")
    law: tuple[_LEVELS["law"], ...] = key((), "", "estimator.law levels")

    @model_validator(mode="after")
    def _unique(self):
        for name in FACTOR_KEYS:
            levels = getattr(self, name)
            if len(set(levels)) != len(levels):
                raise FieldError((name,), f"repeats a level: {list(levels)}")
        return self


@table(ScenarioError)
class CampaignFile:
    """The top level of a campaign file."""

    base: Text | dict[str, Any] = key(..., "", "the base scenario: a file (relative to the campaign file) or an "
                                               "inline table of scenario keys")
    runs: Int = key(..., "", "draws (run indices 0 .. runs-1); each runs once per combination of factor levels",
                    ge=1, le=MAX_RUNS)
    seed: Int = key(0, "", "campaign seed: run i draws from the children of SeedSequence(seed, spawn_key=(i,))",
                    ge=0)
    duration: Real | None = key(None, "s", "every run's duration (none: the base scenario's)", gt=0)
    attitude_bound_deg: Real = key(0.05, "deg", "success: base attitude max after 10 s below this", gt=0)
    worst: Int = key(5, "", "worst runs listed per cell in the report", ge=0, le=1000)
    targets: Targets | None = None
    draws: Draws = field(default_factory=Draws)
    factors: Factors = field(default_factory=Factors)


@dataclass(frozen=True)
class Draw:
    """What run i draws: the target (mass kg, CoM m, principal moments kg m^2, inertia entries xx, xy, xz, yy,
    yz, zz kg m^2), the initial estimate factor, the sensor preset, the capture base rate (rad/s, inertial) and
    the sensor-noise seed; None keeps the base scenario's value."""

    index: int
    seed: int
    mass: float | None = None
    com: tuple | None = None
    moments: tuple | None = None
    inertia: tuple | None = None
    initial: float | None = None
    sensors: str | None = None
    base_rate: tuple | None = None
    linear_momentum: tuple | None = None


@dataclass(frozen=True)
class Campaign:
    """A validated campaign: its file's content and the base scenario (with the campaign's duration)."""

    spec: CampaignFile
    base: Scenario
    source: str = "<campaign>"

    @property
    def factors(self) -> dict[str, tuple]:
        """The crossed factors in declaration order, name -> levels."""
        return {name: getattr(self.spec.factors, name) for name in FACTOR_KEYS if getattr(self.spec.factors, name)}

    def cells(self) -> list[tuple]:
        """Every combination of factor levels (one empty tuple when nothing is crossed)."""
        return list(itertools.product(*self.factors.values()))

    def runs(self) -> list[tuple[int, tuple]]:
        """Every (index, levels) of the campaign."""
        return [(i, levels) for i in range(self.spec.runs) for levels in self.cells()]

    def draw(self, index: int) -> Draw:
        """Run `index`'s draw, from (campaign seed, index) alone: each quantity from its own stream, the child
        STREAMS.index(name) of the index's child of the campaign seed (a table added to the file leaves the
        other quantities' draws as they were)."""
        def rng(name: str) -> np.random.Generator:
            return np.random.default_rng(np.random.SeedSequence(self.spec.seed, spawn_key=(index, STREAMS.index(name))))
        values: dict = {"index": index, "seed": int(rng("noise").integers(2**31))}
        targets, draws = self.spec.targets, self.spec.draws
        if targets is not None:
            target = rng("target")
            values["mass"] = float(target.uniform(*targets.mass))
            values["com"] = tuple(float(v) for v in target.uniform(targets.com_low, targets.com_high))
            values["moments"], values["inertia"] = draw_inertia(target, targets.principal_moments)
        if draws.initial is not None:
            values["initial"] = float(rng("initial").uniform(*draws.initial))
        if draws.sensors is not None:
            values["sensors"] = draws.sensors[int(rng("sensors").integers(len(draws.sensors)))]
        if draws.base_rate is not None:
            rate = rng("base_rate")
            values["base_rate"] = tuple(float(v) for v in rate.uniform(*draws.base_rate) * _unit_vector(rate))
        if draws.linear_momentum is not None:
            momentum = rng("linear_momentum")
            values["linear_momentum"] = tuple(float(v) for v in
                                              momentum.uniform(*draws.linear_momentum) * _unit_vector(momentum))
        return Draw(**values)

    def scenario(self, index: int, levels: tuple) -> Scenario:
        """The full scenario of run (index, levels)."""
        d = self.draw(index)
        changes: dict = {"seed": d.seed, "controller": {}, "estimator": {}}
        if d.mass is not None:
            changes["truth"] = {"mass": d.mass, "com": d.com, "inertia": d.inertia}
        if d.initial is not None:
            changes["estimator"]["initial"] = d.initial
        if d.sensors is not None:
            changes["sensors"] = {"preset": d.sensors}
        capture = {key: value for key, value in (("base_angular_velocity", d.base_rate),
                                                  ("linear_momentum", d.linear_momentum)) if value is not None}
        if capture:
            changes["capture"] = capture
        for (name, _), level in zip(self.factors.items(), levels):
            changes[FACTOR_KEYS[name]][name] = level
        return self.base.replace(**changes)

    def to_dict(self) -> dict:
        """The campaign as plain data, with the base scenario resolved (what a resumed campaign must match)."""
        return {**dataclasses.asdict(self.spec), "base": self.base.to_dict()}


def draw_inertia(rng: np.random.Generator, moments_range) -> tuple[tuple, tuple]:
    """Principal moments uniform in `moments_range`, redrawn until they satisfy the triangle inequality, on
    uniformly random principal axes: (sorted moments, inertia entries xx, xy, xz, yy, yz, zz)."""
    while True:
        moments = np.sort(rng.uniform(*moments_range, size=3))
        if moments[2] < moments[0] + moments[1]:
            break
    rotation = _rotation(rng)
    tensor = rotation @ np.diag(moments) @ rotation.T
    tensor = (tensor + tensor.T) / 2
    return tuple(float(v) for v in moments), tuple(float(tensor[r, c]) for r, c in
                                                   ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation: a normalized Gaussian quaternion."""
    w, x, y, z = rng.standard_normal(4)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def load_campaign(path: str | Path, runs: int | None = None, duration: float | None = None) -> Campaign:
    """Read and validate a campaign file (ScenarioError naming the file and the key); `runs` and `duration`
    override the file's."""
    path = Path(path)
    data = read_toml(path, ScenarioError, "campaign")
    data = {**data, **({"runs": runs} if runs is not None else {}),
            **({"duration": duration} if duration is not None else {})}
    spec = validate(CampaignFile, data, ScenarioError, str(path))
    if isinstance(spec.base, str):
        base = load_scenario(path.parent / spec.base)
    else:
        base = scenario_from_dict(spec.base, where=f"{path}: base")
        if (MODELS_DIR / f"{base.model}.toml").is_file():
            check_model(base, load_model(MODELS_DIR / f"{base.model}.toml"), where=f"{path}: base")
    if spec.duration is not None:
        try:
            base = base.replace(duration=spec.duration)
        except ScenarioError as err:
            raise ScenarioError(f"{path}: duration: {err}") from None
    return Campaign(spec, base, str(path))


# The columns of DIR/runs.csv after the index and the factors, with their units (the header: "name [unit]").
COLUMNS = {"status": "", "reason": "", "seed": "", "mass": "kg", "com_x": "m", "com_y": "m", "com_z": "m",
           "moment_1": "kg m^2", "moment_2": "kg m^2", "moment_3": "kg m^2", "initial": "1", "sensors": "",
           "base_rate": "rad/s", "linear_momentum": "N s", "t_1pct": "s", "t_5pct": "s", "error_final_max": "1",
           "attitude_max_after_10s_deg": "deg", "attitude_median_deg": "deg", "joint_limit_excess_rad": "rad",
           **{name: "s" for name in LIMIT_KEYS}, "qp_fallbacks": "", "controller_step_us_median": "us",
           "wall_time_s": "s", "identified": "", "h_nees": "1"}
TEXT, INTEGER = {"status", "reason", "sensors"}, {"index", "seed", "qp_fallbacks", "identified"}
NEES_BOUND = 23.209     # chi-square(10) 99 % quantile: a consistent h_sigma keeps h_nees below it in 99 % of runs
TIMING = {"wall_time_s", "controller_step_us_median"}   # the columns that differ between reruns of a run


def run_name(index: int, levels: tuple) -> str:
    """The run's file name: 0007-qp (index, then the factor levels)."""
    return "-".join((f"{index:04d}", *levels))


def run_one(scenario: dict, index: int, levels: tuple, factors: tuple, draw: Draw) -> dict:
    """One run as a row: the draw, then the summary's subset; a run that diverges or raises is a row with its
    status ("diverged", "error") and reason."""
    from spacecl.runtime.model import load_cached
    from spacecl.runtime.simulation import simulate
    row = {"index": index, **dict(zip(factors, levels)), "status": "ok", "reason": "", "seed": scenario["seed"],
           "mass": draw.mass, "initial": draw.initial, "sensors": draw.sensors,
           "base_rate": None if draw.base_rate is None else float(np.linalg.norm(draw.base_rate)),
           "linear_momentum": None if draw.linear_momentum is None else float(np.linalg.norm(draw.linear_momentum))}
    row.update(zip(("com_x", "com_y", "com_z"), draw.com or (None,) * 3))
    row.update(zip(("moment_1", "moment_2", "moment_3"), draw.moments or (None,) * 3))
    s: dict = {}
    try:
        sc = scenario_from_dict(scenario)
        s = simulate(load_cached(sc.model), sc).summary
    except SimulationDiverged as err:
        s = err.result.summary if err.result is not None else {}
        row.update(status="diverged", reason=str(err))
    except Exception as err:           # recorded, not fatal: the campaign goes on
        row.update(status="error", reason=f"{type(err).__name__}: {err}")
    row.update(t_1pct=s.get("t_converge"), t_5pct=s.get("t_converge_5pct"),
               error_final_max=s.get("param_error_final_max"),
               attitude_max_after_10s_deg=s.get("base_attitude_max_after_10s_deg"),
               attitude_median_deg=s.get("base_attitude_median_deg"),
               joint_limit_excess_rad=s.get("joint_limit_violation_max_rad"),
               **{name: s.get(name) for name in LIMIT_KEYS}, qp_fallbacks=s.get("qp_fallbacks"),
               controller_step_us_median=s.get("controller_step_us_median"), wall_time_s=s.get("wall_time_s"),
               identified=None if "identified" not in s else int(s["identified"]), h_nees=s.get("h_nees"))
    return row


def _task(args) -> tuple[dict, dict]:
    return run_one(*args), args[0]


def _quiet_worker() -> None:
    """Ctrl-C is the parent's (it stops the pool); the pool's SIGTERM ends a worker without a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def header(factors) -> list[str]:
    """The header of runs.csv: `name [unit]`."""
    return ["index", *factors, *(f"{c} [{u}]" if u else c for c, u in COLUMNS.items())]


def read_runs(path: Path, factors) -> list[dict]:
    """The rows of a runs.csv with their types (an empty cell is None); a truncated last line (no line end: cut
    mid-field, or mid-row) is dropped."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        text = f.read()
    complete = text if text.endswith("\n") else text[:text.rfind("\n") + 1]
    lines = list(csv.reader(io.StringIO(complete, newline="")))
    names = ["index", *factors, *COLUMNS]
    if not lines or lines[0] != header(factors):
        raise ScenarioError(f"{path}: not the runs table of this campaign (its header differs)")
    return [{n: _parse(n, v) for n, v in zip(names, line)} for line in lines[1:] if len(line) == len(names)]


def _parse(name: str, value: str):
    if name in TEXT or name in FACTOR_KEYS:
        return value
    return None if value == "" else int(value) if name in INTEGER else float(value)


def _cell(value) -> str:
    return "" if value is None else repr(value) if isinstance(value, float) else str(value)


def write_runs(path: Path, rows: list[dict], factors) -> None:
    """runs.csv anew (sorted rows), through a temporary file so that an interrupt leaves the old one whole."""
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header(factors))
        writer.writerows([[_cell(r[n]) for n in ("index", *factors, *COLUMNS)] for r in rows])
    tmp.replace(path)


def run_campaign(campaign: Campaign, out_dir: str | Path, jobs: int | None = None, progress: bool = True,
                 scheduler: str | None = None) -> dict:
    """Run what DIR/runs.csv does not hold yet, then write the sorted table and the report; returns the content
    of DIR/campaign.json. `scheduler`: None (a process pool of `jobs` workers), "local" (a Dask LocalCluster of
    `jobs` workers) or a dask.distributed scheduler's address. Ctrl-C stops the workers and raises
    KeyboardInterrupt; the finished runs are kept."""
    from spacecl.runtime.model import load_cached
    if scheduler is not None:
        _distributed()                             # a missing dask: said before anything is written
    out = Path(out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    _check_same(campaign, out / "spec.json")
    factors = tuple(campaign.factors)
    path = out / "runs.csv"
    rows = read_runs(path, factors)
    done = {(r["index"], tuple(r[f] for f in factors)) for r in rows}
    write_runs(path, rows, factors)                # drops a truncated line; the header of a new table
    todo = [(campaign.scenario(i, lv).to_dict(), i, lv, factors, campaign.draw(i))
            for i, lv in campaign.runs() if (i, lv) not in done]
    load_cached(campaign.base.model)   # build and load the library once: pool workers inherit it, Dask's load it
    jobs = max(1, jobs or os.cpu_count() or 1)
    bar = _progress(len(campaign.runs()), len(done), sum(r["status"] != "ok" for r in rows), progress)
    with open(path, "a", newline="") as table_file, contextlib.ExitStack() as workers:
        writer = csv.writer(table_file)
        try:
            for row, scenario in _results(todo, jobs, scheduler, workers):
                writer.writerow([_cell(row[n]) for n in ("index", *factors, *COLUMNS)])
                table_file.flush()
                name = run_name(row["index"], tuple(row[f] for f in factors))
                write_atomically(out / "runs" / f"{name}.json", json.dumps(
                    {"run": row, "units": {**COLUMNS, "index": ""}, "scenario": scenario}, indent=1) + "\n")
                rows.append(row)
                if bar is not None:
                    bar.set_postfix(failures=sum(r["status"] != "ok" for r in rows), refresh=False)
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    rows.sort(key=lambda r: (r["index"], [campaign.factors[f].index(r[f]) for f in factors]))
    write_runs(path, rows, factors)
    wanted = set(campaign.runs())      # a table of more draws (an earlier, larger --runs) keeps them; not reported
    return write_report(campaign, [r for r in rows if (r["index"], tuple(r[f] for f in factors)) in wanted], out)


def _results(todo: list, jobs: int, scheduler: str | None, workers: contextlib.ExitStack):
    """The finished runs of `todo` as (row, scenario), in the order they finish: on a Dask cluster, a process
    pool or (one job) in this process. `workers` stops the pool or cancels the tasks and closes the client."""
    if scheduler is not None and todo:            # nothing to run: no cluster
        client = workers.enter_context(dask_client(scheduler, jobs))
        futures = client.map(_task, todo, pure=False)
        workers.callback(client.cancel, futures)
        return (future.result() for future in _distributed().as_completed(futures))
    if jobs > 1 and len(todo) > 1:
        import multiprocessing
        pool = multiprocessing.Pool(min(jobs, len(todo)), initializer=_quiet_worker)
        workers.callback(pool.terminate)
        return pool.imap_unordered(_task, todo)
    return map(_task, todo)


# A LocalCluster without a dashboard, its HTTP server (health checks) on a free local port, not 8787 (which
# another cluster may hold: a warning).
QUIET_CLUSTER = {"dashboard_address": None, "scheduler_kwargs": {"dashboard_address": "127.0.0.1:0"}}


@contextlib.contextmanager
def dask_client(scheduler: str, jobs: int):
    """A dask.distributed Client of the scheduler at `scheduler`, or for "local" of a silent LocalCluster of
    `jobs` worker processes with one thread each (no dashboard, quiet logs, SIGINT ignored: Ctrl-C stops the
    campaign, which closes the cluster); closed on exit (the LocalCluster too)."""
    distributed = _distributed()
    with contextlib.ExitStack() as stack:
        if scheduler == "local":
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)     # inherited by the workers: Ctrl-C is ours
            try:
                scheduler = stack.enter_context(distributed.LocalCluster(
                    n_workers=jobs, threads_per_worker=1, processes=True, silence_logs=logging.ERROR,
                    **QUIET_CLUSTER))
            finally:
                signal.signal(signal.SIGINT, previous)
        yield stack.enter_context(distributed.Client(scheduler))


def _distributed():
    """The dask.distributed module, or MissingDependency naming the extra that installs it."""
    try:
        import distributed
    except ImportError:
        raise MissingDependency("--scheduler needs dask.distributed: pip install 'spacecl[campaign]'") from None
    return distributed


def _check_same(campaign: Campaign, path: Path) -> None:
    """Record the campaign in DIR/spec.json, or refuse a folder that holds another one (more runs may be
    added: `runs` is not compared)."""
    spec = json.loads(json.dumps(campaign.to_dict()))
    if path.is_file():
        old = json.loads(path.read_text())
        differ = sorted(k for k in spec.keys() | old.keys() if k != "runs" and spec.get(k) != old.get(k))
        if differ:
            raise ScenarioError(f"{path.parent}: holds the runs of another campaign (it differs in "
                                f"{', '.join(differ)}): use another --out")
    path.write_text(json.dumps(spec, indent=2, sort_keys=True) + "\n")


def _progress(total: int, done: int, failures: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    bar = tqdm(total=total, initial=done, unit="run", desc="campaign", disable=None)   # None: off unless a terminal
    bar.set_postfix(failures=failures, refresh=False)
    return bar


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


# ---- the report ---------------------------------------------------------------------------------------------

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
    factors, bound = tuple(campaign.factors), campaign.spec.attitude_bound_deg
    cells = []
    for levels in campaign.cells():
        group = [r for r in rows if tuple(r[f] for f in factors) == levels]
        checks = [successes(r, bound) for r in group]
        worst = sorted(group, key=_worst_key(bound))[:campaign.spec.worst]
        replays = []
        for r in worst:
            name = run_name(r["index"], levels)
            replay = out / "replay" / f"{name}.toml"
            replay.parent.mkdir(exist_ok=True)
            replay.write_text(f"# {campaign.source}: run {r['index']} ({_label(campaign, levels)}), written by "
                              "spacecl campaign\n" + to_toml(campaign.scenario(r["index"], levels).to_dict()))
            replays.append({"run": name, "status": r["status"], "reason": r["reason"], "missed": _missed(r, bound),
                            "t_1pct": r["t_1pct"],
                            "error_final_max": r["error_final_max"],
                            "attitude_max_after_10s_deg": r["attitude_max_after_10s_deg"],
                            "command": f"spacecl simulate {replay} --out {out / 'replay' / name}"})
        cells.append({"levels": dict(zip(factors, levels)), "label": _label(campaign, levels), "runs": len(group),
                      "rates": {k: (sum(c[k] for c in checks) / len(group) if group else None) for k in CRITERIA},
                      "failures": [{"run": run_name(r["index"], levels), "status": r["status"], "reason": r["reason"]}
                                   for r in group if r["status"] != "ok"],
                      **{m: _quantiles([r[m] for r in group if r["status"] == "ok"]) for m in METRICS},
                      "uncertainty": _uncertainty(group), "worst": replays})
    report = {"campaign": campaign.to_dict(), "source": campaign.source, "runs": len(rows),
              "duration_s": campaign.base.duration, "cells": cells, "paired": paired(campaign, rows),
              "units": {**{m: label for m, label in METRICS.items()}, "rates": "fraction of the cell's runs"},
              "bootstrap": {"samples": BOOTSTRAP_SAMPLES, "seed": BOOTSTRAP_SEED}}
    write_atomically(out / "campaign.json", json.dumps(report, indent=2, sort_keys=True) + "\n")
    _plot_cdf(campaign, rows, out / "cdf.png")
    (out / "report.md").write_text(render(report))
    return report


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
    c = report["campaign"]
    d = c["draws"]
    varied = [f"targets ({_target_text(c['targets'])})" if c["targets"] else None,
              f"initial estimate x [{d['initial'][0]:g}, {d['initial'][1]:g}]" if d["initial"] else None,
              f"sensors in {{{', '.join(d['sensors'])}}}" if d["sensors"] else None,
              f"capture base rate [{d['base_rate'][0]:g}, {d['base_rate'][1]:g}] rad/s, random direction"
              if d["base_rate"] else None,
              f"capture linear momentum [{d['linear_momentum'][0]:g}, {d['linear_momentum'][1]:g}] N s, random "
              "direction" if d.get("linear_momentum") else None, "sensor-noise seed"]
    lines = [f"# Campaign `{report['source']}`", "",
             f"Generated by `spacecl campaign`: {c['runs']} draws (campaign seed {c['seed']}) x "
             f"{len(report['cells'])} cell(s), {report['runs']} runs of {report['duration_s']:g} s. Each draw: "
             + ", ".join(v for v in varied if v) + "; every cell runs the same draws (paired). "
             f"Base scenario: the sensors preset `{c['base']['sensors']['preset']}` unless drawn, estimator "
             f"{c['base']['estimator']['form']}/{c['base']['estimator']['law']}, controller "
             f"{c['base']['controller']['prioritization']} unless crossed.", "",
             f"Success: the run finished; every parameter within 1 % before the end (`t_1pct`); no joint beyond a "
             f"position, rate or acceleration limit; base attitude max after 10 s below {c['attitude_bound_deg']:g} "
             "deg. Runs: `runs.csv` (one row per run, units in the header), `runs/<run>.json`; tables: "
             "`campaign.json`.", "", "## Success rates", "",
             "| cell | runs | finished | 1 % reached | position limits held | rate limits held | acceleration "
             "limits held | attitude bound held | all |", "|---|---|---|---|---|---|---|---|---|"]
    for cell in report["cells"]:
        lines.append(f"| {cell['label']} | {cell['runs']} | " + " | ".join(_pct(cell["rates"][k]) for k in CRITERIA)
                     + " |")
    lines += ["", "## Estimate uncertainty", "", f"`identified` (every h_sigma within 1 % of its scale) and the "
              f"consistency of h_sigma: h_nees = (h - h*)^T C^-1 (h - h*) at the end, within the chi-square(10) 99 % "
              f"bound {NEES_BOUND} (a consistent covariance: 99 % of the runs).", "",
              "| cell | runs with a covariance | identified | h_nees within the bound | h_nees median / worst |",
              "|---|---|---|---|---|"]
    for cell in report["cells"]:
        u = cell["uncertainty"]
        lines.append(f"| {cell['label']} | {u['runs']} | {u['identified']} | {u['nees_within']} | "
                     f"{_fmt(u['nees_median'])} / {_fmt(u['nees_worst'])} |")
    lines += ["", "## Distributions (finished runs: median / 90th percentile / worst)", "",
              "| cell | " + " | ".join(METRICS.values()) + " |", "|---|" + "---|" * len(METRICS)]
    for cell in report["cells"]:
        lines.append(f"| {cell['label']} | " + " | ".join(
            f"{_fmt(cell[m]['median'])} / {_fmt(cell[m]['p90'])} / {_fmt(cell[m]['worst'])}"
            + (f" ({cell['runs'] - cell[m]['n']} never)" if m == "t_1pct" and cell[m]["n"] < cell["runs"] else "")
            for m in METRICS) + " |")
    lines += ["", "![CDFs](cdf.png)", ""]
    if report["paired"]:
        lines += ["## Paired comparisons (same draw: target, initial guess, sensors, noise seed)", "",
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
        lines.append("")
    lines += ["## Worst runs", "", "Failed first, then never within 1 % (largest final error first), then more "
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
    return "\n".join(lines)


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
    factors = tuple(campaign.factors)
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), constrained_layout=True)
    axes.flat[-1].set_visible(False)
    for ax, (metric, label) in zip(axes.flat, METRICS.items()):
        for j, levels in enumerate(campaign.cells()):
            group = [r for r in rows if tuple(r[f] for f in factors) == levels]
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
