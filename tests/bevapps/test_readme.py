"""The README's two set-up commands, and CI calling exactly the second."""

import re

from ..conftest import REPO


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
