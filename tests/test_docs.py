"""The documentation holds together: links resolve, the README stays short, and
the README's commands are the ones CI and the package use.

Plain text reads, no Ray: the Markdown files are parsed with a few regular
expressions (fenced code blocks and inline code are not prose, so links and
headings inside them are skipped), and anchors are GitHub's heading slugs.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_README_LINES = 320
FIRST_COMMAND = (
    "pip install -e . && rllib train file tuned_examples/coinrun_short.yaml --storage-path results"
)
TEST_COMMAND = 'pip install -e ".[test]" && python -m pytest -q'


def documents() -> list[Path]:
    """The Markdown files whose links are checked."""
    docs = sorted((ROOT / "docs").glob("*.md"))
    return [README, *docs, ROOT / "benchmarks" / "README.md", ROOT / "cluster" / "README.md"]


def _prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks, with inline code removed."""
    out = []
    fence = None
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.lstrip()
        match = re.match(r"(`{3,}|~{3,})", stripped)
        if match:
            if fence is None:
                fence = match.group(1)
            elif stripped.startswith(fence):
                fence = None
            continue
        if fence is None:
            out.append((number, re.sub(r"(`+).*?\1", "", line)))
    return out


def _bash_blocks(text: str) -> list[list[str]]:
    """The command lines of each ```bash block (comments and blank lines left out)."""
    blocks = re.findall(r"^```bash\n(.*?)^```", text, re.S | re.M)
    return [
        [line.strip() for line in block.splitlines() if line.strip() and not line.startswith("#")]
        for block in blocks
    ]


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading (before the -1, -2 suffixes of repeats)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links: their text
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)  # keeps letters, digits, _, -, spaces
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file, repeats numbered as GitHub does."""
    seen: dict[str, int] = {}
    out = set()
    fence = None
    for line in path.read_text().splitlines():
        stripped = line.lstrip()
        match = re.match(r"(`{3,}|~{3,})", stripped)
        if match:
            if fence is None:
                fence = match.group(1)
            elif stripped.startswith(fence):
                fence = None
            continue
        heading = re.match(r" {0,3}#{1,6}\s+(.*?)\s*#*\s*$", line)
        if fence is None and heading:
            slug = github_slug(heading.group(1))
            count = seen.get(slug, 0)
            out.add(slug if count == 0 else f"{slug}-{count}")
            seen[slug] = count + 1
    return out


def relative_links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every relative link of a Markdown file."""
    out = []
    for number, line in _prose_lines(path.read_text()):
        targets = re.findall(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", line)
        targets += re.findall(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", line)
        for target in targets:
            if re.match(r"[a-zA-Z][a-zA-Z0-9+.-]*:", target):  # https:, mailto:, ...
                continue
            out.append((number, target))
    return out


LINKS = [
    pytest.param(path, number, target, id=f"{path.relative_to(ROOT)}:{number}:{target}")
    for path in documents()
    if path.exists()
    for number, target in relative_links(path)
]


def test_the_documents_exist_and_have_links() -> None:
    for path in documents():
        assert path.exists(), path
    assert any(param.values[0] == README for param in LINKS)


@pytest.mark.parametrize(("path", "number", "target"), LINKS)
def test_relative_link_resolves(path: Path, number: int, target: str) -> None:
    file_part, _, fragment = target.partition("#")
    where = f"{path.relative_to(ROOT)}:{number}: link {target!r}"
    linked = (path.parent / file_part).resolve() if file_part else path
    assert linked.exists(), f"{where}: {file_part} does not exist"
    if fragment:
        assert linked.suffix == ".md", f"{where}: an anchor into a file that is not Markdown"
        known = anchors(linked)
        assert fragment in known, f"{where}: no heading with anchor #{fragment} in {linked.name}"


def test_slugs_are_githubs() -> None:
    assert github_slug("The L_CC schedule of class-1 games") == "the-l_cc-schedule-of-class-1-games"
    assert github_slug("Evaluation (`rllib evaluate`)") == "evaluation-rllib-evaluate"
    assert (
        github_slug("Navigation: `rllib evaluate --split` and `rllib analyze navigation-select`")
        == "navigation-rllib-evaluate---split-and-rllib-analyze-navigation-select"
    )
    assert github_slug("The method and its options") == "the-method-and-its-options"


def test_readme_is_short() -> None:
    lines = len(README.read_text().splitlines())
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines (at most {MAX_README_LINES})"


def test_readme_first_command_trains_a_shipped_example() -> None:
    commands = [line for block in _bash_blocks(README.read_text()) for line in block]
    assert commands[0] == FIRST_COMMAND
    example = shlex.split(FIRST_COMMAND)[shlex.split(FIRST_COMMAND).index("file") + 1]
    assert (ROOT / example).is_file(), example


def test_readme_test_command_is_the_one_ci_runs() -> None:
    readme = [
        line for block in _bash_blocks(README.read_text()) for line in block if "pytest" in line
    ]
    assert readme, "README.md has no test command in a ```bash block"
    assert readme[0] == TEST_COMMAND
    ci = [
        line.strip()
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
        if "pytest" in line and not line.lstrip().startswith("#")
    ]
    assert ci == [readme[0]], f".ci/run runs {ci}, the README says {readme[0]!r}"
