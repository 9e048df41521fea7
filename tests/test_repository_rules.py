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
  ``--help`` documents them) has a Google-style docstring with an ``Args:`` section, or is the
  twin of one that has: a one-line docstring ``As :meth:`Class.method`.`` (or ``:func:`name```,
  ``:meth:`method``` of the same class), naming a documented function of the module's namespace
  (defined in it, or a class or function it imports from the project).

The packages' shape (flat modules per directory, import cycles, shims, ``__all__`` against
submodules, the README example's imports) is kept by tests/test_package_rules.py.

Remove an exception entry when its file complies; a stale entry fails too.
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import textwrap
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
LONG_FILES: dict[str, str] = {}
#: Functions over MAX_FUNCTION_LINES ("file:name"), and why.
LONG_FUNCTIONS = {
    "bevapps/forecasting/run.py:forecast_raster": "the online loop (track, forecast, write, log each frame in "
                                               "order) reads best in one piece; 80 lines of code and its docstring",
    "forecast/train/cached.py:train_cached": "one training loop: set-up, iterations, validation and "
                                             "best-checkpoint bookkeeping read best in one place",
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


#: A twin's whole docstring: ``As :meth:`Recorder.close`.`` (text may follow on the same line).
_TWIN_DOC = re.compile(r"As :(?:meth|func):`~?([A-Za-z_][\w.]*)`(?:[.;:,] .*|\.)?")
_FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef)


def _defined_functions(module: ast.Module) -> dict[str, ast.AST]:
    """``name`` and ``Class.name`` of a module's functions and methods (classes nested in classes too)."""
    found: dict[str, ast.AST] = {}

    def visit(nodes, prefix: str) -> None:
        for node in nodes:
            if isinstance(node, ast.ClassDef):
                visit(node.body, f"{prefix}{node.name}.")
            elif isinstance(node, _FUNCTIONS):
                found[f"{prefix}{node.name}"] = node

    visit(module.body, "")
    return found


def _functions_by_name(path: str, module: ast.Module) -> dict[str, ast.AST]:
    """:func:`_defined_functions` of ``path``, and those of the classes and functions it imports
    from the project at its top level (``from bevapps.viz.x import Cls`` gives ``Cls.method``)."""
    found = _defined_functions(module)
    for node in module.body:
        if not isinstance(node, ast.ImportFrom):
            continue
        source = _absolute(path, node).replace(".", "/")
        file = next((f for f in (f"{source}.py", f"{source}/__init__.py") if (REPO / f).is_file()), None)
        if file is None or source.split("/", 1)[0] not in PACKAGES:
            continue
        theirs = _defined_functions(_tree(file))
        for alias in node.names:
            local = alias.asname or alias.name
            for key, fn in theirs.items():
                if key == alias.name or key.startswith(alias.name + "."):
                    found.setdefault(local + key[len(alias.name):], fn)
    return found


def _twin_of(node: ast.AST, prefix: str, functions: dict[str, ast.AST]) -> ast.AST | None:
    """The documented function a one-line ``As :meth:`X`.`` docstring names, resolved in the
    module (``X`` or ``Class.X``) or, for a method, in its own class first; None if there is none."""
    doc = ast.get_docstring(node) or ""
    match = _TWIN_DOC.fullmatch(doc)
    if match is None:
        return None
    name = match.group(1)
    for candidate in ([f"{prefix}{name}"] if prefix else []) + [name]:
        target = functions.get(candidate)
        if target is not None and target is not node and "Args:" in (ast.get_docstring(target) or ""):
            return target
    return None


def _undocumented(path: str) -> list[str]:
    """Public functions and methods of ``path`` with parameters whose docstring has no ``Args:``
    and that are no twin (``As :meth:`X`.``) of a documented function of the same module."""
    missing: list[str] = []
    module = _tree(path)
    functions = _functions_by_name(path, module)

    def visit(nodes, prefix: str) -> None:
        for node in nodes:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                visit(node.body, f"{prefix}{node.name}.")
            elif isinstance(node, _FUNCTIONS) and not node.name.startswith("_"):
                params = [a.arg for a in node.args.posonlyargs + node.args.args + node.args.kwonlyargs
                          if a.arg not in ("self", "cls")]
                if (params and "Args:" not in (ast.get_docstring(node) or "")
                        and _twin_of(node, prefix, functions) is None):
                    missing.append(f"{path}:{prefix}{node.name}")

    visit(module.body, "")
    return missing


def test_public_functions_document_their_arguments():
    files = [f for f in _source_files() if not f.startswith("bevapps/commands/")]
    missing = [name for f in files for name in _undocumented(f)]
    assert not missing, f"public functions without an Args: section in their docstring: {missing}"


def test_a_twin_docstring_must_name_a_documented_function(tmp_path, monkeypatch):
    """``As :meth:`X`.`` passes only when ``X`` is another documented function of the module's namespace."""
    real = textwrap.dedent('''
        class Real:
            def log(self, x):
                """Log.

                Args:
                    x: a value.
                """

            def bare(self, x):
                """No arguments documented."""
        ''')
    twin = textwrap.dedent('''
        from bevapps.real import Real


        class Twin:
            def log(self, x):
                """As :meth:`Real.log`; nothing is logged."""

            def missing(self, x):
                """As :meth:`Real.nothing`."""

            def undocumented(self, x):
                """As :meth:`Real.bare`."""

            def itself(self, x):
                """As :meth:`itself`."""

            def sibling(self, x):
                """As :meth:`full`."""

            def full(self, x):
                """Full.

                Args:
                    x: a value.
                """

            def chained(self, x):
                """As :meth:`log`."""

            def longer(self, x):
                """As :meth:`Real.log`.

                More.
                """


        def helper(y):
            """As :func:`Real.log`."""
        ''')
    (tmp_path / "bevapps").mkdir()
    (tmp_path / "bevapps" / "real.py").write_text(real)
    (tmp_path / "bevapps" / "twin.py").write_text(twin)
    monkeypatch.setattr(f"{__name__}.REPO", tmp_path)
    assert _undocumented("bevapps/real.py") == ["bevapps/real.py:Real.bare"]
    assert _undocumented("bevapps/twin.py") == [f"bevapps/twin.py:Twin.{name}" for name in
                                                ("missing", "undocumented", "itself", "chained", "longer")]


def test_the_rules_see_the_repository():
    """The checks above read the real tree: the packages, and a few files in them."""
    files = set(_source_files())
    assert {"bevcore/__init__.py", "layout/__init__.py", "bevapps/viz/recorder.py"} <= files
    assert all(any(f.startswith(p + "/") for f in files) for p in PACKAGES)
