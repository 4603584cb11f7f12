"""The C loop as an executable: built against the cached library and run on the host (`run_host`), or
cross-built for a Cortex-M board and run under QEMU (`run_board`); each returns its rows and its wall time."""

from __future__ import annotations

import struct
import subprocess
import time
from pathlib import Path

import numpy as np

from spacecl.runtime.library import COMPILE_FLAGS, compiler
from spacecl.runtime.model import Model
from spacecl.runtime.run_start import RunStart
from spacecl.errors import LibraryError
from spacecl.paths import EMBEDDED_DIR
from spacecl.runtime.loop_data import RowLayout
from spacecl.runtime.loop_rows import row_chunks


def run_host(work: Path, model: Model, run: RunStart, chunk: int):
    """Build the loop against the cached library the default engine runs, run it; its rows (an iterator of
    arrays of `chunk` rows, read from its file) and the run's wall time (the executable's, the build not
    included)."""
    lib = model.library
    exe = work / "loop"
    flags = [f for f in COMPILE_FLAGS if f not in ("-fPIC", "-shared")]
    cmd = [compiler(), *flags, "-I", str(lib.parent), "-I", str(work), "-I", str(model.folder),
           str(EMBEDDED_DIR / "loop.c"), str(EMBEDDED_DIR / "loop_host.c"), str(work / "loop_data.c"), str(lib),
           f"-Wl,-rpath,{lib.parent}", "-lm", "-o", str(exe)]
    _check(subprocess.run(cmd, capture_output=True, text=True), "build the C loop")
    rows = work / "loop_rows.bin"
    start = time.perf_counter()
    with rows.open("wb") as out:      # a file, not a pipe: reading a pipe's 20 MB while it runs cost 0.17 s of 0.6
        ran = subprocess.run([str(exe)], stdout=out, stderr=subprocess.PIPE)
    wall = time.perf_counter() - start
    if ran.returncode != 0:
        why = " (it ran out of sensor errors: loop_errors.bin is shorter than the run)" if ran.returncode == 3 else ""
        raise LibraryError(f"the C loop exited with {ran.returncode}{why}: {ran.stderr.decode()[-2000:]}")
    return row_chunks(rows, RowLayout(model, run, in_process=False).width, chunk), wall


def run_board(work: Path, model: Model, run: RunStart, chunk: int, board_name: str,
               real: str):
    """Cross-build the loop for a board and precision, run it under QEMU; its rows (as doubles, in chunks of
    `chunk` rows of QEMU's output, which is read whole: a board's run is short) and QEMU's wall time (the build
    not included)."""
    from spacecl.codegen import cross
    board = cross.BOARDS[board_name]
    src = cross.source_folder(model.name, real, model.folder.parent)
    objects = [cross.model_object(model.name, real, board, model.folder.parent),
               cross.compile_object(EMBEDDED_DIR / "loop.c", board, work / "loop.o", include=(src, work)),
               cross.compile_object(EMBEDDED_DIR / "loop_target.c", board, work / "loop_target.o",
                                    include=(src, work, EMBEDDED_DIR)),
               cross.compile_object(work / "loop_data.c", board, work / "loop_data.o", include=(src, work)),
               cross.compile_object(EMBEDDED_DIR / "startup.c", board, work / "startup.o", include=(EMBEDDED_DIR,)),
               cross.compile_object(EMBEDDED_DIR / "semihost.c", board, work / "semihost.o")]
    elf = work / "loop.elf"
    cross.link(objects, board, elf)
    start = time.perf_counter()
    output = cross.run(elf, board, timeout=3600.0)
    wall = time.perf_counter() - start
    fmt, width = ("<f", 4) if real == "float" else ("<d", 8)
    rows = [[struct.unpack(fmt, int(word, 16).to_bytes(width, "little"))[0] for word in line.split()]
            for line in output.splitlines() if line and line != "END" and all(c in "0123456789abcdef " for c in line)]
    rows = np.array(rows, dtype=float)
    return (rows[i:i + chunk] for i in range(0, len(rows), chunk)), wall


def _check(result: subprocess.CompletedProcess, what: str) -> None:
    if result.returncode != 0:
        raise LibraryError(f"could not {what}:\n{result.stderr[-3000:]}")

