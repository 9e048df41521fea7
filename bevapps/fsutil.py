"""Safe file input and output for every command: see :mod:`layout.fsutil`, re-exported here.

(The implementation lives in the leaf package ``layout``, like the error types, so that
``layout``, ``tracking`` and ``forecast`` can use it without importing ``bevapps``.)
"""

from __future__ import annotations

from layout.fsutil import (
    MAX_TEXT_BYTES,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    check_input_file,
    check_output_dir,
    check_output_file,
    check_output_names,
    make_dirs,
    publish,
    read_bytes,
    read_text,
    text_lines,
)

__all__ = [
    "MAX_TEXT_BYTES",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_input_file",
    "check_output_dir",
    "check_output_file",
    "check_output_names",
    "make_dirs",
    "publish",
    "read_bytes",
    "read_text",
    "text_lines",
]
