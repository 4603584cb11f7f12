"""Instructions per call, code size and stack of every generated function of the manifest on Cortex-M, the float
variant's accuracy and the closed loop's instructions per step under QEMU; writes docs/embedded.md (linked from
the README and generated/<model>/README.md) and prints it.

    python benchmarks/bench_embedded.py [--model paper6dof] [--out docs/embedded.md]

Builds: M4F float (generated/<model>/float, -mfpu=fpv4-sp-d16), M4F double (the double C on the same
core: every double operation in software), M7 double (-mfpu=fpv5-d16). Flags: arm-none-eabi-gcc -O2
-ffp-contract=off -fstack-usage, the strict warnings of codegen/cross.py. .text is the function's code and that
of every generated function it calls (the steps call the model functions and their cores); stack includes what
the functions it calls need. Instructions: codegen/cross.py's harness under QEMU -icount (cross.counts), one call
on cross.fixed_inputs; the closed loop: embedded/loop.c as `spacecl simulate --engine qemu-m4f | qemu-m7` runs it.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from unittest import mock

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from spacecl.codegen import cross  # noqa: E402
from spacecl.paths import GENERATED_DIR, read_manifest  # noqa: E402
from spacecl.runtime.engine import simulate_engine  # noqa: E402
from spacecl.runtime.model import Model  # noqa: E402
from spacecl.runtime.scenario import load_scenario  # noqa: E402

BUILDS = (("M4F float", "float", "mps2-an386"), ("M4F double", "double", "mps2-an386"),
          ("M7 double", "double", "mps2-an500"))
LOOP_SCENARIO = ROOT / "scenarios" / "noise_free.toml"
LOOPS = {"M4F float": "qemu-m4f", "M7 double": "qemu-m7"}     # runtime/engine.py's boards and precisions
# Clocks assumed for the 100 Hz budget: common parts with these cores, and the MPS2 FPGA images' own SYSCLK.
CLOCKS = {"M4F": (("STM32F407 (Cortex-M4F)", 168e6), ("MPS2 AN386 FPGA", 25e6)),
          "M7": (("STM32F746 (Cortex-M7)", 216e6), ("MPS2 AN500 FPGA", 25e6))}
LOOP_STEP = 0.01       # s: 100 Hz


def internal_functions(c_text: str) -> tuple[dict[str, int], dict[int, set[int]]]:
    """(public name -> index of its casadi_f, call graph index -> callees) from the generated C (its translation
    units, which call a public function of another unit by its name)."""
    owner = {m.group(1): int(m.group(2)) for m in re.finditer(r"/\* (\w+):\(.*?\*/\nstatic int casadi_f(\d+)\(", c_text)}
    calls = {}
    bodies = re.split(r"\nstatic int casadi_f(\d+)\(", c_text)
    for index, body in zip(bodies[1::2], bodies[2::2]):
        body = body.split("\n}\n")[0]
        calls[int(index)] = {int(j) for j in re.findall(r"\bcasadi_f(\d+)\(", body)}
        calls[int(index)] |= {owner[name] for name in re.findall(r"\b(\w+)\(arg1, res1", body) if name in owner}
    return owner, calls


def measure(model: str, real: str, board: str, work: Path) -> tuple[dict[str, tuple[int, int]], int]:
    """(public function -> (.text bytes with its callees, stack bytes), the objects' .text bytes) for one build: every
    translation unit compiled (their internal functions have one numbering: casadi_f<i> is defined in one unit)."""
    sizes, stack, text = {}, {}, ""
    for src in cross.model_sources(model, real):
        obj = work / f"{real}-{board}-{src.stem}.o"
        cross.compile_object(src, cross.BOARDS[board], obj, extra=("-fstack-usage",))
        for line in subprocess.run(["arm-none-eabi-nm", "-S", "--size-sort", str(obj)], check=True,
                                   capture_output=True, text=True).stdout.splitlines():
            _, size, kind, name = line.split()
            if kind in "tT":                     # code (the r symbols are gcc's switch tables)
                name = name.split(".")[0]        # gcc's clones (f5.constprop.0) count as the function
                sizes[name] = sizes.get(name, 0) + int(size, 16)
        for line in obj.with_suffix(".su").read_text().splitlines():
            location, size, _ = line.split("\t")
            name = location.rsplit(":", 1)[1].split(".")[0]
            stack[name] = max(stack.get(name, 0), int(size))
        text += src.read_text()
    owner, calls = internal_functions(text)

    def internal(i):
        return f"{model}__f{i}"

    def total_stack(i, seen=()):
        return stack.get(internal(i), 0) + max((total_stack(j, seen + (i,)) for j in calls.get(i, ()) if j not in seen),
                                                default=0)

    def closure(i, seen=()):
        return {i}.union(*(closure(j, seen + (i,)) for j in calls.get(i, ()) if j not in seen))

    return ({name: (sizes.get(name, 0) + sum(sizes.get(internal(j), 0) for j in closure(i)),
                    stack.get(name, 0) + total_stack(i)) for name, i in owner.items()}, sum(sizes.values()))


def harness_counts(model: str, real: str, board: str, cases: dict, work: Path) -> tuple[str, dict[str, int]]:
    """What the harness (every function once on `cases`) prints on a board under -icount, and its instructions per
    call, which must equal the count from QEMU's log of every instruction executed."""
    b = cross.BOARDS[board]
    elf = cross.build_harness(model, real, b, cases, work / f"{real}-{board}")
    output = cross.run(elf, b, options=cross.ICOUNT)
    counts, traced = cross.counts(output), cross.trace_counts(elf, b, model)
    if counts != traced:
        raise RuntimeError(f"{real} on {board}: the timer's counts {counts} are not the trace's {traced}")
    return output, counts


def float_accuracy(manifest: dict, host: Model, cases: dict, output: str) -> tuple[dict[str, float], dict[str, tuple]]:
    """(largest normwise relative error over each function's outputs but the QP's iteration count, float on the M4F
    (its harness output) against the host; short name -> (float's, host's iteration count))."""
    results = cross.parse(output, manifest, "float")
    errors, iterations = {}, {}
    for entry in manifest["functions"]:
        short = entry["short"]
        errors[short] = 0.0
        for port, ours, theirs in zip(entry["outputs"], results[short], host.evaluate(short, *cases[short])):
            if port["name"] == "iterations":
                iterations[short] = (int(ours[0]), int(theirs[0]))
            else:
                errors[short] = max(errors[short], np.linalg.norm(ours - theirs) / max(np.linalg.norm(theirs), 1e-300))
    return errors, iterations


def step_cases(manifest: dict, host: Model, cases: dict) -> list[str]:
    """What each function with a diagnostics output did on `cases` (the host's diagnostics, field = value)."""
    lines = []
    for entry in manifest["functions"]:
        ports = [p["name"] for p in entry["outputs"]]
        diagnostics = [name for name in ports if name.endswith("_diagnostics") and name in manifest["layouts"]]
        if diagnostics:
            values = host.evaluate(entry["short"], *cases[entry["short"]])[ports.index(diagnostics[0])]
            fields = ", ".join(f"{f['name']} = {values[f['offset']]:.3g}" for f in manifest["layouts"][diagnostics[0]]
                               if f["size"] == 1)
            lines.append(f"`{entry['short']}`: {fields}")
    return lines


def loop_counts(host: Model, engine: str) -> tuple[np.ndarray, int]:
    """(instructions of every full step of embedded/loop.c on LOOP_SCENARIO, the estimator's failed updates), run by
    runtime.engine exactly as `spacecl simulate --engine` runs it, but with QEMU under -icount and its output kept
    (cross.step_counts)."""
    outputs, run = [], cross.run

    def counted_run(elf, board, timeout=60.0, options=()):
        outputs.append(run(elf, board, timeout, options + cross.ICOUNT))
        return outputs[-1]

    with mock.patch.object(cross, "run", counted_run):
        result = simulate_engine(host, load_scenario(LOOP_SCENARIO), engine)
    # counted in single precision; in double a failed update ends the run (SimulationDiverged)
    return np.array(cross.step_counts(outputs[-1])), result.summary.get("estimator_failures", 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="paper6dof")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "embedded.md")
    args = parser.parse_args()
    missing = cross.missing_tools()
    if missing:
        sys.exit(f"missing cross tools {missing}: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm")
    manifest = read_manifest(GENERATED_DIR / args.model)
    host = Model.load(args.model)
    cases = cross.fixed_inputs(manifest, host.h_true)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        builds = {label: measure(args.model, real, board, work) for label, real, board in BUILDS}
        runs = {label: harness_counts(args.model, real, board, cases, work) for label, real, board in BUILDS}
    counts = {label: run[1] for label, run in runs.items()}
    accuracy, iterations = float_accuracy(manifest, host, cases, runs["M4F float"][0])
    loops = {label: loop_counts(host, engine) for label, engine in LOOPS.items()}
    header = ("| function | CasADi ops | " + " | ".join(f"{b[0]} instructions | {b[0]} .text (kB) | {b[0]} stack (kB)"
                                                       for b in BUILDS) + " | float error on the M4F |")
    rows = [header, "|---|---|" + "---|---|---|" * len(BUILDS) + "---|"]
    for entry in manifest["functions"]:
        short = entry["short"]
        unfit = " (unfit)" if short in cross.FLOAT_UNFIT else ""
        cells = []
        for label, real, _ in BUILDS:
            code, stack = builds[label][0][entry["name"]]
            cells.append(f"{counts[label][short]}{unfit if real == 'float' else ''} | {code / 1000:.1f} | "
                         f"{stack / 1000:.2f}")
        rows.append(f"| `{short}` | {entry['n_instructions']} | " + " | ".join(cells)
                    + f" | {accuracy[short]:.1e}{unfit} |")
    rows.append("| all | | " + " | ".join(f" | {builds[label][1] / 1000:.1f} | " for label, _, _ in BUILDS) + " | |")
    table = "\n".join(rows)
    ratio = builds["M4F double"][1] / builds["M4F float"][1]
    budget = ["| build (engine) | steps | median instructions per step | max | clock | cycles per 10 ms "
              "| max step / cycles per 10 ms |", "|---|---|---|---|---|---|---|"]
    for label, (steps, _) in loops.items():
        for part, hz in CLOCKS[label.split()[0]]:
            budget.append(f"| {label} (`{LOOPS[label]}`) | {len(steps)} | {int(np.median(steps))} | {steps.max()} | "
                          f"{part}, {hz / 1e6:.0f} MHz | {hz * LOOP_STEP:.0f} | {steps.max() / (hz * LOOP_STEP):.1%} |")
    flight = {label: counts[label]["estimator_step"] + counts[label]["controller_step"] for label, _, _ in BUILDS}
    (m4f_part, m4f_hz), (m7_part, m7_hz) = CLOCKS["M4F"][0], CLOCKS["M7"][0]
    failures, loop_steps = loops["M4F float"][1], load_scenario(LOOP_SCENARIO).steps
    m7_share, m4f_share = flight["M7 double"] / (m7_hz * LOOP_STEP), flight["M4F double"] / (m4f_hz * LOOP_STEP)
    cases_text = "\n".join(f"- {line}" for line in step_cases(manifest, host, cases))
    iterations_text = ", ".join(f"`{name}` {ours} in float, {theirs} in double" for name, (ours, theirs)
                                in iterations.items())
    text = f"""# `{args.model}` on Cortex-M

Generated by `python benchmarks/bench_embedded.py` (arm-none-eabi-gcc -O2 -ffp-contract=off -fstack-usage; QEMU
mps2-an386 and mps2-an500). The float variant is `generated/{args.model}/float/`; "M4F double" is the double C
built for the same single-precision FPU, where every double operation runs in software. Every function of
`manifest.json` has a row.

**Instructions** are the guest instructions QEMU executes for one call, from the function's first instruction to
its return, inclusive, on the inputs of `codegen/cross.py` `fixed_inputs` (below): whatever it calls is counted
too (the model functions and cores a step calls, libm, the `__aeabi_*` soft-double helpers). How: under `-icount
shift=10` QEMU's virtual clock advances 2^10 ns per executed guest instruction (qemu-system(1), `-icount`), and
timer 0 of the boards' CMSDK APB subsystem runs at their 25 MHz SYSCLK (QEMU's hw/arm/mps2.c), so it ticks 25.6
times per instruction and a count is exact; the harness (`codegen/cross.py`, `embedded/counter.h`) restarts the
timer, calls the function and reads the timer, and a reference function of one instruction (`bx lr`) called the
same way gives the constant offset. Checked: this run found every count of the table equal to the number of
instructions QEMU logs one by one for the same call (`-singlestep -d exec,nochain`, `cross.trace_counts`; the
test `test_instruction_counts_equal_the_executed_instruction_trace` checks `reduced_parameters` and `plant_step`),
{min(min(c.values()) for c in counts.values())} to {max(max(c.values()) for c in counts.values())} instructions;
an interval of more than 2^32 ticks (167 million instructions) is refused, not wrapped.

They are instructions, not cycles: QEMU models no pipeline, memory or cache. A Cortex-M4F issues one instruction
at a time and takes one cycle or more for each (a load up to two, `vdiv.f32` and `vsqrt.f32` fourteen), so on it
the count is a lower bound of the cycles (more with flash wait states); a Cortex-M7 can issue two instructions a
cycle, so there cycles can be as few as half the count (divides and square roots take more than one). The
generated code branches on data only in CasADi's selects and null checks and in libm (`sin`, `cos`, `sqrt`; on the
M4F also `fminf` and `fmaxf`, newlib calls through `__fpclassifyf` where the M7's FPU has `vminnm`/`vmaxnm`: most
of the M4F's float count of the `qp_` functions; the soft-double helpers of "M4F double"); a step computes all its cases and the QP iterates a fixed number
of times, so a count changes little with the inputs (the closed loop below shows how little). On these inputs the
steps took these cases (the host's diagnostics):

{cases_text}

{table}

.text is the function's code and that of every generated function it calls (what linking it alone takes, libm
excluded); "all" is the whole object, every function once. Stack includes what the functions it calls need (libm
excluded). The float build is {ratio:.1f}x smaller than soft double on the M4F. "CasADi ops" is CasADi's count of
the function's own operations (a call is one). Float error: largest normwise relative error of any output against
the host's double, on inputs rounded to float32, the QP's iteration count left out (single precision may stop a
step sooner or later; here {iterations_text}). "(unfit)": the float build of the step is not accurate
(`codegen/cross.py` FLOAT_UNFIT: its normal equations lose their digits in single precision; the tests require it
finite only); its count is of the float code all the same. The double build on the M7 (mps2-an500) reproduced the
host's outputs to the last bit in the parity tests (`tests/test_embedded.py`, tolerance 1e-13).

## The closed loop at 100 Hz
`embedded/loop.c` (estimator step, controller step, plant step, the loop's copies) as `spacecl simulate
{LOOP_SCENARIO.relative_to(ROOT)} --engine qemu-m4f | qemu-m7` runs it, under `-icount`: the instructions of each
step, from the end of one row's output to the start of the next (about 7 of them are the output function's own
return and entry), over every step of the run but the first (which follows no output).

{chr(10).join(budget)}

A 100 Hz loop has 10 ms a step. On the M4F a step's instructions are a lower bound of its cycles, so the share of
the 10 ms it needs is at least the last column; on the M7 dual issue can make it as little as half that. The plant
step is the simulation's truth, not flight software: a target runs the estimator and the controller steps,
{flight["M7 double"]} instructions in double on the M7 on the inputs above ({m7_share:.1%} of 10 ms on the
{m7_part} at {m7_hz / 1e6:.0f} MHz) and {flight["M4F float"]} in float on the M4F. But in float the estimator's
update failed at {failures} of the M4F loop's {loop_steps} steps (single precision, above): the M4F float count is
that of a loop whose estimator runs, not of one that identifies. In double on the M4F, in software, the two take
{flight["M4F double"]} instructions: {m4f_share:.0%} of the 10 ms of the {m4f_part} at {m4f_hz / 1e6:.0f} MHz at one
instruction a cycle, {"more than the step has: they do not fit 100 Hz there" if m4f_share > 1 else "at least"}.
"""
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
