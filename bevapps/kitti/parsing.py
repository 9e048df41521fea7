"""Reading KITTI's text files: rows of fields, numeric columns checked, and the limits every reader
applies (frame indices, coordinates, box sizes, pose rigidity). Formats: docs/kitti.md."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import InputFormatError
from bevcore.files import deferred_signals, read_text, text_lines

__all__ = [
    "AB3DMOT_TYPES",
    "FRAME_RATE_HZ",
    "KITTI_TYPES",
    "MAX_BOX_SIZE_M",
    "MAX_COORDINATE_M",
    "MAX_FRAMES",
    "POSE_ORTHONORMAL_TOL",
    "format_values",
    "numeric_columns",
    "read_rows",
]

#: AB3DMOT's integer class codes in its detection files.
AB3DMOT_TYPES = {1: "Pedestrian", 2: "Car", 3: "Cyclist"}

KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Person", "Cyclist", "Tram", "Misc", "DontCare")

#: KITTI's frame rate (:data:`bevcore.constants.KITTI_FRAME_RATE_HZ`).
FRAME_RATE_HZ = KITTI_FRAME_RATE_HZ

#: Frame indices must be below this: a sequence is held as (T, N, N) grids, so a frame index of
#: 10⁹ would ask for terabytes. 100 000 frames are 2.8 hours at 10 Hz (KITTI's longest sequence
#: has 1 176); frame names have six digits.
MAX_FRAMES = 100_000

#: |x|, |y|, |z| of a box, metres: the grid arithmetic (cells of centimetres, int64 indices) and
#: the Kalman filter stay exact far beyond any sensor's range, but not for 1e300.
MAX_COORDINATE_M = 100_000.0
#: Box sizes (h, w, l), metres: larger is not a vehicle or person.
MAX_BOX_SIZE_M = 1_000.0
#: Rotation part of a pose: ``RᵀR = I`` and ``det R = 1`` within this (ORB-SLAM3 writes 9 decimals).
POSE_ORTHONORMAL_TOL = 1e-3


def read_rows(path: Path, sep: str | None, expected: tuple[int, ...]) -> tuple[list[list[str]], np.ndarray]:
    """Split a text file into rows of fields; blank lines are skipped.

    Args:
        path: the file, read with :func:`bevcore.files.read_text` (a regular file of at most
            1 GiB, ASCII) and split with :func:`~bevcore.files.text_lines`.
        sep: the field separator (``None``: any run of whitespace).
        expected: the field counts a row may have.

    Returns:
        The rows, and their 1-based line numbers, (R,) int64.

    Raises:
        InputFormatError: naming the file and line of a row whose field count is not in ``expected``.
    """
    text = read_text(path, "file", encoding="ascii")
    rows, line_numbers = [], []
    for i, line in text_lines(text, path):
        parts = line.split(sep) if sep else line.split()
        if sep:
            parts = [p.strip() for p in parts]
        if not line.strip():
            continue
        if len(parts) not in expected:
            want = " or ".join(str(e) for e in expected)
            raise InputFormatError(f"expected {want} fields, found {len(parts)}", path, i)
        rows.append(parts)
        line_numbers.append(i)
    return rows, np.asarray(line_numbers, dtype=np.int64)


def numeric_columns(
    path: Path, rows: list[list[str]], lines: np.ndarray, cols: list[int], names: list[str], integer: bool = False
) -> np.ndarray:
    """Columns ``cols`` of ``rows`` as a float64 (K, len(cols)) array, checked finite.

    The fast path converts everything at once; on failure the offending line is located.

    Args:
        path: the file, for messages.
        rows: the rows of :func:`read_rows`; lines: their line numbers, (K,).
        cols: the 0-based columns to convert; names: their names, for messages.
        integer: every value must be a whole number.

    Returns:
        (K, len(cols)) float64.

    Raises:
        InputFormatError: naming the file, line, field and its text for a value that is not a
            (finite, integral where asked) number.
    """
    if not rows:
        return np.zeros((0, len(cols)), dtype=np.float64)
    strings = np.array([[r[c] for c in cols] for r in rows])
    try:
        # numpy's cast of strings drops an exception that a signal handler raises meanwhile (a
        # Ctrl-C or SIGTERM would be lost): the signals are delivered after it
        with deferred_signals():
            values = strings.astype(np.float64)
    except ValueError:
        for k, row in enumerate(strings):
            for j, s in enumerate(row):
                try:
                    float(s)
                except ValueError:
                    raise InputFormatError(
                        f"field {cols[j] + 1} ({names[j]}) is not a number: {str(s)!r}", path, int(lines[k])
                    ) from None
        raise  # pragma: no cover - astype failed but every field parsed
    bad = ~np.isfinite(values)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise InputFormatError(
            f"field {cols[j] + 1} ({names[j]}) must be finite, got {str(strings[k, j])!r}", path, int(lines[k])
        )
    if integer:
        frac = values != np.round(values)
        if frac.any():
            k, j = np.argwhere(frac)[0]
            raise InputFormatError(
                f"field {cols[j] + 1} ({names[j]}) must be an integer, got {str(strings[k, j])!r}", path, int(lines[k])
            )
    return values


def format_values(values: np.ndarray) -> str:
    """Numbers as numbers: ``(1.5, -2, 3)``, not ``(np.float64(1.5), …)``.

    Args:
        values: any array of numbers (flattened), for error messages.

    Returns:
        ``"(v0, v1, …)"``, each value printed with ``{:g}``.
    """
    return "(" + ", ".join(f"{float(v):g}" for v in np.ravel(values)) + ")"
