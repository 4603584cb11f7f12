"""docs/paper-map.md names what exists: every `codegen/x.py` `name` a function defined there (in the SX column;
elsewhere a function, class or module-level name), every C symbol one declared in generated/paper6dof/paper6dof.h,
every `tests/test_x.py::name` a test defined there; every equation cited as Eq. (N) in codegen/ and runtime/ is in
one of its tables, and the tables list the paper's equations 1..N once each."""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAP = ROOT / "docs" / "paper-map.md"
HEADER = ROOT / "generated" / "paper6dof" / "paper6dof.h"
SX_COLUMN = "SX function"

SOURCE = re.compile(r"`((?:codegen|runtime)/\w+\.py)`((?:\s*(?:,|and)?\s*`\w+`)+)")
TEST = re.compile(r"`tests/(test_\w+\.py)::(\w+)`")
C_SYMBOL = re.compile(r"`(paper6dof_\w+)`")
LABEL = re.compile(r"^\((\d+)([ab]?)\)$")
# A citation: Eq. or Eqs., then numbers (in parentheses or not) joined by ranges and lists, as in
# "Eq. (13)-(14)", "Eqs. (25), (29)", "Eq. 2, 3 and 6"; a decimal after a comma (0.001) is not one.
NUMBER = r"\(?\d+[ab]?\)?(?![\w.]\w)"
CITATION = re.compile(rf"\bEqs?\.\s*({NUMBER}(?:\s*(?:-|–|,|and|or|/)\s*{NUMBER})*)")


def _cells(line: str) -> list[str]:
    """The cells of a Markdown table row, split at the pipes that are not escaped."""
    return [cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def _tables() -> list[list[dict[str, str]]]:
    """The tables whose first column is `Eq.`, each a list of rows keyed by the header."""
    tables, header = [], None
    for line in MAP.read_text().splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = _cells(line)
        if header is None:
            header = cells
            tables.append([])
        elif not set("".join(cells)) <= set("-: "):
            tables[-1].append(dict(zip(header, cells)))
    return [table for table in tables if table and "Eq." in table[0]]


def _rows() -> list[dict[str, str]]:
    return [row for table in _tables() for row in table]


@cache
def _defined(path: str) -> dict[str, set[str]]:
    """The functions (any depth) and the other names (classes, module-level assignments) a file defines."""
    tree = ast.parse((ROOT / path).read_text())
    functions = {node.name for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}
    names = {node.name for node in tree.body if isinstance(node, ast.ClassDef)}
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        names |= {target.id for target in targets if isinstance(target, ast.Name)}
    return {"functions": functions, "names": functions | names}


def _numbers(citation: str) -> set[int]:
    """The equation numbers of a citation's numbers part ("(8)-(18)", "2, 3 and 6"), ranges expanded."""
    numbers = set()
    for item in re.split(r"\s*(?:,|and|or|/)\s*", citation):
        ends = [int(re.match(r"\d+", end.strip("() ")).group()) for end in re.split(r"\s*[-–]\s*", item)
                if end.strip("() ")]
        numbers |= set(range(ends[0], ends[-1] + 1))
    return numbers


def _cited() -> dict[int, list[str]]:
    """Equation number -> where codegen/*.py and runtime/*.py cite it (file:line)."""
    cited: dict[int, list[str]] = {}
    for path in sorted([*ROOT.glob("codegen/*.py"), *ROOT.glob("runtime/*.py")]):
        text = path.read_text()
        for match in CITATION.finditer(text):
            where = f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, match.start()) + 1}"
            for number in _numbers(match.group(1)):
                cited.setdefault(number, []).append(where)
    return cited


def test_the_map_has_both_tables():
    tables = _tables()
    assert len(tables) == 2, f"{MAP.name}: {len(tables)} tables with an Eq. column, expected 2"
    assert {SX_COLUMN, "Generated C symbol", "Checked by"} <= set(tables[0][0]), "the first table's columns"


