"""Files in and out, safely: the one place where inputs are opened and outputs are written.

:mod:`~bevcore.files.inputs` (:func:`check_input_file`, :func:`read_bytes`, :func:`read_npz`, :func:`read_text`,
:func:`text_lines`) and :mod:`~bevcore.files.outputs` (:func:`check_output_file`,
:func:`check_output_dir`, :func:`check_output_names`, :func:`atomic_write`, :func:`publish`,
:func:`atomic_link`, :func:`temp_file_beside`); the rules are in docs/conventions.md ("Errors,
inputs and outputs"). :mod:`bevapps.fsutil` and :mod:`layout.fsutil` re-export this package.
"""

from bevcore.files.inputs import MAX_TEXT_BYTES, check_input_file, read_bytes, read_npz, read_text, text_lines
from bevcore.files.outputs import (
    atomic_link,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    check_output_dir,
    check_output_file,
    check_output_names,
    make_dirs,
    publish,
    temp_file_beside,
)

__all__ = [
    "MAX_TEXT_BYTES",
    "atomic_link",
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
    "read_npz",
    "read_text",
    "temp_file_beside",
    "text_lines",
]
