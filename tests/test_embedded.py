"""Embedded-grade C: the float variant is single precision through and through, and every generated function
gives the host's numbers on Cortex-M under QEMU (float on mps2-an386, double on mps2-an500).

Needs gcc-arm-none-eabi, libnewlib-arm-none-eabi and qemu-system-arm (.ci/run installs them): under CI a
missing tool fails these tests, elsewhere they are skipped saying what is missing.
"""

from __future__ import annotations

import os
import re
import subprocess

import numpy as np
import pytest

from spacecl.codegen import cross, emit
from conftest import relative_error
from spacecl.errors import StaleGeneratedError
from spacecl import paths
from spacecl.paths import read_manifest

MODEL = "paper6dof"
FLOAT_TOL = 1e-5      # normwise relative, float32 on the M4F against the host's double
DOUBLE_TOL = 0.0      # double on the M7 against the host: the same bits (portable sin and cos, no FMA)
DOUBLE_HELPERS = re.compile(r"__aeabi_(d\w+|f2d|i2d|ui2d|l2d|ul2d)|__(adddf3|muldf3|divdf3|extendsfdf2)")
DOUBLE_LIBM = {"sin", "cos", "tan", "sqrt", "exp", "log", "pow", "atan2", "fabs", "fmin", "fmax"}


def require_cross_tools():
    missing = cross.missing_tools()
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"cross toolchain missing under CI: {missing} (.ci/run installs them)")
        pytest.skip(f"cross toolchain not installed: {missing} (apt-get install gcc-arm-none-eabi "
                    "libnewlib-arm-none-eabi qemu-system-arm)")


@pytest.fixture(scope="module")
def manifest():
    return read_manifest(paths.GENERATED_DIR / MODEL)


@pytest.fixture(scope="module")
def cases(manifest, paper_model):
    return cross.fixed_inputs(manifest, paper_model.h_true)


def test_float_object_has_no_double_arithmetic():
    """The float variant built for the M4F (single-precision FPU only) calls no double helper or double libm
    function and has no double instruction. (The host build of the same source: test_codegen.py; the M7 runs the
    same source with a double FPU, where a double instruction would cost time, not correctness.)"""
    require_cross_tools()
    b = cross.BOARDS["mps2-an386"]
    obj = cross.model_object(MODEL, "float", b)
    symbols = subprocess.run(["arm-none-eabi-nm", "-u", str(obj)], check=True, capture_output=True,
                             text=True).stdout.split()
    assert not [s for s in symbols if DOUBLE_HELPERS.search(s)], symbols
    assert not set(symbols) & DOUBLE_LIBM
    disassembly = subprocess.run(["arm-none-eabi-objdump", "-d", str(obj)], check=True, capture_output=True,
                                 text=True).stdout
    assert ".f64" not in disassembly


@pytest.mark.parametrize("real, board, tol", [("float", "mps2-an386", FLOAT_TOL), ("double", "mps2-an500", DOUBLE_TOL)])
def test_qemu_parity_with_the_host(real, board, tol, manifest, cases, paper_model, tmp_path):
    require_cross_tools()
    b = cross.BOARDS[board]
    elf = cross.build_harness(MODEL, real, b, cases, tmp_path)
    results = cross.parse(cross.run(elf, b), manifest, real)
    iterations_at = next(f["offset"] for f in manifest["layouts"]["controller_qp_diagnostics"]
                         if f["name"] == "qp_iterations")
    for entry in manifest["functions"]:
        host = paper_model.evaluate(entry["short"], *cases[entry["short"]])
        for port, ours, theirs in zip(entry["outputs"], results[entry["short"]], host):
            if real == "float" and entry["short"] in cross.FLOAT_UNFIT:
                assert np.array_equal(np.isfinite(ours), np.isfinite(theirs)), f"{entry['name']}.{port['name']}"
                continue
            count = {"iterations": 0, "controller_qp_diagnostics": iterations_at}.get(port["name"])
            if real == "float" and count is not None:
                # the QP's iteration count: single precision may meet its stopping test one step sooner or later
                assert abs(ours[count] - theirs[count]) <= 1.0, f"{board} {real}: {entry['name']}.{port['name']}"
                ours, theirs = np.delete(ours, count), np.delete(theirs, count)
                if not ours.size:
                    continue
            err = relative_error(ours, theirs)
            assert err <= tol, f"{board} {real}: {entry['name']}.{port['name']} relative error {err:.2e}"


def test_float_variant_is_covered_by_the_stale_check(tmp_path, paper_spec):
    label = emit.source_label(paths.MODELS_DIR / f"{MODEL}.toml")
    folder = emit.write(paper_spec, label, tmp_path)
    target = folder / "float" / f"{MODEL}_dynamics.c"
    target.write_text(target.read_text().replace("sinf(", "sin(", 1))
    with pytest.raises(StaleGeneratedError, match=r"float/paper6dof_dynamics.c: stale"):
        emit.check(paper_spec, label, tmp_path)


@pytest.mark.parametrize("real, board", [("float", "mps2-an386"), ("double", "mps2-an500")])
def test_instruction_counts_equal_the_executed_instruction_trace(real, board, cases, tmp_path):
    """cross.counts (timer 0 under -icount, 25.6 ticks an instruction, less the reference's offset) against QEMU's
    log of every instruction executed (cross.trace_counts), on a function of 57-59 instructions and on the plant
    step (18,000-19,000): equal, to the instruction."""
    require_cross_tools()
    b = cross.BOARDS[board]
    elf = cross.build_harness(MODEL, real, b, {name: cases[name] for name in ("reduced_parameters", "plant_step")},
                              tmp_path)
    counted = cross.counts(cross.run(elf, b, options=cross.ICOUNT))
    assert counted == cross.trace_counts(elf, b, MODEL)
    assert counted["plant_step"] > 100 * counted["reduced_parameters"] > 0
