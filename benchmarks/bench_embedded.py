"""Code size and stack of every generated function on Cortex-M, and the float variant's accuracy under QEMU;
writes docs/embedded.md (linked from the README and generated/<model>/README.md) and prints the table.

    python benchmarks/bench_embedded.py [--model paper6dof] [--out docs/embedded.md]

Builds: M4F float (generated/<model>/float, -mfpu=fpv4-sp-d16), M4F double (the double C on the same
core: every double operation in software), M7 double (-mfpu=fpv5-d16). Flags: arm-none-eabi-gcc -O2
-ffp-contract=off -fstack-usage, the strict warnings of codegen/cross.py. .text is the function's own code
plus its wrapper; stack includes what the functions it calls need (the RK4 steps call the response).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from codegen import cross  # noqa: E402
from spacecl.paths import GENERATED_DIR, read_manifest  # noqa: E402
from runtime.model import Model  # noqa: E402

BUILDS = (("M4F float", "float", "mps2-an386"), ("M4F double", "double", "mps2-an386"),
          ("M7 double", "double", "mps2-an500"))


def internal_functions(c_text: str) -> tuple[dict[str, int], dict[int, set[int]]]:
    """(public name -> index of its casadi_f, call graph index -> callees) from the generated C."""
    owner = {m.group(1): int(m.group(2)) for m in re.finditer(r"/\* (\w+):\(.*?\*/\nstatic int casadi_f(\d+)\(", c_text)}
    calls = {}
    bodies = re.split(r"\nstatic int casadi_f(\d+)\(", c_text)
    for index, body in zip(bodies[1::2], bodies[2::2]):
        calls[int(index)] = {int(j) for j in re.findall(r"\bcasadi_f(\d+)\(", body.split("\n}\n")[0])}
    return owner, calls


def measure(model: str, real: str, board: str, work: Path) -> dict[str, tuple[int, int]]:
    """Public function -> (.text bytes, stack bytes) for one build."""
    src = cross.source_folder(model, real) / f"{model}.c"
    obj = work / f"{real}-{board}.o"
    cross.compile_object(src, cross.BOARDS[board], obj, extra=("-fstack-usage",))
    sizes, stack = {}, {}
    for line in subprocess.run(["arm-none-eabi-nm", "-S", "--size-sort", str(obj)], check=True, capture_output=True,
                               text=True).stdout.splitlines():
        _, size, _, name = line.split()
        name = name.split(".")[0]            # gcc's clones (f5.constprop.0) count as the function
        sizes[name] = sizes.get(name, 0) + int(size, 16)
    for line in obj.with_suffix(".su").read_text().splitlines():
        location, size, _ = line.split("\t")
        name = location.rsplit(":", 1)[1].split(".")[0]
        stack[name] = max(stack.get(name, 0), int(size))
    owner, calls = internal_functions(src.read_text())

    def internal(i):
        return f"{model}__f{i}"

    def total_stack(i, seen=()):
        return stack.get(internal(i), 0) + max((total_stack(j, seen + (i,)) for j in calls.get(i, ()) if j not in seen),
                                                default=0)

    return {name: (sizes.get(name, 0) + sizes.get(internal(i), 0), stack.get(name, 0) + total_stack(i))
            for name, i in owner.items()}


def float_accuracy(model: str, work: Path) -> dict[str, float]:
    """Largest normwise relative error over each function's outputs, float on the M4F against the host."""
    manifest = read_manifest(GENERATED_DIR / model)
    host = Model.load(model)
    cases = cross.fixed_inputs(manifest, host.h_true)
    board = cross.BOARDS["mps2-an386"]
    results = cross.parse(cross.run(cross.build_harness(model, "float", board, cases, work / "qemu"), board),
                          manifest, "float")
    return {e["name"]: max(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300)
                           for a, b in zip(results[e["short"]], host.evaluate(e["short"], *cases[e["short"]])))
            for e in manifest["functions"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="paper6dof")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "embedded.md")
    args = parser.parse_args()
    missing = cross.missing_tools()
    if missing:
        sys.exit(f"missing cross tools {missing}: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm")
    manifest = read_manifest(GENERATED_DIR / args.model)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        builds = {label: measure(args.model, real, board, work) for label, real, board in BUILDS}
        accuracy = float_accuracy(args.model, work)
    header = ("| function | instructions | " + " | ".join(f"{b[0]} .text (kB) | {b[0]} stack (kB)" for b in BUILDS)
              + " | float error on the M4F |")
    rows = [header, "|---|---|" + "---|---|" * len(BUILDS) + "---|"]
    totals = {label: 0 for label, _, _ in BUILDS}
    for entry in manifest["functions"]:
        name = entry["name"]
        cells = []
        for label, _, _ in BUILDS:
            text, stack = builds[label][name]
            totals[label] += text
            cells.append(f"{text / 1000:.1f} | {stack / 1000:.2f}")
        rows.append(f"| `{entry['short']}` | {entry['n_instructions']} | " + " | ".join(cells)
                    + f" | {accuracy[name]:.1e} |")
    rows.append("| all | | " + " | ".join(f"{totals[label] / 1000:.1f} | " for label, _, _ in BUILDS) + " |")
    table = "\n".join(rows)
    ratio = totals["M4F double"] / totals["M4F float"]
    text = f"""# `{args.model}` on Cortex-M

Generated by `python benchmarks/bench_embedded.py` (arm-none-eabi-gcc -O2 -ffp-contract=off -fstack-usage; QEMU
mps2-an386 for the accuracy). The float variant is `generated/{args.model}/float/`; "M4F double" is the double C
built for the same single-precision FPU, where every double operation runs in software.

{table}

The float build is {ratio:.1f}x smaller than soft double on the M4F. "instructions" is CasADi's count of the
function's own operations (the RK4 steps call the response function four times: their count is of the calls).
Float error: largest normwise relative error of any output against the host's double, on inputs rounded to
float32. The double build on the M7 (mps2-an500) reproduced the host's outputs to the last bit in the parity tests
(`tests/test_embedded.py`, tolerance 1e-13).
"""
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
