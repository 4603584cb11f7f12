"""What both input files (model and scenario, TOML) are described with: pydantic v2 schemas.

A table of a file is a frozen pydantic dataclass made by `table`: unknown keys are refused, numbers are strict
(a string or a boolean is not a number) and finite, and each key is declared once by `key`, with its type, unit,
range, default and meaning. From that one declaration come the validation, the messages `FILE: section.key:
reason` (`messages`) and the key reference of docs/inputs.md (`reference`, from the JSON schema). A value
that is legal but unusual (outside a key's `usual` range) is reported by `unusual`, for a warning.
"""

from __future__ import annotations

import codecs
import dataclasses
import functools
import math
import re
import tomllib
import warnings
from pathlib import Path
from typing import Annotated, Any

import pydantic.dataclasses
from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, Strict, StrictBool, StrictInt, StrictStr
from pydantic import TypeAdapter, ValidationError

from spacecl.errors import InputWarning

Real = Annotated[float, Strict()]      # an integer or a float; never a string or a boolean (finite: CONFIG)
Int = StrictInt
Bool = StrictBool
Text = StrictStr
CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)
MAX_FILE_BYTES = 1 << 20               # a model or scenario file is a few kB; a larger one is not one
MAX_MESSAGES = 10                      # problems listed in one error (then "and N more")


def _length(n: int):
    def check(value):
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ValueError(f"must be a list of {n} numbers, got {_show(value)}")
        return value
    return BeforeValidator(check)


def vector(n: int, **limits):
    """A list of exactly n finite numbers (a tuple once validated), each within `limits` (gt, ge, lt, le)."""
    item = Annotated[Real, Field(**limits)] if limits else Real
    return Annotated[tuple[(item,) * n], _length(n)]


def _identifier(value: str) -> str:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", value):
        raise ValueError(f"must be a C identifier (letters, digits, '_'), got {value!r}")
    return value


Identifier = Annotated[Text, AfterValidator(_identifier)]


def key(default: Any, unit: str, doc: str, *, usual: tuple[float, float] | None = None, **limits):
    """One key: its default (`...`: required), unit ("" for none), meaning, hard limits (gt, ge, lt, le) and an
    optional `usual` range outside which a file's value is legal but warned about."""
    extra = {"unit": unit} | ({"usual": list(usual)} if usual else {})
    return Field(default, description=doc, json_schema_extra=extra, **limits)


class FieldError(ValueError):
    """Raised by a validator across keys: `loc` (relative to the table validated) and the reason."""

    def __init__(self, loc: tuple, reason: str):
        super().__init__(reason)
        self.loc, self.reason = loc, reason


def table(error: type[Exception], section: str = ""):
    """Decorator: a frozen pydantic dataclass whose construction in code raises `error` (a message naming the
    class and `section.key`) instead of a pydantic ValidationError."""
    def wrap(cls):
        cls = pydantic.dataclasses.dataclass(frozen=True, config=CONFIG)(cls)
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self, *args, **kwargs):
            try:
                init(self, *args, **kwargs)
            except ValidationError as err:
                raise error("\n".join(messages(err, cls.__name__, cls, kwargs, (section,) if section else ()))) \
                    from None
        cls.__init__ = __init__
        return cls
    return wrap


def read_toml(path: str | Path, error: type[Exception], kind: str) -> dict:
    """A TOML file as plain data; `error` names the file when it is missing, a directory, not a regular file, too
    large, binary, not UTF-8, not TOML, nested beyond the parser's depth or holding an integer of more than
    Python's 4300 digits (never a traceback)."""
    path = Path(path)
    text = read_text(path, error, kind, "TOML")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML: {err}") from None
    except RecursionError:
        raise error(f"{path}: not a {kind} file: its arrays or tables nest deeper than the TOML reader goes") from None
    except ValueError as err:          # int('9' * 5001): Python's limit on integer digits
        raise error(f"{path}: not valid TOML: {err}") from None


