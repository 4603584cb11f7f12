"""One variant's C file as translation units that compile apart (`translation_units`), the same functions and code.

CasADi writes one file, every function after a prologue (the prefix macros, the helpers, the constant arrays); a
section per function starts with its signature comment and its static core, and a public function's section then has
its wrapper (`<model>_<short>`, which returns its core's value). A unit holds a public function and the internal
functions it calls (file-local, as in the one file: GCC inlines what it did), with every other public function that
calls one of those internal functions too (the two controller steps share their law); a public function of another
unit is called through its wrapper (one call more, through the library's symbol table; units of whole call trees
left the estimator step's, with both sensitivities, 16 s of a 19 s build). A unit takes the prologue's static
definitions it uses (C99 -Wall refuses an unused static one) and the rest of the prologue as it is; `<model>.c`
holds CasADi's version functions and the model hash.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import casadi as ca

from spacecl.codegen.c_patches import EXTERN_C_CLOSING

_SECTION = re.compile(r"^/\* \w+:\([^\n]*\*/\nstatic int casadi_f\d+\(", re.MULTILINE)
_STATIC_DEFINITION = re.compile(r"static (?:const )?[\w ]+?\b((?:casadi|spacecl)_\w+)\s*([\[(])")
_MODEL_HASH = re.compile(r"^CASADI_SYMBOL_EXPORT const char\* \w+_model_hash\(void\) [^\n]*\n\n", re.MULTILINE)
_INTERNAL = re.compile(r"\b(?:casadi|spacecl)_\w+\b")
_SIGNATURE = "(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)"


@dataclass(frozen=True)
class _Parts:
    """One file taken apart: the prologue as `_prologue_items`, its static definitions by name, the function
    sections, the epilogue (from the model hash on), the tail (from the closing extern "C" block on), the section
    each core is defined in, the public function of each core that has a wrapper, and the cores each section names."""
    items: list[tuple[str | None, str]]
    static: dict[str, str]
    sections: list[str]
    epilogue: str
    tail: str
    defined: dict[str, int]
    public: dict[str, str]
    references: list[list[str]]


def translation_units(name: str, text: str) -> list[tuple[str, str]]:
    """One variant's C as translation units: (file name, C), `<model>.c` first (CasADi's version functions and the
    model hash), then a unit per public function with the internal functions it calls (see the module's docstring),
    named after its last public function (`<model>_estimator_step.c`), in CasADi's order. The same functions, the
    same code, so the same numbers; compiled apart and in parallel they build in less than half the time of the one
    file (benchmarks/bench_build.py)."""
    parts = _parts(name, text)
    units = [(f"{name}.c", "".join(body for item, body in parts.items if item is None or item.startswith("export:"))
              + parts.epilogue)]
    units += [_unit(parts, indices) for indices in _groups(parts)]
    if len({unit for unit, _ in units}) != len(units):
        raise RuntimeError(f"{name}: two translation units of the same name; update codegen/c_units.py")
    return units


def _parts(name: str, text: str) -> _Parts:
    """`text` taken apart (see _Parts), checked to have the shape the units assume."""
    starts = [m.start() for m in _SECTION.finditer(text)]
    model_hash = list(_MODEL_HASH.finditer(text))
    if not starts or len(model_hash) != 1 or model_hash[0].start() < starts[-1]:
        raise RuntimeError(f"CasADi {ca.__version__} output: no function sections before the model hash; "
                           "update codegen/c_units.py")
    closing = text.rindex(EXTERN_C_CLOSING)
    prologue, epilogue = text[:starts[0]], text[model_hash[0].start():]
    sections = [text[a:b] for a, b in zip(starts, starts[1:] + [model_hash[0].start()])]
    items = _prologue_items(prologue)
    static = {item: body for item, body in items if item is not None and not item.startswith("export:")}
    defined = _defined_cores(sections)
    public = _public_functions(name, text, sections, defined)
    references = [sorted(set(re.findall(r"\bcasadi_f\d+\b", section))) for section in sections]
    return _Parts(items, static, sections, epilogue, text[closing:], defined, public, references)


def _defined_cores(sections: list[str]) -> dict[str, int]:
    """The index of the section that defines each core, the sections checked to hold nothing else at file scope."""
    defined = {}
    for i, section in enumerate(sections):
        for line in section.splitlines():
            if line and not line.startswith((" ", "}", "/*", "#", "static int casadi_f", "CASADI_SYMBOL_EXPORT ")):
                raise RuntimeError(f"CasADi {ca.__version__} output: {line[:60]!r} at file scope between functions; "
                                   "update codegen/c_units.py")
        for core in re.findall(r"^static int (casadi_f\d+)\(", section, re.MULTILINE):
            defined[core] = i
    return defined


def _public_functions(name: str, text: str, sections: list[str], defined: dict[str, int]) -> dict[str, str]:
    """core -> the public function whose wrapper calls it, each wrapper checked to be in its core's section and
    every public function of `text` to be such a wrapper."""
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
                           "update codegen/c_units.py")
    return public


def _groups(parts: _Parts) -> list[list[int]]:
    """The sections of each unit, as indices: a section joins the sections of the internal cores it names; the
    groups in the order of their first sections."""
    group = list(range(len(parts.sections)))

    def root(i: int) -> int:
        while group[i] != i:
            i = group[i]
        return i

    for i, cores in enumerate(parts.references):
        for core in cores:
            if core not in parts.public or parts.defined[core] == i:
                a, b = sorted((root(i), root(parts.defined[core])))
                group[b] = a
    members: dict[int, list[int]] = {}
    for i in range(len(parts.sections)):
        members.setdefault(root(i), []).append(i)
    return list(members.values())


def _unit(parts: _Parts, indices: list[int]) -> tuple[str, str]:
    """The translation unit of the sections `indices`: (file name, C). Its calls of other units' cores go through
    their public functions, declared above its sections, and it takes the static definitions it uses."""
    body = "".join(parts.sections[i] for i in indices)
    own = [function for core, function in parts.public.items() if parts.defined[core] in indices]
    if not own:
        raise RuntimeError(f"CasADi {ca.__version__} output: functions that no public function calls; "
                           "update codegen/c_units.py")
    called = [core for core in parts.public
              if parts.defined[core] not in indices and any(core in parts.references[i] for i in indices)]
    if called:
        body = re.sub(r"\b(casadi_f\d+)\(",
                      lambda m: f"{parts.public[m.group(1)]}(" if m.group(1) in called else m.group(0), body)
    used = _static_used(body, parts.static)
    declarations = "".join(f"int {parts.public[core]}{_SIGNATURE};\n" for core in called)
    if declarations:
        declarations = f"/* Public functions of the other units that this one calls */\n{declarations}\n"
    return (f"{own[-1]}.c", "".join(text for item, text in parts.items if item is None or item in used)
            + declarations + body + parts.tail)


def _static_used(body: str, static: dict[str, str]) -> set[str]:
    """The static definitions of the prologue that `body` uses, directly or through other ones."""
    used, pending = set(), set(_INTERNAL.findall(body)) & set(static)
    while pending:
        used.add(item := pending.pop())
        pending |= set(_INTERNAL.findall(static[item])) & set(static) - used
    return used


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
