"""The front door and its rooms: README.md stays short, every relative link in it and in docs/*.md reaches a
file, and every docs page can be reached from the README in one click."""

import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
MAX_README_LINES = 200
# Pages that other branches are writing at the same time; the README links them already. Remove a name once
# its page has landed, so that a missing page fails again.
LANDING_ELSEWHERE: set[str] = set()

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~)")


def _prose(text: str) -> str:
    """The Markdown outside fenced code blocks (a `[x](y)` in a code sample is not a link)."""
    lines, inside = [], False
    for line in text.splitlines():
        if FENCE.match(line.lstrip()):
            inside = not inside
            continue
        if not inside:
            lines.append(re.sub(r"`[^`]*`", "", line))  # nor is one in inline code
    return "\n".join(lines)


def _relative_links(page: Path) -> list[tuple[str, Path]]:
    """Every relative link of a page, with the file it names (the anchor dropped)."""
    out = []
    for target in LINK.findall(_prose(page.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # http(s), mailto, or an anchor within the page
        path = unquote(target.split("#", 1)[0])
        out.append((target, (page.parent / path).resolve()))
    return out


def _pages() -> list[Path]:
    return [README, *sorted(DOCS.glob("*.md"))]


def test_readme_is_at_most_200_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; move a section into docs/"


def test_every_relative_link_resolves():
    broken = []
    for page in _pages():
        for target, path in _relative_links(page):
            rel = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else str(path)
            if not path.exists() and rel not in LANDING_ELSEWHERE:
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def test_every_docs_page_is_linked_from_the_readme():
    linked = {path for _, path in _relative_links(README)}
    unlinked = [p.relative_to(ROOT).as_posix() for p in sorted(DOCS.glob("*.md")) if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


def test_the_link_reader_sees_links_and_skips_code(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[a](x.md#s) ![f](figures/f.png) [w](https://e.org) [h](#top)\n`[c](no.md)`\n"
                    "```\n[d](no2.md)\n```\n")
    assert [t for t, _ in _relative_links(page)] == ["x.md#s", "figures/f.png"]
