"""CasADi Functions -> deterministic, standalone C, header, manifest and README in generated/<model>/.

Generation happens in memory (`render`), so writing (`write`) and the stale check (`check`) compare the
very same bytes. CasADi's output is post-processed in these places, each asserted to match: the unused
`arg`, `iw`, `w`, `mem` of every internal function (a switch's constant branch reads no input) and the `mem`
of every `_release` are cast to void (stock output fails -Wextra -Werror), CasADi's helpers are made static
(in a shared library GCC called each casadi_sq through the PLT), casadi_nan is cast to casadi_real,
casadi_copy copies four entries at a time (GCC keeps its element loop scalar at -O2; the steps' MX parts copy
thousands of entries, the stack of the concurrent step among them), the concurrent step's stack slot writes go
into its output directly instead of through a work vector (one copy of the stack a step, not two), a banner is
put on top, `<model>_model_hash()` is appended so that a compiled library can be checked against the manifest it
was built from, the double variant calls the portable sin and cos of codegen/portable_trig.c (the same bits on every
target), and the single-precision variant in float/ rewrites the typedef, the libm calls and the literals. Each
variant's one file is then written as translation units that compile apart (`translation_units`; `one_file` is the
text before).
"""

from __future__ import annotations

import hashlib
import json
import re
import tempfile
from pathlib import Path

import casadi as ca

from spacecl.codegen import concurrent, identification, layout, symbolic
from spacecl.codegen.spec import PARAMETER_NAMES, PARAMETER_UNITS, ModelSpec
from spacecl.errors import StaleGeneratedError
from spacecl.paths import GENERATED_DIR, MODELS_DIR, PACKAGE_ROOT

FORMAT_VERSION = 2

# Every CasADi code-generation option in one place; changing one changes the bytes of generated/.
CODEGEN_OPTIONS = {"with_header": True, "casadi_int": "long long int", "casadi_real": "double",
                   "verbose": False, "indent": 2}

_WRAPPER = re.compile(r"(static int casadi_f\d+\(const casadi_real\*\* arg, casadi_real\*\* res, "
                      r"casadi_int\* iw, casadi_real\* w, int mem\) \{\n)")
_RELEASE = re.compile(r"(CASADI_SYMBOL_EXPORT void \w+_release\(int mem\) \{\n)")
# casadi_copy's element loop, and the loop that replaces it: four loads, then four stores (the same values; GCC
# vectorizes it, and keeps it a loop: no memcpy, whose `rep movsb` was slower than the scalar loop on this host).
# CasADi never copies between overlapping ranges.
# casadi_nan in the type of casadi_real: a parametric read (the max_min_eig rule's) yields it for an index out of
# range, `c ? w[i] : casadi_nan`, and NAN is a float: in the double build -Wdouble-promotion refuses the mix.
_NAN_DEFINE = "  #define casadi_nan NAN\n"
_NAN_TYPED = "  #define casadi_nan ((casadi_real)NAN)\n"
# CasADi's helpers (casadi_sq, casadi_copy, casadi_fmax, ...) are defined at file scope without `static`: in a
# shared library (-fPIC) GCC may then neither inline them nor call them directly (another library could
# interpose them), and every x*x became a call through the PLT (2,519 of them in the paper model's library).
# They are file-local: the header declares none of them.
_HELPER = re.compile(r"^((?:casadi_real|casadi_int|void|int) casadi_\w+\()", re.MULTILINE)
_COPY_LOOP = "    if (x) {\n      for (i=0; i<n; ++i) *y++ = *x++;\n    } else {\n"
_COPY_UNROLLED = ("    if (x) {\n"       # the bound computed once: `i+4<=n` made GCC 12 -O3 warn (aggressive loops)
                  "      casadi_int whole = n - n % 4;\n"
                  "      for (i=0; i<whole; i+=4) {\n"
                  "        casadi_real x0=x[i], x1=x[i+1], x2=x[i+2], x3=x[i+3];\n"
                  "        y[i]=x0; y[i+1]=x1; y[i+2]=x2; y[i+3]=x3;\n"
                  "      }\n"
                  "      for (i=whole; i<n; ++i) y[i] = x[i];\n"
                  "    } else {\n")
