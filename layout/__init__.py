"""BEV layouts: the grid, the Layout container, box rasterisation and the MonoLayout network."""

from bevcore.errors import BevappsError, InputFormatError
from layout.grid import BevGrid
from layout.types import Layout

__all__ = ["BevGrid", "BevappsError", "InputFormatError", "Layout", "MonoLayout"]

# Exported lazily so that `import layout` does not import torch.
_LAZY = {"MonoLayout": "layout.monolayout"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'layout' has no attribute {name!r}")
