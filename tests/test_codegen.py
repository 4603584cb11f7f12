"""The generated C as a product: parity with CasADi, determinism, the stale check, strict and float builds,
no heap, a manifest that describes it, and `casadi.external` loading it."""

from __future__ import annotations

import ctypes
import json
import re
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from spacecl.codegen import c_patches, cross, emit
from spacecl.codegen.model_file import load_model
from spacecl.codegen.layout import example_inputs
from conftest import ARM3_TOML, PAPER_TOML, random_state, relative_error, runtime_model, symbolic_model
from spacecl.runtime.cli import main as cli
from spacecl.errors import StaleGeneratedError
from spacecl.runtime.library import BUILD_LOG, COMPILE_FLAGS, CFunction, compiler, library_path
from spacecl import paths
from spacecl.paths import read_manifest

PARITY_TOL = 1e-12        # normwise relative error of C against CasADi
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
LIBM = {"sin", "cos", "sincos", "sqrt", "tan", "atan2", "exp", "log", "pow", "fabs", "fmax", "fmin"}
# gcc turns the zero-fill loop of casadi_copy into memset; GCC requires even freestanding targets to
# provide memset/memcpy/memmove/memcmp, so these are not a dependency beyond the compiler's own.
COMPILER_RUNTIME = {"memset", "memcpy", "memmove", "memcmp"}
ISSUE_SIGNATURES = {   # the calling order users and the runtime rely on
    "dynamics": (["qb", "theta", "nu", "h"], ["H", "c"]),
    "momentum": (["qb", "theta", "nu", "h"], ["P", "L"]),
    "momentum_regressor": (["qb", "theta", "nu"], ["y", "Phi"]),
    "regressor": (["qb", "theta", "nu", "dnu"], ["z", "Psi"]),
    "attitude_dynamics": (["qb", "theta", "nu", "h"], ["Hbo", "Hbmo", "cbo"]),
    "reduced_regressor": (["qb", "theta", "nu"], ["yr", "Psir"]),
    "reduced_parameters": (["h"], ["hr"]),
    "parameters_from_reduced": (["hr"], ["h"]),
    "momentum_sensitivity": (["qb", "theta", "nu"], ["dy", "dPhi"]),
    "reduced_sensitivity": (["qb", "theta", "nu"], ["dyr", "dPsir"]),
    "torque_drive": (["qb", "theta", "nu", "ddtheta", "h", "effort"], ["tau_cmd", "tau_applied"]),
    "drive_model": (["h", "h_sigma", "h_prior", "confidence"], ["h_drive", "confident"]),
}


def random_inputs(rng, names, n, h, hr=None, manifest=None):
    """Inputs by name; `hr` is the reduced h (pass the map's value of h, so that it is physically plausible);
    the steps' own inputs (state, p, ...) need the manifest."""
    qb, theta, nu = random_state(rng, n)
    pool = {"qb": qb, "theta": theta, "nu": nu, "dnu": rng.normal(size=6 + n), "h": h, "hr": hr, "h_hat": h,
            "ddtheta": rng.normal(size=n), "tau": rng.normal(size=n), "dt": np.array([0.01]),
            "effort": np.where(np.arange(n) % 2 == 0, 0.5, np.inf),      # the torque drive's: some bind, some none
            **({} if h is None else {"h_sigma": 0.05 * np.abs(h), "h_prior": 1.25 * h}),         # drive_model's
            "confidence": np.array([0.1]),
            **cross.qp_inputs(rng, n), **(example_inputs(manifest, rng.permutation(qb[3:7])) if manifest else {})}
    return [pool[name] for name in names]


