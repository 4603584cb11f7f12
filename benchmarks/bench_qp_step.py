"""The generated QP step (codegen/qp.py) with and without skipping the calls after convergence.

`qp_solve` chains ITERATIONS + 1 calls of the SX `qp_iteration`. Without the short circuit each call runs (SX
evaluates both sides of its if_else, so a converged call still computes a Newton step); with it every call
after the first sits in a CasADi Switch (an `if` in the C) that passes the previous outputs through once they
were optimal. Both variants are generated and compiled here with the runtime's flags and timed through the same
ctypes wrapper, interleaved task by task (rotating order), on the tasks of a recorded QP run of the paper's
scenario, and on the same tasks with rel_tol = 0 (the optimality test then fails: every call runs, the worst
case). Times include the ctypes call (~1 us).

    python benchmarks/bench_qp_step.py [--steps 20000] [--tasks tasks.npz]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_qp_solvers import DT, compile_function, cpu_model, load_tasks  # noqa: E402
from spacecl.codegen import qp  # noqa: E402
from spacecl.runtime.model import Model  # noqa: E402
from spacecl.runtime.scenario import Scenario  # noqa: E402


def variant(n: int, short_circuit: bool):
    """qp_step with its qp_solve built with or without the short circuit (the names keep the C symbols apart)."""
    tag = "short" if short_circuit else "full"
    solve = qp.qp_solve(n, f"qp_solve_{tag}", qp.qp_iteration(n, f"qp_iteration_{tag}"), short_circuit=short_circuit)
    return qp.qp_step(n, f"qp_step_{tag}", qp.qp_bounds(n, f"qp_bounds_{tag}"), solve)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000, help="closed-loop steps of the paper run to record")
    parser.add_argument("--tasks", type=Path, help="an .npz of recorded tasks to reuse (written if missing)")
    args = parser.parse_args()
    model = Model.load()
    cfg = Scenario().controller
    tasks = load_tasks(model, args.steps, args.tasks)
    limits = model.limits.bounds()
    with tempfile.TemporaryDirectory() as tmp:
        functions = {"short circuit": compile_function(variant(model.n, True), Path(tmp))[0],
                     "every call": compile_function(variant(model.n, False), Path(tmp))[0]}
    names = list(functions)
    for rel_tol in (cfg.qp_rel_tol, 0.0):
        seconds = {name: np.empty(len(tasks)) for name in names}
        iterations = np.empty(len(tasks))
        for index, task in enumerate(tasks):
            for name in names[index % 2:] + names[:index % 2]:
                fn = functions[name]
                for buffer, value in zip(fn.inputs, (*task, *limits, DT, cfg.qp_slack_weight, cfg.qp_braking, rel_tol)):
                    buffer[...] = value
                t0 = time.perf_counter()
                fn.call_unchecked()
                seconds[name][index] = time.perf_counter() - t0
                iterations[index] = fn.outputs[4][0]
            a, b = (functions[name].outputs[0] for name in names)
            assert np.array_equal(a, b), f"task {index}: the variants differ"
        label = f"rel_tol = {rel_tol:g}" + (" (the default)" if rel_tol else " (never converged: the worst case)")
        print(f"\n{label}: iterations median {np.median(iterations):.0f}, max {iterations.max():.0f}\n")
        print("| qp_step | median (us) | p99 (us) | max (us) | median paired ratio to every call |")
        print("|---|---|---|---|---|")
        for name in names:
            t = seconds[name] * 1e6
            ratio = np.median(seconds[name] / seconds["every call"])
            print(f"| {name} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} | {t.max():.1f} | {ratio:.2f} |")
    print(f"\nCPU: {cpu_model()}; {len(tasks)} tasks recorded along a {len(tasks) * DT:g} s QP run of "
          "scenarios/paper_80pct.toml (Clarabel); both variants give the same command on every task")


if __name__ == "__main__":
    main()