def read_text(path: Path, error: type[Exception], kind: str, syntax: str, max_bytes: int = MAX_FILE_BYTES) -> str:
    """A text file's contents; `error` names the file when it is missing, a directory, larger than max_bytes,
    binary or not UTF-8 (`kind`: what the file is, `syntax`: its language, for the messages), or not a regular
    file (a FIFO or a device would block the read, or never end). A UTF-8 byte order mark is skipped, with an
    InputWarning."""
    if path.exists() and not path.is_dir() and not path.is_file():
        raise error(f"{path}: not a regular file (a FIFO, socket or device), not a {kind} file")
    try:
        with path.open("rb") as stream:
            raw = stream.read(max_bytes + 1)
    except FileNotFoundError:
        raise error(f"{path}: no such {kind} file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {kind} file") from None
    except OSError as err:
        raise error(f"{path}: cannot read the {kind} file: {err.strerror or err}") from None
    if len(raw) > max_bytes:
        raise error(f"{path}: larger than {max_bytes} bytes: not a {kind} file")
    if b"\0" in raw:
        raise error(f"{path}: a binary file (NUL byte at offset {raw.index(0)}), not a {kind} file ({syntax} text)")
    if raw.startswith(codecs.BOM_UTF8):
        warnings.warn(InputWarning(f"{path}: starts with a UTF-8 byte order mark (skipped)"), stacklevel=2)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise error(f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}); a {kind} file "
                    f"is {syntax} in UTF-8") from None


def validate(cls, data, error: type[Exception], where: str):
    """`data` (plain data of a file) validated into `cls`; `error` lists every problem as `where: key: reason`."""
    try:
        return TypeAdapter(cls).validate_python(data)
    except ValidationError as err:
        raise error("\n".join(messages(err, where, cls, data))) from None


@functools.cache
def json_schema(cls) -> dict:
    """The JSON schema of a table (where messages, warnings and the reference find units, ranges, keys)."""
    return TypeAdapter(cls).json_schema()


def messages(err: ValidationError, where: str, cls, data, prefix: tuple = ()) -> list[str]:
    """One `where: key: reason` line per problem of a ValidationError of `cls` validating `data`."""
    schema = json_schema(cls)
    lines = []
    for problem in err.errors(include_url=False):
        loc, reason = tuple(problem["loc"]), _reason(problem, schema)
        cause = (problem.get("ctx") or {}).get("error")
        if isinstance(cause, FieldError):
            loc, reason = loc + cause.loc, cause.reason
        if problem["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
            allowed = ", ".join(_node(schema, loc[:-1]).get("properties", {}))
            reason = f"unknown key; allowed in {_path(prefix + loc[:-1], data, len(prefix)) or 'the top level'}: " \
                     f"{allowed}"
        elif problem["type"] == "missing":
            reason = "missing key"
        lines.append(f"{where}: {_path(prefix + loc, data, len(prefix)) or 'file'}: {reason}")
    if len(lines) > MAX_MESSAGES:
        lines[MAX_MESSAGES:] = [f"{where}: ... and {len(lines) - MAX_MESSAGES} more"]
    return lines


def _reason(problem: dict, schema: dict) -> str:
    kind, ctx, value = problem["type"], problem.get("ctx") or {}, problem.get("input")
    got = f", got {_show(value)}"
    unit = _unit(_node(schema, tuple(problem["loc"])).get("unit", ""))
    bounds = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}
    if kind in bounds:
        limit = next(iter(ctx.values()))
        return f"must be {bounds[kind]} {limit:g}{unit}{got}"
    if kind == "literal_error":
        return f"must be one of {ctx['expected'].replace(' or ', ', ')}{got}"
    if kind == "value_error":
        return str(ctx["error"])
    if kind == "float_type" and type(value) is int:
        return f"must be a number a double can hold, got an integer of {len(str(abs(value)))} digits"
    return {"float_type": "must be a number", "int_type": "must be an integer", "bool_type": "must be true or false",
            "string_type": "must be a string", "finite_number": "must be finite",
            "dataclass_type": "must be a table", "tuple_type": "must be a list", "list_type": "must be a list",
            }.get(kind, problem["msg"]) + got


def _unit(unit: str) -> str:
    """A unit to follow a number: " kg", " (1/s)"; nothing for none or "1"."""
    return "" if unit in ("", "1") else f" ({unit})" if unit[0].isdigit() else f" {unit}"


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _path(loc: tuple, data, skip: int = 0) -> str:
    """`bodies[3] (link3).mass` for the loc ("bodies", 3, "mass"): list items named by their `name` key when
    `data` has one (the first `skip` parts of loc are not in data)."""
    out, item = "", data
    for i, part in enumerate(loc):
        if isinstance(part, int) and i >= skip and isinstance(item, (int, float)):
            continue       # one number that stands for a list (a value per joint): no index to name
        if i >= skip:
            item = _child(item, part)
        if isinstance(part, int):
            out += f"[{part}]" + (f" ({item['name']})" if isinstance(item, dict) and
                                  isinstance(item.get("name"), str) else "")
        else:
            out += f".{part}" if out else str(part)
    return out


def _child(item, part):
    if isinstance(item, dict):
        return item.get(part)
    if isinstance(item, (list, tuple)) and isinstance(part, int) and part < len(item):
        return item[part]
    return getattr(item, part, None) if isinstance(part, str) else None


