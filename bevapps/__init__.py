"""bevapps: tracking and forecasting of vehicles on bird's-eye-view layouts.

``bevapps`` holds the command line, the pipeline glue, KITTI I/O and Rerun logging; the
algorithms live in the sibling packages ``layout``, ``tracking`` and ``forecast``.
"""

from layout.errors import BevappsError, InputFormatError

__all__ = ["BevappsError", "InputFormatError"]