def test_c_equals_casadi(any_spec, request):
    """Every generated function, over random inputs and a perturbed h, to 1e-12 relative, or to ten times what
    one ulp in every input does to CasADi's own evaluation where that is more: the C's sin and cos are not
    libm's (codegen/portable_trig.c, within 1 ulp), and the estimator step amplifies an ulp by the condition
    number of its normal matrix."""
    model = runtime_model(any_spec, request)
    symbolic = symbolic_model(any_spec)
    rng = np.random.default_rng(20)
    for entry in model.manifest["functions"]:
        names = [p["name"] for p in entry["inputs"]]
        for _ in range(5):
            h = any_spec.h_true * rng.uniform(0.5, 1.5, size=10)
            hr = np.array(symbolic.function("reduced_parameters")(h)).ravel()
            args = random_inputs(rng, names, model.n, h, hr, model.manifest)
            ours = model.evaluate(entry["short"], *args)
            theirs = _casadi(symbolic.function(entry["short"]), args, ours)
            moved = [_casadi(symbolic.function(entry["short"]), _ulp_moved(rng, args), ours) for _ in range(3)]
            for i, (name, a, b) in enumerate(zip(entry["outputs"], ours, theirs)):
                floor = max(relative_error(m[i], b) for m in moved)
                err = relative_error(a, b)
                assert err <= max(PARITY_TOL, 10 * floor), f"{entry['name']}.{name['name']}: {err:.3g} ({floor:.3g})"


def _casadi(fn: ca.Function, args: list, like: tuple) -> list[np.ndarray]:
    """CasADi's evaluation of fn, shaped like the C's outputs `like`."""
    out = fn(*args)
    out = out if isinstance(out, tuple) else (out,)
    return [np.array(b).reshape(a.shape, order="F") if a.ndim == 2 else np.array(b).ravel() for a, b in zip(like, out)]


def _ulp_moved(rng: np.random.Generator, args: list) -> list[np.ndarray]:
    """Every entry of every input moved by one ulp up or down (zeros stay zero)."""
    return [np.asarray(a, dtype=float) * (1 + rng.choice([-1.0, 1.0], size=np.shape(a)) * np.finfo(float).eps)
            for a in args]


def test_signatures_match_the_issue(paper_model):
    functions = {e["short"]: e for e in paper_model.manifest["functions"]}
    for short, (inputs, outputs) in ISSUE_SIGNATURES.items():
        entry = functions[short]
        assert entry["name"] == f"paper6dof_{short}"
        assert [p["name"] for p in entry["inputs"]] == inputs
        assert [p["name"] for p in entry["outputs"]] == outputs
    shapes = {p["name"]: p["shape"] for e in functions.values() for p in e["inputs"] + e["outputs"]}
    assert shapes["qb"] == [7, 1] and shapes["H"] == [12, 12] and shapes["Phi"] == [6, 10]
    assert shapes["Psi"] == [6, 10] and shapes["Hbmo"] == [3, 6] and shapes["Hbo"] == [3, 3]
    assert shapes["hr"] == [10, 1] and shapes["Psir"] == [3, 10] and shapes["yr"] == [3, 1]
    assert shapes["dy"] == [6, 24] and shapes["dPhi"] == [60, 24]
    assert shapes["dyr"] == [3, 24] and shapes["dPsir"] == [30, 24]


def test_manifest_describes_the_model(paper_spec):
    manifest = read_manifest(paths.GENERATED_DIR / "paper6dof")
    assert manifest["model_hash"] == paper_spec.model_hash
    assert manifest["generator"]["casadi"] == ca.__version__
    assert manifest["source"] == "codegen/models/paper6dof.toml"
    np.testing.assert_array_equal(manifest["parameters"]["h_true"], paper_spec.h_true)
    assert manifest["joint_limits"]["rate"] == [0.5] * 6
    assert manifest["dimensions"] == {"n": 6, "qb": 7, "nu": 12, "h": 10}
    assert manifest["parameters"]["known_mass"] == sum(b.mass for b in paper_spec.bodies[:-1])
    assert manifest["parameters"]["reduced_names"][0] == "mu" and manifest["parameters"]["reduced_units"][0] == "kg"


def test_generation_is_deterministic_and_committed_files_are_fresh(paper_spec):
    first = emit.render(paper_spec, emit.source_label(PAPER_TOML))
    second = emit.render(load_model(PAPER_TOML), emit.source_label(PAPER_TOML))
    assert first == second
    emit.check(paper_spec, emit.source_label(PAPER_TOML))   # the committed generated/ is up to date
    text = b"".join(first.values()).decode()
    assert "/work" not in text and "/tmp" not in text and "/root" not in text, "absolute path in generated files"


