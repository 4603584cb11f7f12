"""Wall time of whole runs and the per-step cost of their parts, the cases interleaved round by round in one
process (a slow phase of this shared machine hits them alike) and compared by paired ratios (each round's
ratio, then the median over the rounds).

Cases (every one `--duration` simulated seconds, default 200, dt = 0.01 s), each by the default engine (which runs
these scenarios by the C loop in its own process), stepwise (`--stepwise`: the Python loop, one generated call per
step and part) or `--engine c` (the C loop as an executable):
- paper_80pct: scenarios/paper_80pct.toml (noise-free, derivative form, the generated concurrent step), pinv;
- paper_80pct, qp: the same with prioritization = "qp";
- default: Scenario() (nominal sensors, reduced form, the generated information-law step), pinv;
- noise_free: scenarios/noise_free.toml (the default without noise);
- the C engine's loop column: the executable alone, writing its rows to a file (the summary's wall_time_s).

Per step: the means of the logs' plant_us, estimator_us and controller_us (the QP included; in process the C
loop's own clock around each call, stepwise Python's around each part: the screen and commit for the estimator),
and the rest of the loop (sensors, screening, logging, reading the rows back); the bare C calls: `call_unchecked`
in a tight loop on the inputs the last step of a run left in the buffers.

    python benchmarks/bench_simulation.py [--rounds 5] [--duration 200] [--calls 2000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from spacecl.runtime import model as model_module  # noqa: E402
from spacecl.runtime.engine import simulate_engine  # noqa: E402
from spacecl.runtime.model import Model  # noqa: E402
from spacecl.runtime.scenario import Scenario, load_scenario  # noqa: E402
from spacecl.runtime.simulation import simulate  # noqa: E402

PAPER = load_scenario(ROOT / "scenarios" / "paper_80pct.toml")
NOISE_FREE = load_scenario(ROOT / "scenarios" / "noise_free.toml")
QP = {"controller": {"prioritization": "qp"}}
CASES = {      # name: (scenario, changes, engine); "stepwise": the default engine with stepwise=True
    "paper_80pct": (PAPER, {}, "python"),
    "paper_80pct, stepwise": (PAPER, {}, "stepwise"),
    "paper_80pct, qp": (PAPER, QP, "python"),
    "paper_80pct, qp, stepwise": (PAPER, QP, "stepwise"),
    "default": (Scenario(), {}, "python"),
    "default, stepwise": (Scenario(), {}, "stepwise"),
    "noise_free": (NOISE_FREE, {}, "python"),
    "noise_free, --engine c": (NOISE_FREE, {}, "c"),
    "paper_80pct, --engine c": (PAPER, {}, "c"),
}
PAIRED = {"paper_80pct, stepwise": "paper_80pct", "paper_80pct, qp": "paper_80pct",     # case: the case it divides by
          "paper_80pct, qp, stepwise": "paper_80pct, stepwise", "default": "paper_80pct",
          "default, stepwise": "default", "noise_free": "paper_80pct", "noise_free, --engine c": "noise_free",
          "paper_80pct, --engine c": "paper_80pct"}
PARTS = ("plant", "estimator", "controller")
BARE = ("plant_step", "controller_step", "estimator_step", "concurrent_step", "qp_step")
LOOPS = {"paper_80pct": ("concurrent_step", "controller_step", "plant_step"),    # one step's C calls, in its order
         "default, noise_free": ("estimator_step", "controller_step", "plant_step")}


def cpu_model() -> str:
    path = Path("/proc/cpuinfo")
    for line in path.read_text().splitlines() if path.exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def run(model: Model, scenario: Scenario, engine: str) -> tuple[float, float, dict]:
    """(wall time of the whole call, of the loop, the summary); the loop: the summary's wall_time_s (the C engines:
    the executable alone, not building it or reading its rows)."""
    start = time.perf_counter()
    if engine in ("python", "stepwise"):
        result = simulate(model, scenario, stepwise=engine == "stepwise")
    else:
        result = simulate_engine(model, scenario, engine)
    return time.perf_counter() - start, result.summary["wall_time_s"], result.summary


def recorded_workspaces(model: Model, scenario: Scenario) -> list:
    """The workspaces a short stepwise run of `scenario` made, their buffers as its last step left them."""
    made = []
    original = model_module.Model.workspace

    def recording(self):
        made.append(original(self))
        return made[-1]

    model_module.Model.workspace = recording
    try:
        simulate(model, scenario, stepwise=True)
    finally:
        model_module.Model.workspace = original
    return made


def bare_inputs(model: Model) -> dict:
    """name -> CFunction whose inputs are those of a closed-loop step (qp_step: the controller step's task)."""
    found = {}
    for scenario in (PAPER.replace(duration=5.0), Scenario(duration=5.0)):
        for ws in recorded_workspaces(model, scenario):
            for name in BARE[:-1]:
                fn = getattr(ws, name)
                if name not in found and np.any(fn.inputs[fn.input_names.index("theta")]):
                    found[name] = fn
    ctl, qp = found["controller_step"], model.workspace().qp_step
    values = dict(zip(ctl.output_names, ctl.outputs)) | dict(zip(ctl.input_names, ctl.inputs))
    config = PAPER.controller
    lim = model.limits
    task = {"Hbmo": values["Hbmo"], "b": values["b"], "target": values["bound"], "theta": values["theta"],
            "dtheta": values["nu"][6:], "lower": lim.lower, "upper": lim.upper, "rate": lim.rate,
            "acceleration": lim.acceleration,
            "dt": PAPER.dt, "w": config.qp_slack_weight, "braking": config.qp_braking, "rel_tol": 1e-14}
    for name, buffer in zip(qp.input_names, qp.inputs):
        buffer[...] = task[name]
    found["qp_step"] = qp
    return found


def bare_us(fns, calls: int) -> float:
    """Mean time (us) of one round of calls to `fns` (each once, in order) over `calls` rounds back to back."""
    sequence = tuple(fn.call_unchecked for fn in fns)
    start = time.perf_counter()
    for _ in range(calls):
        for call in sequence:
            call()
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5, help="rounds; each runs every case once (default 5)")
    parser.add_argument("--duration", type=float, default=200.0, help="simulated seconds (default 200)")
    parser.add_argument("--calls", type=int, default=2000, help="calls per bare C timing (default 2000)")
    args = parser.parse_args()
    model = Model.load()
    scenarios = {name: (base.replace(duration=args.duration, **changes), engine)
                 for name, (base, changes, engine) in CASES.items()}
    bare = bare_inputs(model)
    load_before = os.getloadavg()
    walls = {name: [] for name in scenarios}
    loops = {name: [] for name in scenarios}
    parts = {name: [] for name in scenarios}
    c_calls = {name: [] for name in (*BARE, *LOOPS)}
    steps = next(iter(scenarios.values()))[0].steps
    for _ in range(args.rounds):                     # interleaved: every case once per round
        for name, (scenario, engine) in scenarios.items():
            wall, loop, s = run(model, scenario, engine)
            walls[name].append(wall)
            loops[name].append(loop)
            if engine in ("python", "stepwise"):
                parts[name].append([s["time_share"][p]["total_s"] / steps * 1e6 for p in PARTS])
        for name, fn in bare.items():
            c_calls[name].append(bare_us((fn,), args.calls))
        for name, sequence in LOOPS.items():
            c_calls[name].append(bare_us([bare[fn] for fn in sequence], args.calls))
    load_after = os.getloadavg()

    print(f"{args.duration:g} s simulated at dt = 0.01 s ({steps} steps), {args.rounds} interleaved rounds, "
          f"{cpu_model()} ({os.cpu_count()} cores), load average {load_before[0]:.2f} before, "
          f"{load_after[0]:.2f} after\n")
    print("| case | run (s), median | run (s), min | loop (s), median | paired ratio, median [min, max] | "
          "plant (us/step) | estimator (us/step) | controller (us/step) | rest (us/step) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, wall in walls.items():
        wall = np.array(wall)
        if name in PAIRED:
            ratio = wall / np.array(walls[PAIRED[name]])
            paired = f"{np.median(ratio):.2f} [{ratio.min():.2f}, {ratio.max():.2f}] of {PAIRED[name]}"
        else:
            paired = "1"
        if parts[name]:
            share = np.median(np.array(parts[name]), axis=0)
            rest = np.median(loops[name]) / steps * 1e6 - share.sum()
            cost = " | ".join(f"{v:.1f}" for v in (*share, rest))
        else:
            cost = " | ".join(["-"] * 4)
        print(f"| {name} | {np.median(wall):.2f} | {wall.min():.2f} | {np.median(loops[name]):.2f} | {paired} | "
              f"{cost} |")
    print("\nrun: the whole simulate() call (the C engine: packing the scenario, building and running embedded/loop.c, "
          "reading its rows back); loop: the summary's wall_time_s (in process: the C loop's calls and reading their "
          "rows back; the C engine: its executable alone, writing its rows to a file). "
          "Per step: means of the logs' channels (median over the rounds): in process the C loop's clock around each "
          "generated call, stepwise Python's around each part (estimator = the screen, where the information law's "
          "step runs, and the commit); controller includes the QP (the generated solver, qp_solver = 'generated'); "
          "rest = loop / steps minus the three: sensors, screening, logging, the loop itself.\n")
    print("| C function | bare call (us), median | min |")
    print("|---|---|---|")
    for name, times in c_calls.items():
        label = f"{model.name}_{name}" if name in BARE else f"a step of {name}: " + " + ".join(LOOPS[name])
        print(f"| {label} | {np.median(times):.2f} | {min(times):.2f} |")
    print(f"\nbare call: `call_unchecked` {args.calls} times back to back on the inputs a closed-loop step left "
          "(qp_step: the controller step's last task), once per round; a step: the step's three calls in turn, "
          f"{args.calls} times (the floor of a loop that calls them: each evicts the others' code from the caches).")


if __name__ == "__main__":
    main()
