"""The user docs hold together: every relative link in README.md and docs/ reaches a file of the
project (never outside it), and every #anchor a heading of the file it points to. A path written
as code that starts with ./ or ../ is a reference to a file too, and is held to the same; so is a
path from the project's top (``docs/...``, ``gcs/...``) in the text or in code."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])

FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")
# [text](target "title") and ![alt](target); [label]: target
INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*(<[^>]*>|[^\s)]+)(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
TOP = ("docs", "configs", "tools", "examples", "gcs", "link", "estimator", "tests")
PROJECT_PATH = re.compile(r"(?<![\w/.-])((?:%s)/[\w./-]*\w)" % "|".join(TOP))


def _prose_lines(path: Path, spans: list | None = None):
    """(line number, text) outside fenced code blocks, with code spans blanked out (and, with
    ``spans``, collected there as (line number, code))."""
    fenced = False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            if spans is not None:
                spans.extend((n, m.group(0).strip("`").strip()) for m in CODE_SPAN.finditer(line))
            yield n, CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)


def links(path: Path) -> list[tuple[int, str]]:
    out = []
    spans: list[tuple[int, str]] = []
    for n, line in _prose_lines(path, spans):
        for m in INLINE.finditer(line):
            out.append((n, m.group(1).strip("<>")))
        m = REFERENCE.match(line)
        if m:
            out.append((n, m.group(1).strip("<>")))
    out += [(n, code) for n, code in spans if re.match(r"^\.{1,2}/[^\s*?]+$", code)]
    return sorted(out)


def project_paths(path: Path) -> list[tuple[int, str]]:
    """Paths from the project's top named in the text or as code (``docs/service.md``)."""
    out = []
    spans: list[tuple[int, str]] = []
    for n, line in _prose_lines(path, spans):
        out += [(n, m.group(1)) for m in PROJECT_PATH.finditer(line)]
    out += [(n, m.group(1)) for n, code in spans if re.match(r"^[^\s*?<>{}]+$", code)
            for m in [PROJECT_PATH.match(code)] if m]
    return sorted(out)


def anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to '-', repeats numbered."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in _prose_lines(path):
        m = re.match(r"^\s{0,3}#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
        k = seen.get(slug, 0)
        seen[slug] = k + 1
        out.add(slug if k == 0 else f"{slug}-{k}")
    for m in re.finditer(r"<a\s+(?:name|id)=\"([^\"]+)\"", path.read_text(encoding="utf-8")):
        out.add(m.group(1))
    return out


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    problems = []
    for n, target in links(path):
        if SCHEME.match(target):
            continue                                  # http(s), mailto: not checked offline
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{path.relative_to(root)}:{n}: {target}"
        if not dest.is_relative_to(root):
            problems.append(f"{where}: points outside the project")
        elif not dest.exists():
            problems.append(f"{where}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{where}: no heading #{anchor} in {dest.relative_to(root)}")
    for n, named in project_paths(path):
        if not (root / named).exists():
            problems.append(f"{path.relative_to(root)}:{n}: {named}: no such file in the project")
    return problems


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []


def test_the_checker_sees_links_and_refuses_bad_ones(tmp_path):
    """The checker itself: a link it does not parse would pass for ever."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "b.md").write_text("# Two words\n\n## Two words\n")
    a = tmp_path / "docs" / "a.md"
    a.write_text("See [b](b.md), [its part](b.md#two-words-1), ![fig](fig.png \"t\"), [up](../../x.md),\n"
                 "[gone](gone.md#x), [bad anchor](b.md#nope), [web](https://example.com/x), [self](#top)\n"
                 "`[code](not-a-link.md)` `../paper/p.md` `./b.md` `configs/x.toml`, see docs/b.md, docs/c.md\n"
                 "```\n[fenced](nor-this.md)\n```\n[ref]: missing.md\n# Top\n")
    got = broken_links(a, root=tmp_path)
    assert [p.split(": ", 1)[1] for p in got] == [
        "../../x.md: points outside the project", "fig.png: no such file", "b.md#nope: no heading #nope in docs/b.md",
        "gone.md#x: no such file", "../paper/p.md: no such file", "missing.md: no such file",
        "configs/x.toml: no such file in the project", "docs/c.md: no such file in the project"]
