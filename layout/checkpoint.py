"""Re-export of :mod:`bevcore.checkpoints` (checkpoint payloads and atomic writes), for existing imports.

New code imports from :mod:`bevcore.checkpoints`.
"""

from bevcore.checkpoints import *  # noqa: F403 - the re-export is the point
from bevcore.checkpoints import __all__  # noqa: F401
