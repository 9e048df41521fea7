"""Files in and out, safely: the one place where inputs are opened and outputs are written.

:mod:`~bevcore.files.inputs` (:func:`check_input_file`, :func:`read_bytes`, :func:`read_npz`, :func:`read_text`,
:func:`text_lines`) and :mod:`~bevcore.files.outputs` (:func:`check_output_file`,
:func:`check_output_dir`, :func:`check_output_names`, :func:`atomic_write`, :func:`publish`,
:func:`atomic_link`, :func:`temp_file_beside`) and :mod:`~bevcore.files.staging` (:func:`output_lock`,
:func:`staged_outputs`, :class:`OutputSet`, :func:`check_only_ours`, :func:`deferred_signals`); the rules are in docs/conventions.md ("Errors,
inputs and outputs"). :mod:`bevcore.files` and :mod:`bevcore.files` re-export this package.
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
from bevcore.files.staging import (
    OutputSet,
    check_only_ours,
    deferred_signals,
    lock_path,
    output_lock,
    staged_outputs,
)

__all__ = [
    "MAX_TEXT_BYTES",
    "OutputSet",
    "atomic_link",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_input_file",
    "check_only_ours",
    "check_output_dir",
    "check_output_file",
    "check_output_names",
    "deferred_signals",
    "lock_path",
    "make_dirs",
    "output_lock",
    "publish",
    "read_bytes",
    "read_npz",
    "read_text",
    "staged_outputs",
    "temp_file_beside",
    "text_lines",
]
