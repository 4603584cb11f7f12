"""Campaign throughput: runs per minute of the local process pool against a Dask LocalCluster, at 1 and 2
workers, the Dask scheduler's overhead per task, and the projected wall time of a large campaign on a cluster.

    python benchmarks/bench_campaign.py [--campaign campaigns/pinv_vs_qp.toml] [--runs 6] [--duration 200]
                                        [--jobs 1 2] [--rounds 3] [--project 10000 100]

Each round runs the whole campaign (runs x cells, report included) into a fresh folder once per engine and
worker count, in turn (interleaved: a load that comes and goes on a shared machine hits every engine alike);
the ratio Dask / pool is taken within each round (paired), its median reported. The pool's wall time includes
starting its processes; the LocalClusters are started before the clock (their start-up is reported apart, as
a remote cluster's would already be running). The library is built before any clock starts.

Scheduler overhead, measured two ways on the 2-worker LocalCluster: a no-op task's round trip (submit, wait
for its result, one at a time: the latency of one task) and the time per task of 2000 no-op tasks submitted at
once (the scheduler's and client's throughput cost, what a campaign of many runs pays); and, for the campaign,
(Dask wall time - pool wall time) / runs at 2 workers.

Projection of N runs on W workers: the runs are independent, so the workers finish after ceil(N / W) runs
each at the per-run cost c (the 2-worker pool's wall time x 2 / runs: a core's cost when every core is busy);
the scheduler and the client handle the N tasks one after the other, N x o (o: the per-task throughput cost
plus the client's recording of a run: its CSV row and JSON, measured), overlapped with the computation; so
T = max(ceil(N / W) x c, N x o) + the report (measured on N rows: the campaign's rows repeated).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import statistics
import tempfile
import time
from pathlib import Path

import distributed

from spacecl.runtime.campaign import COLUMNS, QUIET_CLUSTER, read_runs, run_campaign
from spacecl.runtime.campaign_file import load_campaign
from spacecl.runtime.campaign_report import write_report
from spacecl.runtime.model import Model


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").is_file() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def _noop(i):
    return i


def _wall(campaign, jobs: int, scheduler: str | None) -> float:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        run_campaign(campaign, out, jobs=jobs, progress=False, scheduler=scheduler)
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign", default="campaigns/pinv_vs_qp.toml")
    parser.add_argument("--runs", type=int, default=6)
    parser.add_argument("--duration", type=float, default=200.0)
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--project", type=int, nargs=2, default=[10000, 100], metavar=("RUNS", "WORKERS"))
    args = parser.parse_args()
    logging.getLogger("distributed").setLevel(logging.ERROR)
    campaign = load_campaign(args.campaign, runs=args.runs, duration=args.duration)
    Model.load(campaign.base.model)
    total = len(campaign.runs())
    print(f"{args.campaign}: {args.runs} draws x {len(campaign.cells())} cells = {total} runs of {args.duration:g} s; "
          f"CPU {_cpu()}, {args.rounds} interleaved rounds")
    clusters, startup = {}, {}
    for jobs in args.jobs:
        start = time.perf_counter()
        clusters[jobs] = distributed.LocalCluster(n_workers=jobs, threads_per_worker=1, **QUIET_CLUSTER,
                                                  silence_logs=logging.ERROR)
        startup[jobs] = time.perf_counter() - start
    walls: dict = {(engine, jobs): [] for jobs in args.jobs for engine in ("pool", "dask")}
    for _ in range(args.rounds):
        for jobs in args.jobs:
            walls["pool", jobs].append(_wall(campaign, jobs, None))
            walls["dask", jobs].append(_wall(campaign, jobs, clusters[jobs].scheduler_address))
    print("\n| engine | workers | wall time (s), median | runs per minute | Dask / pool (paired, median) |")
    print("|---|---|---|---|---|")
    for jobs in args.jobs:
        for engine in ("pool", "dask"):
            wall = statistics.median(walls[engine, jobs])
            ratio = statistics.median(d / p for d, p in zip(walls["dask", jobs], walls["pool", jobs]))
            name = "process pool" if engine == "pool" else f"LocalCluster (start-up {startup[jobs]:.1f} s, apart)"
            print(f"| {name} | {jobs} | {wall:.1f} | {60 * total / wall:.0f} | "
                  f"{f'{ratio:.3f}' if engine == 'dask' else '-'} |")

    big = max(args.jobs)
    with distributed.Client(clusters[big].scheduler_address) as client:
        client.submit(_noop, -1, pure=False).result()              # warm: the function known to the workers
        start = time.perf_counter()
        for i in range(200):
            client.submit(_noop, i, pure=False).result()
        latency = (time.perf_counter() - start) / 200
        start = time.perf_counter()
        client.gather(client.map(_noop, range(2000), pure=False))
        throughput = (time.perf_counter() - start) / 2000
    for cluster in clusters.values():
        cluster.close()
    per_run = {jobs: statistics.median(walls["pool", jobs]) * jobs / total for jobs in args.jobs}
    difference = statistics.median(d - p for d, p in zip(walls["dask", big], walls["pool", big])) / total
    with tempfile.TemporaryDirectory() as out:                  # the client's recording of one run, and the report
        run_campaign(campaign, out, jobs=big, progress=False)
        rows = read_runs(Path(out) / "runs.csv", tuple(campaign.factors))
        start = time.perf_counter()
        for i, row in enumerate(rows):
            with open(Path(out) / "t.csv", "a") as f:
                f.write(",".join(str(row[c]) for c in COLUMNS) + "\n")
            (Path(out) / f"{i}.json").write_text(json.dumps({"run": row, "scenario": campaign.base.to_dict()}))
        record = (time.perf_counter() - start) / len(rows)
        n, w = args.project
        cells = len(campaign.cells())
        large = load_campaign(args.campaign, runs=math.ceil(n / cells), duration=args.duration)
        start = time.perf_counter()            # the report of N runs: these rows repeated over N / cells draws
        write_report(large, [{**r, "index": i} for i in range(large.spec.runs) for r in rows if r["index"] == 0],
                     Path(out))
        report = time.perf_counter() - start
    print(f"\nscheduler overhead (LocalCluster, {big} workers): no-op round trip {1e3 * latency:.2f} ms; "
          f"2000 no-op tasks at once {1e3 * throughput:.3f} ms per task; campaign (Dask - pool) / runs "
          f"{1e3 * difference:+.0f} ms per run; the client's recording of a run {1e3 * record:.2f} ms")
    print("per-run cost (pool): " + ", ".join(f"{per_run[j]:.2f} s per run per worker at {j} worker(s)"
                                              for j in args.jobs) + f"; the report of {n} runs {report:.1f} s")
    compute, serial = math.ceil(n / w) * per_run[big], n * (throughput + record)
    projected = max(compute, serial) + report
    print(f"projection: {n} runs on {w} workers: ceil({n}/{w}) x {per_run[big]:.2f} s = {compute:.0f} s of "
          f"computation; {n} x {1e3 * (throughput + record):.2f} ms = {serial:.0f} s at the scheduler and client "
          f"(overlapped); report {report:.0f} s; total ~{projected / 60:.1f} min")


if __name__ == "__main__":
    main()
