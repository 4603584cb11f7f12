"""Generated H + c (the `dynamics` function) against Pinocchio's C++ crba + nonLinearEffects, in one process.

    python benchmarks/bench_dynamics.py [--model paper6dof] [--rounds 31] [--reps 20000] [--baseline REV]

Every contestant is a shared library loaded into one C driver, which times them round by round (each round
runs every contestant once, `reps` calls cycling over 64 random states, the order rotated every round), so
that a slow phase of this shared machine hits them alike. Ratios are paired: per round, the contestant's
time over the reference's in that same round; the table gives their median and range.

Contestants: the generated C of generated/<model>/ at -O2 and at -O2 -march=native (both -ffp-contract=off,
native is what the runtime builds with); the same H and c generated as two functions called one after the
other ("H and c apart"), the same two ways; with --baseline REV the generated C of that git revision, the
same two ways; Pinocchio's crba + nonLinearEffects (the free flyer and the model of tests/reference/pinocchio_ref.py,
with RX/RY/RZ joints for coordinate axes, Pinocchio's fastest), header-only at -O3 (-DNDEBUG). Pinocchio
fills only the upper triangle of its mass matrix and returns its own coordinates; the driver checks, for one
state, that both give the same H and c once mapped to the coordinates of docs/conventions.md.
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from benchmarks.bench_simulation import cpu_model  # noqa: E402
from spacecl.codegen import emit, symbolic  # noqa: E402
from spacecl.codegen.model_file import load_model  # noqa: E402
from conftest import chain_dict, random_state  # noqa: E402
from spacecl import paths  # noqa: E402
from spacecl.paths import CACHE_DIR  # noqa: E402
from tests.reference.pinocchio_ref import PinocchioChain  # noqa: E402

STATES = 64
C_FLAGS = {"-O2": ["-O2", "-ffp-contract=off"], "native": ["-O2", "-march=native", "-ffp-contract=off"]}

PIN_SOURCE = r"""
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/rnea.hpp>
using namespace pinocchio;
static Model *model; static Data *data;
static const double MASS[] = {%(mass)s}, A[][3] = {%(a)s}, B[][3] = {%(b)s}, INERTIA[][9] = {%(inertia)s};
static const double AXIS[][3] = {%(axis)s};
static JointIndex add(JointIndex parent, int i, const SE3& placement) {
  Eigen::Vector3d k(AXIS[i][0], AXIS[i][1], AXIS[i][2]);
  std::string name = "joint" + std::to_string(i + 1);
  if (k == Eigen::Vector3d::UnitX()) return model->addJoint(parent, JointModelRX(), placement, name);
  if (k == Eigen::Vector3d::UnitY()) return model->addJoint(parent, JointModelRY(), placement, name);
  if (k == Eigen::Vector3d::UnitZ()) return model->addJoint(parent, JointModelRZ(), placement, name);
  return model->addJoint(parent, JointModelRevoluteUnaligned(k), placement, name);
}
extern "C" void pin_setup(void) {
  model = new Model();
  model->gravity.setZero();
  JointIndex parent = model->addJoint(0, JointModelFreeFlyer(), SE3::Identity(), "base");
  Eigen::Vector3d offset(B[0][0], B[0][1], B[0][2]);
  for (int i = 0; i <= %(n)d; ++i) {
    if (i > 0) {
      parent = add(parent, i - 1, SE3(Eigen::Matrix3d::Identity(), offset));
      offset = Eigen::Vector3d(A[i][0] + B[i][0], A[i][1] + B[i][1], A[i][2] + B[i][2]);
    }
    model->appendBodyToJoint(parent, Inertia(MASS[i], Eigen::Vector3d(A[i][0], A[i][1], A[i][2]),
                                             Eigen::Map<const Eigen::Matrix3d>(INERTIA[i])), SE3::Identity());
  }
  data = new Data(*model);
}
/* crba + nonLinearEffects at (q, v); out gets M (column-major, upper triangle) and nle */
extern "C" void pin_dynamics(const double* q, const double* v, double* out) {
  Eigen::Map<const Eigen::VectorXd> qv(q, model->nq), vv(v, model->nv);
  crba(*model, *data, qv);
  nonLinearEffects(*model, *data, qv, vv);
  out[0] = data->M(0, model->nv - 1) + data->nle[model->nv - 1];
}
extern "C" void pin_dump(double* M, double* nle) {
  Eigen::Map<Eigen::MatrixXd>(M, model->nv, model->nv) = data->M;
  Eigen::Map<Eigen::VectorXd>(nle, model->nv) = data->nle;
}
"""

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
typedef long long int casadi_int;
typedef int (*casadi_fn)(const double**, double**, casadi_int*, double*, int);
typedef int (*work_fn)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
typedef void (*pin_fn)(const double*, const double*, double*);
#define S %(states)d
#define NV %(nv)d
static const double QB[S][7] = {%(qb)s}, THETA[S][NV - 6] = {%(theta)s}, NU[S][NV] = {%(nu)s}, H[10] = {%(h)s};
static const double PQ[S][NV + 1] = {%(pin_q)s}, PV[S][NV] = {%(pin_v)s};
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static void* open_or_die(const char* path) {
  void* lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
  if (!lib) { fprintf(stderr, "%%s\n", dlerror()); exit(1); }
  return lib;
}
/* a generated contestant is <model>_dynamics (H, c) or <model>_H and <model>_c called one after the other */
struct contestant { const char* label; casadi_fn fn[2]; pin_fn pin; casadi_int* iw; double* w; double out[2][NV * NV]; };
static const char* LABELS[] = {%(labels)s};
static const char* PATHS[] = {%(paths)s};
#define C (int)(sizeof(LABELS) / sizeof(*LABELS))
static struct contestant K[C];
static double sink;
static double run(struct contestant* k, long reps) {
  long i; double t0 = now(), chk[1];
  if (k->pin) {
    for (i = 0; i < reps; ++i) { k->pin(PQ[i %% S], PV[i %% S], chk); sink += chk[0]; }
  } else {
    const double* arg[4]; double* res[2] = {k->out[0], k->out[1]}; double* res_c[1] = {k->out[1]};
    arg[3] = H;
    for (i = 0; i < reps; ++i) {
      arg[0] = QB[i %% S]; arg[1] = THETA[i %% S]; arg[2] = NU[i %% S];
      k->fn[0](arg, res, k->iw, k->w, 0);
      if (k->fn[1]) k->fn[1](arg, res_c, k->iw, k->w, 0);
      sink += k->out[0][NV - 1] + k->out[1][NV - 1];
    }
  }
  return 1e9 * (now() - t0) / reps;
}
int main(int argc, char** argv) {
  int c, r, rounds = atoi(argv[1]); long reps = atol(argv[2]);
  for (c = 0; c < C; ++c) {
    void* lib = open_or_die(PATHS[c]);
    K[c].label = LABELS[c];
    K[c].pin = (pin_fn)dlsym(lib, "pin_dynamics");
    if (K[c].pin) { ((void (*)(void))dlsym(lib, "pin_setup"))(); }
    else {
      casadi_int sz_arg, sz_res, sz_iw = 0, sz_w = 0, iw, w; int f;
      const char* names[2][2] = {{"%(model)s_dynamics", "%(model)s_dynamics_work"}, {"%(model)s_c", "%(model)s_c_work"}};
      if (!dlsym(lib, names[0][0])) { names[0][0] = "%(model)s_H"; names[0][1] = "%(model)s_H_work"; }
      for (f = 0; f < 2; ++f) {
        K[c].fn[f] = (casadi_fn)dlsym(lib, names[f][0]);
        if (!K[c].fn[f]) continue;
        ((work_fn)dlsym(lib, names[f][1]))(&sz_arg, &sz_res, &iw, &w);
        if (iw > sz_iw) sz_iw = iw;
        if (w > sz_w) sz_w = w;
      }
      K[c].iw = calloc(sz_iw + 1, sizeof(casadi_int)); K[c].w = calloc(sz_w + 1, sizeof(double));
    }
    run(&K[c], 1);   /* state 0: dumped for the equality check */
    if (K[c].pin) { double M[NV * NV], nle[NV]; int i;
      ((void (*)(double*, double*))dlsym(lib, "pin_dump"))(M, nle);
      printf("dump %%s", LABELS[c]); for (i = 0; i < NV * NV; ++i) printf(" %%.17g", M[i]);
      for (i = 0; i < NV; ++i) printf(" %%.17g", nle[i]); printf("\n");
    } else { int i; printf("dump %%s", LABELS[c]);
      for (i = 0; i < NV * NV; ++i) printf(" %%.17g", K[c].out[0][i]);
      for (i = 0; i < NV; ++i) printf(" %%.17g", K[c].out[1][i]); printf("\n"); }
    run(&K[c], reps / 4);   /* warm-up */
  }
  for (r = 0; r < rounds; ++r) {
    printf("round %%d", r);
    for (c = 0; c < C; ++c) { int k = (c + r) %% C; printf(" %%s=%%.2f", K[k].label, run(&K[k], reps)); }
    printf("\n");
  }
  fprintf(stderr, "sink %%g\n", sink);
  return 0;
}
"""


