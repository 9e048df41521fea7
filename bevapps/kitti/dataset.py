"""The dataset root: :class:`KittiTracking` finds each sequence's files in either of the two
layouts (docs/kitti.md), and sequence names are normalised to four digits."""

from __future__ import annotations

import os
import re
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

__all__ = ["SOURCES", "KittiTracking", "describe_frames", "iter_frames", "normalise_sequence", "sample_root"]

SOURCES = ("labels", "detections")
_IMAGE_NAME = re.compile(r"[0-9]{6}\.png")  # image_02/NNNN/FFFFFF.png, FFFFFF = the frame


@dataclass(frozen=True)
class KittiTracking:
    """A KITTI tracking dataset root, in the shared layout or the official one.

    A :class:`~bevapps.sequence_source.SequenceSource`: what the pipeline reads of a dataset
    (docs/datasets.md); the ``*_path`` and ``image_dir`` methods are its KITTI-specific extras.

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
        """The ground-truth label file, ``<base>/label_02/NNNN.txt``.

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The path (it need not exist).

        Raises:
            BevappsError: ``seq`` is not a sequence number.
        """
        return self.base / "label_02" / f"{normalise_sequence(seq)}.txt"

    def calib_path(self, seq: str) -> Path:
        """The calibration file, ``<base>/calib/NNNN.txt``.

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The path (it need not exist).

        Raises:
            BevappsError: ``seq`` is not a sequence number.
        """
        return self.base / "calib" / f"{normalise_sequence(seq)}.txt"

    def detections_path(self, seq: str) -> Path:
        """The detections file, ``<base>/detections/<detections>/NNNN.txt`` (AB3DMOT format).

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The path (it need not exist).

        Raises:
            BevappsError: ``seq`` is not a sequence number.
        """
        return self.base / "detections" / self.detections / f"{normalise_sequence(seq)}.txt"

    def pose_path(self, seq: str) -> Path:
        """The ORB-SLAM3 ego-pose file, ``<base>/ego_pose_orbslam3/NNNN.txt``.

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The path (it need not exist).

        Raises:
            BevappsError: ``seq`` is not a sequence number.
        """
        return self.base / "ego_pose_orbslam3" / f"{normalise_sequence(seq)}.txt"

    def oxts_path(self, seq: str) -> Path:
        """The OXTS (GPS/IMU) file, ``<base>/oxts/NNNN.txt``.

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The path (it need not exist).

        Raises:
            BevappsError: ``seq`` is not a sequence number.
        """
        return self.base / "oxts" / f"{normalise_sequence(seq)}.txt"

    def image_dir(self, seq: str) -> Path:
        """The folder of the left colour camera's images, ``<base>/image_02/NNNN``.

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The path (it need not exist).

        Raises:
            BevappsError: ``seq`` is not a sequence number.
        """
        return self.base / "image_02" / normalise_sequence(seq)

    def image_frames(self, seq: str) -> dict[int, Path]:
        """The sequence's camera images keyed by frame: ``image_02/NNNN/FFFFFF.png`` is frame ``FFFFFF``.

        Frames are numbered by their file names, never by their position: a missing image is a
        gap in the keys (its frame is unobserved, docs/kitti.md), and every later image keeps its
        number and so its pose. Hidden entries (``.DS_Store`` …) are ignored.

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            ``{frame: path}`` in frame order; empty when :meth:`image_dir` is not a folder.

        Raises:
            InputFormatError: an entry of the folder is not named ``FFFFFF.png`` (six digits), or an
                image's frame is beyond the sequence's OXTS or pose lines (naming the image).
            BevappsError: ``seq`` is not a sequence number.
        """
        d = self.image_dir(seq)
        if not d.is_dir():
            return {}
        frames: dict[int, Path] = {}
        for name in sorted(os.listdir(d)):
            if name.startswith("."):
                continue
            if not _IMAGE_NAME.fullmatch(name):
                raise InputFormatError("not a camera frame: image_02 files are named FFFFFF.png (six digits, "
                                       "the frame number)", d / name)
            frames[int(name[:6])] = d / name
        if frames:
            n, source = self._pose_length(seq)
            last = max(frames)
            if n is not None and last >= n:
                raise InputFormatError(f"frame {last} is beyond the sequence's {n} poses (frames 0…{n - 1} of "
                                       f"{source})", frames[last])
        return frames

    def image_paths(self, seq: str) -> list[Path]:
        """The sequence's camera images in frame order (:meth:`image_frames`, without the numbers).

        Args:
            seq: the sequence (``7``, ``"0007"`` …; normalised to four digits).

        Returns:
            The image paths; empty when :meth:`image_dir` is not a folder.

        Raises:
            InputFormatError, BevappsError: as :meth:`image_frames`.
        """
        return list(self.image_frames(seq).values())

    def _pose_length(self, seq: str) -> tuple[int | None, str | None]:
        """``(non-empty lines, path)`` of the OXTS file, else of the pose file; ``(None, None)`` without."""
        for path in (self.oxts_path(seq), self.pose_path(seq)):
            if os.path.lexists(path):
                return sum(1 for line in read_bytes(path, "file").split(b"\n") if line.strip()), str(path)
        return None, None

    def labels(self, seq: str) -> KittiObjects:
        """The sequence's ground truth; frames outside its length (when known) are errors.

        Args:
            seq: the sequence (``7``, ``"0007"`` …).

        Returns:
            Every labelled object of the sequence, ``DontCare`` included.

        Raises:
            InputFormatError: the sequence has no calibration file, or the label file is missing
                or has a bad line (or a frame past :meth:`known_length`).
            BevappsError: ``seq`` is not a sequence number.
        """
        seq = self._require(seq)
        return read_labels(self.label_path(seq), *self.known_length(seq))

    def detections_of(self, seq: str) -> KittiObjects:
        """The sequence's detections; frames outside its length (when known) are errors.

        Args:
            seq: the sequence (``7``, ``"0007"`` …).

        Returns:
            The detections of ``detections/<detections>/NNNN.txt`` (AB3DMOT format, with scores).

        Raises:
            InputFormatError: the sequence has no calibration file, or the detections file is
                missing or has a bad line (or a frame past :meth:`known_length`).
            BevappsError: ``seq`` is not a sequence number.
        """
        seq = self._require(seq)
        return read_detections_ab3dmot(self.detections_path(seq), *self.known_length(seq))

    def objects(self, seq: str, source: str) -> KittiObjects:
        """Objects of ``source`` (``"labels"`` or ``"detections"``).

        Args:
            seq: the sequence (``7``, ``"0007"`` …).
            source: ``"labels"`` (:meth:`labels`) or ``"detections"`` (:meth:`detections_of`).

        Returns:
            The sequence's objects of that source.

        Raises:
            BevappsError: an unknown ``source``; else as :meth:`labels` / :meth:`detections_of`.
        """
        if source == "labels":
            return self.labels(seq)
        if source == "detections":
            return self.detections_of(seq)
        raise BevappsError(f"unknown source {source!r}; valid sources: {', '.join(SOURCES)}")

    def calibration(self, seq: str) -> Calibration:
        """The sequence's camera calibration.

        Args:
            seq: the sequence (``7``, ``"0007"`` …).

        Returns:
            The :class:`Calibration` read from :meth:`calib_path`.

        Raises:
            InputFormatError: the sequence has no calibration file, or it cannot be parsed.
            BevappsError: ``seq`` is not a sequence number.
        """
        return read_calibration(self.calib_path(self._require(seq)))

    def poses(self, seq: str) -> np.ndarray | None:
        """(T, 4, 4) ``frame0_T_cam`` from ORB-SLAM3 poses or OXTS; ``None`` if neither exists.

        ORB-SLAM3 poses are preferred; OXTS is converted to camera poses with the sequence's
        calibration. Anything at either path (a folder, FIFO or dangling link too) is read, so a
        bad entry is an error rather than skipped.

        Args:
            seq: the sequence (``7``, ``"0007"`` …).

        Returns:
            (T, 4, 4) float64 rigid transforms, translation in metres; or None.

        Raises:
            InputFormatError: the sequence is unknown, or the pose/OXTS file cannot be read.
            BevappsError: ``seq`` is not a sequence number.
        """
        seq = self._require(seq)
        if os.path.lexists(self.pose_path(seq)):  # a folder, FIFO or dangling link there is an error
            return read_orbslam_poses(self.pose_path(seq))
        if os.path.lexists(self.oxts_path(seq)):
            return camera_poses_from_imu(oxts_to_imu_poses(read_oxts(self.oxts_path(seq))), self.calibration(seq))
        return None

    def known_length(self, seq: str) -> tuple[int | None, str | None]:
        """``(frames, where that number comes from)`` from the images, OXTS or poses.

        Every command takes a sequence's length from here (through :meth:`num_frames`). The
        images count first (the last image's frame number + 1, :meth:`image_frames`), then the
        non-empty lines of the OXTS file, then of the pose file.

        Args:
            seq: the sequence (``7``, ``"0007"`` …).

        Returns:
            ``(frames, description)``, or ``(None, None)`` when the root has none of them for
            ``seq``.

        Raises:
            InputFormatError: the sequence has no calibration file, the OXTS/pose file there
                cannot be read, or an image is misnamed or beyond the poses (:meth:`image_frames`).
            BevappsError: ``seq`` is not a sequence number.
        """
        seq = self._require(seq)
        images = self.image_frames(seq)
        if images:
            last = max(images)
            return last + 1, f"the images in {self.image_dir(seq)} (last frame {last})"
        n, path = self._pose_length(seq)
        return (n, f"{path} ({n} lines)") if n is not None else (None, None)

    def num_frames(self, seq: str) -> int:
        """Sequence length from images, OXTS or poses (label files skip empty frames).

        Falls back to the last labelled frame + 1, with a warning, when none is present.

        Args:
            seq: the sequence (``7``, ``"0007"`` …).

        Returns:
            The number of frames.

        Raises:
            InputFormatError: as :meth:`length`.
        """
        return self.length(seq, stacklevel=3)[0]

    def length(self, seq: str, stacklevel: int = 2) -> tuple[int, str]:
        """``(frames, where that number comes from)``: :meth:`known_length`, else the last labelled frame + 1.

        The fallback emits a ``UserWarning`` (it misses trailing empty frames).

        Args:
            seq: the sequence (``7``, ``"0007"`` …).
            stacklevel: the ``stacklevel`` of that warning (which caller it names).

        Returns:
            ``(frames, description of the source)``.

        Raises:
            InputFormatError: the sequence is unknown, or has no images, OXTS, poses or labels to
                tell its length.
            BevappsError: ``seq`` is not a sequence number.
        """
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


def sample_root() -> Path:
    """The small KITTI sample bundled with the package (sequences 0000 and 0006; docs/kitti.md).

    Returns:
        The folder ``bevapps/data/kitti_sample`` of the installed package, a root for
        :class:`KittiTracking`.
    """
    return Path(__file__).resolve().parent.parent / "data" / "kitti_sample"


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


def describe_frames(frames: list[int], limit: int = 8) -> str:
    """Frame numbers as ranges for a message: ``[4, 7, 8, 9]`` → ``"4, 7–9"`` (at most ``limit`` ranges).

    Args:
        frames: frame numbers, sorted ascending.
        limit: ranges written before ``"…"`` (and how many more).

    Returns:
        The ranges, comma-separated.
    """
    runs: list[tuple[int, int]] = []
    for f in frames:
        if runs and f == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], f)
        else:
            runs.append((f, f))
    text = ", ".join(str(a) if a == b else f"{a}–{b}" for a, b in runs[:limit])
    return text + (f", … ({len(runs) - limit} more)" if len(runs) > limit else "")
