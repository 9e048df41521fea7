"""Rules of the packages' shape, beside tests/test_repository_rules.py (which keeps sizes, import
direction, private names and docstrings).

* No package directory holds more than :data:`MAX_FLAT_MODULES` modules besides its
  ``__init__`` (split it by job into subpackages), and no module is over :data:`HARD_MAX_LINES`
  lines, listed or not.
* No import cycles between modules: every import counts, also one inside a function or under
  ``if TYPE_CHECKING:``.
* No shims: no module that only re-exports names from elsewhere.
* No package's ``__all__`` names one of its own submodules (``from forecast import train_cached``
  must mean one thing).
* The README's Python example imports only from the top-level packages.
"""

from __future__ import annotations

import ast
import re
import subprocess
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("bevcore", "layout", "tracking", "forecast", "bevapps")
MAX_FLAT_MODULES = 12
HARD_MAX_LINES = 600


def _source_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=REPO, capture_output=True, text=True, check=True)
    return [f for f in out.stdout.split() if f.split("/", 1)[0] in PACKAGES and (REPO / f).is_file()]


def _module_name(path: str) -> str:
    parts = path[:-3].split("/")
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_package(module: str) -> bool:
    return (REPO / module.replace(".", "/") / "__init__.py").is_file()


def _is_module(module: str) -> bool:
    return (REPO / (module.replace(".", "/") + ".py")).is_file() or _is_package(module)


def _imported_modules(path: str) -> set[str]:
    """The project modules ``path`` imports: ``from a import b`` counts as ``a.b`` when that is a
    module, else as ``a``; relative imports are resolved against ``path``'s package."""
    this = _module_name(path).split(".")
    package = this if path.endswith("__init__.py") else this[:-1]
    found = set()
    for node in ast.walk(ast.parse((REPO / path).read_text(), filename=path)):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - (node.level - 1)] + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if _is_module(sub) else base)
    return {m for m in found if m.split(".", 1)[0] in PACKAGES and _is_module(m)}


def _import_graph() -> dict[str, set[str]]:
    graph = {_module_name(f): set() for f in _source_files()}
    for f in _source_files():
        graph[_module_name(f)] = _imported_modules(f) - {_module_name(f)}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, edges = work[-1]
            nxt = next((e for e in edges if e in graph), None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_package_directory_is_a_flat_heap():
    flat = defaultdict(list)
    for f in _source_files():
        if not f.endswith("__init__.py"):
            flat[str(Path(f).parent)].append(Path(f).name)
    heaps = {d: len(m) for d, m in flat.items() if len(m) > MAX_FLAT_MODULES}
    assert not heaps, f"package directories with more than {MAX_FLAT_MODULES} modules (split them by job): {heaps}"


def test_no_module_is_over_the_hard_limit():
    over = {f: n for f in _source_files() if (n := len((REPO / f).read_text().splitlines())) > HARD_MAX_LINES}
    assert not over, f"modules over {HARD_MAX_LINES} lines, whatever their reason: {over}"


def test_there_are_no_import_cycles_between_modules():
    cycles = _cycles(_import_graph())
    assert not cycles, f"modules that import each other (type-only imports count): {cycles}"


def test_the_cycle_finder_finds_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def _is_shim(path: str) -> bool:
    """A module whose body is only a docstring, imports and ``__all__``: it re-exports."""
    body = ast.parse((REPO / path).read_text()).body
    if not body or path.endswith("__init__.py"):
        return False
    for node in body:
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        if isinstance(node, (ast.Assign, ast.AnnAssign)) and all(
                getattr(t, "id", None) == "__all__" for t in (node.targets if isinstance(node, ast.Assign)
                                                              else [node.target])):
            continue
        return False
    return any(isinstance(n, ast.ImportFrom) for n in body)


def test_there_are_no_shim_modules():
    shims = [f for f in _source_files() if _is_shim(f)]
    assert not shims, f"modules that only re-export (import from the names' home instead): {shims}"


def _all_names(path: str) -> list[str]:
    for node in ast.parse((REPO / path).read_text()).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) \
            else []
        if any(getattr(t, "id", None) == "__all__" for t in targets) and node.value is not None:
            try:
                return list(ast.literal_eval(node.value))
            except ValueError:  # sorted(_LAZY) and the like: evaluated by importing below
                import importlib

                return list(importlib.import_module(_module_name(path)).__all__)
    return []


def test_no_public_name_of_a_package_is_also_one_of_its_submodules():
    clashes = []
    for f in _source_files():
        if f.endswith("__init__.py"):
            package = _module_name(f)
            clashes += [f"{package}.{n}" for n in _all_names(f) if _is_module(f"{package}.{n}")]
    assert not clashes, f"names in __all__ that are also submodules (the import order decides which one you get): " \
                        f"{clashes}"


def test_the_readme_example_imports_only_top_level_packages():
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README.md has no Python example"
    deep = []
    for block in blocks:
        for node in ast.walk(ast.parse(block)):
            if isinstance(node, ast.ImportFrom) and "." in (node.module or ""):
                deep.append(node.module)
            elif isinstance(node, ast.Import):
                deep += [a.name for a in node.names if "." in a.name]
    assert not deep, f"the README's example imports from inside packages: {deep}"
