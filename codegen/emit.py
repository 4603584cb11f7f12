"""Writing a model's generated/<model>/ and the stale check: CasADi Functions -> deterministic, standalone C,
header, manifest and README.

Generation happens in memory (`render`), so writing (`write`) and the stale check (`check`) compare the very same
bytes. CasADi writes the model's functions as one file; codegen/c_patches.py rewrites it (the fixes both variants
share, the banner and model hash, the portable sine and cosine of the double variant, the single-precision variant
in float/), codegen/c_units.py splits each variant's file into translation units that compile apart
(`one_file` is the text before), and codegen/manifest.py writes manifest.json and README.md.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import casadi as ca

from spacecl import manifest_schema
from spacecl.codegen import c_patches, c_units, manifest, symbolic
from spacecl.codegen.spec import ModelSpec
from spacecl.errors import StaleGeneratedError
from spacecl.paths import GENERATED_DIR, MODELS_DIR, PACKAGE_ROOT

# Every CasADi code-generation option in one place; changing one changes the bytes of generated/.
CODEGEN_OPTIONS = {"with_header": True, "casadi_int": "long long int", "casadi_real": "double",
                   "verbose": False, "indent": 2}


def model_files() -> list[Path]:
    """Every model file of codegen/models/, sorted by name."""
    return sorted(MODELS_DIR.glob("*.toml"))


def render(spec: ModelSpec, source: str) -> dict[str, bytes]:
    """Every file of generated/<model>/ as bytes, keyed by file name; `source` is the model file's label."""
    model = symbolic.build(spec)
    content = manifest.content(model, source, CODEGEN_OPTIONS)
    files = {}
    for name, text in one_file(spec, source, model, content).items():
        units = c_units.translation_units(spec.name, text) if name.endswith(".c") else [(Path(name).name, text)]
        files.update({f"{Path(name).parent / unit}".removeprefix("./"): c.encode() for unit, c in units})
    files.update(manifest.documents(model, content, files))
    return files


def one_file(spec: ModelSpec, source: str, model: symbolic.SymbolicModel | None = None,
             content: dict | None = None) -> dict[str, str]:
    """The C of both variants as one file each, before `translation_units` splits them: `<model>.c`, `<model>.h`,
    `float/<model>.c`, `float/<model>.h` (the split build's numbers are this file's: tests/test_codegen.py).
    `content` is the manifest but its files (`manifest.content`), whose digest the C carries."""
    model = model or symbolic.build(spec)
    content = content or manifest.content(model, source, CODEGEN_OPTIONS)
    c_text, h_text = c_patches.with_banner_and_hash(*_casadi_sources(model), spec, source,
                                                    manifest_schema.digest_text(content))
    return {f"{spec.name}.c": c_patches.portable_trigonometry(c_text), f"{spec.name}.h": h_text,
            f"float/{spec.name}.c": c_patches.single_precision(c_text),
            f"float/{spec.name}.h": c_patches.single_precision(h_text)}


def write(spec: ModelSpec, source: str, out_dir: Path = GENERATED_DIR) -> Path:
    """Write generated/<model>/ (removing files that generation no longer makes); returns the folder."""
    folder = Path(out_dir) / spec.name
    files = render(spec, source)
    for stale in sorted(_present(folder) - set(files)):
        (folder / stale).unlink()
    for name, data in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    return folder


def _present(folder: Path) -> set[str]:
    """Files below folder, as posix paths relative to it."""
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} if folder.is_dir() else set()


def check(spec: ModelSpec, source: str, out_dir: Path = GENERATED_DIR) -> None:
    """Raise StaleGeneratedError naming the first file (and line) of generated/<model>/ that differs."""
    folder = Path(out_dir) / spec.name
    files = render(spec, source)
    fix = "run `spacecl codegen` and commit generated/"
    if not folder.is_dir():
        raise StaleGeneratedError(f"{folder}: missing; {fix}")
    extra = sorted(_present(folder) - set(files))
    if extra:
        raise StaleGeneratedError(f"{folder / extra[0]}: not made by codegen any more; {fix}")
    for name, data in files.items():
        path = folder / name
        if not path.is_file():
            raise StaleGeneratedError(f"{path}: missing; {fix}")
        old = path.read_bytes()
        if old != data:
            raise StaleGeneratedError(f"{path}: stale ({_first_difference(old, data)}); {fix}")


def source_label(path: Path) -> str:
    """The model file's path relative to the project (no absolute paths in generated files)."""
    path = Path(path).resolve()
    try:
        return path.relative_to(PACKAGE_ROOT).as_posix()
    except ValueError:
        return path.name


def _casadi_sources(model: symbolic.SymbolicModel) -> tuple[str, str]:
    """CasADi's C and header of the model's functions, the C with `c_patches.fixed`."""
    name = model.spec.name
    generator = ca.CodeGenerator(f"{name}.c", {**CODEGEN_OPTIONS, "prefix": f"{name}_"})
    for fn in model.functions:
        generator.add(fn)
    with tempfile.TemporaryDirectory() as tmp:
        generator.generate(tmp + "/")
        c_text = Path(tmp, f"{name}.c").read_text()
        h_text = Path(tmp, f"{name}.h").read_text()
    return c_patches.fixed(c_text, model.functions), h_text


def _first_difference(old: bytes, new: bytes) -> str:
    old_lines, new_lines = old.decode(errors="replace").splitlines(), new.decode(errors="replace").splitlines()
    for number, (a, b) in enumerate(zip(old_lines, new_lines), start=1):
        if a != b:
            return f"first difference at line {number}: committed {a[:80]!r}, generated {b[:80]!r}"
    return f"committed has {len(old_lines)} lines, generated {len(new_lines)}"