def test_check_names_the_stale_file(tmp_path, paper_spec, capsys):
    label = emit.source_label(PAPER_TOML)
    folder = emit.write(paper_spec, label, tmp_path)
    emit.check(paper_spec, label, tmp_path)
    c_file = folder / "paper6dof_dynamics.c"
    c_file.write_text(c_file.read_text().replace("return 0;", "return 1;", 1))
    with pytest.raises(StaleGeneratedError, match=r"paper6dof_dynamics\.c: stale \(first difference at line \d+"):
        emit.check(paper_spec, label, tmp_path)
    assert cli(["codegen", "--check", "--out", str(tmp_path), str(PAPER_TOML)]) == 1
    assert "paper6dof_dynamics.c: stale" in capsys.readouterr().err
    emit.write(paper_spec, label, tmp_path)
    (folder / "manifest.json").unlink()
    with pytest.raises(StaleGeneratedError, match="manifest.json: missing"):
        emit.check(paper_spec, label, tmp_path)
    emit.write(paper_spec, label, tmp_path)
    (folder / "notes.txt").write_text("x")
    with pytest.raises(StaleGeneratedError, match="notes.txt: not made by codegen"):
        emit.check(paper_spec, label, tmp_path)


def test_check_fails_when_the_model_changes(tmp_path, paper_spec):
    label = emit.source_label(PAPER_TOML)
    emit.write(paper_spec, label, tmp_path)
    changed = tmp_path / "paper6dof.toml"
    changed.write_text(PAPER_TOML.read_text().replace("mass = 12.0", "mass = 12.5"))
    with pytest.raises(StaleGeneratedError, match="paper6dof.c: stale"):
        emit.check(load_model(changed), label, tmp_path)


def _undefined(obj: Path, nm: tuple[str, ...] = ("nm", "-u")) -> set[str]:
    """The undefined (U) symbols of an object or shared library, without symbol versions."""
    lines = subprocess.run([*nm, str(obj)], check=True, capture_output=True, text=True).stdout.splitlines()
    return {line.split()[-1].split("@")[0] for line in lines if line.split()[:1] == ["U"]}


def _assert_only_libm(undefined: set[str]) -> None:
    allowed = LIBM | {f"{s}f" for s in LIBM} | COMPILER_RUNTIME
    assert undefined <= allowed, f"symbols beyond libm: {sorted(undefined - allowed)}"
    assert not undefined & {"malloc", "calloc", "realloc", "free"}


def test_strict_c99_build_with_only_libm(any_spec, request):
    """The runtime's build (-std=c99 -Wall -Wextra -pedantic -O2, from the generated folder alone: every translation
    unit compiled, then linked) prints no warning, and the library needs nothing but libm and the compiler's memset."""
    model = runtime_model(any_spec, request)
    lines = (model.library.parent / BUILD_LOG).read_text().splitlines()
    commands = [line for line in lines if line.startswith(compiler())]
    units = paths.c_sources(model.manifest)
    assert len(commands) == len(units) + 1 and all(f"/{unit} -o " in " ".join(commands) for unit in units), commands
    for command in commands:
        assert all(flag in command.split() for flag in STRICT if flag != "-Werror"), command
    assert lines == commands, "\n".join(line for line in lines if line not in commands)
    _assert_only_libm(_undefined(model.library, ("nm", "-D")))


def test_the_split_build_computes_what_the_one_file_computes(paper_model, paper_spec, tmp_path):
    """The translation units (codegen/c_units.py `translation_units`) hold every function once, and the runtime's
    library built from them gives, bit for bit, the outputs of the one file CasADi wrote (`emit.one_file`), compiled
    here at -O0 (its bits are those of -O2 without FMA: runtime/library.py), on every function's fixed inputs."""
    units = {name: (paper_model.folder / name).read_text() for name in paths.c_sources(paper_model.manifest)}
    one = emit.one_file(paper_spec, emit.source_label(PAPER_TOML))
    for text in (one["paper6dof.c"], "".join(units.values())):
        cores = re.findall(r"^static int (casadi_f\d+)\(", text, re.MULTILINE)
        public = re.findall(r"^CASADI_SYMBOL_EXPORT \w+ (paper6dof_\w+)\(", text, re.MULTILINE)
        assert len(set(cores)) == len(cores) and len(set(public)) == len(public)
    assert sorted(cores) == sorted(re.findall(r"^static int (casadi_f\d+)\(", one["paper6dof.c"], re.MULTILINE))
    (tmp_path / "one.c").write_text(one["paper6dof.c"])
    flags = [f for f in COMPILE_FLAGS if f != "-O2"]
    subprocess.run([compiler(), *flags, "-O0", "one.c", "-o", "libone.so", "-lm"], cwd=tmp_path, check=True,
                   capture_output=True)
    whole = ctypes.CDLL(str(tmp_path / "libone.so"))
    cases = cross.fixed_inputs(paper_model.manifest, paper_spec.h_true)
    for entry in paper_model.manifest["functions"]:
        split, single = CFunction(ctypes.CDLL(str(paper_model.library)), entry), CFunction(whole, entry)
        for ours, theirs in zip(split(*cases[entry["short"]]), single(*cases[entry["short"]])):
            assert ours.tobytes() == theirs.tobytes(), entry["name"]


