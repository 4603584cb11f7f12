"""Campaign throughput: runs per minute against worker processes, on a short version of an example campaign.

    python benchmarks/bench_campaign.py [--campaign campaigns/pinv_vs_qp.toml] [--runs 10] [--duration 50]
                                        [--jobs 1 2]

Each worker count runs the whole campaign (runs x cells) into a fresh folder, report included; the wall time
is the campaign's, from the first run to the report (the library is built before the clock starts); the
report's own share (tables, CDF plot, replay files) is timed apart by writing it again.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from pathlib import Path

from runtime.campaign import load_campaign, read_runs, run_campaign, write_report
from runtime.model import Model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign", default="campaigns/pinv_vs_qp.toml")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--duration", type=float, default=50.0)
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    campaign = load_campaign(args.campaign, runs=args.runs, duration=args.duration)
    Model.load(campaign.base.model)
    total = len(campaign.runs())
    print(f"{args.campaign}: {args.runs} draws x {len(campaign.cells())} cells = {total} runs of {args.duration:g} s")
    print("| workers | wall time (s) | of which the report (s) | runs per minute | simulated s per wall s |")
    print("|---|---|---|---|---|")
    for jobs in args.jobs:
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            run_campaign(campaign, out, jobs=jobs, progress=False)
            wall = time.perf_counter() - start
            start = time.perf_counter()
            write_report(campaign, read_runs(Path(out) / "runs.csv", tuple(campaign.factors)), Path(out))
            report = time.perf_counter() - start
        print(f"| {jobs} | {wall:.1f} | {report:.1f} | {60 * total / wall:.0f} | {total * args.duration / wall:.0f} |")


if __name__ == "__main__":
    main()
