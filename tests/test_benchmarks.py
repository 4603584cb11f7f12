"""The benchmark scripts run: each answers --help, and the quick ones print their table on a short setting (a
benchmark that no test runs broke unseen once: bench_functions overflowed its C buffers when the steps were
generated). Their figures are not checked: speed lives in the scripts' tables, never in tests."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import TESTS

BENCHMARKS = TESTS.parent / "benchmarks"
SHORT = {"bench_simulation.py": ["--rounds", "1", "--duration", "0.5", "--calls", "10"],
         "bench_prioritization.py": ["--steps", "20", "--passes", "1"],
         "bench_qp_step.py": ["--steps", "20"],
         "bench_qp_solvers.py": ["--steps", "20", "--random", "2"],
         "bench_memory.py": ["--long", "1"],
         "bench_results.py": ["--rounds", "1", "--duration", "1"],
         "bench_excite.py": ["--rounds", "1", "--evaluations", "8", "--window", "4"]}


def _run(script: str, *args: str, cwd=TESTS.parent) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCHMARKS / script), *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


@pytest.mark.parametrize("script", sorted(p.name for p in BENCHMARKS.glob("bench_*.py")))
def test_every_benchmark_answers_help(script):
    done = _run(script, "--help")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage:")


@pytest.mark.parametrize("script", sorted(SHORT))
def test_the_quick_benchmarks_print_their_table(script, tmp_path):
    done = _run(script, *SHORT[script], cwd=tmp_path)      # in a folder of their own: nothing left in the project
    assert done.returncode == 0, done.stderr[-2000:]
    assert "|---" in done.stdout, done.stdout[-2000:]
    assert not list(tmp_path.iterdir())
    if os.environ.get("CI"):     # .ci/run installs the ARM toolchain: its column left out there is a failure
        assert "not on PATH" not in done.stdout, done.stdout[:2000]     # (DAQP is the [bench] extra's: optional)
