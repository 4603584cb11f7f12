"""What writing the results costs, as a user runs it: the whole `spacecl simulate SCENARIO --out DIR --no-plots`
command (a fresh process: start-up, the run, its series and summary written) in three cases, interleaved round by
round (the order rotated) so that the machine's drift falls on every case alike:

- `parquet`: the default, the series as Parquet parts;
- `nothing`: the same run keeping almost nothing (`--every` beyond the run: its first and last rows);
- `csv`: the default and `--csv` (series.csv as well).

Printed: per case the median wall time, the loop's own time (summary.json's wall_time_s), the bytes written, and
the median over rounds of the paired ratio to `nothing` in the same round. The goal of issue 23 is the default's
ratio within 1.5.

    python benchmarks/bench_results.py [--scenario scenarios/paper_80pct.toml] [--rounds 5] [--duration S]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_build import commit  # noqa: E402
from benchmarks.bench_simulation import cpu_model  # noqa: E402

CASES = {"parquet": [], "nothing": ["--every", "100000000"], "csv": ["--csv"]}


def scenario_file(source: Path, duration: float | None, work: Path) -> Path:
    """The scenario to run: `source`, or a copy of it with `duration` (the lines of the file kept otherwise)."""
    if duration is None:
        return source
    text = source.read_text()
    if "duration" not in tomllib.loads(text):
        raise SystemExit(f"{source}: no top-level duration to replace; give the scenario without --duration")
    lines = [f"duration = {duration}" if line.split("=")[0].strip() == "duration" else line
             for line in text.splitlines()]
    path = work / source.name
    path.write_text("\n".join(lines) + "\n")
    return path


def run(scenario: Path, out: Path, options: list[str]) -> dict:
    """One command in its own process: its wall time, the loop's time, the bytes it wrote."""
    command = [sys.executable, "-m", "spacecl.runtime.cli", "simulate", str(scenario), "--out", str(out),
               "--no-plots", "--quiet", *options]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=out.parent)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    loop = json.loads((out / "summary.json").read_text())["summary"]["wall_time_s"]
    disk = sum(path.stat().st_size for path in out.rglob("*") if path.is_file())
    return {"wall": wall, "loop": loop, "disk": disk}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper_80pct.toml")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of the three cases (medians)")
    parser.add_argument("--duration", type=float, help="run the scenario for this long instead (s)")
    args = parser.parse_args()
    names = list(CASES)
    measured = {name: [] for name in names}
    with tempfile.TemporaryDirectory(prefix="spacecl-bench-results-") as tmp:
        work = Path(tmp)
        scenario = scenario_file(args.scenario.resolve(), args.duration, work)
        run(scenario, work / "warm", [])          # the library built and cached before anything is timed
        for r in range(args.rounds):
            for name in names[r % len(names):] + names[:r % len(names)]:
                measured[name].append(run(scenario, work / f"{name}{r}", CASES[name]))
    print(f"CPU: {cpu_model()}; commit {commit()}; {args.rounds} rounds, interleaved; "
          f"`spacecl simulate {args.scenario.name} --out DIR --no-plots`"
          + (f", duration {args.duration:g} s" if args.duration else "") + "\n")
    print("| case | options | command, median (s) | the loop, median (s) | written (MB) | paired ratio to nothing |")
    print("|---|---|---|---|---|---|")
    nothing = np.array([m["wall"] for m in measured["nothing"]])
    for name in names:
        wall = np.array([m["wall"] for m in measured[name]])
        print(f"| {name} | {' '.join(CASES[name]) or '(default)'} | {np.median(wall):.2f} "
              f"| {np.median([m['loop'] for m in measured[name]]):.2f} "
              f"| {np.median([m['disk'] for m in measured[name]]) / 1e6:.1f} | {np.median(wall / nothing):.2f} |")


if __name__ == "__main__":
    main()
