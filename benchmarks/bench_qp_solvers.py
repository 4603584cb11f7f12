"""The bounded QP of runtime/qp.py, solved by the candidates for heap-free C, against Clarabel:

- `generated`: codegen/qp.py's dual Newton step, the generated C (`<model>_qp_solve`) through the runtime;
- `qrqp`: CasADi's qrqp conic solver, code-generated C, compiled and called the same way;
- `daqp`: DAQP (pip `daqp`, its Python call: setup + solve of the C library);
- `clarabel`: runtime/qp.py's BoundedQP (what the closed loop uses), recorded tasks only.

The reference is Clarabel with tight tolerances (1e-12). Tasks: every step of a QP run of the paper's scenario
(bench_prioritization.recorded_tasks), and random instances (infeasible, rank-deficient, zero columns, fixed
joints, small slack weights). Times are per solve, the candidates interleaved task by task in one run.

    python benchmarks/bench_qp_solvers.py [--steps 20000] [--random 2000]
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import clarabel
import numpy as np
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_prioritization import recorded_tasks  # noqa: E402
from spacecl.codegen import qp as qp_codegen  # noqa: E402
from spacecl.runtime.library import CFunction  # noqa: E402
from spacecl.runtime.model import Model  # noqa: E402
from spacecl.runtime.qp import BoundedQP, joint_bounds  # noqa: E402
from spacecl.runtime.scenario import Scenario, load_scenario  # noqa: E402

DT = 0.01
REL_TOL = 1e-14
FLAGS = ["-O2", "-march=native", "-ffp-contract=off", "-fPIC", "-shared"]
M4F = ["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2",
       "-ffp-contract=off", "-c"]
HEAP = ("malloc", "calloc", "realloc", "free")


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


@contextlib.contextmanager
def tight_clarabel():
    """Clarabel solvers made inside get tolerances of 1e-12 (runtime/qp.py builds its settings itself)."""
    original = clarabel.DefaultSettings

    def tight():
        settings = original()
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
        settings.tol_ktratio = 1e-10
        return settings

    clarabel.DefaultSettings = tight
    try:
        yield
    finally:
        clarabel.DefaultSettings = original


def reference(n: int, w: float) -> BoundedQP:
    """runtime/qp.py's BoundedQP with tight tolerances; `solve_bounds` takes lo, hi instead of the joint state."""
    limits = Model.load().limits
    with tight_clarabel():
        return BoundedQP(n, limits.bounds(), DT, w, 400, Scenario().controller.qp_braking)


def solve_bounds(qp: BoundedQP, A, b, t, lo, hi):
    """BoundedQP.solve with the bounds given (its joint_bounds bypassed): (u, slack) or None."""
    import spacecl.runtime.qp as runtime_qp
    original = runtime_qp.joint_bounds
    runtime_qp.joint_bounds = lambda *args: (list(lo), list(hi), False)
    try:
        return qp.solve(A, b, t, None, None)
    finally:
        runtime_qp.joint_bounds = original


def load_tasks(model: Model, steps: int, path: Path | None = None) -> list:
    """(Hbmo, b, target, theta, dtheta) of `steps` steps of a QP run of the paper's scenario: read from the .npz at
    `path` when it exists, else recorded (and written there when `path` is given)."""
    keys = ("Hbmo", "b", "target", "theta", "dtheta")
    if path and path.is_file():
        data = np.load(path)
        return list(zip(*(data[k] for k in keys)))[:steps]
    tasks = recorded_tasks(model, steps, load_scenario(ROOT / "scenarios" / "paper_80pct.toml"))
    if path:
        np.savez(path, **{k: np.array([task[i] for task in tasks]) for i, k in enumerate(keys)})
    return tasks


