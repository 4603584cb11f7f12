"""The schema of a generated folder's manifest.json, and the digest its library carries of it.

`validate` refuses (LibraryError, naming the file and the key) a manifest that is not the one codegen writes: a
missing or unknown key, a string where a number goes, a negative size, a port shape that is not two positive
integers, a sha256 that is not 64 hex digits. codegen validates what it writes with the same schema.

`section_digests` gives, per top-level key but "files", the sha256 of its canonical JSON (sorted keys, no spaces).
The C carries them (`<model>_manifest_digest()`, codegen/c_patches.py) and the runtime compares them with the
manifest it reads (runtime/library.py), so an edit of h_true, a layout offset, a joint limit or a work size in a
generated folder is refused, naming the key, instead of changing results silently. "files" is left out because it
holds the sha256 of the C itself.
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, Strict, StrictBool, StrictInt, StrictStr, ValidationError

from spacecl.errors import LibraryError

FORMAT_VERSION = 2
DIGEST_CHARS = 16          # hex digits kept of each section's sha256 in the C string


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


Real = Annotated[float, Strict()]      # an integer or a float, never a string or a boolean
Count = Annotated[StrictInt, Field(ge=0)]
Size = Annotated[StrictInt, Field(ge=1)]
Name = Annotated[StrictStr, Field(min_length=1)]
Sha256 = Annotated[StrictStr, Field(pattern=r"^[0-9a-f]{64}$")]
Vector3 = Annotated[list[Real], Field(min_length=3, max_length=3)]
Matrix3 = Annotated[list[Vector3], Field(min_length=3, max_length=3)]


class _Port(_Strict):
    name: Name
    shape: Annotated[list[Size], Field(min_length=2, max_length=2)]


class _Work(_Strict):
    sz_arg: Count
    sz_res: Count
    sz_iw: Count
    sz_w: Count


class _Function(_Strict):
    name: Name
    short: Name
    summary: StrictStr
    inputs: list[_Port]
    outputs: list[_Port]
    work: _Work
    n_instructions: Count


class _Field(_Strict):
    name: Name
    offset: Count
    size: Size
    unit: StrictStr
    doc: StrictStr
    default: Optional[Real]


class _Limits(_Strict):
    lower: Optional[Real]
    upper: Optional[Real]
    rate: Optional[Real]
    acceleration: Optional[Real]
    effort: Optional[Real]


class _Body(_Strict):
    name: Name
    mass: Real
    inertia: Matrix3
    a: Vector3
    b: Vector3
    axis: Optional[Vector3] = None
    limits: Optional[_Limits] = None
    rotation: Optional[Matrix3] = None


class _Dimensions(_Strict):
    n: Size
    qb: Literal[7]
    nu: Size
    h: Literal[10]


class _Parameters(_Strict):
    names: list[Name]
    units: list[StrictStr]
    h_true: list[Real]
    body: Name
    known_mass: Real
    reduced_names: list[Name]
    reduced_units: list[StrictStr]


class _JointLimits(_Strict):
    lower: list[Optional[Real]]
    upper: list[Optional[Real]]
    rate: list[Optional[Real]]
    acceleration: list[Optional[Real]]
    effort: list[Optional[Real]]


class _Generator(_Strict):
    casadi: Name
    codegen_options: dict[str, StrictStr | StrictInt | StrictBool]
    function_options: dict[str, StrictStr | StrictInt | StrictBool]


class Manifest(_Strict):
    """manifest.json of generated/<model>/ (codegen/manifest.py writes it)."""
    format_version: Literal[2]
    model: Name
    description: StrictStr
    source: Name
    model_hash: Sha256
    generator: _Generator
    dimensions: _Dimensions
    parameters: _Parameters
    joint_limits: _JointLimits
    bodies: list[_Body]
    functions: list[_Function]
    layouts: dict[Name, list[_Field]]
    files: dict[Name, Sha256]


def validate(manifest, path) -> dict:
    """`manifest` (parsed JSON) if it is a spacecl manifest, else LibraryError naming `path` and the first keys
    that are wrong."""
    try:
        Manifest.model_validate(manifest)
    except ValidationError as err:
        problems = [f"{'.'.join(map(str, e['loc'])) or '(top)'}: {e['msg']}" for e in err.errors()[:3]]
        more = f" (and {err.error_count() - 3} more)" if err.error_count() > 3 else ""
        raise LibraryError(f"{path}: not a spacecl manifest: {'; '.join(problems)}{more}; regenerate the folder "
                           "with `spacecl codegen`") from None
    return manifest


def section_digests(manifest: dict) -> dict[str, str]:
    """{key: the first DIGEST_CHARS hex digits of the sha256 of its canonical JSON} for every key but "files"."""
    return {key: hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode())
            .hexdigest()[:DIGEST_CHARS] for key, value in sorted(manifest.items()) if key != "files"}


def digest_text(manifest: dict) -> str:
    """The string `<model>_manifest_digest()` returns: `key=digest` per section, separated by spaces."""
    return " ".join(f"{key}={digest}" for key, digest in section_digests(manifest).items())


def parse_digest_text(text: str) -> dict[str, str]:
    """digest_text's inverse; ValueError on a string it did not write."""
    pairs = [item.split("=") for item in text.split(" ")]
    if not all(len(pair) == 2 and pair[0] and len(pair[1]) == DIGEST_CHARS for pair in pairs):
        raise ValueError(f"not a manifest digest: {text[:80]!r}")
    return dict(pairs)
