"""The dataset root: :class:`KittiTracking` finds each sequence's files in either of the two
layouts (docs/kitti.md), and sequence names are normalised to four digits."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bevapps.kitti.calib import Calibration, read_calibration
from bevapps.kitti.objects import KittiObjects, read_detections_ab3dmot, read_labels
from bevapps.kitti.poses import camera_poses_from_imu, oxts_to_imu_poses, read_orbslam_poses, read_oxts
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import read_bytes

__all__ = ["SOURCES", "KittiTracking", "iter_frames", "normalise_sequence"]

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
    """A sequence name as four digits: ``7``, ``"7"`` or ``"0007"`` → ``"0007"``.

    Args:
        seq: the sequence, as an int or a string of digits.

    Returns:
        The name, zero-padded to at least four digits.

    Raises:
        BevappsError: if ``seq`` is not a non-negative integer (a string of digits).
    """
    s = str(seq).strip()
    if not s.isdigit():
        raise BevappsError(f"sequence must be a number like 0004, got {seq!r}")
    return s.zfill(4)


def iter_frames(objects: KittiObjects, num_frames: int) -> Iterator[tuple[int, KittiObjects]]:
    """Every frame of a sequence with its objects, also the frames without any.

    Args:
        objects: the sequence's objects.
        num_frames: the sequence's length.

    Returns:
        An iterator over ``(frame, objects of that frame)`` for ``frame`` = 0 … num_frames−1.
    """
    yield from enumerate(objects.split_by_frame(num_frames))
