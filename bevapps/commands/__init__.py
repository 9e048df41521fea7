"""The sub-commands of ``bevapps``: one module per command (or family of commands), each exposing
``register(subparsers)``; :mod:`bevapps.cli` lists them. :mod:`bevapps.commands.common` holds
the argument types and checks they share. Nothing here is a Python API: import the packages
the commands call (``bevapps.tracking_run``, ``bevapps.forecasting.run``, ``layout``, ``forecast`` …).
"""

__all__: list[str] = []
