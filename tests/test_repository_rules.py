"""Rules of the code's shape that review would otherwise have to keep by hand.

* No Python file of the repository is over :data:`MAX_FILE_LINES` lines and no function over
  :data:`MAX_FUNCTION_LINES`, except the files and functions listed below with their reason.
* Imports point one way: ``bevcore`` ← ``layout`` ← ``tracking`` ← ``forecast`` ← ``bevapps``
  (every import counts, also one inside a function); only ``bevapps.viz`` imports ``rerun``.
* Nothing private crosses a module boundary: no ``from project.module import _name``.
* Every package's ``__init__`` states its public API (``__all__``), and every name listed exists.
* A file named in a comment or docstring of the source (``docs/layout.md``, ``MODEL_CARD.md``)
  exists in the repository.
* Every public function and method with parameters (outside ``bevapps/commands/``, whose
  ``--help`` documents them) has a Google-style docstring with an ``Args:`` section.

Remove an exception entry when its file complies; a stale entry fails too.
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("bevcore", "layout", "tracking", "forecast", "bevapps")
#: What each package may import from the project (besides itself).
ALLOWED_IMPORTS = {
    "bevcore": set(),
    "layout": {"bevcore"},
    "tracking": {"bevcore", "layout"},
    "forecast": {"bevcore", "layout", "tracking"},
    "bevapps": {"bevcore", "layout", "tracking", "forecast"},
}
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80

#: Files over MAX_FILE_LINES, and why.
LONG_FILES = {
    "bevapps/viz/recorder.py": "one Recorder (and its no-op twin) whose log_* methods share the stream's "
                               "state: under 500 lines of code, the rest their Args/Returns docstrings",
    "forecast/network/model.py": "the ConvLSTM-ENet module and its step functions: about 500 lines of code, the "
                         "rest its Args/Returns docstrings; roll-out, frames, checkpoints and config "
                         "already live in their own modules",
}
#: Functions over MAX_FUNCTION_LINES ("file:name"), and why.
LONG_FUNCTIONS = {
    "bevapps/forecast_run.py:forecast_raster": "the online loop (track, forecast, write, log each frame in "
                                               "order) reads best in one piece; 80 lines of code and its docstring",
    "forecast/train/cached.py:train_cached": "one training loop: set-up, iterations, validation and "
                                             "best-checkpoint bookkeeping read best in one place",
    "forecast/inputs/adapter.py:render_channels": "temporary: forecast/ is being split by other work",
    "bevapps/commands/train_forecast.py:run_train_forecast": "temporary: the forecast commands are being "
                                                            "changed with forecast/ by other work",
}
#: Cross-module private imports ("file: module._name"), and why.
PRIVATE_IMPORTS: dict[str, str] = {}
#: Packages whose __init__ has no __all__ yet, and why.
NO_ALL: dict[str, str] = {}


def _python_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=REPO, capture_output=True, text=True, check=True)
    files = [f for f in out.stdout.split() if (REPO / f).is_file()]
    assert files, "git ls-files found no Python files"
    return files


def _source_files() -> list[str]:
    return [f for f in _python_files() if f.split("/", 1)[0] in PACKAGES]


def _tree(path: str) -> ast.Module:
    return ast.parse((REPO / path).read_text(), filename=path)


def _module_name(path: str) -> str:
    parts = path[:-3].split("/")
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(path: str, node: ast.ImportFrom) -> str:
    """The absolute module of a ``from … import`` (relative ones resolved against ``path``)."""
    if not node.level:
        return node.module or ""
    package = _module_name(path).split(".")
    if not path.endswith("__init__.py"):
        package = package[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: str) -> list[tuple[int, str, list[str]]]:
    """(line, module, imported names) of every import of a file."""
    found = []
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.lineno, _absolute(path, node), [a.name for a in node.names]))
    return found


def test_no_file_is_over_the_limit_unless_listed():
    over = {}
    for path in _python_files():
        n = len((REPO / path).read_text().splitlines())
        if n > MAX_FILE_LINES:
            over[path] = n
    unlisted = {p: n for p, n in over.items() if p not in LONG_FILES}
    assert not unlisted, f"files over {MAX_FILE_LINES} lines (split them by job, or list them with a reason): {unlisted}"
    stale = sorted(set(LONG_FILES) - set(over))
    assert not stale, f"listed as long but no longer over {MAX_FILE_LINES} lines (remove the entries): {stale}"


def test_no_function_is_over_the_limit_unless_listed():
    over = {}
    for path in _python_files():
        for node in ast.walk(_tree(path)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    over[f"{path}:{node.name}"] = n
    unlisted = {k: n for k, n in over.items() if k not in LONG_FUNCTIONS}
    assert not unlisted, f"functions over {MAX_FUNCTION_LINES} lines (split them, or list them with a reason): {unlisted}"
    stale = sorted(set(LONG_FUNCTIONS) - set(over))
    assert not stale, f"listed as long but no longer over {MAX_FUNCTION_LINES} lines (remove the entries): {stale}"


def test_imports_point_one_way_and_only_viz_imports_rerun():
    wrong = []
    for path in _source_files():
        package = path.split("/", 1)[0]
        for line, module, _ in _imports(path):
            top = module.split(".", 1)[0]
            if top in PACKAGES and top != package and top not in ALLOWED_IMPORTS[package]:
                wrong.append(f"{path}:{line} imports {module}")
            if top == "rerun" and not path.startswith("bevapps/viz/"):
                wrong.append(f"{path}:{line} imports rerun (only bevapps.viz may)")
    assert not wrong, "\n".join(wrong)


def test_nothing_private_crosses_a_module_boundary():
    found = {}
    for path in _source_files():
        this = _module_name(path)
        for line, module, names in _imports(path):
            if module.split(".", 1)[0] not in PACKAGES or module == this:
                continue
            for name in names:
                if name.startswith("_") and not name.startswith("__"):
                    found[f"{path}: {module}.{name}"] = line
    unlisted = {k: v for k, v in found.items() if k not in PRIVATE_IMPORTS}
    assert not unlisted, f"private names imported from another module (make them public or move them): {unlisted}"
    stale = sorted(set(PRIVATE_IMPORTS) - set(found))
    assert not stale, f"listed private imports that no longer exist (remove the entries): {stale}"


@pytest.mark.parametrize("package", sorted({_module_name(f) for f in _source_files() if f.endswith("__init__.py")}))
def test_every_package_states_its_public_api(package):
    top = package.split(".", 1)[0]
    path = REPO / (package.replace(".", "/") + "/__init__.py")
    assigned = [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, (ast.Assign, ast.AnnAssign))
                and any(getattr(t, "id", None) == "__all__" for t in (n.targets if isinstance(n, ast.Assign)
                                                                      else [n.target]))]
    if package in NO_ALL:
        assert not assigned, f"{package} has __all__ now: remove it from NO_ALL"
        return
    assert assigned, f"{path.relative_to(REPO)} has no __all__"
    module = importlib.import_module(package)
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert not missing, f"{package}.__all__ lists names it does not have: {missing}"
    assert top in PACKAGES


_CITED_FILE = re.compile(r"(?<![\w/.])((?:[\w-]+/)*[\w-]+\.(?:md|toml))\b")


def _comments_and_docstrings(path: str) -> list[tuple[int, str]]:
    text = (REPO / path).read_text()
    out = [(i, line.split("#", 1)[1]) for i, line in enumerate(text.splitlines(), 1) if "#" in line]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                out.append((getattr(node, "lineno", 1), doc))
    return out


def test_comments_cite_only_files_that_exist():
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    names = {Path(f).name for f in tracked}
    missing = []
    for path in _source_files():
        for line, text in _comments_and_docstrings(path):
            for cited in _CITED_FILE.findall(text):
                known = cited in tracked or (REPO / cited).is_file() if "/" in cited else cited in names
                if not known and not (REPO / Path(path).parent / cited).is_file():
                    missing.append(f"{path}:{line} cites {cited}")
    assert not missing, "comments name files that are not in the repository:\n" + "\n".join(missing)


def _undocumented(path: str) -> list[str]:
    """Public functions and methods of ``path`` with parameters whose docstring has no ``Args:``."""
    missing: list[str] = []

    def visit(nodes, prefix: str) -> None:
        for node in nodes:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                visit(node.body, f"{prefix}{node.name}.")
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not node.name.startswith("_"):
                params = [a.arg for a in node.args.posonlyargs + node.args.args + node.args.kwonlyargs
                          if a.arg not in ("self", "cls")]
                if params and "Args:" not in (ast.get_docstring(node) or ""):
                    missing.append(f"{path}:{prefix}{node.name}")

    visit(_tree(path).body, "")
    return missing


def test_public_functions_document_their_arguments():
    files = [f for f in _source_files() if not f.startswith("bevapps/commands/")]
    missing = [name for f in files for name in _undocumented(f)]
    assert not missing, f"public functions without an Args: section in their docstring: {missing}"


def test_the_rules_see_the_repository():
    """The checks above read the real tree: the packages, and a few files in them."""
    files = set(_source_files())
    assert {"bevcore/__init__.py", "layout/__init__.py", "bevapps/viz/recorder.py"} <= files
    assert all(any(f.startswith(p + "/") for f in files) for p in PACKAGES)
