"""KITTI tracking objects: the :class:`KittiObjects` container, label and AB3DMOT detection
readers, and the tracker-results writer. Formats: docs/kitti.md."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from bevapps.kitti.parsing import (
    AB3DMOT_TYPES,
    FRAME_RATE_HZ,
    KITTI_TYPES,
    MAX_BOX_SIZE_M,
    MAX_COORDINATE_M,
    MAX_FRAMES,
    format_values,
    numeric_columns,
    read_rows,
)
from bevcore.checks import check_dtype_kind, check_shape
from bevcore.errors import InputFormatError
from bevcore.files import atomic_write_text

__all__ = ["KittiObjects", "format_results", "read_detections_ab3dmot", "read_labels", "write_results"]


@dataclass(frozen=True, eq=False)
class KittiObjects:
    """Objects of a sequence in the KITTI tracking format, one array per field (length K).

    frame: (K,) int64; track_id: (K,) int64 (−1 for DontCare and for untracked
    detections); type: (K,) str; truncated: (K,) float64; occluded: (K,) int64;
    alpha_rad: (K,); bbox_xyxy_px: (K, 4) left, top, right, bottom in ``image_02``;
    size_hwl_m: (K, 3) height, width, length; location_xyz_m: (K, 3) bottom centre in the
    rectified camera frame; rotation_y_rad: (K,); score: (K,) float64, NaN where the
    source has no score (ground truth).
    """

    frame: np.ndarray
    track_id: np.ndarray
    type: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha_rad: np.ndarray
    bbox_xyxy_px: np.ndarray
    size_hwl_m: np.ndarray
    location_xyz_m: np.ndarray
    rotation_y_rad: np.ndarray
    score: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.frame)
        expect = {
            "frame": (k,),
            "track_id": (k,),
            "type": (k,),
            "truncated": (k,),
            "occluded": (k,),
            "alpha_rad": (k,),
            "bbox_xyxy_px": (k, 4),
            "size_hwl_m": (k, 3),
            "location_xyz_m": (k, 3),
            "rotation_y_rad": (k,),
            "score": (k,),
        }
        for name, shape in expect.items():
            check_shape(f"KittiObjects.{name}", getattr(self, name), shape)
        for name in ("frame", "track_id", "occluded"):
            check_dtype_kind(f"KittiObjects.{name}", getattr(self, name), np.integer, "integers")

    def __len__(self) -> int:
        return len(self.frame)

    def __getitem__(self, index: np.ndarray | slice) -> "KittiObjects":
        """Select objects by a boolean mask, an index array or a slice."""
        return KittiObjects(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @classmethod
    def empty(cls) -> "KittiObjects":
        return cls(
            frame=np.zeros(0, np.int64),
            track_id=np.zeros(0, np.int64),
            type=np.zeros(0, "<U14"),
            truncated=np.zeros(0),
            occluded=np.zeros(0, np.int64),
            alpha_rad=np.zeros(0),
            bbox_xyxy_px=np.zeros((0, 4)),
            size_hwl_m=np.zeros((0, 3)),
            location_xyz_m=np.zeros((0, 3)),
            rotation_y_rad=np.zeros(0),
            score=np.zeros(0),
        )

    @classmethod
    def concatenate(cls, parts: list["KittiObjects"]) -> "KittiObjects":
        """All objects of ``parts``, in order, as one :class:`KittiObjects`.

        Args:
            parts: the batches to join (field by field).

        Returns:
            Their concatenation; :meth:`empty` when ``parts`` is empty.
        """
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    @property
    def centre_xz_m(self) -> np.ndarray:
        """(K, 2) ground-plane position ``(x, z)``, metres."""
        return self.location_xyz_m[:, [0, 2]]

    @property
    def size_lw_m(self) -> np.ndarray:
        """(K, 2) footprint length and width, metres."""
        return self.size_hwl_m[:, [2, 1]]

    @property
    def has_score(self) -> bool:
        return bool(len(self)) and not np.isnan(self.score).all()

    def of_types(self, types: tuple[str, ...] | list[str]) -> "KittiObjects":
        """The objects whose ``type`` is one of ``types``, in their order.

        Args:
            types: KITTI type names (``"Car"``, ``"Van"`` …), matched exactly.

        Returns:
            The selected objects (possibly none).
        """
        return self[np.isin(self.type, list(types))]

    def at_frame(self, frame: int) -> "KittiObjects":
        """The objects of one frame, in their order.

        Args:
            frame: the frame index (0-based).

        Returns:
            The objects with ``self.frame == frame`` (possibly none).
        """
        return self[self.frame == frame]

    def split_by_frame(self, num_frames: int) -> list["KittiObjects"]:
        """One ``KittiObjects`` per frame ``0 … num_frames−1`` (empty where a frame has none).

        Objects keep their order within a frame (stable sort); objects with a frame outside
        ``0 … num_frames−1`` are in no part.

        Args:
            num_frames: the sequence's length.

        Returns:
            A list of ``num_frames`` batches, item t the objects of frame t.
        """
        order = np.argsort(self.frame, kind="stable")
        sorted_objs = self[order]
        bounds = np.searchsorted(sorted_objs.frame, np.arange(num_frames + 1))
        return [sorted_objs[bounds[i] : bounds[i + 1]] for i in range(num_frames)]


_LABEL_NAMES = [
    "frame", "track_id", "type", "truncated", "occluded", "alpha",
    "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z", "rotation_y", "score",
]  # fmt: skip


def _check_sizes(path: Path, lines: np.ndarray, objs_type: np.ndarray, size_hwl: np.ndarray) -> None:
    """Negative box sizes are an error, except the −1000 placeholders of DontCare; so are sizes
    past :data:`MAX_BOX_SIZE_M`."""
    real = objs_type != "DontCare"
    bad = (size_hwl < 0).any(axis=1) & real
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"box size (h, w, l) must be non-negative, got {format_values(size_hwl[k])}", path, int(lines[k]))
    bad = (size_hwl > MAX_BOX_SIZE_M).any(axis=1) & real
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"box size (h, w, l) {format_values(size_hwl[k])} is larger than {MAX_BOX_SIZE_M:g} m",
                               path, int(lines[k]))


def _check_locations(path: Path, lines: np.ndarray, objs_type: np.ndarray, xyz: np.ndarray) -> None:
    """Box positions must lie within :data:`MAX_COORDINATE_M` of the camera."""
    bad = (np.abs(xyz) > MAX_COORDINATE_M).any(axis=1) & (objs_type != "DontCare")
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"box location (x, y, z) {format_values(xyz[k])} is more than {MAX_COORDINATE_M:g} m from "
                               "the camera", path, int(lines[k]))


def _frames(path: Path, rows: list[list[str]], lines: np.ndarray, values: np.ndarray, num_frames: int | None,
            length_source: str | None) -> np.ndarray:
    """The frame column (already checked integral) as int64: in ``0 … num_frames−1`` when the
    length is known, below :data:`MAX_FRAMES` always; the message quotes the field's text."""
    limit = MAX_FRAMES if num_frames is None else min(int(num_frames), MAX_FRAMES)
    bad = (values < 0) | (values >= limit)
    if bad.any():
        k = int(np.argmax(bad))
        text, v = rows[k][0], values[k]
        if v < 0:
            why = "must be >= 0"
        elif num_frames is not None and v >= num_frames and num_frames <= MAX_FRAMES:
            src = f" (the length comes from {length_source})" if length_source else ""
            why = f"is beyond the sequence's last frame {int(num_frames) - 1}{src}"
        else:
            why = f"is too large: at most {MAX_FRAMES} frames ({MAX_FRAMES / FRAME_RATE_HZ / 3600:.1f} h at 10 Hz)"
        raise InputFormatError(f"frame {text!r} {why}", path, int(lines[k]))
    return values.astype(np.int64)


