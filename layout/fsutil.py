"""Re-export of :mod:`bevcore.files` (safe file input and atomic output), for existing imports.

New code imports from :mod:`bevcore.files`.
"""

from bevcore.files import *  # noqa: F403 - the re-export is the point
from bevcore.files import __all__  # noqa: F401
