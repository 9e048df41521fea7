"""bevcore: what every package of the project builds on, and nothing else.

It imports no other package of the project (the import order is ``bevcore`` ← ``layout`` ←
``tracking`` ← ``forecast`` ← ``bevapps``) and ``import bevcore`` imports neither numpy nor torch.

* :mod:`bevcore.errors` — the error types (:class:`BevappsError`, :class:`InputFormatError`).
* :mod:`bevcore.files` — checked inputs and atomic outputs (temporary file + rename).
* :mod:`bevcore.checkpoints` — safe ``torch.load``, state-dict checks, checkpoint writes (torch).
* :mod:`bevcore.tomlconfig` — TOML files → frozen dataclasses, table merging.
* :mod:`bevcore.ranges` — the physical ranges of configuration values.
* :mod:`bevcore.checks` — array shape and dtype validation (numpy).
* :mod:`bevcore.constants` — dataset constants (KITTI camera height, frame rate).
* :mod:`bevcore.lazy` — lazy package attributes (``import layout`` does not import torch).
"""

from bevcore.errors import BevappsError, InputFormatError

__all__ = ["BevappsError", "InputFormatError"]
