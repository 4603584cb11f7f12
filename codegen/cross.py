"""Cross-builds of generated/<model>/ for Cortex-M and runs under QEMU (mps2-an386, mps2-an500).

The bare-metal harness lives in embedded/ (start-up, linker script, semihosting, the instruction counter).
`harness_source` writes a main() that evaluates every generated function on fixed inputs and prints each output's
raw bits in hex and the timer ticks over each call; `build_harness` builds it for a board and a precision, `run`
runs it in QEMU, `parse` reads the outputs and, from a run with ICOUNT, `counts` the instructions per call
(`trace_counts` counts them a second way, from QEMU's log of every instruction executed).
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import os
import shutil
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from spacecl.codegen import identification
from spacecl.codegen.layout import example_inputs
from spacecl.paths import CACHE_DIR, EMBEDDED_DIR, GENERATED_DIR, c_sources, cache_lock, read_manifest

GCC, QEMU = "arm-none-eabi-gcc", "qemu-system-arm"
# -ffp-contract pinned: no FMA contraction, so the M7 double build computes what the host computes.
COMMON_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Wdouble-promotion",
                "-Wfloat-conversion", "-Werror")
LINK_FLAGS = ("-nostartfiles", "--specs=nano.specs", "--specs=nosys.specs")
# Steps whose float build is checked finite, not accurate (tests/test_embedded.py). In single precision the
# information law's normal equations (weights of 1e12 against a unit prior, condition numbers up to 1e8 on real
# data) lose every digit: run it in double (docs/embedded.md). The concurrent step likewise: with the D(t) scaling
# cond(E + gamma dt Thetabar) reaches 1e5 (1e-2 relative error per step in float) and its inverse-iteration shift,
# 1e-12 tr(S), is below float's resolution (a rank-deficient stack then factors with zero pivots).
FLOAT_UNFIT = {"estimator_step", "concurrent_step"}
# Instruction counts (embedded/counter.h): under -icount shift=N QEMU's virtual cpu "will execute one instruction
# every 2^N ns of virtual time" (qemu-system(1), -icount; 10 is the largest N it takes), and the MPS2 boards clock
# timer 0 at SYSCLK, 25 MHz (QEMU's hw/arm/mps2.c): 25.6 ticks per instruction, so a count is exact.
ICOUNT_SHIFT = 10
TIMER_HZ = 25_000_000
TICKS_PER_INSTRUCTION = 2 ** ICOUNT_SHIFT * TIMER_HZ / 1e9
ICOUNT = ("-icount", f"shift={ICOUNT_SHIFT}")
COUNTER_WRAPPED = 0xFFFFFFFF


@dataclass(frozen=True)
class Board:
    name: str
    cpu: str
    flags: tuple[str, ...]


BOARDS = {
    "mps2-an386": Board("mps2-an386", "cortex-m4",
                        ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16")),
    "mps2-an500": Board("mps2-an500", "cortex-m7",
                        ("-mcpu=cortex-m7", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv5-d16")),
}


def missing_tools() -> list[str]:
    """The cross tools that are not on PATH."""
    return [tool for tool in (GCC, QEMU, "arm-none-eabi-nm", "arm-none-eabi-objdump") if shutil.which(tool) is None]


def source_folder(model: str, real: str, generated: Path = GENERATED_DIR) -> Path:
    """generated/<model>/ for double, generated/<model>/float/ for float."""
    return Path(generated) / model / ("float" if real == "float" else "")


def fixed_inputs(manifest: dict, h: np.ndarray, seed: int = 80) -> dict[str, list[np.ndarray]]:
    """Seeded inputs for every function (short name -> inputs), rounded to float32 so that every build, float or
    double, host or target, sees the same bits."""
    rng = np.random.default_rng(seed)
    n = manifest["dimensions"]["n"]
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)

    def f32(x):
        return np.asarray(x, dtype=np.float32).astype(float)

    pool = {"qb": f32(np.r_[0.1, -0.2, 0.3, quat]), "theta": f32(rng.uniform(-1, 1, n)),
            "nu": f32(rng.normal(scale=0.3, size=6 + n)), "dnu": f32(rng.normal(size=6 + n)), "h": f32(h),
            "hr": f32(_reduced(f32(h), manifest["parameters"]["known_mass"])),
            "ddtheta": f32(rng.normal(size=n)), "tau": f32(rng.normal(size=n)), "dt": f32([0.01]), "h_hat": f32(h),
            "effort": f32(np.full(n, 20.0)), "h_sigma": f32(0.05 * np.abs(h)), "h_prior": f32(1.25 * h),
            "confidence": f32([0.1]), **qp_inputs(rng, n, f32)}
    pool.update({name: f32(value) for name, value in example_inputs(manifest, quat[::-1]).items()})
    return {e["short"]: [pool[p["name"]] for p in e["inputs"]] for e in manifest["functions"]}


def qp_inputs(rng: np.random.Generator, n: int, cast=np.asarray) -> dict[str, np.ndarray]:
    """Inputs of the qp_ functions by name: an attitude task that the bounds cannot meet (slack weight 1, so the
    slack is large and a relative comparison of it means something: a met task has a slack at round-off), joints
    mid-range (limits like paper6dof's, asymmetric); rel_tol 1e-3: single precision then stops at the same
    iteration as double."""
    return {"Hbmo": cast(rng.normal(scale=20.0, size=(3, n))), "b": cast(rng.normal(scale=1000.0, size=3)),
            "target": cast(rng.normal(scale=0.5, size=n)), "dtheta": cast(rng.uniform(-0.3, 0.3, n)),
            "lower": cast(np.full(n, -np.pi / 4)), "upper": cast(np.full(n, np.pi / 3)), "rate": cast(np.full(n, 0.5)), "acceleration": cast(np.full(n, 2.0)),
            "w": cast([1.0]), "braking": cast([0.5]), "rel_tol": cast([1e-3]),
            "lo": cast(np.full(n, -2.0)), "hi": cast(np.full(n, 2.0)), "lam": cast(rng.normal(scale=0.01, size=3)),
            "taken": cast([0.0])}


def _reduced(h: np.ndarray, known_mass: float) -> np.ndarray:
    """hr of h by codegen.identification's map (evaluated, not re-derived)."""
    h_sym = ca.SX.sym("h", 10)
    reduced = ca.Function("reduced", [h_sym], [identification.reduced_parameters(h_sym, known_mass)])
    return np.array(reduced(h)).ravel()


def compile_object(source: Path, board: Board, out: Path, include: tuple[Path, ...] = (),
                   extra: tuple[str, ...] = ()) -> Path:
    """arm-none-eabi-gcc -c with the board's and the strict flags; raises with gcc's stderr on failure."""
    cmd = [GCC, *board.flags, *COMMON_FLAGS, *extra, *(f"-I{p}" for p in include), "-c", str(source), "-o", str(out)]
    _run(cmd)
    return out


def model_sources(model: str, real: str, generated: Path = GENERATED_DIR) -> list[Path]:
    """The generated model's translation units for a precision (the manifest's, spacecl.paths.c_sources)."""
    folder = Path(generated) / model
    return [folder / name for name in c_sources(read_manifest(folder), real)]


def model_object(model: str, real: str, board: Board, generated: Path = GENERATED_DIR,
                 cache_dir: Path = CACHE_DIR) -> Path:
    """The generated model's object for a board and precision: its translation units compiled (as many at once as
    the machine has cores) and joined into one relocatable object (`-r`), once per sources and flags, into the build
    cache (the tests, the harness and the C engines share it)."""
    sources = model_sources(model, real, generated)
    key = (b"".join(s.name.encode() + b"\0" + s.read_bytes() for s in sources)
           + " ".join((GCC, *board.flags, *COMMON_FLAGS)).encode())
    target = Path(cache_dir) / "boards" / f"{model}-{board.name}-{real}-{hashlib.sha256(key).hexdigest()[:16]}.o"
    with cache_lock(target.parent):
        if not target.is_file():
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                objects = [Path(tmp) / f"{source.stem}.o" for source in sources]
                with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
                    list(pool.map(lambda pair: compile_object(pair[0], board, pair[1]), zip(sources, objects)))
                partial = Path(tmp) / "model.o"
                _run([GCC, *board.flags, "-nostdlib", "-r", "-o", str(partial), *map(str, objects)])
                os.replace(partial, target)
    return target


def harness_source(manifest: dict, cases: dict[str, list[np.ndarray]], real: str) -> str:
    """C main() calling every function of the manifest that `cases` has inputs for (short name -> inputs) and
    printing its outputs' bits, then its ticks of embedded/counter.h over the call (`counts` reads them); first
    the ticks of a reference function of one instruction (`bx lr`) through the same path."""
    suffix = "f" if real == "float" else ""
    entries = [e for e in manifest["functions"] if e["short"] in cases]
    lines = ['#include "counter.h"', '#include "semihost.h"', f'#include "{manifest["model"]}.h"', ""]
    body = []
    work = max(f["work"]["sz_w"] for f in entries) + 1
    iwork = max(f["work"]["sz_iw"] for f in entries) + 1
    lines += [f"static casadi_real w[{work}];", f"static casadi_int iw[{iwork}];",
              "typedef int (*counted)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);",
              "/* A function of one instruction: what harness_count() adds to a call is its count less one. */",
              "int count_reference(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);",
              '__asm__(".text\\n.thumb\\n.syntax unified\\n.global count_reference\\n"',
              '        ".type count_reference, %function\\n.thumb_func\\ncount_reference: bx lr\\n"',
              '        ".size count_reference, . - count_reference\\n");',
              "",
              "/* Ticks over one call of f (the same instructions around every f), its return value in *status. */",
              "static uint32_t __attribute__((noinline)) harness_count(counted f, const casadi_real **arg,",
              "                                                        casadi_real **res, int *status) {",
              "  uint32_t ticks;",
              "  counter_start();",
              "  *status = f(arg, res, iw, w, 0);",
              "  ticks = counter_ticks();",
              "  return ticks;",
              "}",
              "",
              "static void ticks_line(const char *name, uint32_t ticks) {",
              '  semihost_write("ticks ");',
              "  semihost_write(name);",
              '  semihost_write(" ");',
              "  semihost_hex(&ticks, sizeof ticks);",
              '  semihost_write("\\n");',
              "}"]
    for entry in entries:
        name, short = entry["name"], entry["short"]
        for i, value in enumerate(cases[short]):
            literals = ", ".join(repr(float(v)) + suffix for v in np.ravel(value, order="F"))
            lines.append(f"static const casadi_real {short}_in{i}[] = {{{literals}}};")
        for i, port in enumerate(entry["outputs"]):
            lines.append(f"static casadi_real {short}_out{i}[{port['shape'][0] * port['shape'][1]}];")
        args = ", ".join(f"{short}_in{i}" for i in range(len(entry["inputs"])))
        outs = ", ".join(f"{short}_out{i}" for i in range(len(entry["outputs"])))
        body += [f"  {{ const casadi_real *arg[{name}_SZ_ARG] = {{{args}}};",
                 f"    casadi_real *res[{name}_SZ_RES] = {{{outs}}};",
                 "    unsigned k;",
                 f"    uint32_t ticks = harness_count({name}, arg, res, &status);",
                 "    if (status) return 2;",
                 f'    semihost_write("{short}\\n");']
        for i, port in enumerate(entry["outputs"]):
            size = port["shape"][0] * port["shape"][1]
            body += [f"    for (k = 0; k < {size}u; ++k) semihost_hex(&{short}_out{i}[k], sizeof(casadi_real));",
                     '    semihost_write("\\n");']
        body += [f'    ticks_line("{short}", ticks);', "  }"]
    head = ["", "int main(void) {", "  int status;",
            '  ticks_line("reference", harness_count(count_reference, 0, 0, &status));']
    return "\n".join(lines + head + body + ['  semihost_write("END\\n");', "  return 0;", "}", ""])


def build_harness(model: str, real: str, board: Board, cases: dict, work_dir: Path,
                  generated: Path = GENERATED_DIR) -> Path:
    """Compile and link the harness ELF for a board and precision into work_dir."""
    src = source_folder(model, real, generated)
    manifest = read_manifest(Path(generated) / model)
    work_dir.mkdir(parents=True, exist_ok=True)
    main = work_dir / "harness.c"
    main.write_text(harness_source(manifest, cases, real))
    objects = [model_object(model, real, board, generated),
               compile_object(main, board, work_dir / "harness.o", include=(src, EMBEDDED_DIR)),
               compile_object(EMBEDDED_DIR / "startup.c", board, work_dir / "startup.o", include=(EMBEDDED_DIR,)),
               compile_object(EMBEDDED_DIR / "semihost.c", board, work_dir / "semihost.o")]
    return link(objects, board, work_dir / "harness.elf")


def link(objects: list[Path], board: Board, elf: Path) -> Path:
    """Link bare-metal objects (start-up and semihosting among them) into an ELF for the board."""
    _run([GCC, *board.flags, *LINK_FLAGS, "-T", str(EMBEDDED_DIR / "link.ld"), *map(str, objects), "-lm",
          "-o", str(elf)])
    return elf


def run(elf: Path, board: Board, timeout: float = 60.0, options: tuple[str, ...] = ()) -> str:
    """Run the ELF in QEMU with semihosting and `options` (ICOUNT: timer ticks count instructions); returns what it
    printed (QEMU sends semihosting output to stderr), raises on a nonzero exit or a time-out."""
    cmd = [QEMU, "-M", board.name, "-nographic", "-monitor", "none", "-serial", "none",
           "-semihosting-config", "enable=on,target=native", *options, "-kernel", str(elf)]
    result = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=timeout)
    if result.returncode != 0 or "END" not in result.stdout:
        raise RuntimeError(f"{board.name}: {elf.name} exited with {result.returncode}\n{result.stdout[-3000:]}")
    return result.stdout


