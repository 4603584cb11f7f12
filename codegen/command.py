"""The codegen command, shared by `spacecl codegen` and `python -m codegen`: its arguments and its job.

CasADi is imported only when the job runs, so that building the CLI's parser stays light.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from spacecl import paths


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("models", nargs="*", type=Path, metavar="MODEL.toml",
                        help="model files (default: every file in codegen/models/)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder (default: generated/, or $SPACECL_GENERATED)")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 naming the first stale file if generated/ differs")


def run(args: argparse.Namespace) -> int:
    """Write (or check) generated/<model>/ for each model file; StaleGeneratedError when --check fails."""
    from codegen import emit
    from codegen.spec import load_model
    out = args.out or paths.GENERATED_DIR
    for path in args.models or emit.model_files():
        spec = load_model(path)
        start = time.perf_counter()
        if args.check:
            emit.check(spec, emit.source_label(path), out)
            print(f"{spec.name}: {Path(out) / spec.name} is up to date ({time.perf_counter() - start:.1f} s)")
        else:
            folder = emit.write(spec, emit.source_label(path), out)
            print(f"{spec.name}: wrote {folder} ({time.perf_counter() - start:.1f} s)")
    return 0
