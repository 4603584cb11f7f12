"""Per-call cost of every generated function, side by side: a C loop, the runtime from Python (unchecked
hot-loop path and checked call), the CasADi Function from Python, and Pinocchio's crba + nonLinearEffects;
plus operation counts and the time to generate and to compile.

    python benchmarks/bench_functions.py [--model paper6dof] [--json out.json]

Prints a Markdown table (the README's). Ratios are against the C loop of the same function. Pinocchio's C++
against the generated C in one interleaved run: benchmarks/bench_dynamics.py.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_simulation import cpu_model  # noqa: E402
from spacecl.codegen import cross, emit, symbolic  # noqa: E402
from spacecl.codegen.model_file import load_model  # noqa: E402
from spacecl.runtime.library import COMPILE_FLAGS, build_library  # noqa: E402
from spacecl.runtime.model import Model  # noqa: E402
from spacecl import paths  # noqa: E402

RUNTIME_FLAGS = [f for f in COMPILE_FLAGS if f not in ("-fPIC", "-shared", "-std=c99")]
C_LOOP = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "%(model)s.h"
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static casadi_real w[%(sz_w)d];
static casadi_int iw[%(sz_iw)d];
#define BENCH(fn, arg, res) do { \
  long k, reps = %(reps)d; double t0, best = 1e30; int r; \
  for (r = 0; r < 5; ++r) { t0 = now(); for (k = 0; k < reps; ++k) fn(arg, res, iw, w, 0); \
    if (now() - t0 < best) best = now() - t0; } \
  printf("%%s %%.1f\n", #fn, 1e9 * best / reps); } while (0)
%(buffers)s
int main(void) {
%(calls)s
  return 0;
}
"""


def _c_array(name: str, values: np.ndarray | None, size: int, const: bool) -> str:
    body = "" if values is None else " = {" + ", ".join(repr(float(v)) for v in values.ravel(order="F")) + "}"
    return f"static {'const ' if const else ''}casadi_real {name}[{max(size, 1)}]{body};"


def c_loops(folder: Path, manifest: dict, inputs: dict[str, list], reps: int, builds: dict[str, list[str]],
            rounds: int) -> dict[str, dict]:
    """ns per call of each function for every build (label -> compile flags), against the folder alone, each
    function called on `inputs[name]` (the runtime's inputs, column-major), its buffers sized from the manifest.

    The executables run alternately, `rounds` times each, so that a slow phase of the machine hits every build
    alike; each function's figure is its best over the rounds (each run: best of 5 runs of `reps` calls).
    """
    model = manifest["model"]
    buffers, calls = [], []
    for i, f in enumerate(manifest["functions"]):
        args = [f"in_{i}_{k}" for k in range(len(f["inputs"]))]
        results = [f"out_{i}_{k}" for k in range(len(f["outputs"]))]
        for name, port, value in zip(args, f["inputs"], inputs[f["name"]]):
            buffers.append(_c_array(name, np.asarray(value, dtype=float), int(np.prod(port["shape"])), True))
        buffers += [_c_array(name, None, int(np.prod(port["shape"])), False)
                    for name, port in zip(results, f["outputs"])]
        calls.append(f"  {{ const casadi_real* arg[{f['work']['sz_arg']}] = {{{', '.join(args)}}}; "
                     f"casadi_real* res[{f['work']['sz_res']}] = {{{', '.join(results)}}}; "
                     f"BENCH({f['name']}, arg, res); }}")
    work = [f["work"] for f in manifest["functions"]]
    source = C_LOOP % {"model": model, "reps": reps, "buffers": "\n".join(buffers), "calls": "\n".join(calls),
                       "sz_w": max(1, *(x["sz_w"] for x in work)), "sz_iw": max(1, *(x["sz_iw"] for x in work))}
    best: dict[str, dict] = {label: {} for label in builds}
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "bench.c"
        src.write_text(source)
        exes = {}
        for i, (label, flags) in enumerate(builds.items()):
            exes[label] = Path(tmp) / f"bench{i}"
            units = [str(folder / unit) for unit in paths.c_sources(manifest)]
            subprocess.run(["cc", "-std=c99", *flags, "-I", str(folder), str(src), *units, "-o", str(exes[label]),
                            "-lm"], check=True)
        for _ in range(rounds):
            for label, exe in exes.items():
                out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
                for line in out.splitlines():
                    name, ns = line.split()[0], float(line.split()[1])
                    best[label][name] = min(best[label].get(name, ns), ns)
    return best


def per_call_us(fn, number: int) -> float:
    """Best of 5 timeit repeats, in microseconds per call."""
    return 1e6 * min(timeit.repeat(fn, number=number, repeat=5)) / number


