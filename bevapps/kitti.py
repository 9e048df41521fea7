"""KITTI tracking I/O: labels, tracker results, AB3DMOT detections, calibration, ego poses.

Everything is read into typed, vectorised containers (one numpy array per field) and every
reader raises :class:`~layout.errors.InputFormatError` naming the file, the 1-based line and
what was expected. Writers go through a temporary file and a rename, so an interrupted run
never leaves a half-written file behind.

Two dataset layouts are understood (see :class:`KittiTracking`):

* the one of ``shared/data/kitti_tracking``: ``label_02/``, ``calib/``,
  ``detections/<name>/``, ``ego_pose_orbslam3/`` (and optionally ``image_02/NNNN/``,
  ``oxts/``);
* the official download: ``training/label_02``, ``training/calib``, ``training/oxts``,
  ``training/image_02/NNNN/`` (``testing/`` likewise, via ``split=``).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from bevapps.fsutil import atomic_write_text as _atomic_write_text
from bevapps.fsutil import read_bytes, read_text, text_lines
from layout.errors import BevappsError, InputFormatError

__all__ = [
    "AB3DMOT_TYPES",
    "Calibration",
    "KittiObjects",
    "KittiTracking",
    "atomic_write_text",
    "camera_poses_from_imu",
    "oxts_to_imu_poses",
    "read_calibration",
    "read_detections_ab3dmot",
    "read_labels",
    "read_orbslam_poses",
    "read_oxts",
    "write_results",
]

#: AB3DMOT's integer class codes in its detection files.
AB3DMOT_TYPES = {1: "Pedestrian", 2: "Car", 3: "Cyclist"}

KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Person", "Cyclist", "Tram", "Misc", "DontCare")

FRAME_RATE_HZ = 10.0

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


# ---------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ASCII ``text`` to ``path`` through a temporary file in the same folder and a rename
    (:func:`bevapps.fsutil.atomic_write_text`)."""
    return _atomic_write_text(path, text, encoding="ascii")


