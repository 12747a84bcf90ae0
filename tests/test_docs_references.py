"""Citations of the results by section title point at sections that exist.

The results are a report (docs/results.md) and a journal of every run (docs/results_journal.md).
Code, docs and tests cite their sections by title, e.g. ``(docs/results_journal.md, "A start
gate")``, and the two files cite each other's (``journal, "..."``, ``report section "..."``) and
their own (``section "..."``). A moved or renamed section would leave such a citation pointing
nowhere, which no other test notices.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REPORT, JOURNAL = "results.md", "results_journal.md"

#: Where other files cite the results: ``results.md, "Title"``, ``results_journal.md ("Title"``,
#: ``results.md section "Title"`` (the title may wrap onto the next line, in a ``#:`` comment too).
FILE_CITATION = re.compile(r'\b(results(?:_journal)?\.md)[,:]?\s*\(?(?:section\s)?"([A-Z0-9][^"]{2,90})"')
#: Citations inside the two result files: ``journal, "Title"``, ``report section "Title"``,
#: ``sections "Title"`` (the file's own; only the first of a list is checked).
INNER_CITATION = re.compile(r'\b(?:(report|journal)(?:\ssections?)?,?\s|[Ss]ections?\s)\(?"([A-Z0-9][^"]{2,90})"')
CITING = ("README.md", "recipes/*.md", "docs/*.md", "datasets/**/*.md", "src/kdp_lerobot/**/*.py",
          "scripts/*.py", "tests/*.py")


def _title(text: str) -> str:
    """A cited title as one line: wrapped lines joined, comment markers dropped."""
    return " ".join(re.sub(r"\s*#:?\s+", " ", text).split())


def _headings(name: str) -> list[str]:
    lines = (REPO / "docs" / name).read_text().splitlines()
    return [line.lstrip("#").strip() for line in lines if line.startswith("#")]


HEADINGS = {name: _headings(name) for name in (REPORT, JOURNAL)}


def resolves(name: str, title: str) -> bool:
    """A citation names a heading by its start ("A start gate" for "A start gate (2026-12-24, ...)"),
    or by a start cut with "..."."""
    title = title[:-3].rstrip() if title.endswith("...") else title
    return any(heading.startswith(title) for heading in HEADINGS[name])


def _where(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def test_resolves_by_the_start_of_a_heading():
    assert resolves(REPORT, "The shipped checkpoint")
    assert resolves(JOURNAL, "A start gate")
    assert resolves(JOURNAL, "Five KDP seeds ...")
    assert not resolves(REPORT, "A start gate")
    assert not resolves(JOURNAL, "No such section")
    assert _title('Can the\n#: policy see what') == "Can the policy see what"


def test_citations_from_code_and_docs_name_existing_sections():
    bad = []
    for pattern in CITING:
        for path in sorted(REPO.glob(pattern)):
            if path == Path(__file__).resolve():
                continue
            text = path.read_text()
            for m in FILE_CITATION.finditer(text):
                name, title = m.group(1), _title(m.group(2))
                if not resolves(name, title):
                    bad.append(f"{path.relative_to(REPO)}:{_where(text, m.start())}: docs/{name} has no section {title!r}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("name", [REPORT, JOURNAL])
def test_citations_inside_the_results_name_existing_sections(name):
    text = (REPO / "docs" / name).read_text()
    bad = []
    for m in INNER_CITATION.finditer(text):
        target = {"report": REPORT, "journal": JOURNAL}.get(m.group(1), name)
        title = _title(m.group(2))
        if not resolves(target, title):
            bad.append(f"docs/{name}:{_where(text, m.start())}: docs/{target} has no section {title!r}")
    assert not bad, "\n".join(bad)


def test_the_report_links_its_journal():
    report = (REPO / "docs" / REPORT).read_text()
    assert f"]({JOURNAL})" in report
