"""The rewrites of the C that CasADi emits, each asserted to match (a CasADi whose output changed shape is refused).

`fixed`, on CasADi's one file: the unused `arg`, `iw`, `w`, `mem` of every internal function (a switch's constant
branch reads no input) and the `mem` of every `_release` are cast to void (stock output fails -Wextra -Werror),
CasADi's helpers are made static (in a shared library GCC called each casadi_sq through the PLT), casadi_nan is cast
to casadi_real, casadi_copy copies four entries at a time (GCC keeps its element loop scalar at -O2; the steps' MX
parts copy thousands of entries, the stack of the concurrent step among them), and the concurrent step's stack slot
writes go into its output directly instead of through a work vector (one copy of the stack a step, not two),
checked to stay right when the step runs in place. `with_banner_and_hash` puts a banner on top and appends
`<model>_model_hash()`, so that a compiled library can be checked against the manifest it was built from.
`portable_trigonometry` makes the double variant call the portable sin and cos of codegen/portable_trig.c (the same
bits on every target), and `single_precision` makes the variant in float/: the typedef, the libm calls and the
literals.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Callable, Sequence

import casadi as ca

from spacecl.codegen import concurrent
from spacecl.codegen.spec import ModelSpec

EXTERN_C_CLOSING = '#ifdef __cplusplus\n} /* extern "C" */\n#endif\n'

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
_TRIG_LINE = re.compile(r"  (a\d+)=spacecl_(sin|cos)\((a\d+)\);")


def fixed(c_text: str, functions: Sequence[ca.Function]) -> str:
    """CasADi's one file of the model's `functions` with the rewrites that both variants share (the module's
    docstring): void casts, static helpers, typed casadi_nan, direct stack slot writes, the unrolled copy."""
    # by identity, not name: the steps' Switches all have branches named f_true and f_false
    internal = {hash(f) for fn in functions for f in fn.find_functions()} - {hash(fn) for fn in functions}
    c_text = _substitute(_WRAPPER, r"\1  (void)arg; (void)iw; (void)w; (void)mem;\n", c_text,
                         len(functions) + len(internal))       # the steps' cores are internal functions
    c_text = _substitute(_RELEASE, r"\1  (void)mem;\n", c_text, len(functions))
    if c_text.count(_NAN_DEFINE) > 1:
        raise RuntimeError(f"CasADi {ca.__version__} output defines casadi_nan more than once; update codegen/c_patches.py")
    c_text, helpers = _HELPER.subn(r"static \1", c_text)
    if not helpers:
        raise RuntimeError(f"CasADi {ca.__version__} output has no helper definitions; update codegen/c_patches.py")
    c_text = _direct_slot_writes(c_text, len(concurrent.RECORDED))
    return _unrolled_copy(c_text.replace(_NAN_DEFINE, _NAN_TYPED))


def with_banner_and_hash(c_text: str, h_text: str, spec: ModelSpec, source: str,
                         manifest_digest: str) -> tuple[str, str]:
    """The C and the header with the banner on top (`source` is the model file's label), `<model>_model_hash()`
    and `<model>_manifest_digest()` (`manifest_digest`: spacecl/manifest_schema.py `digest_text`) defined in the C
    and declared in the header, all before the closing extern "C" block."""
    banner = _banner(spec, source)
    functions = {f"const char* {spec.name}_model_hash(void)": spec.model_hash,
                 f"const char* {spec.name}_manifest_digest(void)": manifest_digest}
    c_text = _append_before_closing(banner + c_text, "".join(
        f'CASADI_SYMBOL_EXPORT {fn} {{ return "{text}"; }}\n\n' for fn, text in functions.items()))
    h_text = _append_before_closing(banner + h_text, "".join(f"{fn};\n" for fn in functions))
    return c_text, h_text


def _direct_slot_writes(text: str, expected: int) -> str:
    """The stack's slot writes into the output directly (see _SLOT_WRITE); `expected` of them, all but one (the
    order's) with the prefix of a slot's indices, written as one copy. The copy of a stack field is skipped when the
    output is the input (a call in place), and the function is checked to stay right in place (`_check_in_place`)."""
    copies = []
    text = _substitute(_SLOT_WRITE, functools.partial(_direct_slot_write, text=text, copies=copies), text, expected)
    if len(copies) != expected - 1:
        raise RuntimeError(f"CasADi {ca.__version__} output: {len(copies)} stack slot writes with their slot's "
                           f"indices, expected {expected - 1}; update codegen/c_patches.py")
    start = text.rindex("\nstatic int casadi_f", 0, text.index("    if (res[0]+"))
    _check_in_place(text[start:text.index("\n}\n", start)])
    return text


def _direct_slot_write(match: re.Match, text: str, copies: list[str]) -> str:
    """One slot write of `text` (a match of _SLOT_WRITE) into the output directly; the offset of one written as one
    copy is appended to `copies`."""
    m = match.groupdict()
    rest = text[match.end():text.index("\n}\n", match.end())]
    unfilled = [m["work"]] + ([m["indices"]] if m["prefix"] else [])   # vectors no longer written
    for vector in unfilled:
        if re.search(rf"\b{vector}\b", rest):
            raise RuntimeError(f"CasADi {ca.__version__} output reads {vector} after a stack slot write; "
                               "update codegen/c_patches.py")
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
                           "update codegen/c_patches.py")
    copies.append(m["offset"])
    return (f"  {m['pointer']} = {m['constant']};\n  (void){m['pointer']};\n"
            f"  {m['index']} = {size}.;\n  {m['index']} *= {m['slot']};\n"
            f"  (void){m['indices']}; (void){m['work']};\n  if (res[0]) {{\n{skipped}"
            f"    i=(casadi_int){m['index']};\n"
            f"    if (i>=0 && i<={int(m['field']) - int(size)}) casadi_copy({m['value']}, {size}, "
            f"res[0]+{m['offset']}+i);\n  }}\n")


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
                           "codegen/c_patches.py")
    aliases, written = {state.group(1): 0}, []
    for line in body.splitlines():
        alias = re.fullmatch(rf"\s*(wr\d+) = {state.group(1)}\+(\d+);", line)
        if alias:
            aliases[alias.group(1)] = int(alias.group(2))
            continue
        for start, end in _state_reads(line, aliases):
            if any(start < w_end and w_start < end for w_start, w_end in written):
                raise RuntimeError(f"CasADi {ca.__version__} output: the concurrent step reads entries {start}.."
                                   f"{end} of its state after writing them into its output, so it cannot run in "
                                   f"place ({line.strip()!r}); update codegen/c_patches.py")
        written += _output_writes(line)


def _state_reads(line: str, aliases: dict[str, int]) -> list[tuple[int, float]]:
    """The entries of the state that one line of `_check_in_place`'s body reads, as [start, end) ranges; `aliases`
    maps the state's pointer and its aliases to their offsets."""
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
    return reads


def _output_writes(line: str) -> list[tuple[int, int]]:
    """The entries of the first output that one line of `_check_in_place`'s body writes, as [start, end) ranges."""
    written = []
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
    return written


def _unrolled_copy(text: str) -> str:
    """casadi_copy four entries at a time instead of one (see _COPY_UNROLLED)."""
    if text.count(_COPY_LOOP) != 1:
        raise RuntimeError(f"CasADi {ca.__version__} output has no single casadi_copy loop; update codegen/c_patches.py")
    return text.replace(_COPY_LOOP, _COPY_UNROLLED)


def single_precision(text: str) -> str:
    """The same C in single precision: float typedef, f-suffixed libm calls and literals (CasADi's own
    `casadi_real` option changes only the typedef, so a float build would still compute in double)."""
    if _REAL_TYPEDEF not in text:
        raise RuntimeError(f"CasADi {ca.__version__} output has no '{_REAL_TYPEDEF.strip()}'; update codegen/c_patches.py")
    text = text.replace(_REAL_TYPEDEF, "#define casadi_real float\n")
    text = _LIBM_CALL.sub(lambda m: f"{m.group(1)}f(", text)
    return _FLOAT_LITERAL.sub(lambda m: m.group(1) + "f", text)


def portable_trigonometry(text: str) -> str:
    """The double variant calls codegen/portable_trig.c's sin and cos instead of libm's, so that every IEEE-754
    target computes the same bits (libms differ by an ulp on some arguments: newlib's cos on the M7 did)."""
    calls = {name: len(re.findall(rf"\b{name}\(", text)) for name in ("sin", "cos")}
    if not all(calls.values()):
        if any(calls.values()):     # the block defines both; C99 -Wall warns about an unused static function
            raise RuntimeError(f"generated C calls {calls}; codegen/c_patches.py expects both sin and cos or neither")
        return text
    if _INT_TYPEDEF not in text:
        raise RuntimeError(f"CasADi {ca.__version__} output has no '{_INT_TYPEDEF.strip()}'; update codegen/c_patches.py")
    text = _fused_sine_cosine(re.sub(r"\b(sin|cos)\(", r"spacecl_\1(", text))
    block = (Path(__file__).with_name("portable_trig.c")).read_text()
    for name in ("spacecl_sin", "spacecl_cos", "spacecl_sincos"):
        if not re.search(rf"\b{name}\(", text):     # -Wunused-function: only what the C calls
            start = block.index(f"static {'void' if name.endswith('sincos') else 'double'} {name}(")
            block = block[:start] + block[block.index("\n}\n", start) + 3:]
    return text.replace(_INT_TYPEDEF, _INT_TYPEDEF + "\n" + block, 1)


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


def _substitute(pattern: re.Pattern, replacement: str | Callable[[re.Match], str], text: str, expected: int) -> str:
    new, count = pattern.subn(replacement, text)
    if count != expected:
        raise RuntimeError(f"CasADi {ca.__version__} output changed shape: pattern {pattern.pattern!r} "
                           f"matched {count} times, expected {expected}; update codegen/c_patches.py")
    return new


def _append_before_closing(text: str, addition: str) -> str:
    head, sep, tail = text.rpartition(EXTERN_C_CLOSING)
    if not sep:
        raise RuntimeError(f"CasADi {ca.__version__} output has no closing extern \"C\" block; update codegen/c_patches.py")
    return head + addition + sep + tail


def _banner(spec: ModelSpec, source: str) -> str:
    return (f"/* {spec.name}: generated by `spacecl codegen` from {source}. Do not edit.\n"
            f" * model hash {spec.model_hash}\n"
            f" * Regenerate with `spacecl codegen`; `spacecl codegen --check` tells whether this file is stale.\n"
            f" * See manifest.json for every function's inputs and outputs and README.md for how to build it.\n"
            f" */\n")
