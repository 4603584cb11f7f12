"""Memory of a run against its duration: `spacecl simulate` (series streamed to --out; the default engine, or
`--engine c`) for 200 s and a long run (default 10,000 s), each in a fresh process whose resident set (VmRSS)
is sampled while it runs; then the result folder is loaded back and checked against its summary.

Printed per case: steps, the peak RSS, the RSS when a tenth and nine tenths of the run were done (constant
memory: the two are equal to within the allocator's noise), wall time, the bytes on disk, and whether the
result loads (every row present, the last h equal to the summary's h_final). The peak of the long run against
the 200 s run's is the ratio that issue 9 asks to be below 2.

    python benchmarks/bench_memory.py [--long 10000] [--csv] [--every 1] [--engine python|c]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_simulation import cpu_model  # noqa: E402
from spacecl.runtime.results import SimulationResult  # noqa: E402


def _rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def run(duration: float, out: Path, csv: bool, every: int, engine: str) -> dict:
    """One `spacecl simulate` in its own process, its RSS sampled every 50 ms against its progress."""
    scenario = out.with_suffix(".toml")
    paper = (ROOT / "scenarios" / "paper_80pct.toml").read_text()
    assert "\nduration = 200.0" in paper
    scenario.write_text(paper.replace("\nduration = 200.0", f"\nduration = {duration}"))
    command = [sys.executable, "-m", "spacecl.runtime.cli", "simulate", str(scenario), "--out", str(out), "--no-plots",
               "--quiet", "--every", str(every), "--engine", engine] + (["--csv"] if csv else [])
    start = time.perf_counter()
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = []          # (seconds since start, RSS KiB)
    while process.poll() is None:
        rss = _rss_kib(process.pid)
        if rss is not None:
            samples.append((time.perf_counter() - start, rss))
        time.sleep(0.05)
    wall = time.perf_counter() - start
    _, err = process.communicate()
    if process.returncode != 0:
        raise RuntimeError(f"simulate {duration} s failed:\n{err[-2000:]}")
    times, rss = np.array(samples).T
    loop = json.loads((out / "summary.json").read_text())["summary"]["wall_time_s"]
    begin = wall - loop        # the loop ran in the last `loop` seconds, less the summary (small)

    def at(fraction: float) -> float:
        return float(np.interp(begin + fraction * loop, times, rss)) / 1024

    result = SimulationResult.load(out)
    t, h = result.series["t"], result.series["h"]
    kept = len(np.arange(0, round(duration / 0.01) + 1, every)) + (round(duration / 0.01) % every != 0)
    loads = len(t) == kept and np.array_equal(h[-1], result.summary["h_final"])
    disk = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"duration": duration, "steps": round(duration / 0.01), "peak": rss.max() / 1024, "tenth": at(0.1),
            "nine_tenths": at(0.9), "wall": wall, "disk": disk / 2**20, "loads": loads}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--long", type=float, default=10_000.0, help="the long run's duration (s)")
    parser.add_argument("--csv", action="store_true", help="write series.csv too (1.6 kB a step)")
    parser.add_argument("--every", type=int, default=1, help="keep every N-th row")
    parser.add_argument("--engine", default="python", choices=("python", "c"), help="the loop's engine")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="spacecl-bench-memory-") as tmp:
        rows = [run(d, Path(tmp) / f"run{int(d)}", args.csv, args.every, args.engine) for d in (200.0, args.long)]
    print(f"CPU: {cpu_model()}; engine: {args.engine}; csv: {args.csv}; every: {args.every}\n")
    print("| duration (s) | steps | peak RSS (MiB) | RSS at 10 % / 90 % of the loop (MiB) | wall (s) | on disk (MiB) "
          "| loads back |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['duration']:g} | {r['steps']:,} | {r['peak']:.0f} | {r['tenth']:.0f} / {r['nine_tenths']:.0f} "
              f"| {r['wall']:.1f} | {r['disk']:.0f} | {'yes' if r['loads'] else 'NO'} |")
    print(f"\npeak RSS, {rows[1]['duration']:g} s against 200 s: {rows[1]['peak'] / rows[0]['peak']:.2f}x")


if __name__ == "__main__":
    main()