def test_float_variant_is_strict_c99_and_pure_single_precision(tmp_path):
    """float/: every translation unit with strict flags plus -Wdouble-promotion -Wfloat-conversion, at -O3 (the
    runtime's build covers -O2; GCC 12 -O3 once warned on the helpers both variants share), every function of the
    manifest defined (the steps' Switches among them), only float libm functions."""
    folder = paths.GENERATED_DIR / "paper6dof"
    manifest = read_manifest(folder)
    flags = [*STRICT, "-O3", "-Wdouble-promotion", "-Wfloat-conversion"]
    for i, unit in enumerate(paths.c_sources(manifest, "float")):
        subprocess.run(["gcc", *flags, "-c", str(folder / unit), "-o", str(tmp_path / f"f{i}.o")], check=True,
                       capture_output=True)
    subprocess.run(["gcc", "-r", "-nostdlib", *map(str, sorted(tmp_path.glob("f*.o"))), "-o", str(tmp_path / "f.o")],
                   check=True, capture_output=True)
    defined = subprocess.run(["nm", "--defined-only", str(tmp_path / "f.o")], check=True, capture_output=True,
                             text=True).stdout.split()
    assert {f["name"] for f in manifest["functions"]} <= set(defined), "a function of the manifest is missing"
    undefined = _undefined(tmp_path / "f.o")
    _assert_only_libm(undefined)
    assert not undefined & LIBM, f"double libm calls left: {sorted(undefined & LIBM)}"
    assert undefined & {"sinf", "cosf", "sincosf"}, "the float variant should call the float trigonometry"


def test_c_main_links_and_runs(paper_model, tmp_path):
    """A plain C program using only the folder's header, linked with the library and -lm, evaluates H at rest."""
    (tmp_path / "main.c").write_text("""
#include <stdio.h>
#include "paper6dof.h"
int main(void) {
  casadi_real qb[7] = {0, 0, 0, 1, 0, 0, 0}, theta[6] = {0}, nu[12] = {0};
  casadi_real h[10] = {1.0 / 30, -0.27, 0, 0.43, 13.98, -0.69, 0.13, 16.78, 0.51, 14.05};
  casadi_real H[144], c[12], w[paper6dof_dynamics_SZ_W + 1];
  casadi_int iw[paper6dof_dynamics_SZ_IW + 1];
  const casadi_real* arg[paper6dof_dynamics_SZ_ARG] = {qb, theta, nu, h};
  casadi_real* res[paper6dof_dynamics_SZ_RES] = {H, c};
  if (paper6dof_dynamics(arg, res, iw, w, 0)) return 1;
  printf("%.6f %s\\n", H[0], paper6dof_model_hash());
  return 0;
}
""")
    isolated = tmp_path / "include"
    isolated.mkdir()
    shutil.copy(paper_model.folder / "paper6dof.h", isolated)
    subprocess.run(["gcc", *STRICT, "-I", str(isolated), "main.c", str(paper_model.library), "-o", "main",
                    f"-Wl,-rpath,{paper_model.library.parent}", "-lm"], cwd=tmp_path, check=True, capture_output=True,
                   text=True)
    out = subprocess.run(["./main"], cwd=tmp_path, check=True, capture_output=True, text=True).stdout
    total_mass, model_hash = out.split()
    assert float(total_mass) == 476.0
    assert model_hash == read_manifest(paper_model.folder)["model_hash"]


