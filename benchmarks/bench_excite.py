"""`spacecl excite` as a user runs it: the whole design (runtime/excitation.py `design`), in one worker process and
in two, and the predicted run that dominates it, on the paper's arm.

The scenario is the paper's arm with nominal sensors and the QP, 30 s or twice the window (a short version of what
the command runs on a real arm), without an attitude bound: the time is measured, not the design. Each round runs the design with 1 and with 2 workers in alternating order and times one predicted run
alone; the table gives the medians and the median paired ratio of 2 workers to 1. Both designs must write the same
coefficients (the search does not depend on the process count).

    python benchmarks/bench_excite.py [--rounds 3] [--evaluations 200] [--window 20]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_build import commit  # noqa: E402
from bench_qp_solvers import cpu_model  # noqa: E402
from spacecl.runtime import excitation  # noqa: E402
from spacecl.runtime.model import Model  # noqa: E402
from spacecl.runtime.scenario import Scenario  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the interleaved designs")
    parser.add_argument("--evaluations", type=int, default=200, help="the design's predicted runs")
    parser.add_argument("--window", type=float, default=20.0, help="the predicted run's length (s)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    model = Model.load()
    scenario = Scenario().replace(duration=max(30.0, 2 * args.window), seed=3,
                                  controller={"prioritization": "qp", "amplitude": 0.4})
    predicted = excitation.prior_scenario(scenario, model, args.window)
    excitation.evaluate(model, predicted)          # warm-up: the C loop's library loaded before any timing
    names = ("1 worker", "2 workers")
    seconds = {name: [] for name in names}
    runs, one = [], []
    for round_ in range(args.rounds):
        designs = {}
        for name in names[round_ % 2:] + names[:round_ % 2]:
            t0 = time.perf_counter()
            designs[name] = excitation.design(model, scenario, window=args.window, evaluations=args.evaluations,
                                              attitude_bound=math.inf, workers=int(name[0]))
            seconds[name].append(time.perf_counter() - t0)
        assert np.array_equal(designs[names[0]].fourier_sin, designs[names[1]].fourier_sin), "the designs differ"
        runs.append(designs[names[0]].evaluations)
        t0 = time.perf_counter()
        excitation.evaluate(model, predicted)
        one.append(time.perf_counter() - t0)
    ratio = np.median(np.array(seconds[names[1]]) / np.array(seconds[names[0]]))
    print(f"\n| design ({args.evaluations} runs asked, {runs[0]} run, {args.window:g} s each) | median (s) | "
          "paired ratio to 1 worker |")
    print("|---|---|---|")
    for name in names:
        paired = np.median(np.array(seconds[name]) / np.array(seconds[names[0]]))
        print(f"| {name} | {np.median(seconds[name]):.2f} | {paired:.2f} |")
    print(f"| one predicted run | {np.median(one):.3f} | |")
    print(f"\n2 workers / 1: {ratio:.2f}. CPU: {cpu_model()}; commit {commit()}; {args.rounds} rounds; the search "
          "runs besides one verification run per design tried over the scenario's whole duration")


if __name__ == "__main__":
    main()