def _node(schema: dict, loc: tuple) -> dict:
    """The JSON-schema node of the key at `loc` (list indices step into the items; {} if there is none)."""
    current = _resolve(schema, schema)
    for part in loc:
        if isinstance(part, int):     # an item: its own schema, with the list's unit
            current = {"unit": current.get("unit", ""), **_resolve(schema, current.get("items", current))}
        else:
            current = _resolve(schema, current.get("properties", {}).get(part, {}))
    return current


def _resolve(schema: dict, item: dict) -> dict:
    """A node with its $ref followed and a nullable anyOf (`X | None`) reduced to X (keeping its own keys)."""
    if "$ref" in item:
        item = {**schema["$defs"][item["$ref"].split("/")[-1]], **{k: v for k, v in item.items() if k != "$ref"}}
    options = [o for o in item.get("anyOf", ()) if o.get("type") != "null"]
    if len(options) == 1:
        item = {**_resolve(schema, options[0]), **{k: v for k, v in item.items() if k != "anyOf"}}
    return item


def unusual(value, cls, prefix: str = "") -> list[str]:
    """`key: reason` for every number of a validated table outside its key's `usual` range."""
    out = []
    schema = json_schema(cls)
    for name, spec in _resolve(schema, schema).get("properties", {}).items():
        item = getattr(value, name)
        if dataclasses.is_dataclass(item):
            out += unusual(item, type(item), f"{prefix}{name}.")
        elif "usual" in spec and isinstance(item, (int, float)) and not spec["usual"][0] <= item <= spec["usual"][1]:
            low, high = spec["usual"]
            out.append(f"{prefix}{name}: {item:g} is legal but outside the usual {low:g} .. {high:g}"
                       f"{_unit(spec.get('unit', ''))}: {spec['description']}")
    return out


def reference(cls) -> list[tuple[str, str, str, str, str, str]]:
    """(key, type, unit, range, default, meaning) of every key of `cls` and of its tables, in declaration order."""
    schema = json_schema(cls)
    rows = []

    def walk(item: dict, path: str):
        for name, spec in item.get("properties", {}).items():
            spec = _resolve(schema, spec)
            key_name = f"{path}{name}"
            element = _resolve(schema, spec.get("items") or (spec.get("prefixItems") or [{}])[0]) \
                if spec.get("type") == "array" else {}
            entry = spec.get("additionalProperties")
            if isinstance(entry, dict):          # a table of tables by name: [joints.<name>]
                walk(_resolve(schema, entry), f"{key_name}.<name>.")
                continue
            if spec.get("type") == "object" or element.get("type") == "object":
                walk(spec if spec.get("type") == "object" else element,
                     f"{key_name}." if spec.get("type") == "object" else f"{key_name}[].")
                continue
            rows.append((key_name, _type(schema, spec), spec.get("unit", ""), _range(spec, element),
                         _default(spec), spec.get("description", "")))
    walk(_resolve(schema, schema), "")
    return rows


def _type(schema: dict, spec: dict) -> str:
    if "enum" in spec or "const" in spec:
        return "one of " + ", ".join(f'"{v}"' for v in spec.get("enum", [spec.get("const")]))
    kind = spec.get("type")
    if kind == "array":
        if "prefixItems" in spec:
            inner = _type(schema, _resolve(schema, spec["prefixItems"][0]))
            return f"{len(spec['prefixItems'])} {'numbers' if inner == 'number' else 'lists of ' + inner}"
        inner = _type(schema, _resolve(schema, spec.get("items", {})))
        return f"list of {inner}s" if inner in ("number", "integer") else f"list of ({inner})"
    return {"number": "number", "integer": "integer", "boolean": "true/false", "string": "string"}.get(kind, str(kind))


def _range(spec: dict, element: dict) -> str:
    """The key's limits (a list's: its items'), and its usual range."""
    usual = f" (usual {spec['usual'][0]:g} .. {spec['usual'][1]:g})" if "usual" in spec else ""
    spec = spec if any(k in spec for k in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum")) \
        else element
    low = (f"> {spec['exclusiveMinimum']:g}" if "exclusiveMinimum" in spec else
           f">= {spec['minimum']:g}" if "minimum" in spec else "")
    high = (f"< {spec['exclusiveMaximum']:g}" if "exclusiveMaximum" in spec else
            f"<= {spec['maximum']:g}" if "maximum" in spec else "")
    return ", ".join(p for p in (low, high) if p) + usual


def _default(spec: dict) -> str:
    if "default" not in spec:
        return "required"
    value = spec["default"]
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}" if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return f'"{value}"'
    return str(value)
