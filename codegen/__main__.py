"""`python -m spacecl.codegen [MODEL.toml ...] [--check] [--out DIR]`: the same as `spacecl codegen`."""

import argparse
import sys

from spacecl.codegen import command
from spacecl.errors import SpaceclError

parser = argparse.ArgumentParser(prog="python -m spacecl.codegen", description="Generate (or --check) the C of model "
                                 "files into generated/; the same as `spacecl codegen`.")
command.add_arguments(parser)
try:
    sys.exit(command.run(parser.parse_args()))
except SpaceclError as err:
    print(f"python -m spacecl.codegen: error: {err}", file=sys.stderr)
    sys.exit(1)