def c_array(rows) -> str:
    return ", ".join("{" + ", ".join(repr(float(x)) for x in row) + "}" for row in rows)


def compile_generated(c_file: Path, folder: Path, flags: list[str], out: Path) -> Path:
    subprocess.run(["cc", "-std=c99", *flags, "-fPIC", "-shared", "-I", str(folder), str(c_file), "-o", str(out),
                    "-lm"], check=True)
    return out


def apart_source(spec, tmp: Path) -> Path:
    """The generated H and c as two functions `<model>_H` and `<model>_c` (same inputs), in one C file."""
    dynamics = symbolic.build(spec).function("dynamics")
    inputs = dynamics.sx_in()
    H, c = dynamics(*inputs)
    generator = ca.CodeGenerator(f"{spec.name}_apart.c", {**emit.CODEGEN_OPTIONS, "with_header": False})
    for name, out in (("H", H), ("c", c)):
        generator.add(ca.Function(f"{spec.name}_{name}", inputs, [out], symbolic.FUNCTION_OPTIONS))
    generator.generate(str(tmp) + "/")
    return tmp / f"{spec.name}_apart.c"


def pinocchio_library(spec) -> Path:
    """crba + nonLinearEffects header-only at -O3 against the headers of the `pin` wheel (cmeel prefix).

    The build takes minutes here, so the library is kept in the runtime's cache, keyed by source and command.
    """
    import casadi
    import pinocchio
    prefix = Path(pinocchio.__file__).resolve().parents[4]   # cmeel.prefix/lib/python3.x/site-packages/pinocchio
    eigen = Path(casadi.__file__).resolve().parent / "include" / "eigen3"
    if not (prefix / "include" / "pinocchio").is_dir() or not eigen.is_dir():
        raise SystemExit(f"no Pinocchio headers under {prefix}/include or no Eigen under {eigen}")
    chain = chain_dict(spec)
    source = PIN_SOURCE % {
        "n": spec.n, "mass": ", ".join(repr(float(m)) for m in chain["mass"]), "a": c_array(chain["a"]),
        "b": c_array(chain["b"]), "inertia": c_array(np.asarray(chain["inertia"]).reshape(-1, 9)),
        "axis": c_array(chain["axis"])}
    defines = ["-DNDEBUG", "-DBOOST_MPL_LIMIT_LIST_SIZE=30", "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
               "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS", "-DBOOST_FUSION_INVOKE_MAX_ARITY=12"]
    command = ["c++", "-std=c++17", "-O3", *defines, "-fPIC", "-shared", "-I", str(prefix / "include"),
               "-isystem", str(eigen)]
    version = subprocess.run(["c++", "--version"], check=True, capture_output=True, text=True).stdout
    key = hashlib.sha256("\n".join([source, *command, version]).encode()).hexdigest()[:16]
    out = CACHE_DIR / "bench" / f"pinocchio-{key}.so"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        src = out.with_suffix(".cpp")
        src.write_text(source)
        print(f"compiling Pinocchio at -O3 into {out} (minutes)", file=sys.stderr)
        subprocess.run([*command, str(src), "-o", str(out.with_suffix(".tmp"))], check=True)
        out.with_suffix(".tmp").rename(out)
    return out


