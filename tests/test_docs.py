"""The documentation: the site builds with `mkdocs build --strict` (every link and page resolves, every page is in
the navigation), the README is an entry point of at most 150 lines whose links resolve, and the project's text
speaks of the project (no sessions)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_the_site_builds_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="mkdocs is the [docs] and [test] extras'")
    built = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                           capture_output=True, text=True, cwd=ROOT)
    assert built.returncode == 0, built.stdout + built.stderr
    assert "not included in the \"nav\"" not in built.stderr, built.stderr      # every page is reachable
    assert (tmp_path / "site" / "paper-map" / "index.html").is_file()


def test_the_readme_is_short_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    missing = [target for target in LINK.findall(text)
               if not target.startswith(("http://", "https://")) and not (ROOT / target).exists()]
    assert not missing


def test_the_text_speaks_of_the_project():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    wrong = [f"{page.relative_to(ROOT)}:{n}" for page in pages
             for n, line in enumerate(page.read_text().splitlines(), 1) if re.search(r"\bsessions?\b", line, re.I)]
    assert not wrong


def test_the_link_finder_finds_links():
    assert LINK.findall("see [a](docs/a.md#x), [b](b.png) and [c](https://x.org)") == ["docs/a.md", "b.png",
                                                                                   "https://x.org"]
