"""bevapps: tracking and forecasting of vehicles on bird's-eye-view layouts.

``bevapps`` holds the command line, the pipeline glue, KITTI I/O and Rerun logging; the
algorithms live in the sibling packages ``layout``, ``tracking`` and ``forecast``.
"""

__all__ = ["BevappsError", "InputFormatError"]


def __getattr__(name: str):
    # lazy, so that importing the command line's entry point is instant and a Ctrl-C while the
    # rest (numpy …) loads is caught by `bevapps.cli.main` (one line, exit 130)
    if name in __all__:
        from bevcore import errors

        return getattr(errors, name)
    raise AttributeError(f"module 'bevapps' has no attribute {name!r}")