_CLOSING = '#ifdef __cplusplus\n} /* extern "C" */\n#endif\n'
# The history stack's slot writes of the concurrent step (codegen/concurrent.py `_write`: an MX SetNonzeros of a
# state field at a parametric index): CasADi copies the field into a work vector, writes the slot there and copies
# the work vector into the output. They write into the output itself: one copy of the 2,520-entry stack a step
# instead of two (0.6 of 6.6 us measured). Only where the work vector is not read again in its function (checked);
# the work vector is then cast to void (-Wunused-variable). A field of more than one entry a slot (all but the
# order) has a prefix: the slot's indices, its offset plus a constant 0..size-1, filled into a vector that the
# scatter reads entry by entry, each checked against the field's bounds (30 M of the 940 M instructions of the
# paper run's C loop); its write is then one copy at the slot's offset instead: the same entries for the integer
# slot the step computes, all of them when its first and last are in the field, none else (slot -1: nothing).
_SLOT_WRITE = re.compile(r"(?P<prefix>  (?P<pointer>wr\d+) = (?P<constant>casadi_c\d+);\n"
                         r"  (?P<index>w\d+) = (?P<size>\d+)\.;\n  (?P=index) \*= (?P<slot>w\d+);\n"
                         r"  for \(i=0, rr=(?P<indices>w\d+), cr=(?P=pointer); i<(?P=size); \+\+i\) "
                         r"\(\*rr\+\+\)  = \(\(\*cr\+\+\)\+(?P=index)\);\n)?"
                         r"  casadi_copy\((?P<source>wr\d+), (?P<field>\d+), (?P<work>w\d+)\);\n"
                         r"  (?P<scatter>for \(cs=(?P<value>\S+?), cr=(?P<cursor>\S+?); [^\n]*\{ i=\(int\) \*cr\+\+; "
                         r"if \(i>=0 && i<(?P=field)\) )(?P=work)\[i\] = \*cs; \}\n"
                         r"  if \(res\[0\]\) casadi_copy\((?P=work), (?P=field), res\[0\]\+(?P<offset>\d+)\);\n")
# The single-precision variant: every libm call to its f form, every floating literal to a float literal.
_LIBM_CALL = re.compile(r"\b(sin|cos|tan|asin|acos|atan|atan2|sinh|cosh|tanh|exp|log|log10|pow|sqrt|fabs|fmin|fmax|"
                        r"floor|ceil|fmod|erf|copysign)\(")
_FLOAT_LITERAL = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+|\.\d+(?:[eE][+-]?\d+)?)(?![\w.])")
_REAL_TYPEDEF = "#define casadi_real double\n"
_INT_TYPEDEF = "#ifndef casadi_int\n#define casadi_int long long int\n#endif\n"
# The vectors of the generated steps (state, parameters, diagnostics), described in the manifest.
LAYOUTS = {"controller_state": layout.CONTROLLER_STATE, "controller_parameters": layout.CONTROLLER_PARAMETERS,
           "controller_diagnostics": layout.CONTROLLER_DIAGNOSTICS,
           "controller_qp_diagnostics": layout.CONTROLLER_QP_DIAGNOSTICS, "estimator_state": layout.ESTIMATOR_STATE,
           "estimator_parameters": layout.ESTIMATOR_PARAMETERS, "estimator_diagnostics": layout.ESTIMATOR_DIAGNOSTICS,
           "concurrent_state": layout.CONCURRENT_STATE, "concurrent_parameters": layout.CONCURRENT_PARAMETERS,
           "concurrent_diagnostics": layout.CONCURRENT_DIAGNOSTICS, "sensor_errors": layout.SENSOR_ERRORS,
           "sensor_parameters": layout.SENSOR_PARAMETERS}


def model_files() -> list[Path]:
    """Every model file of codegen/models/, sorted by name."""
    return sorted(MODELS_DIR.glob("*.toml"))


def render(spec: ModelSpec, source: str) -> dict[str, bytes]:
    """Every file of generated/<model>/ as bytes, keyed by file name; `source` is the model file's label."""
    model = symbolic.build(spec)
    files = {}
    for name, text in one_file(spec, source, model).items():
        units = translation_units(spec.name, text) if name.endswith(".c") else [(Path(name).name, text)]
        files.update({f"{Path(name).parent / unit}".removeprefix("./"): c.encode() for unit, c in units})
    manifest = _manifest(model, source, files)
    files["manifest.json"] = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    files["README.md"] = _readme(model, manifest).encode()
    return files