def pinocchio_us(spec, number: int) -> tuple[float, float] | None:
    """crba and crba + nonLinearEffects from Python on the same model, or None without `pin`."""
    try:
        import pinocchio as pin
        sys.path.insert(0, str(ROOT / "tests"))
        from conftest import chain_dict
        from reference.pinocchio_ref import PinocchioChain
    except ImportError:
        return None
    ref = PinocchioChain(chain_dict(spec))
    q, v = pin.randomConfiguration(ref.model), np.random.default_rng(0).normal(size=ref.model.nv)
    crba = per_call_us(lambda: pin.crba(ref.model, ref.data, q), number)
    both = per_call_us(lambda: (pin.crba(ref.model, ref.data, q), pin.nonLinearEffects(ref.model, ref.data, q, v)), number)
    return crba, both


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="paper6dof")
    parser.add_argument("--reps", type=int, default=20000, help="calls per timing run")
    parser.add_argument("--rounds", type=int, default=3, help="alternate runs of the -O2 and native C loops")
    parser.add_argument("--json", type=Path, help="also write the numbers as JSON")
    args = parser.parse_args()

    path = paths.MODELS_DIR / f"{args.model}.toml"
    spec = load_model(path)
    start = time.perf_counter()
    sym = symbolic.build(spec)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    emit.render(spec, emit.source_label(path))
    render_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        folder = emit.write(spec, emit.source_label(path), Path(tmp))
        start = time.perf_counter()
        build_library(folder, Path(tmp) / "cache")
        compile_s = time.perf_counter() - start
    model = Model.load(args.model)
    folder = paths.GENERATED_DIR / args.model
    c_bytes = sum((folder / unit).stat().st_size for unit in paths.c_sources(model.manifest))
    ws = model.workspace()
    by_short = cross.fixed_inputs(model.manifest, model.h_true)     # the parity runs' inputs, every function's
    inputs = {entry["name"]: by_short[entry["short"]] for entry in model.manifest["functions"]}
    loops = c_loops(folder, model.manifest, inputs, args.reps, {"-O2": ["-O2", "-ffp-contract=off"],
                                                                "native": RUNTIME_FLAGS},
                    args.rounds)
    c_ns, native_ns = loops["-O2"], loops["native"]
    rows = []
    number = max(args.reps // 4, 1000)
    for entry in model.manifest["functions"]:
        fn = getattr(ws, entry["short"])
        for buffer, value in zip(fn.inputs, inputs[entry["name"]]):
            buffer[:] = value
        casadi_fn = sym.function(entry["short"])
        rows.append({
            "function": entry["short"], "instructions": entry["n_instructions"], "c_ns": c_ns[entry["name"]],
            "native_ns": native_ns[entry["name"]],
            "unchecked_us": per_call_us(fn.call_unchecked, number),
            "checked_us": per_call_us(lambda: model.evaluate(entry["short"], *inputs[entry["name"]]), number // 4),
            "casadi_us": per_call_us(lambda: casadi_fn(*inputs[entry["name"]]), number // 10),
        })
    pin = pinocchio_us(spec, number)

    print(f"model {args.model} on {cpu_model()}: symbolic build {build_s:.2f} s, C generation {render_s:.2f} s, "
          f"compile (-O2, shared) {compile_s:.1f} s; C source {c_bytes / 1e3:.0f} kB\n")
    print("| function | instructions | C loop -O2 (ns) | C loop native (ns) | runtime unchecked (us) | "
          "overhead over C (us) | runtime checked (us) | CasADi Function (us) | CasADi / unchecked |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['function']} | {r['instructions']} | {r['c_ns']:.0f} | {r['native_ns']:.0f} | "
              f"{r['unchecked_us']:.2f} | {r['unchecked_us'] - r['native_ns'] / 1e3:.2f} | {r['checked_us']:.1f} | "
              f"{r['casadi_us']:.1f} | {r['casadi_us'] / r['unchecked_us']:.0f}x |")
    print(f"\nC loop -O2: -O2 -ffp-contract=off; native: {' '.join(RUNTIME_FLAGS)}, the flags the runtime builds "
          f"with (not -fPIC -shared); the two alternate, {args.rounds} runs each, best kept. "
          "Overhead = runtime unchecked - C loop native.")
    if pin:
        dyn = next(r for r in rows if r["function"] == "dynamics")
        print(f"\nPinocchio from Python: crba {pin[0]:.2f} us, crba + nonLinearEffects {pin[1]:.2f} us; "
              f"our H + c through the runtime {dyn['unchecked_us']:.2f} us "
              f"({pin[1] / dyn['unchecked_us']:.1f}x faster), in the C loop {dyn['native_ns']:.0f} ns.")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "pinocchio_us": pin, "symbolic_build_s": build_s,
                                         "render_s": render_s, "compile_s": compile_s}, indent=2))


if __name__ == "__main__":
    main()
