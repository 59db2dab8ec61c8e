"""Every relative link of the README and of ``docs/`` resolves: the file exists, and a
``#fragment`` names a heading of the page it points to (GitHub's anchor rule). The pages name
no machine's paths and no tracker numbers."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~)")


def _prose(text):
    """The page without its fenced code blocks and inline code spans (links there are not links)."""
    out, in_fence = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            in_fence = not in_fence
            continue
        if not in_fence:
            out.append(re.sub(r"`[^`]*`", "", line))
    return out


def slug(heading):
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(path):
    seen, out = {}, set()
    in_fence = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line.strip()):
            in_fence = not in_fence
            continue
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m and not in_fence:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            out.add(s if n == 0 else f"{s}-{n}")
            seen[s] = n + 1
    return out


def links(path):
    for lineno, line in enumerate(_prose(path.read_text(encoding="utf-8")), 1):
        for m in LINK.finditer(line):
            yield lineno, m.group(1)


def test_slug_follows_githubs_rule():
    assert slug("Table 1 with the router (`medium`, seed 0, test split, 1,500 samples)") == \
        "table-1-with-the-router-medium-seed-0-test-split-1500-samples"
    assert slug("Resumable runs, locks and outputs") == "resumable-runs-locks-and-outputs"


def test_pages_exist():
    assert (ROOT / "docs" / "index.md") in PAGES and len(PAGES) > 10


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    bad = []
    for lineno, target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file, _, frag = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        if not dest.exists():
            bad.append(f"{lineno}: {target} (no such file)")
            continue
        if ROOT not in dest.parents and dest != ROOT:
            bad.append(f"{lineno}: {target} (outside the repository)")
            continue
        if frag and dest.suffix == ".md" and frag not in anchors(dest):
            bad.append(f"{lineno}: {target} (no heading #{frag})")
    assert not bad, f"{page.relative_to(ROOT)}:\n" + "\n".join(bad)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_machine_paths_or_tracker_numbers(page):
    text = page.read_text(encoding="utf-8")
    found = re.findall(r"/work/\S*|/home/\w+\S*|\bissues? \d+|\(#\d+\)", text)
    assert not found, f"{page.relative_to(ROOT)}: {found[:5]}"


def test_checker_catches_a_broken_link(tmp_path):
    page = tmp_path / "p.md"
    (tmp_path / "there.md").write_text("# A heading\n")
    page.write_text("[ok](there.md#a-heading) [gone](missing.md) [frag](there.md#nope) `[code](x.md)`\n")
    found = [t for _, t in links(page)]
    assert found == ["there.md#a-heading", "missing.md", "there.md#nope"]
    assert "a-heading" in anchors(tmp_path / "there.md") and "nope" not in anchors(tmp_path / "there.md")
