"""Lazy package attributes (PEP 562): a package lists its public names and the modules that
define them, and each module is imported on first use, so ``import PACKAGE`` stays light
(no torch, no OpenCV) while ``from PACKAGE import Name`` still works."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, MutableMapping
from typing import Any

__all__ = ["lazy_getattr"]


def lazy_getattr(package: str, table: Mapping[str, str],
                 namespace: MutableMapping[str, Any]) -> Callable[[str], Any]:
    """A module-level ``__getattr__`` that imports each listed name on first use.

    Args:
        package: the package's name (``__name__``), for the error message.
        table: public name → the module that defines it (e.g. ``{"MonoLayout": "layout.network.monolayout"}``).
        namespace: the package's ``globals()``; a name once imported is stored there, so the
            next access does not come back here.

    Returns:
        The function to bind as the package's ``__getattr__``.

    Raises:
        AttributeError: (from the returned function) the name is not in ``table``.
    """

    def __getattr__(name: str) -> Any:
        if name in table:
            value = getattr(importlib.import_module(table[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
