"""`spacecl campaign`'s runs: `run_campaign` runs a campaign (`runtime/campaign_file.py`) into a folder, and the
runs table DIR/runs.csv is read and written here.

Runs go to a process pool or to a dask.distributed cluster (the same per-run function, `run_one`); each finished
run appends its row to DIR/runs.csv (flushed) and writes DIR/runs/<run>.json, so a rerun skips what is recorded and
an interrupted campaign resumes; a run that diverges or raises is recorded with its status and reason. At the end
DIR/runs.csv is rewritten sorted by run, and the report (`runtime/campaign_report.py`: DIR/report.md,
DIR/campaign.json, DIR/cdf.png and DIR/replay/<run>.toml) is written.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import os
import signal
from pathlib import Path

import numpy as np

from spacecl.runtime.campaign_file import FACTOR_KEYS, Campaign, Draw, run_name
from spacecl.runtime.campaign_report import LIMIT_KEYS, write_report
from spacecl.runtime.scenario import scenario_from_dict
from spacecl.runtime.results import write_atomically
from spacecl.errors import MissingDependency, ScenarioError, SimulationDiverged

# The columns of DIR/runs.csv after the index and the factors, with their units (the header: "name [unit]").
COLUMNS = {"status": "", "reason": "", "seed": "", "mass": "kg", "com_x": "m", "com_y": "m", "com_z": "m",
           "moment_1": "kg m^2", "moment_2": "kg m^2", "moment_3": "kg m^2", "initial": "1", "sensors": "",
           "base_rate": "rad/s", "linear_momentum": "N s", "t_1pct": "s", "t_5pct": "s", "error_final_max": "1",
           "attitude_max_after_10s_deg": "deg", "attitude_median_deg": "deg", "joint_limit_excess_rad": "rad",
           **{name: "s" for name in LIMIT_KEYS}, "qp_fallbacks": "", "controller_step_us_median": "us",
           "wall_time_s": "s", "identified": "", "h_nees": "1"}
TEXT, INTEGER = {"status", "reason", "sensors"}, {"index", "seed", "qp_fallbacks", "identified"}
TIMING = {"wall_time_s", "controller_step_us_median"}   # the columns that differ between reruns of a run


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
    """runs.csv anew (sorted rows), whole or not at all (results.write_atomically): an interrupt or a full disk
    leaves the old one."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header(factors))
    writer.writerows([[_cell(r[n]) for n in ("index", *factors, *COLUMNS)] for r in rows])
    write_atomically(path, text.getvalue())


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
        try:
            _record(_results(todo, jobs, scheduler, workers), rows, factors, table_file, out, bar)
        finally:
            if bar is not None:
                bar.close()
    rows.sort(key=lambda r: (r["index"], [campaign.factors[f].index(r[f]) for f in factors]))
    write_runs(path, rows, factors)
    wanted = set(campaign.runs())      # a table of more draws (an earlier, larger --runs) keeps them; not reported
    return write_report(campaign, [r for r in rows if (r["index"], tuple(r[f] for f in factors)) in wanted], out)


def _record(results, rows: list[dict], factors: tuple, table_file, out: Path, bar) -> None:
    """Each finished run of `results`, as it comes: its row appended to runs.csv (`table_file`, flushed) and to
    `rows`, DIR/runs/<run>.json written, the progress bar advanced."""
    writer = csv.writer(table_file)
    for row, scenario in results:
        writer.writerow([_cell(row[n]) for n in ("index", *factors, *COLUMNS)])
        table_file.flush()
        name = run_name(row["index"], tuple(row[f] for f in factors))
        write_atomically(out / "runs" / f"{name}.json", json.dumps(
            {"run": row, "units": {**COLUMNS, "index": ""}, "scenario": scenario}, indent=1) + "\n")
        rows.append(row)
        if bar is not None:
            bar.set_postfix(failures=sum(r["status"] != "ok" for r in rows), refresh=False)
            bar.update(1)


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
