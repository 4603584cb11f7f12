"""Wall time of the 200 s paper scenario and the share of plant, estimator and controller per step, side by
side for the estimator variants (ratios against the paper scenario).

    python benchmarks/bench_simulation.py [--repeat 3] [--duration 200]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.model import Model  # noqa: E402
from runtime.scenario import Scenario  # noqa: E402
from runtime.simulation import simulate  # noqa: E402

VARIANTS = {
    "paper (fifo, pinv)": {},
    "max_min_eig stack": {"estimator": {"stack": "max_min_eig"}},
    "gradient law": {"estimator": {"law": "gradient"}},
    "torque drive": {"drive": "torque"},
    "QP prioritization": {"controller": {"prioritization": "qp"}},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=3, help="runs per variant (the fastest is reported)")
    parser.add_argument("--duration", type=float, default=200.0, help="simulated seconds")
    args = parser.parse_args()
    model = Model.load()
    rows = []
    for name, changes in VARIANTS.items():
        scenario = Scenario(duration=args.duration).replace(**changes)
        best = min((simulate(model, scenario) for _ in range(args.repeat)), key=lambda r: r.summary["wall_time_s"])
        s = best.summary
        steps = s["steps"]
        share = {k: v["total_s"] / steps * 1e6 for k, v in s["time_share"].items()}
        rows.append((name, s["wall_time_s"], share, steps))
    base = rows[0][1]
    print(f"{args.duration:g} s simulated at dt = 0.01 s ({rows[0][3]} steps), best of {args.repeat}\n")
    print("| variant | wall (s) | ratio | plant (us/step) | estimator (us/step) | controller (us/step) | "
          "rest (us/step) |")
    print("|---|---|---|---|---|---|---|")
    for name, wall, share, steps in rows:
        rest = wall / steps * 1e6 - sum(share.values())
        print(f"| {name} | {wall:.2f} | {wall / base:.2f} | {share['plant']:.0f} | {share['estimator']:.0f} | "
              f"{share['controller']:.0f} | {rest:.0f} |")
    print("\nplant: the generated RK4 step (4 base-response evaluations in C); estimator: regressor call, "
          "scaling, stack and the exact step; controller: Eq. (19)-(33); rest: logging and the loop.")


if __name__ == "__main__":
    main()