def _read_rows(path: Path, sep: str | None, expected: tuple[int, ...]) -> tuple[list[list[str]], np.ndarray]:
    """Split a text file into rows of fields; blank lines are skipped.

    Returns the rows and their 1-based line numbers. Raises on a row whose field count is
    not in ``expected``. The file is read with :func:`bevapps.fsutil.read_text` (a regular
    file of at most 1 GiB, ASCII) and split with :func:`~bevapps.fsutil.text_lines`.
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


def _numeric(
    path: Path, rows: list[list[str]], lines: np.ndarray, cols: list[int], names: list[str], integer: bool = False
) -> np.ndarray:
    """Columns ``cols`` of ``rows`` as a float64 (K, len(cols)) array, checked finite.

    The fast path converts everything at once; on failure the offending line is located.
    """
    if not rows:
        return np.zeros((0, len(cols)), dtype=np.float64)
    strings = np.array([[r[c] for c in cols] for r in rows])
    try:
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


# ---------------------------------------------------------------------------------------
# objects: labels, results, detections
# ---------------------------------------------------------------------------------------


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
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.shape != shape:
                got = getattr(value, "shape", type(value).__name__)
                raise BevappsError(f"KittiObjects.{name} must have shape {shape}, got {got}")
        for name in ("frame", "track_id", "occluded"):
            if not np.issubdtype(getattr(self, name).dtype, np.integer):
                raise BevappsError(f"KittiObjects.{name} must hold integers, got dtype {getattr(self, name).dtype}")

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
        return self[np.isin(self.type, list(types))]

    def at_frame(self, frame: int) -> "KittiObjects":
        return self[self.frame == frame]

    def split_by_frame(self, num_frames: int) -> list["KittiObjects"]:
        """One ``KittiObjects`` per frame ``0 … num_frames−1`` (empty where a frame has none)."""
        order = np.argsort(self.frame, kind="stable")
        sorted_objs = self[order]
        bounds = np.searchsorted(sorted_objs.frame, np.arange(num_frames + 1))
        return [sorted_objs[bounds[i] : bounds[i + 1]] for i in range(num_frames)]


_LABEL_NAMES = [
    "frame", "track_id", "type", "truncated", "occluded", "alpha",
    "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z", "rotation_y", "score",
]  # fmt: skip


def _fmt(values: np.ndarray) -> str:
    """Numbers as numbers: ``(1.5, -2, 3)``, not ``(np.float64(1.5), …)``."""
    return "(" + ", ".join(f"{float(v):g}" for v in np.ravel(values)) + ")"


def _check_sizes(path: Path, lines: np.ndarray, objs_type: np.ndarray, size_hwl: np.ndarray) -> None:
    """Negative box sizes are an error, except the −1000 placeholders of DontCare; so are sizes
    past :data:`MAX_BOX_SIZE_M`."""
    real = objs_type != "DontCare"
    bad = (size_hwl < 0).any(axis=1) & real
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"box size (h, w, l) must be non-negative, got {_fmt(size_hwl[k])}", path, int(lines[k]))
    bad = (size_hwl > MAX_BOX_SIZE_M).any(axis=1) & real
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"box size (h, w, l) {_fmt(size_hwl[k])} is larger than {MAX_BOX_SIZE_M:g} m",
                               path, int(lines[k]))


def _check_locations(path: Path, lines: np.ndarray, objs_type: np.ndarray, xyz: np.ndarray) -> None:
    """Box positions must lie within :data:`MAX_COORDINATE_M` of the camera."""
    bad = (np.abs(xyz) > MAX_COORDINATE_M).any(axis=1) & (objs_type != "DontCare")
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"box location (x, y, z) {_fmt(xyz[k])} is more than {MAX_COORDINATE_M:g} m from "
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

    Frames without objects have no lines; empty files are valid. Frames must lie in
    ``0 … num_frames−1`` when the sequence length is known (``length_source`` says where it
    came from, for the message), and below :data:`MAX_FRAMES` in any case; a track id may
    appear once per frame (``-1``, DontCare and untracked, excepted).
    """
    path = Path(path)
    rows, lines = _read_rows(path, None, (17, 18))
    if not rows:
        return KittiObjects.empty()
    n_fields = {len(r) for r in rows}
    if len(n_fields) > 1:
        k = int(np.argmax([len(r) != len(rows[0]) for r in rows]))
        raise InputFormatError(
            f"mixed field counts: line {lines[0]} has {len(rows[0])}, this one {len(rows[k])}", path, int(lines[k])
        )
    ints = _numeric(path, rows, lines, [0, 1, 4], ["frame", "track_id", "occluded"], integer=True)
    num_cols = list(range(5, len(rows[0]))) + [3]
    nums = _numeric(path, rows, lines, num_cols, [_LABEL_NAMES[c] for c in num_cols])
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
    """KITTI tracking result lines (18 fields; score written as 1 where unknown)."""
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

    Lines are sorted by frame then track id; the file is replaced atomically.
    """
    return atomic_write_text(path, format_results(objects))


def read_detections_ab3dmot(path: str | os.PathLike, num_frames: int | None = None,
                            length_source: str | None = None) -> KittiObjects:
    """Read AB3DMOT-format 3D detections.

    Comma-separated, 15 fields: ``frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,rotation_y,alpha``
    with ``type`` 1 = Pedestrian, 2 = Car, 3 = Cyclist. ``track_id`` is −1. Frames are checked
    as in :func:`read_labels`.
    """
    path = Path(path)
    rows, lines = _read_rows(path, ",", (15,))
    if not rows:
        return KittiObjects.empty()
    names = ["frame", "type", "x1", "y1", "x2", "y2", "score", "h", "w", "l", "x", "y", "z", "rotation_y", "alpha"]
    ints = _numeric(path, rows, lines, [0, 1], names[:2], integer=True)
    nums = _numeric(path, rows, lines, list(range(2, 15)), names[2:])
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


# ---------------------------------------------------------------------------------------
# calibration
# ---------------------------------------------------------------------------------------

# canonical name → (accepted spellings, number of values)
_CALIB_KEYS = {
    "P0": (("P0",), 12),
    "P1": (("P1",), 12),
    "P2": (("P2",), 12),
    "P3": (("P3",), 12),
    "R0_rect": (("R0_rect", "R_rect"), 9),
    "Tr_velo_to_cam": (("Tr_velo_to_cam", "Tr_velo_cam"), 12),
    "Tr_imu_to_velo": (("Tr_imu_to_velo", "Tr_imu_velo"), 12),
}


def _to_homogeneous(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


@dataclass(frozen=True, eq=False)
class Calibration:
    """KITTI calibration of one sequence.

    P0…P3: (3, 4) rectified projection matrices (P2 = left colour camera, ``image_02``);
    R0_rect: (3, 3); Tr_velo_to_cam, Tr_imu_to_velo: (3, 4) rigid transforms.
    """

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray

    @property
    def rect_T_imu(self) -> np.ndarray:
        """(4, 4) transform from the IMU frame to the rectified reference camera frame."""
        return _to_homogeneous(self.R0_rect) @ _to_homogeneous(self.Tr_velo_to_cam) @ _to_homogeneous(self.Tr_imu_to_velo)

    @property
    def rect_T_velo(self) -> np.ndarray:
        """(4, 4) transform from Velodyne to the rectified reference camera frame."""
        return _to_homogeneous(self.R0_rect) @ _to_homogeneous(self.Tr_velo_to_cam)

    def project_to_image(self, xyz_m: np.ndarray, camera: int = 2) -> np.ndarray:
        """Pixel coordinates of rectified-camera points: (..., 3) → (..., 2) via ``P{camera}``."""
        P = getattr(self, f"P{camera}")
        xyz = np.asarray(xyz_m, dtype=np.float64)
        h = xyz @ P[:, :3].T + P[:, 3]
        return h[..., :2] / h[..., 2:3]


def read_calibration(path: str | os.PathLike) -> Calibration:
    """Read a KITTI calibration file, accepting both key spellings.

    ``R0_rect:``/``R_rect``, ``Tr_velo_to_cam:``/``Tr_velo_cam``, ``Tr_imu_to_velo:``/
    ``Tr_imu_velo`` (with or without the colon).
    """
    path = Path(path)
    text = read_text(path, "calibration file", encoding="ascii")
    alias = {spelling: canon for canon, (spellings, _) in _CALIB_KEYS.items() for spelling in spellings}
    found: dict[str, np.ndarray] = {}
    keys_seen = []
    for i, line in text_lines(text, path):
        parts = line.split()
        if not parts:
            continue
        key = parts[0].rstrip(":")
        keys_seen.append(key)
        if key not in alias:
            continue  # other keys (e.g. S_02, K_02 of the raw calibration) are not needed
        canon = alias[key]
        n = _CALIB_KEYS[canon][1]
        if len(parts) - 1 != n:
            raise InputFormatError(f"{key} must have {n} values, found {len(parts) - 1}", path, i)
        try:
            values = np.array(parts[1:], dtype=np.float64)
        except ValueError:
            bad = next(p for p in parts[1:] if not _is_float(p))
            raise InputFormatError(f"{key}: value {bad!r} is not a number", path, i) from None
        if not np.isfinite(values).all():
            raise InputFormatError(f"{key}: values must be finite", path, i)
        found[canon] = values.reshape(3, 3) if n == 9 else values.reshape(3, 4)
    missing = [k for k in _CALIB_KEYS if k not in found]
    if missing:
        spellings = ", ".join("/".join(_CALIB_KEYS[k][0]) for k in missing)
        raise InputFormatError(f"missing calibration keys {spellings}; keys found: {', '.join(keys_seen) or 'none'}", path)
    return Calibration(**found)


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------------------------
# ego poses
# ---------------------------------------------------------------------------------------


def read_orbslam_poses(path: str | os.PathLike) -> np.ndarray:
    """Read poses in the KITTI odometry format (12 values a line, row-major ``[R | t]``).

    Returns (T, 4, 4) ``frame0_T_cam``: the camera pose at frame k in the camera frame of
    frame 0 (``p_frame0 = T[k] @ p_framek``).
    """
    path = Path(path)
    rows, lines = _read_rows(path, None, (12,))
    if not rows:
        raise InputFormatError("pose file has no poses", path)
    values = _numeric(path, rows, lines, list(range(12)), [f"T[{i // 4},{i % 4}]" for i in range(12)])
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = values.reshape(-1, 3, 4)
    check_rigid(poses, path, lines)
    return poses


def check_rigid(poses: np.ndarray, path: str | os.PathLike | None = None, lines: np.ndarray | None = None,
                tol: float = POSE_ORTHONORMAL_TOL) -> None:
    """(T, 4, 4) poses must be rigid: rotation orthonormal with determinant +1 within ``tol``
    and a finite translation within :data:`MAX_COORDINATE_M`; the first bad one is named
    (its line in ``path`` when ``lines`` are given)."""
    R = poses[:, :3, :3]
    err = np.abs(np.einsum("tji,tjk->tik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = ~(err <= tol) | ~(np.abs(det - 1.0) <= tol) | ~(np.abs(poses[:, :3, 3]) <= MAX_COORDINATE_M).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        if not (err[k] <= tol and abs(det[k] - 1.0) <= tol):
            what = (f"rotation is not orthonormal (|RᵀR − I| up to {err[k]:.3g}, det {det[k]:.6g}; "
                    f"tolerance {tol:g}): not a rigid pose")
        else:
            what = f"translation {_fmt(poses[k, :3, 3])} is more than {MAX_COORDINATE_M:g} m from the first frame"
        if lines is not None:
            raise InputFormatError(what, path, int(lines[k]))
        raise InputFormatError(f"pose {k}: {what}", path)


OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az",
    "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy",
    "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip

EARTH_RADIUS_M = 6378137.0


def read_oxts(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI OXTS file: one line a frame, 30 fields → (T, 30) float64."""
    path = Path(path)
    rows, lines = _read_rows(path, None, (30,))
    if not rows:
        raise InputFormatError("OXTS file has no lines", path)
    values = _numeric(path, rows, lines, list(range(30)), list(OXTS_FIELDS))
    bad = (np.abs(values[:, 0]) > 90) | (np.abs(values[:, 1]) > 180) | (np.abs(values[:, 2]) > MAX_COORDINATE_M)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"latitude/longitude/altitude {_fmt(values[k, :3])} out of range", path, int(lines[k]))
    return values