def one_file(spec: ModelSpec, source: str, model: symbolic.SymbolicModel | None = None) -> dict[str, str]:
    """The C of both variants as one file each, before `translation_units` splits them: `<model>.c`, `<model>.h`,
    `float/<model>.c`, `float/<model>.h` (the split build's numbers are this file's: tests/test_codegen.py)."""
    model = model or symbolic.build(spec)
    c_text, h_text = _casadi_sources(model)
    banner = _banner(spec, source)
    hash_fn = f'const char* {spec.name}_model_hash(void)'
    c_text = _append_before_closing(banner + c_text,
                                    f'CASADI_SYMBOL_EXPORT {hash_fn} {{ return "{spec.model_hash}"; }}\n\n')
    h_text = _append_before_closing(banner + h_text, f"{hash_fn};\n")
    return {f"{spec.name}.c": _portable_trigonometry(c_text), f"{spec.name}.h": h_text,
            f"float/{spec.name}.c": _single_precision(c_text), f"float/{spec.name}.h": _single_precision(h_text)}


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
    name = model.spec.name
    generator = ca.CodeGenerator(f"{name}.c", {**CODEGEN_OPTIONS, "prefix": f"{name}_"})
    for fn in model.functions:
        generator.add(fn)
    with tempfile.TemporaryDirectory() as tmp:
        generator.generate(tmp + "/")
        c_text = Path(tmp, f"{name}.c").read_text()
        h_text = Path(tmp, f"{name}.h").read_text()
    # by identity, not name: the steps' Switches all have branches named f_true and f_false
    internal = {hash(f) for fn in model.functions for f in fn.find_functions()} - {hash(fn) for fn in model.functions}
    c_text = _substitute(_WRAPPER, r"\1  (void)arg; (void)iw; (void)w; (void)mem;\n", c_text,
                         len(model.functions) + len(internal))       # the steps' cores are internal functions
    c_text = _substitute(_RELEASE, r"\1  (void)mem;\n", c_text, len(model.functions))
    if c_text.count(_NAN_DEFINE) > 1:
        raise RuntimeError(f"CasADi {ca.__version__} output defines casadi_nan more than once; update codegen/emit.py")
    c_text, helpers = _HELPER.subn(r"static \1", c_text)
    if not helpers:
        raise RuntimeError(f"CasADi {ca.__version__} output has no helper definitions; update codegen/emit.py")
    c_text = _direct_slot_writes(c_text, len(concurrent.RECORDED))
    return _unrolled_copy(c_text.replace(_NAN_DEFINE, _NAN_TYPED)), h_text


# The translation units: CasADi writes one file, every function after a prologue (the prefix macros, the helpers,
# the constant arrays); a section per function starts with its signature comment and its static core, and a public
# function's section then has its wrapper (`<model>_<short>`, which returns its core's value). A unit holds a public
# function and the internal functions it calls (file-local, as in the one file: GCC inlines what it did), with
# every other public function that calls one of those internal functions too (the two controller steps share their
# law); a public function of another unit is called through its wrapper (one call more, through the library's
# symbol table; units of whole call trees left the estimator step's, with both sensitivities, 16 s of a 19 s build).
# A unit takes the prologue's static definitions it uses (C99 -Wall refuses an unused static one) and the rest of the
# prologue as it is; `<model>.c` holds CasADi's version functions and the model hash.
_SECTION = re.compile(r"^/\* \w+:\([^\n]*\*/\nstatic int casadi_f\d+\(", re.MULTILINE)
_STATIC_DEFINITION = re.compile(r"static (?:const )?[\w ]+?\b((?:casadi|spacecl)_\w+)\s*([\[(])")
_MODEL_HASH = re.compile(r"^CASADI_SYMBOL_EXPORT const char\* \w+_model_hash\(void\) [^\n]*\n\n", re.MULTILINE)
_INTERNAL = re.compile(r"\b(?:casadi|spacecl)_\w+\b")
_SIGNATURE = "(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)"