def test_casadi_external_loads_the_library(paper_model, paper_spec):
    """CasADi's own calling convention: casadi.external on the cached library gives the same numbers."""
    folder = paths.GENERATED_DIR / "paper6dof"
    lib = library_path(folder, read_manifest(folder))
    external = ca.external("paper6dof_regressor", str(lib))
    rng = np.random.default_rng(21)
    args = random_inputs(rng, ["qb", "theta", "nu", "dnu"], 6, None)
    z, Psi = external(*args)
    ours = paper_model.regressor(*args)
    np.testing.assert_allclose(np.array(z).ravel(), ours.z, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(np.array(Psi), ours.Psi, rtol=1e-14, atol=1e-12)


def test_other_model_generates_and_checks(arm3_generated, arm3_spec):
    """A 3-joint arm generates its own folder, which the stale check accepts (its strict build:
    test_strict_c99_build_with_only_libm[arm3])."""
    manifest = read_manifest(arm3_generated / "arm3")
    assert manifest["dimensions"]["n"] == 3
    emit.check(arm3_spec, emit.source_label(ARM3_TOML), arm3_generated)


def test_check_covers_every_generated_folder(tmp_path, arm3_generated, capsys, monkeypatch):
    """`codegen --check` without model files checks the folders of codegen/models/ and every other one: against its
    model file when it is in the project, else its files against the manifest's hashes; the messages name the
    command that regenerates the folder (its model file, and --out)."""
    out = tmp_path / "generated"
    shutil.copytree(paths.GENERATED_DIR / "paper6dof", out / "paper6dof")
    shutil.copytree(arm3_generated / "arm3", out / "arm3")          # tests/models/arm3.toml: in the project
    assert cli(["codegen", "--check", "--out", str(out)]) == 0
    assert "arm3: " in capsys.readouterr().out
    c_file = out / "arm3" / "arm3.c"
    c_file.write_text(c_file.read_text() + "/* corrupt */\n")
    assert cli(["codegen", "--check", "--out", str(out)]) == 1
    assert "arm3.c: stale" in capsys.readouterr().err
    manifest = json.loads((out / "arm3" / "manifest.json").read_text())   # a model file outside the project
    manifest["source"] = "arm7.toml"
    (out / "arm3" / "manifest.json").write_text(json.dumps(manifest))
    assert cli(["codegen", "--check", "--out", str(out)]) == 1
    assert f"arm3.c: does not match its manifest; run `spacecl codegen arm7.toml --out {out.resolve()}`" in \
        capsys.readouterr().err
    shutil.copy(arm3_generated / "arm3" / "arm3.c", c_file)
    assert cli(["codegen", "--check", "--out", str(out)]) == 0
    assert "matches its manifest (arm7.toml is not here" in capsys.readouterr().out


def test_portable_sine_and_cosine_are_within_one_ulp(tmp_path):
    """codegen/portable_trig.c against glibc (through numpy) and exact values (mpmath, 200 bits): within 1 ulp of
    glibc and of the truth (0.76 ulp measured) on |x| <= 1e6; signed zeros, tiny, NaN and infinite arguments as libm; beyond
    1e6 rad libm itself; spacecl_sincos gives the bits of both. And the generated double C calls it (not libm's sin
    and cos)."""
    import ctypes
    from mpmath import mp
    block = Path(c_patches.__file__).with_name("portable_trig.c").read_text()
    (tmp_path / "t.c").write_text("#include <math.h>\n" + block + """
void vsin(const double* x, double* y, long n) { long i; for (i = 0; i < n; ++i) y[i] = spacecl_sin(x[i]); }
void vcos(const double* x, double* y, long n) { long i; for (i = 0; i < n; ++i) y[i] = spacecl_cos(x[i]); }
void vsincos(const double* x, double* s, double* c, long n) {
  long i;
  for (i = 0; i < n; ++i) spacecl_sincos(x[i], s + i, c + i);
}
""")
    subprocess.run(["gcc", *STRICT, "-ffp-contract=off", "-fPIC", "-shared", "t.c", "-o", "libt.so", "-lm"],
                   cwd=tmp_path, check=True, capture_output=True)
    lib = ctypes.CDLL(str(tmp_path / "libt.so"))

    def run(name, x):
        x = np.ascontiguousarray(x, dtype=float)
        y = np.empty_like(x)
        getattr(lib, name)(ctypes.c_void_p(x.ctypes.data), ctypes.c_void_p(y.ctypes.data), ctypes.c_long(len(x)))
        return y

    rng = np.random.default_rng(40)
    x = np.concatenate([rng.uniform(-1.0, 1.0, 50000), rng.uniform(-100.0, 100.0, 50000), rng.uniform(-1e6, 1e6, 50000),
                        np.arange(-400, 401) * (np.pi / 4)])
    mp.prec = 200
    for name, reference, exact in (("vsin", np.sin, mp.sin), ("vcos", np.cos, mp.cos)):
        ours, glibc = run(name, x), reference(x)
        assert np.all(np.abs(ours - glibc) <= np.spacing(np.abs(glibc))), f"{name}: more than 1 ulp from glibc"
        worst = x[np.argsort(-np.abs(ours - glibc))[:300]]
        errors = [abs(mp.mpf(float(y)) - exact(mp.mpf(float(v)))) / float(np.spacing(abs(y)))
                  for v, y in zip(worst, run(name, worst))]
        assert float(max(errors)) < 1.0, f"{name}: {float(max(errors)):.3f} ulp from the exact value"
        special = np.array([0.0, -0.0, 5e-324, -1e-300, 1e6, -1e6, 2e6, 1e300, np.inf, -np.inf, np.nan])
        with np.errstate(invalid="ignore"):
            expected = reference(special)
        got = run(name, special)
        assert np.array_equal(got, expected, equal_nan=True) and np.array_equal(np.signbit(got), np.signbit(expected))
        x_all = np.concatenate([x, special])
        sine, cosine = np.empty_like(x_all), np.empty_like(x_all)
        lib.vsincos(*(ctypes.c_void_p(a.ctypes.data) for a in (x_all, sine, cosine)), ctypes.c_long(len(x_all)))
        both = sine if name == "vsin" else cosine
        assert np.array_equal(both.view(np.uint64), run(name, x_all).view(np.uint64)), \
            "spacecl_sincos: other bits than spacecl_sin and spacecl_cos"
    folder = paths.GENERATED_DIR / "paper6dof"
    source = "".join((folder / unit).read_text() for unit in paths.c_sources(read_manifest(folder)))
    outside = re.sub(r"static (?:double|void) spacecl_\w+\(.*?\n}\n", "", source, flags=re.S)   # the fallbacks
    assert "spacecl_sincos(" in source and not re.findall(r"\b(sin|cos)\(", outside)


def test_the_in_place_check_refuses_a_read_of_an_entry_already_written():
    """codegen/c_patches.py `_check_in_place` on the concurrent step's C: the generated body passes; moved so that it
    reads an entry of its state after writing it into its output (a scalar read, a copy from an alias, the state
    passed to a call), it is refused."""
    text = (paths.GENERATED_DIR / "paper6dof" / "paper6dof_concurrent_step.c").read_text()
    start = text.rindex("\nstatic int casadi_f", 0, text.index("    if (res[0]+"))
    body = text[start:text.index("\n}\n", start)]
    c_patches._check_in_place(body)
    size, start = re.findall(r"  if \(res\[0\]\) casadi_copy\(\w+, (\d+), res\[0\]\+(\d+)\);\n", body)[-1]
    last_write = int(start) + int(size) - 1
    state = re.search(r"(wr\d+) = arg\[0\]", body).group(1)
    alias = re.search(rf"(wr\d+) = {state}\+10;", body).group(1)     # the grams' field, written first
    for read in (f"  w01 = {state}[{last_write}];", f"  casadi_copy({alias}, 55, w40);", f"  arg1[0]={state};"):
        with pytest.raises(RuntimeError, match="cannot run in place"):
            c_patches._check_in_place(body + "\n" + read)
    # the grams' slot copy alone (its field's skipped copy taken out) marks the field written too
    skipped = re.search(rf"    if \(res\[0\]\+10 != {alias}\) casadi_copy\({alias}, \d+, res\[0\]\+10\);\n", body)
    slot_only = body[:skipped.start()] + body[skipped.end():]
    c_patches._check_in_place(slot_only)
    with pytest.raises(RuntimeError, match="cannot run in place"):
        c_patches._check_in_place(slot_only + f"\n  w01 = {state}[1000];")


def test_sine_and_cosine_of_one_variable_share_one_call():
    """codegen/c_patches.py `_fused_sine_cosine`: a sine and a later cosine of one variable become one spacecl_sincos
    call (the other result kept until its line), in either order; not when the variable is assigned in between,
    nor from a call that overwrites its own argument."""
    body = ("static int casadi_f0(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, "
            "int mem) {\n  casadi_real a0, a1, a2, a3;\n"
            "  a1=spacecl_cos(a0);\n  a2=a1;\n  a0=spacecl_sin(a0);\n"          # a pair, cosine first
            "  a3=spacecl_sin(a2);\n  a2=(a2+a1);\n  a1=spacecl_cos(a2);\n"     # a2 changes in between
            "  a3=spacecl_sin(a3);\n  a0=spacecl_cos(a3);\n"                    # the sine overwrote a3
            "  return 0;\n}\n")
    fused = c_patches._fused_sine_cosine(body)
    assert "  casadi_real sc0;\n" in fused
    assert "  spacecl_sincos(a0, &sc0, &a1);\n  a2=a1;\n  a0=sc0;\n" in fused
    assert "  a3=spacecl_sin(a2);\n  a2=(a2+a1);\n  a1=spacecl_cos(a2);\n" in fused
    assert "  a3=spacecl_sin(a3);\n  a0=spacecl_cos(a3);\n" in fused


_SLOT_WRITES = """
static const casadi_real casadi_c0[2] = 
  {0., 1.};

static int casadi_f0(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {
  casadi_int i;
  casadi_real *rr, w01, w02, *w03=w+0, *w04=w+2, *w05=w+6, *w06=w+8;
  const casadi_real *cr, *cs, *wr00, *wr03, *wr07, *wr08;
  wr00 = arg[0] ? arg[0] : casadi_zeros;
  w02 = arg[1] ? arg[1][0] : 0;
  wr07 = wr00+2;
  wr03 = casadi_c0;
  w01 = 2.;
  w01 *= w02;
  for (i=0, rr=w03, cr=wr03; i<2; ++i) (*rr++)  = ((*cr++)+w01);
  casadi_copy(wr07, 4, w04);
  for (cs=w05, cr=w03; cs!=w05+2; ++cs) { i=(int) *cr++; if (i>=0 && i<4) w04[i] = *cs; }
  if (res[0]) casadi_copy(w04, 4, res[0]+2);
  wr08 = wr00+6;
  w01 = 1.;
  casadi_copy(wr08, 2, w06);
  for (cs=(&w01), cr=(&w02); cs!=(&w01)+1; ++cs) { i=(int) *cr++; if (i>=0 && i<2) w06[i] = *cs; }
  if (res[0]) casadi_copy(w06, 2, res[0]+6);
  return 0;
}
"""


def test_a_slot_write_becomes_one_copy_at_the_slot_offset_and_odd_output_is_refused():
    """codegen/c_patches.py `_direct_slot_writes` on a function in CasADi's form (a 2-entry slot of a 4-entry field at
    offset 2, then a 1-entry order field): the field's write becomes one copy of the slot at 2 + 2 slot, for a slot
    in the field only; the 1-entry write stays a scatter. Refused: index constants other than 0..size-1, and C that
    reads the index vector it no longer fills."""
    out = c_patches._direct_slot_writes(_SLOT_WRITES, 2)
    assert "    i=(casadi_int)w01;\n    if (i>=0 && i<=2) casadi_copy(w05, 2, res[0]+2+i);\n" in out
    assert "if (i>=0 && i<2) res[0][6+i] = *cs; }" in out and "w04[i]" not in out
    with pytest.raises(RuntimeError, match="indices are not 0..2-1"):
        c_patches._direct_slot_writes(_SLOT_WRITES.replace("{0., 1.}", "{1., 0.}"), 2)
    with pytest.raises(RuntimeError, match="reads w03 after a stack slot write"):
        c_patches._direct_slot_writes(_SLOT_WRITES.replace("  return 0;", "  w01 = w03[1];\n  return 0;"), 2)
