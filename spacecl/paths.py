"""Where the project's files live: one definition each, honoured by codegen and runtime alike.

`SPACECL_GENERATED` moves generated/ (both where codegen writes and where the runtime reads), `SPACECL_CACHE`
the build cache of compiled libraries.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from spacecl import manifest_schema
from spacecl.errors import LibraryError


def _root() -> Path:
    """The folder holding codegen/, generated/, embedded/ and scenarios/: the repository's top level (spacecl/ is
    one of its folders), or, in a non-editable install, the installed spacecl/ itself, where they are data."""
    here = Path(__file__).resolve().parent
    return here if (here / "codegen").is_dir() else here.parent


PACKAGE_ROOT = _root()
MODELS_DIR = PACKAGE_ROOT / "codegen" / "models"
GENERATED_DIR = Path(os.environ.get("SPACECL_GENERATED", PACKAGE_ROOT / "generated"))
EMBEDDED_DIR = PACKAGE_ROOT / "embedded"
SCENARIOS_DIR = PACKAGE_ROOT / "scenarios"
CACHE_DIR = Path(os.environ.get("SPACECL_CACHE", Path.home() / ".cache" / "spacecl"))




def read_manifest(folder: Path) -> dict:
    """The manifest of a generated folder, checked against its schema (spacecl/manifest_schema.py); LibraryError
    says how to create it when it is missing, and names the key when it is malformed."""
    folder = Path(folder)
    path = folder / "manifest.json"
    if not path.is_file():
        model = MODELS_DIR / f"{folder.name}.toml"
        how = (f"run {regenerate_command(model.relative_to(PACKAGE_ROOT).as_posix(), folder)}" if model.is_file()
               else f"regenerate it with `spacecl codegen MODEL.toml{_out_option(folder)}` from the model file that "
                    f"makes it (no {model.relative_to(PACKAGE_ROOT)} here)")
        raise LibraryError(f"{path}: missing; {how}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise LibraryError(f"{path}: not a readable manifest ({err}); regenerate the folder with `spacecl codegen`")
    return manifest_schema.validate(manifest, path)


def c_sources(manifest: dict, real: str = "double") -> list[str]:
    """The C translation units of a generated folder, relative to it, sorted: `<model>.c` and `<model>_<function>.c`
    (codegen/c_units.py `translation_units`) for double, the same below float/ for float. A build compiles each on its
    own (none includes another; `<model>.h` declares what they define) and links the objects."""
    folder = "float/" if real == "float" else ""
    return sorted(name for name in manifest["files"]
                  if name.endswith(".c") and name.startswith(folder) and "/" not in name[len(folder):])


def regenerate_command(source: str, folder: Path) -> str:
    """The command that regenerates the generated folder `folder` from its model file `source` (a manifest's
    "source": relative to the project, or the file's name when it was outside)."""
    return f"`spacecl codegen {source}{_out_option(folder)}`"


def _out_option(folder: Path) -> str:
    """`--out DIR` when the folder is not in the generated/ that `spacecl codegen` writes by default."""
    out = Path(folder).resolve().parent
    return "" if out == GENERATED_DIR.resolve() else f" --out {out}"


@contextlib.contextmanager
def cache_lock(folder: Path):
    """Hold an exclusive lock on folder/.lock (POSIX flock) while a build writes into the cache folder, so that
    processes building the same thing at once (a process pool, parallel tests) wait for the first instead of
    compiling it again. Elsewhere there is no lock: builds still end in an atomic rename, at worst twice."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    Path(folder).mkdir(parents=True, exist_ok=True)
    with open(Path(folder) / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