def translation_units(name: str, text: str) -> list[tuple[str, str]]:
    """One variant's C as translation units: (file name, C), `<model>.c` first (CasADi's version functions and the
    model hash), then a unit per public function with the internal functions it calls (see _SECTION), named after
    its last public function (`<model>_estimator_step.c`), in CasADi's order. The same functions, the same code, so
    the same numbers; compiled apart and in parallel they build in less than half the time of the one file
    (benchmarks/bench_build.py)."""
    starts = [m.start() for m in _SECTION.finditer(text)]
    model_hash = list(_MODEL_HASH.finditer(text))
    if not starts or len(model_hash) != 1 or model_hash[0].start() < starts[-1]:
        raise RuntimeError(f"CasADi {ca.__version__} output: no function sections before the model hash; "
                           "update codegen/emit.py")
    closing = text.rindex(_CLOSING)
    prologue, epilogue = text[:starts[0]], text[model_hash[0].start():]
    sections = [text[a:b] for a, b in zip(starts, starts[1:] + [model_hash[0].start()])]
    items = _prologue_items(prologue)
    static = {item: body for item, body in items if item is not None and not item.startswith("export:")}
    defined = {}
    for i, section in enumerate(sections):
        for line in section.splitlines():
            if line and not line.startswith((" ", "}", "/*", "#", "static int casadi_f", "CASADI_SYMBOL_EXPORT ")):
                raise RuntimeError(f"CasADi {ca.__version__} output: {line[:60]!r} at file scope between functions; "
                                   "update codegen/emit.py")
        for core in re.findall(r"^static int (casadi_f\d+)\(", section, re.MULTILINE):
            defined[core] = i
    wrapper = re.compile(rf"^CASADI_SYMBOL_EXPORT int ({name}_\w+){re.escape(_SIGNATURE)}\{{\n"
                         r"  return (casadi_f\d+)\(arg, res, iw, w, mem\);\n\}", re.MULTILINE)
    public = {core: function for section in sections for function, core in wrapper.findall(section)}
    for i, section in enumerate(sections):
        for function, core in wrapper.findall(section):
            if defined.get(core) != i:     # its core emitted earlier, as another public function's dependency
                raise RuntimeError(f"{function}: its wrapper is not in its core's section; add it to "
                                   "codegen.symbolic.FUNCTIONS before the functions that call it")
    if len(public) != len(re.findall(rf"^CASADI_SYMBOL_EXPORT int {name}_\w+\(const casadi_real\*\* arg", text,
                                     re.MULTILINE)):
        raise RuntimeError(f"CasADi {ca.__version__} output: a public function that is no wrapper of its core; "
                           "update codegen/emit.py")
    group = list(range(len(sections)))

    def root(i: int) -> int:
        while group[i] != i:
            i = group[i]
        return i

    references = [sorted(set(re.findall(r"\bcasadi_f\d+\b", section))) for section in sections]
    for i, cores in enumerate(references):
        for core in cores:
            if core not in public or defined[core] == i:
                a, b = sorted((root(i), root(defined[core])))
                group[b] = a
    members: dict[int, list[int]] = {}
    for i in range(len(sections)):
        members.setdefault(root(i), []).append(i)
    tail = text[closing:]
    units = [(f"{name}.c", "".join(body for item, body in items if item is None or item.startswith("export:"))
              + epilogue)]
    for indices in members.values():
        body = "".join(sections[i] for i in indices)
        own = [function for core, function in public.items() if defined[core] in indices]
        if not own:
            raise RuntimeError(f"CasADi {ca.__version__} output: functions that no public function calls; "
                               "update codegen/emit.py")
        called = [core for core in public
                  if defined[core] not in indices and any(core in references[i] for i in indices)]
        if called:
            body = re.sub(r"\b(casadi_f\d+)\(",
                          lambda m: f"{public[m.group(1)]}(" if m.group(1) in called else m.group(0), body)
        used, pending = set(), set(_INTERNAL.findall(body)) & set(static)
        while pending:
            used.add(item := pending.pop())
            pending |= set(_INTERNAL.findall(static[item])) & set(static) - used
        declarations = "".join(f"int {public[core]}{_SIGNATURE};\n" for core in called)
        if declarations:
            declarations = f"/* Public functions of the other units that this one calls */\n{declarations}\n"
        units.append((f"{own[-1]}.c", "".join(body for item, body in items if item is None or item in used)
                      + declarations + body + tail))
    if len({unit for unit, _ in units}) != len(units):
        raise RuntimeError(f"{name}: two translation units of the same name; update codegen/emit.py")
    return units


def _prologue_items(prologue: str) -> list[tuple[str | None, str]]:
    """The prologue as (name, text): a static definition (helper, constant array, portable sine) under its name,
    a public one (CasADi's version functions) as "export:", everything else (comments, macros) as None."""
    lines, items, i = prologue.splitlines(keepends=True), [], 0
    while i < len(lines):
        static, public = _STATIC_DEFINITION.match(lines[i]), lines[i].startswith("CASADI_SYMBOL_EXPORT ")
        if not static and not public:
            items.append((None, lines[i]))
            i += 1
            continue
        end, line = i, lines[i].rstrip()
        if static and static.group(2) == "[":                    # a constant array: to its `;`
            while not lines[end].rstrip().endswith(";"):
                end += 1
        elif not (line.endswith("}") and "{" in line):         # a function of more than one line: to its `}`
            while lines[end] != "}\n":
                end += 1
        comment = []                                           # the comment right above it goes with it
        if items and items[-1][0] is None and items[-1][1].endswith("*/\n"):
            while items and items[-1][0] is None and not items[-1][1].startswith("/*"):
                comment.insert(0, items.pop()[1])
            comment.insert(0, items.pop()[1])
        end += end + 1 < len(lines) and lines[end + 1] == "\n"     # and the blank line after it
        items.append((static.group(1) if static else f"export:{i}", "".join(comment + lines[i:end + 1])))
        i = end + 1
    return items


