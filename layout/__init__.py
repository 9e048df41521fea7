"""BEV layouts: the grid, the Layout container, box rasterisation and the MonoLayout network."""

from layout.errors import BevappsError, InputFormatError
from layout.grid import BevGrid
from layout.types import Layout

__all__ = ["BevGrid", "BevappsError", "InputFormatError", "Layout"]