def _check_unique_ids(path: Path, lines: np.ndarray, frame: np.ndarray, track_id: np.ndarray) -> None:
    """A track id (>= 0) at most once per frame."""
    ok = track_id >= 0
    if ok.sum() < 2:
        return
    idx = np.flatnonzero(ok)
    order = idx[np.lexsort((track_id[idx], frame[idx]))]
    same = (frame[order][1:] == frame[order][:-1]) & (track_id[order][1:] == track_id[order][:-1])
    if same.any():
        j = int(np.argmax(same))
        a, b = sorted((int(lines[order[j]]), int(lines[order[j + 1]])))
        raise InputFormatError(f"track id {int(track_id[order[j]])} appears twice in frame {int(frame[order[j]])} "
                               f"(lines {a} and {b})", path, b)


def read_labels(path: str | os.PathLike, num_frames: int | None = None, length_source: str | None = None
                ) -> KittiObjects:
    """Read a KITTI tracking label file (17 fields) or tracker results (18 fields, with score).

    Frames without objects have no lines; empty files are valid. A track id may appear once per
    frame (``-1``, DontCare and untracked, excepted).

    Args:
        path: the label or results file (ASCII, whitespace-separated).
        num_frames: the sequence's length when known: frames must lie in ``0 … num_frames−1``
            (and below :data:`MAX_FRAMES` in any case).
        length_source: where ``num_frames`` came from, for the message.

    Returns:
        The objects, in file order; ``score`` NaN for 17-field lines.

    Raises:
        InputFormatError: naming the file and 1-based line of a wrong field count, a field that
            is not a (finite, integral where required) number, an out-of-range frame, size or
            location, or a repeated track id.
    """
    path = Path(path)
    rows, lines = read_rows(path, None, (17, 18))
    if not rows:
        return KittiObjects.empty()
    n_fields = {len(r) for r in rows}
    if len(n_fields) > 1:
        k = int(np.argmax([len(r) != len(rows[0]) for r in rows]))
        raise InputFormatError(
            f"mixed field counts: line {lines[0]} has {len(rows[0])}, this one {len(rows[k])}", path, int(lines[k])
        )
    ints = numeric_columns(path, rows, lines, [0, 1, 4], ["frame", "track_id", "occluded"], integer=True)
    num_cols = list(range(5, len(rows[0]))) + [3]
    nums = numeric_columns(path, rows, lines, num_cols, [_LABEL_NAMES[c] for c in num_cols])
    frame = _frames(path, rows, lines, ints[:, 0], num_frames, length_source)
    types = np.array([r[2] for r in rows])
    unknown = ~np.isin(types, KITTI_TYPES)
    if unknown.any():
        k = int(np.argmax(unknown))
        raise InputFormatError(
            f"unknown object type {str(types[k])!r}; expected one of {', '.join(KITTI_TYPES)}", path, int(lines[k])
        )
    size_hwl = nums[:, 5:8]
    _check_sizes(path, lines, types, size_hwl)
    _check_locations(path, lines, types, nums[:, 8:11])
    track_id = ints[:, 1].astype(np.int64)
    _check_unique_ids(path, lines, frame, track_id)
    score = nums[:, 12] if len(rows[0]) == 18 else np.full(len(rows), np.nan)
    return KittiObjects(
        frame=frame,
        track_id=track_id,
        type=types,
        truncated=nums[:, -1],
        occluded=ints[:, 2].astype(np.int64),
        alpha_rad=nums[:, 0],
        bbox_xyxy_px=nums[:, 1:5],
        size_hwl_m=size_hwl,
        location_xyz_m=nums[:, 8:11],
        rotation_y_rad=nums[:, 11],
        score=score,
    )


