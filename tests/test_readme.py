"""The README stays short, and the documentation's links, anchors and named commands exist."""

from __future__ import annotations

import importlib.util
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
MAX_README_LINES = 160

FENCE = re.compile(r"^(```|~~~)")
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def _prose(text: str) -> list[str]:
    """The lines outside fenced code blocks (a link or heading in a code block is not one)."""
    lines, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if not fenced:
            lines.append(line)
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: the rendered text (a link's text, no code marks), lower
    case, without punctuation other than '-' and '_', spaces as '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = re.sub(r"<[^>]+>", "", text).lower()
    text = "".join(ch for ch in text if ch.isalnum() or ch in " -_")
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _prose(page.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if m is None:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(page: Path) -> list[str]:
    found = []
    for line in _prose(page.read_text(encoding="utf-8")):
        line = re.sub(r"`[^`]*`", "", line)   # inline code is not a link
        found += [m.group(1) for m in LINK.finditer(line)]
    return found


def test_slug_follows_github():
    assert slug("Planner speed (`bench/bench_planner.py`)") == "planner-speed-benchbench_plannerpy"
    assert slug("Re-planning scenarios (issue 14, [replanning.md](replanning.md))") == \
        "re-planning-scenarios-issue-14-replanningmd"
    assert slug("The 1 kHz loop") == "the-1-khz-loop"


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines (at most {MAX_README_LINES}): move detail to docs/"


def broken_links(page: Path) -> list[str]:
    broken = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):      # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = page if not path_part else (page.parent / path_part).resolve()
        if not dest.exists():
            broken.append(f"{target}: no file {dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading with the anchor #{anchor} in {dest.name}")
    return broken


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page):
    broken = broken_links(page)
    assert not broken, f"{page.name}: " + "; ".join(broken)


def test_a_broken_link_or_anchor_is_found(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## A `code` heading (x)\n")
    page = tmp_path / "page.md"
    page.write_text("# Page\n[ok](other.md#a-code-heading-x) [ok](#page) [web](https://example.org/x)\n"
                    "[gone](missing.md) [bad anchor](other.md#nope) ![img](img/none.png) [self](#none)\n"
                    "```\n[in code](nothere.md)\n```\n")
    found = broken_links(page)
    assert [f.split(":")[0] for f in found] == ["missing.md", "other.md#nope", "img/none.png", "#none"], found


def test_commands_named_in_the_readme_exist():
    text = README.read_text(encoding="utf-8")
    modules = set(re.findall(r"python3?(?:\.\d+)? -m ([A-Za-z_][\w.]*)", text)) - {"venv", "pytest", "pip"}
    files = set(re.findall(r"\b((?:scripts|bench)/[\w/.-]+\.(?:py|sh))\b", text))
    assert modules and files   # the examples are there
    missing = [m for m in sorted(modules) if importlib.util.find_spec(m) is None]
    missing += [f for f in sorted(files) if not (ROOT / f).is_file()]
    assert not missing, f"README.md names what does not exist: {missing}"


def test_installed_commands_named_in_the_readme_are_the_projects():
    scripts = set(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"])
    named = set(re.findall(r"`(purpose-[a-z-]+)`", README.read_text(encoding="utf-8")))
    assert named == scripts, f"only in the README: {named - scripts}; not in the README: {scripts - named}"
