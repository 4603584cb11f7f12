"""`spacecl`: one command line for the toolchain; each subcommand is a thin wrapper around a library call."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from runtime.errors import SpaceclError

DESCRIPTION = """\
spacecl: identification and reactionless control of a space manipulator after it captured an unknown
object. Model files (codegen/models/*.toml) become symbolic free-floating dynamics (CasADi), then
standalone C in generated/<model>/, which the Python runtime compiles and calls.

typical use:
  spacecl codegen              regenerate generated/ from every model file
  spacecl codegen --check      fail (exit 1) if generated/ is stale, naming the file
  spacecl build                compile the generated C into the cache and print the library path
"""


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return 2
    try:
        return args.run(args)
    except SpaceclError as err:
        print(f"spacecl {args.command}: error: {err}", file=sys.stderr)
        return 1


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spacecl", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    gen = sub.add_parser("codegen", help="generate (or --check) the C of model files into generated/",
                         description="Build each model's symbolic dynamics with CasADi and write generated/<model>/: "
                                     "C source, header, manifest.json and README.md.")
    gen.add_argument("models", nargs="*", type=Path, metavar="MODEL.toml",
                     help="model files (default: every file in codegen/models/)")
    gen.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (default: generated/)")
    gen.add_argument("--check", action="store_true",
                     help="write nothing; exit 1 naming the first stale file if generated/ differs")
    gen.set_defaults(run=_codegen)

    build = sub.add_parser("build", help="compile generated C into the build cache",
                           description="Compile generated/<model>/<model>.c into a shared library in the cache "
                                       "($SPACECL_CACHE, default ~/.cache/spacecl) and print its path.")
    build.add_argument("models", nargs="*", metavar="MODEL", help="model names (default: every generated model)")
    build.add_argument("--generated", type=Path, default=None, metavar="DIR", help="generated folder (default: generated/)")
    build.set_defaults(run=_build)
    return parser


def _codegen(args) -> int:
    from codegen import emit   # CasADi is needed here only
    from codegen.spec import load_model
    out = args.out or emit.GENERATED_DIR
    paths = args.models or emit.model_files()
    for path in paths:
        spec = load_model(path)
        start = time.perf_counter()
        if args.check:
            emit.check(spec, emit.source_label(path), out)
            print(f"{spec.name}: generated/{spec.name} is up to date ({time.perf_counter() - start:.1f} s)")
        else:
            folder = emit.write(spec, emit.source_label(path), out)
            print(f"{spec.name}: wrote {folder} ({time.perf_counter() - start:.1f} s)")
    return 0


def _build(args) -> int:
    from runtime.library import GENERATED_DIR, build_library
    generated = args.generated or GENERATED_DIR
    names = args.models or sorted(p.parent.name for p in generated.glob("*/manifest.json"))
    if not names:
        print(f"spacecl build: no generated models in {generated}; run `spacecl codegen`", file=sys.stderr)
        return 1
    for name in names:
        start = time.perf_counter()
        path = build_library(generated / name)
        print(f"{name}: {path} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
