"""docs/reference.md, the summary of the reference code that sources cite by section: every
section cited anywhere in the tree exists there, with its anchor, and no page still points at
the design file REFERENCE.md (not part of this repository)."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "reference.md"
#: Where citations live (the design file's numbering is the page's numbering).
CITING = ("tapkit", "plugins", "docs", "tests", "benchmarks", "examples")
#: "REFERENCE.md section 3.2", "REFERENCE.md 7.23", "REFERENCE §4", "reference.md §7.4".
CITATION = re.compile(r"(?:REFERENCE(?:\.md)?|reference\.md)(?: sections?| ?§)? ?(\d+(?:\.\d+)*)")
LINK = re.compile(r"reference\.md#s([\d.]+?)\)")


def sections() -> dict[str, str]:
    """Anchor number -> the heading that follows it."""
    text = PAGE.read_text()
    found = re.findall(r'<a id="s([\d.]+)"></a>\n#+ (.*)', text)
    numbers = [number for number, _ in found]
    assert len(numbers) == len(set(numbers)), "duplicate anchors in docs/reference.md"
    return dict(found)


def test_each_anchor_heads_its_own_section():
    for number, heading in sections().items():
        assert heading.startswith(f"§{number} "), (number, heading)


def test_every_cited_section_exists():
    known = sections()
    missing: dict[str, set[str]] = {}
    cited: set[str] = set()
    for folder in CITING:
        for path in (REPO / folder).rglob("*"):
            if path.suffix not in (".py", ".md", ".yaml", ".toml") or "build" in path.parts:
                continue
            for number in CITATION.findall(path.read_text(errors="replace")):
                cited.add(number)
                if number not in known:
                    missing.setdefault(number, set()).add(str(path.relative_to(REPO)))
    assert {"2.4", "3.2", "7.2"} <= cited  # the pattern still recognises the citations
    assert not missing, f"cited sections absent from docs/reference.md: {missing}"


def test_docs_link_to_existing_sections_and_not_to_the_design_file():
    known = sections()
    for page in sorted((REPO / "docs").glob("*.md")):
        text = page.read_text()
        assert "REFERENCE.md" not in text, f"{page.name} cites REFERENCE.md"
        for number in LINK.findall(text):
            assert number in known, (page.name, number)