def test_every_source_function_named_exists():
    missing = []
    for row in _rows():
        for column, cell in row.items():
            for match in SOURCE.finditer(cell):
                path, kind = match.group(1), "functions" if column == SX_COLUMN else "names"
                for name in re.findall(r"`(\w+)`", match.group(2)):
                    if not (ROOT / path).is_file():
                        missing.append(f"Eq. {row['Eq.']}: no file {path}")
                    elif name not in _defined(path)[kind]:
                        missing.append(f"Eq. {row['Eq.']}: {path} defines no {kind[:-1]} {name}")
    assert not missing, "\n".join(missing)


def test_every_c_symbol_named_is_declared():
    header = HEADER.read_text()
    missing = [f"Eq. {row['Eq.']}: {name}" for row in _rows() for cell in row.values()
               for name in C_SYMBOL.findall(cell) if not re.search(rf"\b{name}\s*\(", header)]
    assert not missing, f"not declared in {HEADER.relative_to(ROOT)}:\n" + "\n".join(missing)


def test_every_test_named_exists():
    missing = []
    for row in _rows():
        for cell in row.values():
            for file, name in TEST.findall(cell):
                path = ROOT / "tests" / file
                tests = {node.name for node in ast.parse(path.read_text()).body
                         if isinstance(node, ast.FunctionDef)} if path.is_file() else set()
                if not name.startswith("test") or name not in tests:
                    missing.append(f"Eq. {row['Eq.']}: tests/{file}::{name}")
    assert not missing, "no such test:\n" + "\n".join(missing)


def test_every_implemented_row_names_its_code_and_a_test():
    incomplete = []
    for row in _tables()[0]:
        if not (SOURCE.search(row[SX_COLUMN]) or row[SX_COLUMN] == "—"):
            incomplete.append(f"Eq. {row['Eq.']}: no SX function (or —)")
        if not (C_SYMBOL.search(row["Generated C symbol"]) or row["Generated C symbol"].startswith("—")):
            incomplete.append(f"Eq. {row['Eq.']}: no C symbol (or —)")
        if not TEST.search(row["Checked by"]):
            incomplete.append(f"Eq. {row['Eq.']}: no test")
    assert not incomplete, "\n".join(incomplete)


def test_the_tables_list_each_equation_once():
    labels = [row["Eq."] for row in _rows()]
    bad = [label for label in labels if not LABEL.match(label)]
    assert not bad, f"Eq. cells not of the form (N) or (Na): {bad}"
    twice = sorted({label for label in labels if labels.count(label) > 1})
    assert not twice, f"listed more than once: {twice}"
    numbers = {int(LABEL.match(label).group(1)) for label in labels}
    gaps = sorted(set(range(1, max(numbers) + 1)) - numbers)
    assert not gaps, f"equations missing from both tables: {gaps}"


def test_every_equation_the_code_cites_is_mapped():
    numbers = {int(LABEL.match(row["Eq."]).group(1)) for row in _rows() if LABEL.match(row["Eq."])}
    missing = [f"Eq. ({number}), cited at {', '.join(list(dict.fromkeys(where))[:3])}"
               for number, where in sorted(_cited().items()) if number not in numbers]
    assert not missing, f"cited in the code but not in {MAP.name}:\n" + "\n".join(missing)


@pytest.mark.parametrize("text, numbers", [
    ("Eq. (13)-(14)", {13, 14}), ("Eqs. (25), (29)", {25, 29}), ("Eq. 2, 3 and 6 of", {2, 3, 6}),
    ("Eq. (22a)-(24)", {22, 23, 24}), ("Eq. 14 once xi2 <= 0.001", {14}), ("Eq. (14), 0.001", {14}),
])
def test_the_citation_pattern_reads_the_forms_used(text, numbers):
    assert _numbers(CITATION.search(text).group(1)) == numbers
