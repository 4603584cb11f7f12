"""`python -m codegen [MODEL.toml ...] [--check]`: the same as `spacecl codegen`."""

import sys

from runtime.cli import main

sys.exit(main(["codegen", *sys.argv[1:]]))
