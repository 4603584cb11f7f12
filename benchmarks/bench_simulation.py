"""Wall time of the 200 s paper scenario and the share of plant, estimator and controller per step, side by
side for the estimator variants (ratios against the paper scenario). The variants run interleaved, round by
round, so that a slow phase of this shared machine hits them alike; the best of the rounds is reported.

    python benchmarks/bench_simulation.py [--repeat 3] [--duration 200]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.model import Model  # noqa: E402
from runtime.scenario import Scenario, load_scenario  # noqa: E402
from runtime.simulation import simulate  # noqa: E402

PAPER = load_scenario(ROOT / "scenarios" / "paper_80pct.toml")
DEFAULT = Scenario()     # nominal sensors, reduced form, information law
VARIANTS = {
    "paper (fifo, pinv)": (PAPER, {}),
    "max_min_eig stack": (PAPER, {"estimator": {"stack": "max_min_eig"}}),
    "gradient law": (PAPER, {"estimator": {"law": "gradient"}}),
    "torque drive": (PAPER, {"drive": "torque"}),
    "QP prioritization": (PAPER, {"controller": {"prioritization": "qp"}}),
    "default (nominal sensors, reduced, information)": (DEFAULT, {}),
    "default, momentum form": (DEFAULT, {"estimator": {"form": "momentum"}}),
    "default, QP": (DEFAULT, {"controller": {"prioritization": "qp"}}),
}


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=3, help="runs per variant (the fastest is reported)")
    parser.add_argument("--duration", type=float, default=200.0, help="simulated seconds")
    args = parser.parse_args()
    model = Model.load()
    scenarios = {name: base.replace(duration=args.duration, **changes) for name, (base, changes) in VARIANTS.items()}
    best = {}
    for _ in range(args.repeat):                     # interleaved: one run of every variant per round
        for name, scenario in scenarios.items():
            s = simulate(model, scenario).summary
            if name not in best or s["wall_time_s"] < best[name]["wall_time_s"]:
                best[name] = s
    rows = []
    for name, s in best.items():
        steps = s["steps"]
        share = {k: v["total_s"] / steps * 1e6 for k, v in s["time_share"].items()}
        rows.append((name, s["wall_time_s"], share, steps))
    base = rows[0][1]
    print(f"{args.duration:g} s simulated at dt = 0.01 s ({rows[0][3]} steps), best of {args.repeat} interleaved "
          f"rounds, {cpu_model()}\n")
    print("| variant | wall (s) | ratio | plant (us/step) | estimator (us/step) | controller (us/step) | "
          "rest (us/step) |")
    print("|---|---|---|---|---|---|---|")
    for name, wall, share, steps in rows:
        rest = wall / steps * 1e6 - sum(share.values())
        print(f"| {name} | {wall:.2f} | {wall / base:.2f} | {share['plant']:.0f} | {share['estimator']:.0f} | "
              f"{share['controller']:.0f} | {rest:.0f} |")
    print("\nplant: the generated RK4 step (4 base-response evaluations in C); estimator: the update after the "
          "plant step (concurrent: regressor, scaling, stack and exact step; information: weights, accumulation, "
          "solve, projection); controller: Eq. (19)-(33); rest: sensors, screening, the rows and outlier test of "
          "the information law, logging and the loop.")


if __name__ == "__main__":
    main()
