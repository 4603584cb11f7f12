"""Wall time of building a model's library: CasADi's one file compiled as the runtime compiled it before the
translation units (one `cc ... -shared` of `<model>.c`, codegen/emit.py `one_file`) against the runtime's build now
(runtime/library.py `build_library`: every translation unit compiled, as many at once as the machine has cores,
then one link), the same flags (runtime/library.py COMPILE_FLAGS) and a fresh cache for every build.

    python benchmarks/bench_build.py [--model tests/models/arm7_sat.toml ...] [--rounds 1]

Prints a Markdown table: model, its C, the two builds' wall and compiler CPU times (medians over the rounds, the two
builds in turn), with the CPU model and the commit. The machine's other load counts: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_simulation import cpu_model  # noqa: E402
from spacecl.codegen import emit  # noqa: E402
from spacecl.codegen.model_file import load_model  # noqa: E402
from spacecl.runtime.library import COMPILE_FLAGS, build_library, compiler  # noqa: E402
from spacecl import paths  # noqa: E402

MODELS = (ROOT / "tests" / "models" / "arm7_sat.toml", paths.MODELS_DIR / "paper6dof.toml")


def timed(build) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the compilers: user + system of the finished child processes) of build()."""
    before, start = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    build()
    wall, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime


def one_file(text: str, work: Path) -> tuple[float, float]:
    """Compile CasADi's one file into a library, as runtime/library.py did before the translation units."""
    (work / "one.c").write_text(text)
    return timed(lambda: subprocess.run([compiler(), *COMPILE_FLAGS, "-o", str(work / "libone.so"),
                                         str(work / "one.c"), "-lm"], check=True, capture_output=True))


def commit() -> str:
    done = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return (done.stdout.strip() or "unknown") + (" + uncommitted changes" if dirty else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, action="append", help="model file (repeatable; default: the 7-joint "
                        "test arm tests/models/arm7_sat.toml and paper6dof)")
    parser.add_argument("--rounds", type=int, default=1, help="builds of each kind per model (median)")
    args = parser.parse_args()
    rows = []
    for path in args.model or MODELS:
        spec = load_model(path)
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            folder = emit.write(spec, emit.source_label(path), work / "generated")
            one = emit.one_file(spec, emit.source_label(path))[f"{spec.name}.c"]
            units = paths.c_sources(paths.read_manifest(folder))
            old, new = [], []
            for r in range(args.rounds):
                old.append(one_file(one, work))
                new.append(timed(lambda: build_library(folder, work / f"cache{r}")))
        rows.append((spec.name, spec.n, len(one.encode()) / 1e6, len(units),
                     *(statistics.median(x[k] for x in runs) for runs in (old, new) for k in (0, 1))))
    jobs = os.cpu_count() or 1
    print(f"{cpu_model()}, {jobs} cores; commit {commit()}; {compiler()} {' '.join(COMPILE_FLAGS)}; "
          f"median of {args.rounds} round(s)\n")
    print(f"| model | joints | C (MB) | translation units | one file: wall (s) | CPU (s) | units, {jobs} at once, "
          "and the link: wall (s) | CPU (s) | wall ratio |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, n, size, count, old, old_cpu, new, new_cpu in rows:
        print(f"| {name} | {n} | {size:.2f} | {count} | {old:.1f} | {old_cpu:.1f} | {new:.1f} | {new_cpu:.1f} | "
              f"{new / old:.2f} |")


if __name__ == "__main__":
    main()
