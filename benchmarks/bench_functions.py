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
from codegen import emit, symbolic  # noqa: E402
from codegen.layout import example_inputs  # noqa: E402
from codegen.spec import load_model  # noqa: E402
from runtime.library import build_library  # noqa: E402
from runtime.model import Model  # noqa: E402
from spacecl import paths  # noqa: E402

C_LOOP = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "%(model)s.h"
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static casadi_real in[8][200], out[4][200], w[4096];
static casadi_int iw[256];
#define BENCH(fn, nin, nout) do { \
  const casadi_real* arg[fn##_SZ_ARG]; casadi_real* res[fn##_SZ_RES]; long k, reps = %(reps)d; double t0, best = 1e30; int r; \
  for (k = 0; k < nin; ++k) arg[k] = in[k]; for (k = 0; k < nout; ++k) res[k] = out[k]; \
  for (r = 0; r < 5; ++r) { t0 = now(); for (k = 0; k < reps; ++k) { in[2][0] += 1e-9; fn(arg, res, iw, w, 0); } \
    if (now() - t0 < best) best = now() - t0; } \
  printf("%%s %%.1f\n", #fn, 1e9 * best / reps); } while (0)
int main(void) {
  int i, j;
  for (i = 0; i < 8; ++i) for (j = 0; j < 200; ++j) in[i][j] = 0.1 + 0.01 * j;
  for (i = 0; i < 8; ++i) { in[i][3] = 1.0; in[i][4] = in[i][5] = in[i][6] = 0.0; }  /* unit quaternion in qb */
  in[0][3] = 0.9; in[0][4] = 0.3; in[0][5] = 0.3; in[0][6] = 0.0954451150103322;
  for (i = 0; i < 8; ++i) in[i][0] = 1.0 / 30;   /* a positive 1/m wherever h lands */
%(calls)s
  return 0;
}
"""


def c_loops(folder: Path, manifest: dict, reps: int, builds: dict[str, list[str]], rounds: int) -> dict[str, dict]:
    """ns per call of each function for every build (label -> compile flags), against the folder alone.

    The executables run alternately, `rounds` times each, so that a slow phase of the machine hits every build
    alike; each function's figure is its best over the rounds (each run: best of 5 runs of `reps` calls).
    """
    model = manifest["model"]
    calls = "\n".join(f"  BENCH({f['name']}, {len(f['inputs'])}, {len(f['outputs'])});" for f in manifest["functions"])
    best: dict[str, dict] = {label: {} for label in builds}
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "bench.c"
        src.write_text(C_LOOP % {"model": model, "reps": reps, "calls": calls})
        exes = {}
        for i, (label, flags) in enumerate(builds.items()):
            exes[label] = Path(tmp) / f"bench{i}"
            subprocess.run(["cc", "-std=c99", *flags, "-I", str(folder), str(src), str(folder / f"{model}.c"), "-o",
                            str(exes[label]), "-lm"], check=True)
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


def sample_inputs(model: Model, names, rng):
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    pool = {"qb": np.r_[rng.normal(size=3), quat], "theta": rng.normal(size=model.n),
            "nu": rng.normal(size=6 + model.n), "dnu": rng.normal(size=6 + model.n), "h": model.h_true.copy(),
            "ddtheta": rng.normal(size=model.n), "tau": rng.normal(size=model.n), "dt": np.array([0.01]),
            "h_hat": model.h_true.copy(), **example_inputs(model.manifest, quat[::-1])}
    pool["hr"] = model.reduced_parameters(model.h_true).hr
    return [pool[name] for name in names]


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
    loops = c_loops(folder, model.manifest, args.reps, {"-O2": ["-O2", "-ffp-contract=off"],
                                                        "native": ["-O2", "-march=native", "-ffp-contract=off"]},
                    args.rounds)
    c_ns, native_ns = loops["-O2"], loops["native"]
    ws = model.workspace()
    rng = np.random.default_rng(0)
    rows = []
    number = max(args.reps // 4, 1000)
    for entry in model.manifest["functions"]:
        fn = getattr(ws, entry["short"])
        inputs = sample_inputs(model, fn.input_names, rng)
        for buffer, value in zip(fn.inputs, inputs):
            buffer[:] = value
        casadi_fn = sym.function(entry["short"])
        rows.append({
            "function": entry["short"], "instructions": entry["n_instructions"], "c_ns": c_ns[entry["name"]],
            "native_ns": native_ns[entry["name"]],
            "unchecked_us": per_call_us(fn.call_unchecked, number),
            "checked_us": per_call_us(lambda: model.evaluate(entry["short"], *inputs), number // 4),
            "casadi_us": per_call_us(lambda: casadi_fn(*inputs), number // 10),
        })
    pin = pinocchio_us(spec, number)

    print(f"model {args.model} on {cpu_model()}: symbolic build {build_s:.2f} s, C generation {render_s:.2f} s, "
          f"compile (-O2, shared) {compile_s:.1f} s; C source {len((folder / (args.model + '.c')).read_bytes()) / 1e3:.0f} kB\n")
    print("| function | instructions | C loop -O2 (ns) | C loop native (ns) | runtime unchecked (us) | "
          "overhead over C (us) | runtime checked (us) | CasADi Function (us) | CasADi / unchecked |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['function']} | {r['instructions']} | {r['c_ns']:.0f} | {r['native_ns']:.0f} | "
              f"{r['unchecked_us']:.2f} | {r['unchecked_us'] - r['native_ns'] / 1e3:.2f} | {r['checked_us']:.1f} | "
              f"{r['casadi_us']:.1f} | {r['casadi_us'] / r['unchecked_us']:.0f}x |")
    print(f"\nC loop -O2: -O2 -ffp-contract=off; native: -O2 -march=native -ffp-contract=off, the flags the runtime "
          f"builds with; the two alternate, {args.rounds} runs each, best kept. "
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