def random_instances(rng, count: int):
    """(A, b, t, lo, hi, w) of five kinds in turn (see the module docstring)."""
    kinds = ("feasible", "infeasible", "rank2", "zero_cols", "fixed_joints")
    out = []
    for k in range(count):
        kind = kinds[k % len(kinds)]
        A = rng.normal(size=(3, 6)) * 10 ** rng.uniform(-1, 2)
        if kind == "rank2":
            A[2] = A[0] * rng.normal() + A[1] * rng.normal()
        if kind == "zero_cols":
            A[:, rng.choice(6, 3, replace=False)] = 0.0
        half = 10 ** rng.uniform(-2, 0.5, size=6)
        mid = rng.uniform(-1, 1, 6) * half * rng.choice([0, 1, 3], size=6)
        lo, hi = mid - half, mid + half
        if kind == "fixed_joints":
            fixed = rng.choice(6, 3, replace=False)
            lo[fixed] = hi[fixed]
        t = rng.normal(size=6) * 10 ** rng.uniform(-1, 1.5)
        b = A @ rng.uniform(lo, hi)
        if kind in ("infeasible", "rank2", "zero_cols"):
            b = b + rng.normal(size=3) * 10 ** rng.uniform(-1, 2)
        w = 1e5 if rng.uniform() < 0.5 else 10 ** rng.uniform(-1, 2)
        out.append((kind, A, b, t, lo, hi, w))
    return out


def _entry(fn: ca.Function) -> dict:
    """A manifest-like entry, so that runtime.library.CFunction wraps any compiled CasADi Function."""
    def ports(count, name, size):
        return [{"name": name(i), "shape": list(size(i))} for i in range(count)]
    return {"name": fn.name(), "inputs": ports(fn.n_in(), fn.name_in, fn.size_in),
            "outputs": ports(fn.n_out(), fn.name_out, fn.size_out),
            "work": {"sz_arg": fn.sz_arg(), "sz_res": fn.sz_res(), "sz_iw": fn.sz_iw(), "sz_w": fn.sz_w()}}


def compile_function(fn: ca.Function, folder: Path) -> tuple[CFunction, Path]:
    """fn as C (CasADi's code generator), compiled into a shared library: (wrapper, C file)."""
    source = folder / f"{fn.name()}.c"
    gen = ca.CodeGenerator(source.name, {"with_header": False, "casadi_int": "long long int"})
    gen.add(fn)
    gen.generate(str(folder) + "/")
    lib = folder / f"lib{fn.name()}.so"
    subprocess.run(["gcc", *FLAGS, source.name, "-o", lib.name, "-lm"], cwd=folder, check=True)
    return CFunction(ctypes.CDLL(str(lib)), _entry(fn)), source


def qrqp_function(n: int) -> ca.Function:
    """x = (u, s_plus, s_minus) of runtime/qp.py's QP by qrqp: inputs A, b, t, lo, hi, w; outputs u, slack, ok."""
    H = ca.DM(sp.block_diag([np.eye(n), np.zeros((6, 6))]).toarray())
    a_sparsity = ca.Sparsity.dense(3, n + 6)
    solver = ca.conic("qrqp_solver", "qrqp", {"h": ca.DM(H).sparsity(), "a": a_sparsity},
                      {"print_iter": False, "print_header": False, "error_on_fail": False, "max_iter": 1000})
    A, b, t = ca.MX.sym("Hbmo", 3, n), ca.MX.sym("b", 3), ca.MX.sym("target", n)
    lo, hi, w = ca.MX.sym("lo", n), ca.MX.sym("hi", n), ca.MX.sym("w")
    a = ca.horzcat(A, -ca.MX.eye(3), ca.MX.eye(3))
    g = ca.vertcat(-t, w * ca.MX.ones(6))
    result = solver(h=ca.MX(H), g=g, a=a, lba=b, uba=b, lbx=ca.vertcat(lo, ca.MX.zeros(6)),
                    ubx=ca.vertcat(hi, ca.inf * ca.MX.ones(6)))
    x = result["x"]
    return ca.Function("qrqp_step", [A, b, t, lo, hi, w], [x[:n], x[n:n + 3] - x[n + 3:]],
                       ["Hbmo", "b", "target", "lo", "hi", "w"], ["ddtheta", "slack"])