def oxts_to_imu_poses(oxts: np.ndarray) -> np.ndarray:
    """IMU poses from OXTS packets, as the KITTI devkit's ``convertOxtsToPose`` computes them.

    Mercator projection with the scale of the first latitude, rotation
    ``Rz(yaw) · Ry(pitch) · Rx(roll)``, all poses expressed relative to the first.
    oxts: (T, ≥6) → (T, 4, 4) ``imu0_T_imu`` (IMU frame: x forward, y left, z up).
    """
    oxts = np.asarray(oxts, dtype=np.float64)
    lat, lon, alt, roll, pitch, yaw = (oxts[:, i] for i in range(6))
    scale = math.cos(math.radians(lat[0]))
    tx = scale * EARTH_RADIUS_M * np.radians(lon)
    ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    tz = alt

    def rot(axis: int, angle: np.ndarray) -> np.ndarray:
        c, s = np.cos(angle), np.sin(angle)
        m = np.tile(np.eye(3), (len(angle), 1, 1))
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        m[:, i, i], m[:, j, j] = c, c
        if axis == 1:  # rotation about y
            m[:, i, j], m[:, j, i] = s, -s
        else:
            m[:, i, j], m[:, j, i] = -s, s
        return m

    R = rot(2, yaw) @ rot(1, pitch) @ rot(0, roll)
    poses = np.tile(np.eye(4), (len(oxts), 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = np.stack([tx, ty, tz], axis=1)
    return np.linalg.inv(poses[0]) @ poses


def camera_poses_from_imu(imu0_T_imu: np.ndarray, calib: Calibration) -> np.ndarray:
    """Turn IMU poses into rectified-camera poses: (T, 4, 4) ``frame0_T_cam``.

    The same convention as :func:`read_orbslam_poses`, so either source can drive
    ego-motion compensation.
    """
    cam_T_imu = calib.rect_T_imu
    return cam_T_imu @ imu0_T_imu @ np.linalg.inv(cam_T_imu)


# ---------------------------------------------------------------------------------------
# dataset root
# ---------------------------------------------------------------------------------------

SOURCES = ("labels", "detections")


@dataclass(frozen=True)
class KittiTracking:
    """A KITTI tracking dataset root, in the shared layout or the official one.

    Args:
        root: the folder holding ``label_02/``, ``calib/`` … or ``training/``.
        split: ``"training"`` or ``"testing"``, used for the official layout only.
        detections: name of the folder under ``detections/`` to read.
    """

    root: Path
    split: str = "training"
    detections: str = "pointrcnn_Car"

    def __post_init__(self) -> None:
        root = Path(self.root)
        object.__setattr__(self, "root", root)
        if not root.is_dir():
            raise InputFormatError("KITTI root is not a folder", root)
        if self.split not in ("training", "testing"):
            raise BevappsError(f"split must be 'training' or 'testing', got {self.split!r}")
        if not (self.base / "calib").is_dir():
            raise InputFormatError(
                "not a KITTI tracking root: expected calib/ (with label_02/ …) or training/calib/ inside", root
            )

    @property
    def official_layout(self) -> bool:
        return (self.root / self.split / "calib").is_dir()

    @property
    def base(self) -> Path:
        """The folder that directly holds ``calib/``, ``label_02/`` …"""
        return self.root / self.split if (self.root / self.split / "calib").is_dir() else self.root

    def sequences(self) -> list[str]:
        """Sequence names (``"0000"`` …) that have a calibration file."""
        return sorted(p.stem for p in (self.base / "calib").glob("*.txt"))

    def _require(self, seq: str) -> str:
        seq = normalise_sequence(seq)
        if seq not in self.sequences():
            raise InputFormatError(
                f"sequence {seq} not found; available: {', '.join(self.sequences()) or 'none'}", self.base / "calib"
            )
        return seq

    def label_path(self, seq: str) -> Path:
        return self.base / "label_02" / f"{normalise_sequence(seq)}.txt"

    def calib_path(self, seq: str) -> Path:
        return self.base / "calib" / f"{normalise_sequence(seq)}.txt"

    def detections_path(self, seq: str) -> Path:
        return self.base / "detections" / self.detections / f"{normalise_sequence(seq)}.txt"

    def pose_path(self, seq: str) -> Path:
        return self.base / "ego_pose_orbslam3" / f"{normalise_sequence(seq)}.txt"

    def oxts_path(self, seq: str) -> Path:
        return self.base / "oxts" / f"{normalise_sequence(seq)}.txt"

    def image_dir(self, seq: str) -> Path:
        return self.base / "image_02" / normalise_sequence(seq)

    def image_paths(self, seq: str) -> list[Path]:
        d = self.image_dir(seq)
        return sorted(d.glob("*.png")) if d.is_dir() else []

    def labels(self, seq: str) -> KittiObjects:
        """The sequence's ground truth; frames outside its length (when known) are errors."""
        seq = self._require(seq)
        return read_labels(self.label_path(seq), *self.known_length(seq))

    def detections_of(self, seq: str) -> KittiObjects:
        """The sequence's detections; frames outside its length (when known) are errors."""
        seq = self._require(seq)
        return read_detections_ab3dmot(self.detections_path(seq), *self.known_length(seq))

    def objects(self, seq: str, source: str) -> KittiObjects:
        """Objects of ``source`` (``"labels"`` or ``"detections"``)."""
        if source == "labels":
            return self.labels(seq)
        if source == "detections":
            return self.detections_of(seq)
        raise BevappsError(f"unknown source {source!r}; valid sources: {', '.join(SOURCES)}")

    def calibration(self, seq: str) -> Calibration:
        return read_calibration(self.calib_path(self._require(seq)))

    def poses(self, seq: str) -> np.ndarray | None:
        """(T, 4, 4) ``frame0_T_cam`` from ORB-SLAM3 poses or OXTS; ``None`` if neither exists."""
        seq = self._require(seq)
        if os.path.lexists(self.pose_path(seq)):  # a folder, FIFO or dangling link there is an error
            return read_orbslam_poses(self.pose_path(seq))
        if os.path.lexists(self.oxts_path(seq)):
            return camera_poses_from_imu(oxts_to_imu_poses(read_oxts(self.oxts_path(seq))), self.calibration(seq))
        return None

    def known_length(self, seq: str) -> tuple[int | None, str | None]:
        """``(frames, where that number comes from)`` from the images, OXTS or poses, or
        ``(None, None)`` when the root has none of them for ``seq``. Every command takes a
        sequence's length from here (through :meth:`num_frames`)."""
        seq = self._require(seq)
        images = self.image_paths(seq)
        if images:
            return len(images), f"the {len(images)} images in {self.image_dir(seq)}"
        for path in (self.oxts_path(seq), self.pose_path(seq)):
            if os.path.lexists(path):
                n = sum(1 for line in read_bytes(path, "file").split(b"\n") if line.strip())
                return n, f"{path} ({n} lines)"
        return None, None

    def num_frames(self, seq: str) -> int:
        """Sequence length from images, OXTS or poses (label files skip empty frames).

        Falls back to the last labelled frame + 1, with a warning, when none is present.
        """
        return self.length(seq, stacklevel=3)[0]

    def length(self, seq: str, stacklevel: int = 2) -> tuple[int, str]:
        """``(frames, where that number comes from)``: :meth:`known_length`, else the last
        labelled frame + 1 (with a warning)."""
        seq = self._require(seq)
        n, source = self.known_length(seq)
        if n is not None:
            return n, source
        path = self.label_path(seq)
        if os.path.lexists(path):
            labels = read_labels(path)
            warnings.warn(
                f"sequence {seq}: no images, OXTS or poses under {self.base}; the length is taken from "
                "the last labelled frame, which misses trailing empty frames",
                stacklevel=stacklevel,
            )
            return (int(labels.frame.max()) + 1 if len(labels) else 0), f"the last labelled frame in {path}"
        raise InputFormatError(f"sequence {seq}: cannot tell its length (no images, OXTS, poses or labels)", self.base)


def normalise_sequence(seq: str | int) -> str:
    """``7``, ``"7"`` or ``"0007"`` → ``"0007"``."""
    s = str(seq).strip()
    if not s.isdigit():
        raise BevappsError(f"sequence must be a number like 0004, got {seq!r}")
    return s.zfill(4)


def iter_frames(objects: KittiObjects, num_frames: int) -> Iterator[tuple[int, KittiObjects]]:
    """``(frame, objects of that frame)`` for every frame ``0 … num_frames−1``."""
    yield from enumerate(objects.split_by_frame(num_frames))