def _direct_slot_writes(text: str, expected: int) -> str:
    """The stack's slot writes into the output directly (see _SLOT_WRITE); `expected` of them, all but one (the
    order's) with the prefix of a slot's indices, written as one copy. The copy of a stack field is skipped when the
    output is the input (a call in place), and the function is checked to stay right in place (`_check_in_place`)."""
    copies = []

    def direct(match: re.Match) -> str:
        m = match.groupdict()
        rest = text[match.end():text.index("\n}\n", match.end())]
        unfilled = [m["work"]] + ([m["indices"]] if m["prefix"] else [])   # vectors no longer written
        for vector in unfilled:
            if re.search(rf"\b{vector}\b", rest):
                raise RuntimeError(f"CasADi {ca.__version__} output reads {vector} after a stack slot write; "
                                   "update codegen/emit.py")
        offset, source, field = m["offset"], m["source"], m["field"]
        skipped = f"    if (res[0]+{offset} != {source}) casadi_copy({source}, {field}, res[0]+{offset});\n"
        if not m["prefix"]:
            return (f"  (void){m['work']};\n  if (res[0]) {{\n{skipped}"
                    f"    {m['scatter']}res[0][{m['offset']}+i] = *cs; }}\n  }}\n")
        size = m["size"]
        entries = re.search(rf"static const casadi_real {m['constant']}\[{size}\] = \s*\{{([^}}]*)\}};", text)
        if (m["cursor"] != m["indices"] or entries is None
                or [float(x) for x in entries.group(1).split(",")] != list(range(int(size)))):
            raise RuntimeError(f"CasADi {ca.__version__} output: a stack slot write's indices are not 0..{size}-1; "
                               "update codegen/emit.py")
        copies.append(m["offset"])
        return (f"  {m['pointer']} = {m['constant']};\n  (void){m['pointer']};\n"
                f"  {m['index']} = {size}.;\n  {m['index']} *= {m['slot']};\n"
                f"  (void){m['indices']}; (void){m['work']};\n  if (res[0]) {{\n{skipped}"
                f"    i=(casadi_int){m['index']};\n"
                f"    if (i>=0 && i<={int(m['field']) - int(size)}) casadi_copy({m['value']}, {size}, "
                f"res[0]+{m['offset']}+i);\n  }}\n")
    text = _substitute(_SLOT_WRITE, direct, text, expected)
    if len(copies) != expected - 1:
        raise RuntimeError(f"CasADi {ca.__version__} output: {len(copies)} stack slot writes with their slot's "
                           f"indices, expected {expected - 1}; update codegen/emit.py")
    start = text.rindex("\nstatic int casadi_f", 0, text.index("    if (res[0]+"))
    _check_in_place(text[start:text.index("\n}\n", start)])
    return text


def _check_in_place(body: str) -> None:
    """Raise unless the function `body` may be called with its first output the same buffer as its first input:
    after its first write into res[0], it reads no entry of arg[0] that it has already written, but for the
    skipped copies of `_direct_slot_writes` (an entry onto itself in place). Reads are `S[k]`, `casadi_copy(A, n,
    ...)` of an alias A = S+k, and any other use of S or of an alias (a call's argument: all of it, from its
    offset on); writes are `casadi_copy(X, n, res[0]+k)`, `res[0][k] =`, the scatter `res[0][k+i]` over
    `i<n` and the slot copy `casadi_copy(X, n, res[0]+k+i)` over `i<=b`."""
    state = re.search(r"(wr\d+) = arg\[0\] \? arg\[0\] : casadi_zeros;", body)
    if state is None:
        raise RuntimeError(f"CasADi {ca.__version__} output: the concurrent step reads its state otherwise; update "
                           "codegen/emit.py")
    aliases, written = {state.group(1): 0}, []
    for line in body.splitlines():
        alias = re.fullmatch(rf"\s*(wr\d+) = {state.group(1)}\+(\d+);", line)
        if alias:
            aliases[alias.group(1)] = int(alias.group(2))
            continue
        skipped = re.search(r"if \(res\[0\]\+(\d+) != (wr\d+)\)", line)
        reads = []
        for name, offset in aliases.items():
            for use in re.finditer(rf"\b{name}\b(\[(\d+)\])?", line):
                if skipped and name == skipped.group(2) and aliases[name] == int(skipped.group(1)):
                    continue
                copied = re.search(rf"casadi_copy\({name}, (\d+),", line)
                start = offset + int(use.group(2) or 0)
                end = start + 1 if use.group(1) else start + int(copied.group(1)) if copied else float("inf")
                reads.append((start, end))
        for start, end in reads:
            if any(start < w_end and w_start < end for w_start, w_end in written):
                raise RuntimeError(f"CasADi {ca.__version__} output: the concurrent step reads entries {start}.."
                                   f"{end} of its state after writing them into its output, so it cannot run in "
                                   f"place ({line.strip()!r}); update codegen/emit.py")
        for copy in re.finditer(r"casadi_copy\(\w+, (\d+), res\[0\](?:\+(\d+))?\)", line):
            written.append((int(copy.group(2) or 0), int(copy.group(2) or 0) + int(copy.group(1))))
        for entry in re.finditer(r"res\[0\]\[(\d+)\] =", line):
            written.append((int(entry.group(1)), int(entry.group(1)) + 1))
        scatter = re.search(r"i<(\d+)\) res\[0\]\[(\d+)\+i\] =", line)
        if scatter:
            written.append((int(scatter.group(2)), int(scatter.group(2)) + int(scatter.group(1))))
        slot = re.search(r"i<=(\d+)\) casadi_copy\(\w+, (\d+), res\[0\]\+(\d+)\+i\)", line)
        if slot:
            written.append((int(slot.group(3)), int(slot.group(3)) + int(slot.group(1)) + int(slot.group(2))))