def daqp_solve(A, b, t, lo, hi, w):
    """(u, slack, ok) by DAQP: x = (u, s_plus, s_minus), the semidefinite Hessian by its proximal iterations."""
    import daqp
    n = len(t)
    H = np.diag(np.r_[np.ones(n), np.zeros(6)])
    f = np.r_[-t, np.full(6, w)]
    Aeq = np.hstack([A, -np.eye(3), np.eye(3)])
    upper = np.r_[hi, np.full(6, 1e30), b]
    lower = np.r_[lo, np.zeros(6), b]
    sense = np.r_[np.zeros(n + 6), np.full(3, 5)].astype(np.int32)   # 5: equality
    x, _, exitflag, _ = daqp.solve(H, f, Aeq, upper, lower, sense)
    return x[:n], x[n:n + 3] - x[n + 3:], exitflag >= 1


def _tool(cmd: list[str]) -> str:
    """A cross tool's stdout; on failure a RuntimeError that shows the command and the tool's own stderr."""
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {done.returncode}):\n{done.stderr or done.stdout}")
    return done.stdout


def cross_missing() -> list[str]:
    """The ARM tools that the M4F size column needs and PATH lacks."""
    return [tool for tool in ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm") if shutil.which(tool) is None]


def object_size(source: Path, folder: Path, real: str) -> tuple[int, bool]:
    """(.text bytes on the M4F, heap symbols referenced) of a generated C file, double or float."""
    obj = folder / f"{source.stem}_{real}.o"
    _tool([*M4F, f"-Dcasadi_real={real}", str(source), "-o", str(obj)])
    text = _tool(["arm-none-eabi-size", "-A", str(obj)])
    size = sum(int(line.split()[1]) for line in text.splitlines() if line.startswith(".text"))
    undefined = _tool(["arm-none-eabi-nm", "-u", str(obj)])
    return size, any(sym in undefined.split() for sym in HEAP)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000, help="closed-loop steps of the paper run to record")
    parser.add_argument("--random", type=int, default=2000, help="random instances")
    parser.add_argument("--tasks", type=Path, help="an .npz of recorded tasks to reuse (written if missing)")
    args = parser.parse_args()
    model = Model.load()
    cfg = Scenario().controller
    limits = tuple(a.tolist() for a in model.limits.bounds())
    recorded = load_tasks(model, args.steps, args.tasks)
    w = cfg.qp_slack_weight
    cases = []
    for A, b, t, theta, dtheta in recorded:
        lo, hi, _ = joint_bounds(theta, dtheta, DT, *limits, cfg.qp_braking)
        cases.append(("recorded", A, b, t, np.array(lo), np.array(hi), w, theta, dtheta))
    cases += [(*case, None, None) for case in random_instances(np.random.default_rng(0), args.random)]

    runtime_qp = BoundedQP(model.n, model.limits.bounds(), DT, w, cfg.qp_max_iter, cfg.qp_braking)
    references = {}
    ours = model.workspace().qp_solve
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        qrqp, qrqp_source = compile_function(qrqp_function(model.n), folder)
        _, ours_source = compile_function(qp_codegen.qp_step(model.n, "qp_step_alone"), folder)
        missing = cross_missing()
        if missing:     # the size column needs the ARM toolchain; the solver columns do not
            print(f"{', '.join(missing)} not on PATH (apt-get install gcc-arm-none-eabi): the M4F size column is "
                  "left out\n")
            sizes = {}
        else:
            sizes = {name: object_size(src, folder, "float") + object_size(src, folder, "double")
                     for name, src in (("generated", ours_source), ("qrqp", qrqp_source))}

    def run_ours(A, b, t, lo, hi, w):
        for buffer, value in zip(ours.inputs, (A, b, t, lo, hi, w, REL_TOL)):
            buffer[...] = value
        ours.call_unchecked()
        return ours.outputs[0].copy(), ours.outputs[1].copy(), bool(ours.outputs[2])

    def run_qrqp(A, b, t, lo, hi, w):
        for buffer, value in zip(qrqp.inputs, (A, b, t, lo, hi, w)):
            buffer[...] = value
        qrqp.call_unchecked()
        u, slack = (out.copy() for out in qrqp.outputs)
        return u, slack, bool(np.all(np.isfinite(u)))

    candidates = {"generated": run_ours, "qrqp": run_qrqp, "daqp": daqp_solve}
    if importlib.util.find_spec("daqp") is None:
        print("daqp is not installed (pip install -e \".[bench]\"): its column is left out\n")
        del candidates["daqp"]
    results = {name: {} for name in (*candidates, "clarabel")}     # name -> case index -> (seconds, output)
    refs = []
    for index, (kind, A, b, t, lo, hi, w_case, theta, dtheta) in enumerate(cases):
        order = list(candidates.items())
        order = order[index % len(order):] + order[:index % len(order)]    # interleaved, rotating order
        for name, solve in order:
            t0 = time.perf_counter()
            out = solve(A, b, t, lo, hi, w_case)
            results[name][index] = (time.perf_counter() - t0, out)
        if kind == "recorded":
            t0 = time.perf_counter()
            step = runtime_qp.solve(A, b, t, theta, dtheta)
            results["clarabel"][index] = (time.perf_counter() - t0,
                                          None if step is None else (step.ddtheta, step.slack, True))
        if w_case not in references:
            references[w_case] = reference(model.n, w_case)
        refs.append(solve_bounds(references[w_case], A, b, t, lo, hi))

    print(f"CPU: {cpu_model()}; {len(recorded)} tasks recorded along a {len(recorded) * DT:g} s QP run of "
          f"scenarios/paper_80pct.toml, {args.random} random instances; reference: Clarabel with tolerances 1e-12\n")
    print("| solver (tasks) | solves | failures | max abs diff u | max abs diff slack | solves > 1e-6 | median (us) | "
          "p99 (us) | max (us) | median paired ratio to generated | M4F .text float / double (B) | heap |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for subset in ("recorded", "random"):
        for name, by_case in results.items():
            indices = [i for i in by_case if (cases[i][0] == "recorded") == (subset == "recorded")]
            if not indices:
                continue
            du, ds, bad, fails = [], [], 0, 0
            for i in indices:
                out, ref = by_case[i][1], refs[i]
                if out is None or not out[2]:
                    fails += 1
                    continue
                if ref is None:
                    continue
                slack = np.abs(out[1]).max() if np.ndim(out[1]) else out[1]
                du.append(np.abs(out[0] - ref.ddtheta).max())
                ds.append(abs(slack - ref.slack))
                bad += max(du[-1], ds[-1]) > 1e-6
            t = np.array([by_case[i][0] for i in indices]) * 1e6
            ratio = np.median([by_case[i][0] / results["generated"][i][0] for i in indices])
            size = sizes.get(name)
            size_text = f"{size[0]} / {size[2]}" if size else "-"
            heap = ("yes" if size[1] or size[3] else "no") if size else \
                ("yes (setup mallocs its workspace)" if name == "daqp" else "yes (Rust)" if name == "clarabel"
                 else "not measured")
            print(f"| {name} ({subset}) | {len(t)} | {fails} | {max(du, default=np.nan):.2e} | "
                  f"{max(ds, default=np.nan):.2e} | {bad} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} | "
                  f"{t.max():.1f} | {ratio:.2f} | {size_text} | {heap} |")
    failed_refs = sum(ref is None for ref in refs)
    print(f"\nreference failures (cases left out of the differences): {failed_refs}")

if __name__ == "__main__":
    main()