def instructions(ticks: int) -> int:
    """Timer 0's ticks under -icount shift=ICOUNT_SHIFT -> guest instructions (a tick is 1/25.6 instruction)."""
    if ticks == COUNTER_WRAPPED:
        raise RuntimeError("timer 0 wrapped: the interval exceeds 2^32 ticks")
    return round(ticks / TICKS_PER_INSTRUCTION)


def counts(output: str) -> dict[str, int]:
    """Function short name -> instructions per call, from the ticks lines of the harness run with icount: from the
    function's first instruction to its return, inclusive (the reference, one instruction, gives the offset)."""
    ticks = dict(line.split()[1:] for line in output.splitlines() if line.startswith("ticks "))
    offset = instructions(int(ticks.pop("reference"), 16)) - 1
    return {name: instructions(int(word, 16)) - offset for name, word in ticks.items()}


def trace_counts(elf: Path, board: Board, model: str) -> dict[str, int]:
    """The harness's calls counted a second way: QEMU runs one instruction per translation block (-singlestep,
    QEMU 7.2's spelling) and logs every block it executes (-d exec,nochain); a call's instructions are the log's lines
    from the callee's entry to the return into harness_count(). Short name -> instructions, as `counts`. A log line
    per instruction: 80 bytes each, a minute for the 10 million of the M4F's soft double."""
    log = elf.with_suffix(".exec.log")
    run(elf, board, timeout=600.0, options=("-singlestep", "-d", "exec,nochain", "-D", str(log)))
    symbols = {}
    for line in subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], check=True, capture_output=True,
                               text=True).stdout.splitlines():
        fields = line.split()
        if len(fields) == 4:
            symbols[fields[3].split(".")[0]] = (int(fields[0], 16) & ~1, int(fields[1], 16))
    names = {address: name for name, (address, _) in symbols.items()}
    start, size = symbols["harness_count"]
    result, call, was = {}, None, False
    with log.open() as lines:
        for k, pc in enumerate(int(line.split("/")[1], 16) for line in lines if line.startswith("Trace ")):
            now = start <= pc < start + size
            if was and not now and pc in names:          # a call (the return to main() is no entry)
                call = (names[pc], k)
            elif now and not was and call:
                result[call[0]] = k - call[1]
                call = None
            was = now
    log.unlink()
    result.pop("count_reference")
    return {name.removeprefix(f"{model}_"): count for name, count in result.items()}