def _unrolled_copy(text: str) -> str:
    """casadi_copy four entries at a time instead of one (see _COPY_UNROLLED)."""
    if text.count(_COPY_LOOP) != 1:
        raise RuntimeError(f"CasADi {ca.__version__} output has no single casadi_copy loop; update codegen/emit.py")
    return text.replace(_COPY_LOOP, _COPY_UNROLLED)


def _single_precision(text: str) -> str:
    """The same C in single precision: float typedef, f-suffixed libm calls and literals (CasADi's own
    `casadi_real` option changes only the typedef, so a float build would still compute in double)."""
    if _REAL_TYPEDEF not in text:
        raise RuntimeError(f"CasADi {ca.__version__} output has no '{_REAL_TYPEDEF.strip()}'; update codegen/emit.py")
    text = text.replace(_REAL_TYPEDEF, "#define casadi_real float\n")
    text = _LIBM_CALL.sub(lambda m: f"{m.group(1)}f(", text)
    return _FLOAT_LITERAL.sub(lambda m: m.group(1) + "f", text)


def _portable_trigonometry(text: str) -> str:
    """The double variant calls codegen/portable_trig.c's sin and cos instead of libm's, so that every IEEE-754
    target computes the same bits (libms differ by an ulp on some arguments: newlib's cos on the M7 did)."""
    calls = {name: len(re.findall(rf"\b{name}\(", text)) for name in ("sin", "cos")}
    if not all(calls.values()):
        if any(calls.values()):     # the block defines both; C99 -Wall warns about an unused static function
            raise RuntimeError(f"generated C calls {calls}; codegen/emit.py expects both sin and cos or neither")
        return text
    if _INT_TYPEDEF not in text:
        raise RuntimeError(f"CasADi {ca.__version__} output has no '{_INT_TYPEDEF.strip()}'; update codegen/emit.py")
    text = _fused_sine_cosine(re.sub(r"\b(sin|cos)\(", r"spacecl_\1(", text))
    block = (Path(__file__).with_name("portable_trig.c")).read_text()
    for name in ("spacecl_sin", "spacecl_cos", "spacecl_sincos"):
        if not re.search(rf"\b{name}\(", text):     # -Wunused-function: only what the C calls
            start = block.index(f"static {'void' if name.endswith('sincos') else 'double'} {name}(")
            block = block[:start] + block[block.index("\n}\n", start) + 3:]
    return text.replace(_INT_TYPEDEF, _INT_TYPEDEF + "\n" + block, 1)


_TRIG_LINE = re.compile(r"  (a\d+)=spacecl_(sin|cos)\((a\d+)\);")


def _fused_sine_cosine(text: str) -> str:
    """Where a generated function takes the sine and the cosine of one variable (each `aN=spacecl_sin(aK);` and a
    later `aM=spacecl_cos(aK);` or the other way round, aK not assigned in between), one spacecl_sincos call at
    the first, its other result kept in a new local until the second: one argument reduction instead of two, the
    same bits."""
    out, end = [], 0
    for match in re.finditer(r"static int casadi_f\d+\(.*?\n}\n", text, re.S):
        lines, kept = match.group(0).split("\n"), []
        for i, line in enumerate(lines):
            first = _TRIG_LINE.fullmatch(line)
            if not first or first.group(1) == first.group(3):
                continue
            target, name, angle = first.groups()
            for j in range(i + 1, len(lines)):
                second = _TRIG_LINE.fullmatch(lines[j])
                if second and second.group(3) == angle and second.group(2) != name:
                    temp = f"sc{len(kept)}"
                    sine, cosine = (f"&{target}", f"&{temp}") if name == "sin" else (f"&{temp}", f"&{target}")
                    lines[i] = f"  spacecl_sincos({angle}, {sine}, {cosine});"
                    lines[j] = f"  {second.group(1)}={temp};"
                    kept.append(temp)
                    break
                if re.match(rf"\s*{angle}=", lines[j]):
                    break
        if kept:
            lines.insert(1, f"  casadi_real {', '.join(kept)};")
        out += [text[end:match.start()], "\n".join(lines)]
        end = match.end()
    return "".join(out) + text[end:]


def _substitute(pattern: re.Pattern, replacement: str, text: str, expected: int) -> str:
    new, count = pattern.subn(replacement, text)
    if count != expected:
        raise RuntimeError(f"CasADi {ca.__version__} output changed shape: pattern {pattern.pattern!r} "
                           f"matched {count} times, expected {expected}; update codegen/emit.py")
    return new


