"""The codegen command, shared by `spacecl codegen` and `python -m spacecl.codegen`: its arguments and its job.

CasADi is imported only when the job runs, so that building the CLI's parser stays light.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

from spacecl import paths
from spacecl.errors import StaleGeneratedError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("models", nargs="*", type=Path, metavar="MODEL.toml",
                        help="model files (default: every file in codegen/models/)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder (default: generated/, or $SPACECL_GENERATED)")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 naming the first stale file if generated/ differs")


def run(args: argparse.Namespace) -> int:
    """Write (or check) generated/<model>/ for each model file; StaleGeneratedError when --check fails. Without model
    files, --check covers every folder of generated/: those of codegen/models/ and any other with a manifest
    (against its model file when that is in the project, else its files against the manifest's hashes)."""
    from spacecl.codegen import emit
    from spacecl.codegen.model_file import load_model
    out = Path(args.out or paths.GENERATED_DIR)
    done = set()
    for path in args.models or emit.model_files():
        spec = load_model(path)
        start = time.perf_counter()
        if args.check:
            emit.check(spec, emit.source_label(path), out)
            print(f"{spec.name}: {out / spec.name} is up to date ({time.perf_counter() - start:.1f} s)")
        else:
            folder = emit.write(spec, emit.source_label(path), out)
            print(f"{spec.name}: wrote {folder} ({time.perf_counter() - start:.1f} s)")
        done.add(spec.name)
    if args.check and not args.models:
        for manifest_path in sorted(out.glob("*/manifest.json")):
            if manifest_path.parent.name not in done:
                _check_other(manifest_path.parent, emit, load_model)
    return 0


def _check_other(folder: Path, emit, load_model) -> None:
    """--check of a generated folder that no file of codegen/models/ makes."""
    manifest = paths.read_manifest(folder)
    source = paths.PACKAGE_ROOT / manifest["source"]
    if source.is_file():
        emit.check(load_model(source), emit.source_label(source), folder.parent)
        print(f"{manifest['model']}: {folder} is up to date (from {manifest['source']})")
        return
    for name, expected in sorted(manifest["files"].items()):
        path = folder / name
        if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != expected:
            raise StaleGeneratedError(f"{path}: {'missing' if not path.is_file() else 'does not match its manifest'}; "
                                      f"run {paths.regenerate_command(manifest['source'], folder)}")
    print(f"{manifest['model']}: {folder} matches its manifest ({manifest['source']} is not here to regenerate it)")