def format_results(objects: KittiObjects) -> str:
    """KITTI tracking result lines (18 fields; score written as 1 where unknown).

    Args:
        objects: the tracker's output (sizes in metres, angles in radians).

    Returns:
        The text, one line per object, sorted by frame then track id.
    """
    order = np.lexsort((objects.track_id, objects.frame))
    o = objects[order]
    score = np.where(np.isnan(o.score), 1.0, o.score)
    out = []
    for i in range(len(o)):
        out.append(
            "%d %d %s %d %d %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f\n"
            % (
                o.frame[i], o.track_id[i], o.type[i], round(o.truncated[i]), o.occluded[i], o.alpha_rad[i],
                *o.bbox_xyxy_px[i], *o.size_hwl_m[i], *o.location_xyz_m[i], o.rotation_y_rad[i], score[i],
            )
        )  # fmt: skip
    return "".join(out)


def write_results(path: str | os.PathLike, objects: KittiObjects) -> Path:
    """Write tracker results in the KITTI tracking format the official devkit reads.

    Args:
        path: the output file, replaced atomically (temporary file + rename).
        objects: the tracker's output.

    Returns:
        ``path`` as a Path.

    Raises:
        BevappsError: if ``path`` is a folder, a link or a special file, or cannot be written.
    """
    return atomic_write_text(path, format_results(objects), encoding="ascii")


def read_detections_ab3dmot(path: str | os.PathLike, num_frames: int | None = None,
                            length_source: str | None = None) -> KittiObjects:
    """Read AB3DMOT-format 3D detections.

    Comma-separated, 15 fields: ``frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,rotation_y,alpha``
    with ``type`` 1 = Pedestrian, 2 = Car, 3 = Cyclist.

    Args:
        path: the detection file.
        num_frames, length_source: as for :func:`read_labels`.

    Returns:
        The detections; ``track_id`` −1.

    Raises:
        InputFormatError: as :func:`read_labels`, or for an unknown type code.
    """
    path = Path(path)
    rows, lines = read_rows(path, ",", (15,))
    if not rows:
        return KittiObjects.empty()
    names = ["frame", "type", "x1", "y1", "x2", "y2", "score", "h", "w", "l", "x", "y", "z", "rotation_y", "alpha"]
    ints = numeric_columns(path, rows, lines, [0, 1], names[:2], integer=True)
    nums = numeric_columns(path, rows, lines, list(range(2, 15)), names[2:])
    codes = ints[:, 1].astype(np.int64)
    unknown = ~np.isin(codes, list(AB3DMOT_TYPES))
    if unknown.any():
        k = int(np.argmax(unknown))
        raise InputFormatError(
            f"unknown AB3DMOT type code {codes[k]}; expected one of {AB3DMOT_TYPES}", path, int(lines[k])
        )
    frame = _frames(path, rows, lines, ints[:, 0], num_frames, length_source)
    types = np.array([AB3DMOT_TYPES[c] for c in codes])
    size_hwl = nums[:, 5:8]
    _check_sizes(path, lines, types, size_hwl)
    _check_locations(path, lines, types, nums[:, 8:11])
    k = len(rows)
    return KittiObjects(
        frame=frame,
        track_id=np.full(k, -1, np.int64),
        type=types,
        truncated=np.zeros(k),
        occluded=np.zeros(k, np.int64),
        alpha_rad=nums[:, 12],
        bbox_xyxy_px=nums[:, 0:4],
        size_hwl_m=size_hwl,
        location_xyz_m=nums[:, 8:11],
        rotation_y_rad=nums[:, 11],
        score=nums[:, 4],
    )