def step_counts(output: str) -> list[int]:
    """Instructions of every full step of embedded/loop.c from its ticks lines (embedded/loop_target.c) in a run
    with icount: from the end of one row's output to the start of the next; the last row's, which is only its
    bookkeeping, is left out."""
    return [instructions(int(line.split()[1], 16)) for line in output.splitlines() if line.startswith("ticks ")][:-1]


def parse(output: str, manifest: dict, real: str) -> dict[str, list[np.ndarray]]:
    """Function short name -> its outputs (shaped, column-major) from the harness's hex lines."""
    fmt, width = ("<f", 4) if real == "float" else ("<d", 8)
    lines = output.splitlines()
    results = {}
    for entry in manifest["functions"]:
        at = lines.index(entry["short"])
        outputs = []
        for i, port in enumerate(entry["outputs"]):
            words = lines[at + 1 + i].split()
            values = [struct.unpack(fmt, int(word, 16).to_bytes(width, "little"))[0] for word in words]
            rows, cols = port["shape"]
            outputs.append(np.array(values, dtype=float).reshape((rows, cols), order="F").squeeze(axis=1)
                           if cols == 1 else np.array(values, dtype=float).reshape((rows, cols), order="F"))
        results[entry["short"]] = outputs
    return results


def _run(cmd: list[str]) -> None:
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{result.stderr}")
