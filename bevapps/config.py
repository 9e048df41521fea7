"""Re-export of :mod:`bevcore.tomlconfig` (TOML files → frozen dataclasses), for existing imports.

New code imports from :mod:`bevcore.tomlconfig`.
"""

from bevcore.tomlconfig import *  # noqa: F403 - the re-export is the point
from bevcore.tomlconfig import __all__  # noqa: F401
