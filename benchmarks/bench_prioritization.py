"""One prioritization step, side by side: the pseudoinverse law (Eq. 32-33) and the bounded QP (data
update + Clarabel solve, solver built once), on attitude tasks recorded along a closed-loop run.

    python benchmarks/bench_prioritization.py [--steps 2000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from spacecl.runtime.model import Model  # noqa: E402
from spacecl.runtime.qp import BoundedQP  # noqa: E402
from spacecl.runtime.scenario import Scenario  # noqa: E402
from spacecl.runtime.simulation import simulate  # noqa: E402
from tests.reference.controller import damped_pinv  # noqa: E402


def recorded_tasks(model: Model, steps: int, scenario: Scenario | None = None):
    """(Hbmo, b, target, theta, dtheta) at every step of a QP run of `steps` steps of `scenario` (default: the
    default scenario, nominal sensors), its prioritization set to "qp" by Clarabel (whose solve is spied on)."""
    scenario = (scenario or Scenario()).replace(duration=steps * 0.01, controller={"prioritization": "qp",
                                                                                   "qp_solver": "clarabel"})
    tasks = []
    original = BoundedQP.solve

    def spy(self, Hbmo, b, target, theta, dtheta):
        tasks.append((Hbmo.copy(), b.copy(), target.copy(), theta.copy(), dtheta.copy()))
        return original(self, Hbmo, b, target, theta, dtheta)

    BoundedQP.solve = spy
    try:
        simulate(model, scenario)
    finally:
        BoundedQP.solve = original
    return tasks


def timed(fn, tasks, passes: int) -> np.ndarray:
    """Per-step times (us) of the pass with the lowest median: this shared VM's speed drifts by 2x."""
    best = None
    for _ in range(passes):
        out = np.empty(len(tasks))
        for i, task in enumerate(tasks):
            t0 = time.perf_counter()
            fn(*task)
            out[i] = time.perf_counter() - t0
        if best is None or np.median(out) < np.median(best):
            best = out
    return best * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="closed-loop steps to record and replay")
    parser.add_argument("--passes", type=int, default=5, help="replays of the recorded steps (the best is shown)")
    args = parser.parse_args()
    model = Model.load()
    cfg = Scenario().controller
    tasks = recorded_tasks(model, args.steps)
    qp = BoundedQP(model.n, model.limits.bounds(), 0.01, cfg.qp_slack_weight, cfg.qp_max_iter, cfg.qp_braking)

    def pinv_step(Hbmo, b, target, theta, dtheta):
        pinv, _, _ = damped_pinv(Hbmo, cfg.sigma_min)
        return target + pinv @ (b - Hbmo @ target)

    def qp_step(Hbmo, b, target, theta, dtheta):
        return qp.solve(Hbmo, b, target, theta, dtheta)

    t_pinv, t_qp = timed(pinv_step, tasks, args.passes), timed(qp_step, tasks, args.passes)
    print(f"{len(tasks)} attitude tasks recorded along a {args.steps * 0.01:g} s QP run, replayed {args.passes} "
          "times in one process (the pass with the lowest median)\n")
    print("| step | median (us) | p99 (us) | max (us) | median ratio |")
    print("|---|---|---|---|---|")
    for name, t in (("pseudoinverse (Eq. 32-33)", t_pinv), ("bounded QP (update + solve)", t_qp)):
        print(f"| {name} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} | {t.max():.1f} | "
              f"{np.median(t) / np.median(t_pinv):.1f} |")


if __name__ == "__main__":
    main()