def states(spec, ref: PinocchioChain):
    rng = np.random.default_rng(0)
    qb, theta, nu, pin_q, pin_v = [], [], [], [], []
    for _ in range(STATES):
        q, th, v = random_state(rng, spec.n)
        qb.append(q), theta.append(th), nu.append(v)
        pin_q.append(ref._q(q, th))
        pin_v.append(ref._T(q) @ v)
    return qb, theta, nu, pin_q, pin_v


def check_equal(dumps: dict, spec, ref: PinocchioChain, state) -> float:
    """Largest relative difference between every contestant's H, c and Pinocchio's, mapped to the coordinates of docs/conventions.md."""
    nv = 6 + spec.n
    qb, _, nu = state
    T = ref._T(qb)
    pin_values = dumps.pop("pinocchio")
    M = pin_values[:nv * nv].reshape(nv, nv, order="F")
    M = np.triu(M) + np.triu(M, 1).T
    H_ref, c_ref = T.T @ M @ T, T.T @ (pin_values[nv * nv:] + M @ ref._dT_nu(qb, nu))
    worst = 0.0
    for values in dumps.values():
        H, c = values[:nv * nv].reshape(nv, nv, order="F"), values[nv * nv:]
        worst = max(worst, np.abs(H - H_ref).max() / np.abs(H_ref).max(), np.abs(c - c_ref).max() / np.abs(c_ref).max())
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="paper6dof")
    parser.add_argument("--rounds", type=int, default=31)
    parser.add_argument("--reps", type=int, default=20000, help="calls per contestant per round")
    parser.add_argument("--baseline", help="also time the generated C of this git revision (e.g. HEAD~1)")
    args = parser.parse_args()
    spec = load_model(paths.MODELS_DIR / f"{args.model}.toml")
    ref = PinocchioChain(chain_dict(spec))
    folder = paths.GENERATED_DIR / args.model
    libraries = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # <model>_dynamics.c: the translation unit of <model>_dynamics (codegen/c_units.py translation_units)
        sources = {"generated": folder / f"{args.model}_dynamics.c", "H and c apart": apart_source(spec, tmp)}
        if args.baseline:
            old = tmp / "baseline"
            old.mkdir()
            for name in (f"{args.model}_dynamics.c", f"{args.model}.c"):   # one file before the translation units
                shown = subprocess.run(["git", "-C", str(ROOT), "show",
                                        f"{args.baseline}:generated/{args.model}/{name}"], capture_output=True)
                if shown.returncode == 0:
                    (old / name).write_bytes(shown.stdout)
                    sources[f"baseline {args.baseline}"] = old / name
                    break
            else:
                raise SystemExit(f"{args.baseline}: no generated/{args.model}/{args.model}_dynamics.c nor .c")
        for label, c_file in sources.items():   # compiles one after the other (the machine has 2 cores)
            for flag_label, flags in C_FLAGS.items():
                name = f"{label} {flag_label}"
                libraries[name] = compile_generated(c_file, c_file.parent, flags, tmp / f"lib{len(libraries)}.so")
        libraries["pinocchio"] = pinocchio_library(spec)
        qb, theta, nu, pin_q, pin_v = states(spec, ref)
        labels = list(libraries)
        driver = tmp / "driver.c"
        driver.write_text(DRIVER % {
            "states": STATES, "nv": 6 + spec.n, "model": args.model, "qb": c_array(qb), "theta": c_array(theta),
            "nu": c_array(nu), "h": ", ".join(repr(float(x)) for x in spec.h_true), "pin_q": c_array(pin_q),
            "pin_v": c_array(pin_v), "labels": ", ".join(f'"k{i}"' for i in range(len(labels))),
            "paths": ", ".join(f'"{libraries[label]}"' for label in labels)})
        subprocess.run(["cc", "-std=c99", "-O2", str(driver), "-o", str(tmp / "driver"), "-ldl"], check=True)
        out = subprocess.run([str(tmp / "driver"), str(args.rounds), str(args.reps)], check=True, capture_output=True,
                             text=True).stdout
    dumps, rounds = {}, []
    for line in out.splitlines():   # the driver names contestant i "k<i>"
        kind, first, *rest = line.split()
        if kind == "dump":
            dumps[labels[int(first[1:])]] = np.array(rest, dtype=float)
        else:
            rounds.append({labels[int(key[1:])]: float(t) for key, t in (pair.split("=") for pair in rest)})
    worst = check_equal(dumps, spec, ref, (qb[0], theta[0], nu[0]))

    print(f"model {args.model}, {cpu_model()}; {args.rounds} rounds of {args.reps} calls per contestant, interleaved; "
          f"H, c equal to Pinocchio's within {worst:.1e} (relative, state 0)\n")
    print("| contestant | median (ns) | min (ns) | Pinocchio / contestant, paired: median | min | max |")
    print("|---|---|---|---|---|---|")
    for label in labels:
        times = [r[label] for r in rounds]
        ratios = [r["pinocchio"] / r[label] for r in rounds]
        print(f"| {label} | {statistics.median(times):.0f} | {min(times):.0f} | {statistics.median(ratios):.2f}x | "
              f"{min(ratios):.2f}x | {max(ratios):.2f}x |")
    def paired(slow: str, fast: str) -> str:
        ratios = [r[slow] / r[fast] for r in rounds]
        return f"median {statistics.median(ratios):.2f}x (min {min(ratios):.2f}x, max {max(ratios):.2f}x)"

    print()
    for label in sources:
        print(f"- {label}: -O2 / native, paired: {paired(f'{label} -O2', f'{label} native')}")
    for flag_label in C_FLAGS:
        print(f"- H and c apart / generated, {flag_label}, paired: "
              f"{paired(f'H and c apart {flag_label}', f'generated {flag_label}')}")

if __name__ == "__main__":
    main()
