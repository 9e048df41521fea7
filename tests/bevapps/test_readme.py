"""The README's two set-up commands, CI calling exactly the second, and the docs' code and links.

Convention for code blocks in README.md, docs/*.md and the model cards: every ```` ```python ````
block is run (each in a fresh namespace, from an empty temporary directory) unless the line right
before its opening fence is the HTML comment ``<!-- not-run -->``. Mark a block so when it needs
weights, the full shared data, a display, or variables from the surrounding text. Other fences
(```` ```bash ````, plain ```` ``` ````) are never run here; the first two ```` ```bash ```` blocks
of the README are the set-up commands checked below.

Every relative link ``[text](path)`` / ``![alt](path)`` in those files (README.md,
CHANGELOG.md, docs/*.md, the model cards) must point to an existing file, and a ``#anchor`` to a
heading of that file (GitHub's heading ids).
"""

import re
from pathlib import Path

import pytest

from ..conftest import REPO

NOT_RUN = "<!-- not-run -->"
DOCS = [
    REPO / "README.md",
    REPO / "CHANGELOG.md",
    *sorted((REPO / "docs").glob("*.md")),
    *sorted(REPO.glob("*/weights/MODEL_CARD.md")),
]
FENCE = re.compile(r"^```([^\n]*)\n(.*?)^```$", flags=re.S | re.M)


def _commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    return re.findall(r"```bash\n(.+?)\n```", text, flags=re.S)[:2]


def test_readme_starts_with_demo_and_test_commands():
    demo, tests = _commands()
    assert demo.endswith("bevapps demo") and "torch==2.13.0" in demo
    assert tests.endswith("pytest -q") and "torch==2.13.0" in tests
    assert (REPO / "README.md").read_text().index(demo) < 200


def test_ci_runs_the_readme_test_command():
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert _commands()[1] in ci


def _python_blocks() -> list[tuple[str, str]]:
    """(id, code) of every python block meant to run."""
    blocks = []
    for path in DOCS:
        text = path.read_text()
        for k, m in enumerate(m for m in FENCE.finditer(text) if m.group(1).strip() == "python"):
            before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1].strip()
            if before != NOT_RUN:
                blocks.append((f"{path.relative_to(REPO)}:{k}", m.group(2)))
    return blocks


@pytest.mark.parametrize("code", [c for _, c in _python_blocks()], ids=[i for i, _ in _python_blocks()])
def test_python_blocks_run(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "<doc block>", "exec"), {"__name__": "__doc_block__"})


def test_readme_has_a_runnable_example():
    assert any(i.startswith("README.md:") for i, _ in _python_blocks())


def _slug(heading: str, seen: dict[str, int]) -> str:
    """GitHub's id of a heading: lower case, punctuation dropped, spaces → '-', repeats get -1, -2 …"""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
    n = seen.get(s, 0)
    seen[s] = n + 1
    return s if n == 0 else f"{s}-{n}"


def _prose(text: str) -> str:
    return FENCE.sub("", text)


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    return {_slug(m.group(1), seen) for m in re.finditer(r"^#+ (.+)$", _prose(path.read_text()), flags=re.M)}


@pytest.mark.parametrize("doc", DOCS, ids=[str(p.relative_to(REPO)) for p in DOCS])
def test_relative_links_resolve(doc):
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", _prose(doc.read_text())):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (doc.parent / file).resolve() if file else doc
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not bad, f"{doc.relative_to(REPO)}: " + "; ".join(bad)


def test_docs_pages_are_listed_in_the_index():
    index = (REPO / "docs" / "index.md").read_text()
    pages = {p.name for p in (REPO / "docs").glob("*.md")} - {"index.md"}
    assert pages and all(f"({name})" in index for name in pages)