def _append_before_closing(text: str, addition: str) -> str:
    head, sep, tail = text.rpartition(_CLOSING)
    if not sep:
        raise RuntimeError(f"CasADi {ca.__version__} output has no closing extern \"C\" block; update codegen/emit.py")
    return head + addition + sep + tail


def _banner(spec: ModelSpec, source: str) -> str:
    return (f"/* {spec.name}: generated by `spacecl codegen` from {source}. Do not edit.\n"
            f" * model hash {spec.model_hash}\n"
            f" * Regenerate with `spacecl codegen`; `spacecl codegen --check` tells whether this file is stale.\n"
            f" * See manifest.json for every function's inputs and outputs and README.md for how to build it.\n"
            f" */\n")


def _manifest(model: symbolic.SymbolicModel, source: str, files: dict[str, bytes]) -> dict:
    spec = model.spec
    limits = [b.limits for b in spec.bodies[1:]]
    return {
        "format_version": FORMAT_VERSION,
        "model": spec.name,
        "description": spec.description,
        "source": source,
        "model_hash": spec.model_hash,
        "generator": {"casadi": ca.__version__, "codegen_options": CODEGEN_OPTIONS,
                      "function_options": symbolic.FUNCTION_OPTIONS},
        "dimensions": {"n": spec.n, "qb": 7, "nu": 6 + spec.n, "h": len(PARAMETER_NAMES)},
        "parameters": {"names": list(PARAMETER_NAMES), "units": list(PARAMETER_UNITS),
                       "h_true": spec.h_true.tolist(), "body": spec.unknown.name,
                       "known_mass": identification.known_mass(spec),
                       "reduced_names": list(identification.REDUCED_PARAMETER_NAMES),
                       "reduced_units": list(identification.REDUCED_PARAMETER_UNITS)},
        "joint_limits": {key: [lim.to_dict()[key] for lim in limits]          # None: unbounded, no limit
                         for key in ("lower", "upper", "rate", "acceleration", "effort")},
        "bodies": spec.to_dict()["bodies"],
        "functions": [_function_entry(doc, fn) for doc, fn in zip(symbolic.FUNCTIONS, model.functions)],
        "layouts": {name: table.describe(layout.dimensions(spec.n)) for name, table in LAYOUTS.items()},
        "files": {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())},
    }


def _function_entry(doc: symbolic.FunctionDoc, fn: ca.Function) -> dict:
    for i in range(fn.n_out()):
        if not fn.sparsity_out(i).is_dense():
            raise RuntimeError(f"{fn.name()}: output {i} is sparse; the runtime and the README promise dense outputs")
    def ports(names, size):
        return [{"name": nm, "shape": list(size(i))} for i, nm in enumerate(names)]
    return {
        "name": fn.name(), "short": doc.name, "summary": doc.summary,
        "inputs": ports(doc.inputs, fn.size_in), "outputs": ports(doc.outputs, fn.size_out),
        "work": {"sz_arg": fn.sz_arg(), "sz_res": fn.sz_res(), "sz_iw": fn.sz_iw(), "sz_w": fn.sz_w()},
        "n_instructions": fn.n_instructions(),
    }


def _first_difference(old: bytes, new: bytes) -> str:
    old_lines, new_lines = old.decode(errors="replace").splitlines(), new.decode(errors="replace").splitlines()
    for number, (a, b) in enumerate(zip(old_lines, new_lines), start=1):
        if a != b:
            return f"first difference at line {number}: committed {a[:80]!r}, generated {b[:80]!r}"
    return f"committed has {len(old_lines)} lines, generated {len(new_lines)}"


