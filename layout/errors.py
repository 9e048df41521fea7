"""Re-export of :mod:`bevcore.errors` (the error types' home), kept so that existing imports work.

New code imports ``from bevcore.errors import BevappsError, InputFormatError``.
"""

from bevcore.errors import BevappsError, InputFormatError, plain_numbers

__all__ = ["BevappsError", "InputFormatError", "plain_numbers"]
