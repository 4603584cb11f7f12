"""The C loop (`spacecl simulate SCENARIO --engine c`) of this checkout against the same loop of other commits: the
executables alone, run in turn round by round (a slow phase of this shared machine hits every build alike),
compared by paired ratios (each round's ratio to the first build, then the median over the rounds), with the
instructions each executes (valgrind's callgrind: the same count on every run, whatever the machine's phase).

    python benchmarks/bench_loop.py [--reference REV ...] [--rounds 20] [--scenario scenarios/paper_80pct.toml]
                                    [--instructions] [--goal 0.2]

Each build is made by its own commit's code (a `git worktree` of REV in a temporary folder, its library in a
cache of its own): `simulate_engine` of that tree runs the scenario once, its loop folder kept (the executable,
its data, its rows). Every round's rows must equal the first round's, bit for bit. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_simulation import cpu_model  # noqa: E402

# Run inside the build's own tree: one simulate_engine call whose loop folder is kept; prints the folder.
_BUILD = r"""
import importlib, sys, tempfile
from pathlib import Path
tree = Path.cwd()
prefix = ""
if "spacecl.runtime" in (tree / "runtime" / "cli.py").read_text():    # one package over the folders
    import spacecl
    spacecl.__path__.append(str(tree))        # spacecl.runtime, spacecl.codegen: this tree's folders
    prefix = "spacecl."
engine = importlib.import_module(prefix + "runtime.engine")
Model = importlib.import_module(prefix + "runtime.model").Model
load_scenario = importlib.import_module(prefix + "runtime.scenario").load_scenario

class Kept:
    def __init__(self, *args, **kwargs):
        self.name = tempfile.mkdtemp(prefix="bench-loop-", dir=sys.argv[2])
    def __enter__(self):
        return self.name
    def __exit__(self, *exc):
        print(self.name)

engine.tempfile.TemporaryDirectory = Kept
scenario = load_scenario(sys.argv[1])
engine.simulate_engine(Model.load(scenario.model), scenario, "c")
"""


def build(tree: Path, scenario: Path, scratch: Path, cache: Path) -> Path:
    """The loop folder of `tree`'s code for `scenario` (its executable `loop`, its rows `loop_rows.bin`)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "SPACECL_CACHE": str(cache),
           "SPACECL_GENERATED": str(tree / "generated")}
    done = subprocess.run([sys.executable, "-c", _BUILD, str(scenario), str(scratch)], cwd=tree, env=env,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"building the loop of {tree} failed:\n{done.stderr[-3000:]}")
    return Path(done.stdout.split()[-1])


def run_once(folder: Path) -> tuple[float, float, bytes]:
    """(wall s, CPU s, the rows) of one run of the loop in `folder`."""
    out = folder / "bench_rows.bin"
    with out.open("wb") as f:
        start = time.perf_counter()
        process = subprocess.Popen([str(folder / "loop")], stdout=f)
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - start
    if status != 0:
        raise SystemExit(f"{folder}/loop exited with status {status}")
    return wall, usage.ru_utime + usage.ru_stime, out.read_bytes()


def instructions(folder: Path) -> int | None:
    """Instructions the loop executes (callgrind's total), or None without valgrind."""
    out = folder / "callgrind.out"
    try:
        done = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", str(folder / "loop")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    except FileNotFoundError:
        return None
    found = re.search(r"Collected : (\d+)", done.stderr)
    return int(found.group(1)) if found else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", action="append", default=[], metavar="REV",
                        help="a commit to compare with (repeatable)")
    parser.add_argument("--rounds", type=int, default=20, help="rounds; each runs every build once (default 20)")
    parser.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper_80pct.toml")
    parser.add_argument("--instructions", action="store_true", help="also count instructions (valgrind, ~1 min)")
    parser.add_argument("--goal", type=float, default=0.2, help="count the rounds under this many s (default 0.2)")
    parser.add_argument("--json", type=Path, help="write the figures there too")
    args = parser.parse_args()
    scenario = args.scenario.resolve()
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        scratch = Path(tmp)
        trees = {"this checkout": ROOT}
        for rev in args.reference:
            tree = scratch / f"tree-{len(trees)}"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                           capture_output=True)
            trees[rev] = tree
        try:
            folders = {label: build(tree, scenario, scratch, scratch / f"cache-{i}")
                       for i, (label, tree) in enumerate(trees.items())}
            figures = measure(folders, args.rounds, args.instructions)
        finally:
            for rev in args.reference:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(trees[rev])],
                               capture_output=True)
    report(figures, args, scenario)


def measure(folders: dict[str, Path], rounds: int, count: bool) -> dict:
    labels = list(folders)
    walls, cpus, rows = {k: [] for k in labels}, {k: [] for k in labels}, {}
    loads = [os.getloadavg()[0]]
    for r in range(rounds):
        for label in labels if r % 2 == 0 else labels[::-1]:
            wall, cpu, data = run_once(folders[label])
            if rows.setdefault(label, data) != data:
                raise SystemExit(f"{label}: round {r} wrote other rows than round 0")
            walls[label].append(wall)
            cpus[label].append(cpu)
    loads.append(os.getloadavg()[0])
    first = labels[0]
    return {"labels": labels, "wall": walls, "cpu": cpus, "loads": loads,
            "same_rows": {label: rows[label] == rows[first] for label in labels},
            "instructions": {label: instructions(folders[label]) if count else None for label in labels}}


def report(figures: dict, args, scenario: Path) -> None:
    labels, walls, cpus = figures["labels"], figures["wall"], figures["cpu"]
    first = labels[0]
    print(f"C loop of {scenario.name}, {args.rounds} rounds, {cpu_model()}, {os.cpu_count()} cores, load average "
          f"{figures['loads'][0]:.2f} before, {figures['loads'][1]:.2f} after\n")
    print("| build | wall (s), median [min, max] | rounds under "
          f"{args.goal} s | paired wall ratio, median [min, max] | CPU (s), median | paired CPU ratio | "
          "instructions | rows equal to the first build's |")
    print("|---|---|---|---|---|---|---|---|")
    for label in labels:
        wall, cpu = walls[label], cpus[label]
        ratio = [a / b for a, b in zip(wall, walls[first])]
        cpu_ratio = [a / b for a, b in zip(cpu, cpus[first])]
        count = figures["instructions"][label]
        print(f"| {label} | {statistics.median(wall):.3f} [{min(wall):.3f}, {max(wall):.3f}] | "
              f"{sum(w < args.goal for w in wall)} of {len(wall)} | {statistics.median(ratio):.2f} "
              f"[{min(ratio):.2f}, {max(ratio):.2f}] | {statistics.median(cpu):.3f} | "
              f"{statistics.median(cpu_ratio):.2f} | {'-' if count is None else f'{count:,}'} | "
              f"{'yes' if figures['same_rows'][label] else 'no'} |")
    if args.json:
        args.json.write_text(json.dumps({**figures, "cpu_model": cpu_model(), "scenario": str(scenario)}, indent=2))


if __name__ == "__main__":
    main()
