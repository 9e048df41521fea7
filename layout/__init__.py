"""BEV layouts: the grid, the Layout container, box rasterisation and the MonoLayout network."""

from bevcore.lazy import lazy_getattr
from bevcore.errors import BevappsError, InputFormatError
from layout.grid import BevGrid
from layout.types import Layout

__all__ = ["BevGrid", "BevappsError", "InputFormatError", "Layout", "MonoLayout"]

# Exported lazily so that `import layout` does not import torch.
_LAZY = {"MonoLayout": "layout.network.monolayout"}


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