def _readme(model: symbolic.SymbolicModel, manifest: dict) -> str:
    name = model.spec.name
    units = ", ".join(f"`{unit}`" for unit in sorted(n for n in manifest["files"] if n.endswith(".c") and "/" not in n))
    rows = "\n".join(
        f"| `{f['name']}` | {_ports(f['inputs'])} | {_ports(f['outputs'])} | {f['work']['sz_w']} | {f['summary']} |"
        for f in manifest["functions"])
    return f"""# `{name}`: generated C (do not edit)

Generated by `spacecl codegen` from `{manifest['source']}` with CasADi {manifest['generator']['casadi']}
(model hash `{manifest['model_hash']}`). {manifest['description']}.

## Files
- `{name}.h` and the translation units {units}: every function below in double precision, standalone C99.
  A unit holds a public function and the internal (file-local) functions it calls and calls the public functions of
  other units by name, so the units compile apart and in parallel; `{name}.c` holds CasADi's version functions and
  `{name}_model_hash()`.
- `float/`: the same files, functions and signatures in single precision: `casadi_real`
  is `float`, every libm call is its `f` form (`sinf`, `cosf`, `sqrtf`) and every literal a float literal,
  so no double arithmetic is left (CasADi's own `casadi_real` option changes only the typedef).
- `manifest.json`: dimensions, parameter names and units, joint limits, each function's inputs, outputs
  and work sizes, and the sha256 of every file.

Take every `.c` of one variant and its `.h` (`cc -c` each, then link the objects, or `cc ... *.c`); they need nothing
but libm and `memset` (which GCC requires of every target), and allocate no heap memory. Both variants define the
same symbols: link one of them. All internal symbols carry the prefix `{name}_`, so several models link into one
binary.

## Which build, which flags
| core | sources | flags (tested with arm-none-eabi-gcc 12.2, newlib 3.3) |
|---|---|---|
| Cortex-M4F (single-precision FPU) | `float/` | `-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -O2 -ffp-contract=off` |
| Cortex-M7 (double-precision FPU) | `.` or `float/` | `-mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=fpv5-d16 -O2 -ffp-contract=off` |
| host, tests | `.` | `gcc -std=c99 -Wall -Wextra -Werror -pedantic -O2` |

Both variants compile clean with `-std=c99 -Wall -Wextra -Werror -Wdouble-promotion -Wfloat-conversion`;
the float objects reference no `__aeabi_d*` helper and no double libm function. Enable the FPU (CPACR)
before calling them. Sizes, stack and accuracy per function: [docs/embedded.md](../../docs/embedded.md)
(`python benchmarks/bench_embedded.py`); the QEMU harness that checks them is [embedded/](../../embedded/).

## Calling convention (CasADi's)
`int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)`: `arg[i]`
points to input i and `res[i]` to output i, dense and column-major; `arg` and `res` must have `f_SZ_ARG` and
`f_SZ_RES` entries, `w` must hold `f_SZ_W` reals and `iw` `f_SZ_IW` integers (macros in the header); `mem` is
0; the return value is 0. `casadi_int` is `long long int` (8 bytes, what `casadi.external` expects).
`{name}_model_hash()` returns the model hash of the manifest.

Coordinates (the project's docs/conventions.md): `qb = (r0, eta, eps)` with a scalar-first unit quaternion, `nu = (v_b,
w_b, dtheta)` with `v_b` and `w_b` in the inertial frame, `h = [1/m, a_x, a_y, a_z, I_xx, I_xy, I_xz, I_yy,
I_yz, I_zz]` of the last body (CoM offset and inertia in its frame, inertia about its CoM). `hr = [mu, c_x,
c_y, c_z, J_xx, J_xy, J_xz, J_yy, J_yz, J_zz]` (kg, kg m, kg m^2) are the reduced parameters: mu = M_k m/(M_k + m)
with M_k = {manifest['parameters']['known_mass']!r} kg the mass of the known bodies, c = mu a, J = I + mu (|a|^2 E -
a a^T). The sensitivities differentiate with respect to the measurement errors `e = (dr0, dphi, dtheta, dv_b,
dw_b, ddtheta)` (12 + 2n): dr0, dv_b, dw_b in the inertial frame, dphi a small base-frame rotation
(q_measured = q (x) (1, dphi/2)).

## Accuracy to expect
Double: the round-off of the operations. sin and cos are not libm's but the portable ones at the top of
the units that call them (FreeBSD msun's kernels, within 1 ulp), so every IEEE-754 double target built with
`-ffp-contract=off` computes the host's bits: the M7 parity tests require equality. Float: normwise relative errors of 1e-7 to 1e-6 per output against the
double evaluation (tests allow 1e-5); the plant steps and forward dynamics, which solve with H, are at the
upper end.

The steps keep their state, gains and diagnostics in flat vectors that `manifest.json` lays out field by field
(`layouts`). `{name}_controller_step` and `{name}_controller_qp_step` take the same inputs and return the same
outputs but for their diagnostics (`controller_qp_diagnostics`: controller_step's fields, then the QP's). The QP
(`qp_step`, and inside `controller_qp_step`) stops when its dual optimality test holds within `rel_tol`
(`qp_rel_tol` of `controller_p`, default 1e-14). In float use 1e-6: 1e-14 is never met in single precision, and
every step then falls back to the pseudoinverse command. In float the QP's command differed from double by up
to 8.6e-3 rad/s^2 on 2,000 recorded closed-loop tasks; on an attitude task the bounds cannot meet (slack > 0,
the dual variables at +-w) by about eps w |Hbmo| (0.5 rad/s^2 measured at w = 1e5).

| function | inputs | outputs | sz_w | computes |
|---|---|---|---|---|
{rows}
"""


def _ports(ports: list[dict]) -> str:
    """'qb[7], H[12x12]' from manifest port entries."""
    def shape(rows, cols):
        return f"{rows}" if cols == 1 else f"{rows}x{cols}"
    return ", ".join(f"{p['name']}[{shape(*p['shape'])}]" for p in ports)
