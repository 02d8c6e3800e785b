"""The README stays a page a newcomer reads in five minutes: at most 150 lines, opening with the
two commands (the test one being what CI runs), every relative link in it and in the docs pages
resolving to a file that exists, and every docs page reachable from it."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from tests.conftest import ROOT

README = ROOT / "README.md"
DOCS = ROOT / "docs"
MAX_LINES = 150

FENCE = re.compile(r"^```.*?^```[ \t]*$", re.M | re.S)
CODE_SPAN = re.compile(r"`[^`\n]*`")
INLINE_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]\n]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.M)
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//)", re.I)


def pages() -> list[Path]:
    """The README and the docs pages beside the results (each results page links its own)."""
    return [README, *sorted(DOCS.glob("*.md")), DOCS / "results" / "README.md"]


def relative_links(text: str) -> list[str]:
    """Every relative link target of a markdown text (outside code), without its #fragment."""
    prose = CODE_SPAN.sub("", FENCE.sub("", text))
    targets = INLINE_LINK.findall(prose) + REFERENCE_LINK.findall(prose)
    out = []
    for target in targets:
        if EXTERNAL.match(target) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def broken_links(page: Path) -> list[str]:
    """The relative links of a page whose target does not exist, relative to the page."""
    return [t for t in relative_links(page.read_text()) if not (page.parent / t).exists()]


def ci_command() -> str:
    """The command `.ci/run` runs: its one line that is not a comment, `set` or `cd`."""
    lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    commands = [line for line in lines
                if line and not line.startswith(("#", "set ", "cd "))]
    assert len(commands) == 1, commands
    return commands[0]


def first_block() -> tuple[str, list[str]]:
    """The README before its first code block, and that block's commands (comments dropped)."""
    text = README.read_text()
    m = re.search(r"^```(\w*)\n(.*?)^```", text, re.M | re.S)
    assert m, "README has no code block"
    assert m.group(1) == "bash", f"the first code block is {m.group(1)!r}, not bash"
    commands = [line.split(" # ", 1)[0].strip() for line in m.group(2).splitlines()]
    return text[:m.start()], [c for c in commands if c]


def test_readme_is_short() -> None:
    n = len(README.read_text().splitlines())
    assert n <= MAX_LINES, f"README.md is {n} lines, the limit is {MAX_LINES}: move detail to docs/"


def test_the_two_commands_come_first() -> None:
    before, commands = first_block()
    # nothing but the title before them: no other section, no command
    assert [line for line in before.splitlines() if line.strip()] == ["# Skeptic"], before
    assert len(commands) == 2, commands
    demo, tests = commands
    assert shlex.split(demo) == ["bash", "scripts/setup.sh", "&&", ".venv/bin/python", "-m",
                                 "clients.demo"], demo
    assert shlex.split(tests)[:2] == ["bash", "scripts/setup.sh"] and "pytest" in tests, tests
    assert tests == ci_command(), f".ci/run runs {ci_command()!r}, the README says {tests!r}"


def test_every_relative_link_resolves() -> None:
    broken = {str(p.relative_to(ROOT)): b for p in pages() if (b := broken_links(p))}
    assert not broken, f"links to files that do not exist: {broken}"


def test_every_docs_page_is_linked_from_the_readme() -> None:
    linked = {(ROOT / t).resolve() for t in relative_links(README.read_text())}
    missing = [p.name for p in [*DOCS.glob("*.md"), DOCS / "results" / "README.md"]
               if p.resolve() not in linked]
    assert not missing, f"docs pages the README does not link: {missing}"


def test_a_missing_link_target_is_caught(tmp_path: Path) -> None:
    (tmp_path / "there.md").write_text("# here\n")
    (tmp_path / "sub").mkdir()
    page = tmp_path / "page.md"
    page.write_text("See [there](there.md#here), [gone](gone.md), [up](sub/../nowhere.md),\n"
                    "[web](https://example.org/x.md), [anchor](#top), `[code](code.md)`,\n"
                    "![figure](missing.png) and [folder](sub/).\n\n"
                    "```python\nx = [a](b)\n```\n\n[ref]: also-gone.md\n")
    assert broken_links(page) == ["gone.md", "sub/../nowhere.md", "missing.png", "also-gone.md"]
