"""What the pipeline reads of a dataset: the :class:`SequenceSource` protocol.

Tracking, evaluation, forecasting and the benchmarks take any object with these methods;
:class:`bevapps.kitti.KittiTracking` (KITTI-format roots, also the synthetic ones that
``bevapps synth`` writes) is one. Another dataset plugs in by implementing them, in memory or
over its own files: docs/datasets.md. Objects and frames follow the conventions of
docs/conventions.md (the KITTI camera frame: x right, y down, z forward, metres).

Sequence names are four-digit strings (``"0000"``): the pipeline normalises the names it is
given (:func:`bevapps.kitti.normalise_sequence`) and names its output files ``NNNN.txt``.
Frames are numbered ``0 … T−1``, evenly spaced at the tracker's frame rate (10 Hz for KITTI,
``TrackerConfig.frame_rate_hz``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from pathlib import Path

    import numpy as np

    from bevapps.kitti import Calibration, KittiObjects

__all__ = ["SequenceSource"]


@runtime_checkable
class SequenceSource(Protocol):
    """Sequences of frames with objects, ego poses, calibration and images where known.

    ``isinstance(x, SequenceSource)`` checks that ``x`` has every method (not their
    signatures). A method given a sequence the source does not have should raise
    :class:`~bevcore.errors.BevappsError` (:class:`~bevapps.kitti.KittiTracking` raises its subclass
    :class:`~bevcore.errors.InputFormatError`, naming the root's ``calib/`` folder).
    """

    def sequences(self) -> list[str]:
        """The sequence names, sorted (``["0000", "0006"]``)."""
        ...

    def num_frames(self, seq: str) -> int:
        """The sequence's length T: frames ``0 … T−1``, also those without any object.

        Args:
            seq: the sequence name (four digits).

        Returns:
            T, the number of frames (``length(seq)[0]``).
        """
        ...

    def length(self, seq: str) -> tuple[int, str]:
        """The sequence's length and where that number comes from, for messages.

        Args:
            seq: the sequence name (four digits).

        Returns:
            ``(T, description)``: T as :meth:`num_frames`, and a phrase naming its origin
            (``"the images in …"``, ``"3 frames in memory"``) that errors about frames out of
            range quote.
        """
        ...

    def objects(self, seq: str, source: str) -> KittiObjects:
        """The boxes that become the tracker's vehicle occupancy.

        Args:
            seq: the sequence name (four digits).
            source: ``"labels"`` (the ground truth, :meth:`labels`) or ``"detections"`` (a 3D
                detector's boxes, with scores) — :data:`bevapps.kitti.SOURCES`.

        Returns:
            Every box of the sequence, frames in ``0 … T−1``: ``location_xyz_m`` (K, 3) the
            bottom centre in the camera frame (metres), ``size_hwl_m`` (K, 3) metres,
            ``rotation_y_rad`` (K,), ``type`` (K,) KITTI class names (``Car``, ``Van``,
            ``Truck`` are rasterised by default), ``score`` (K,) NaN where there is none
            (ground truth); the image fields may be −1.

        Raises:
            BevappsError: an unknown ``source``, or one the source has no boxes of.
        """
        ...

    def labels(self, seq: str) -> KittiObjects:
        """The ground truth that tracks are scored against, with track ids.

        Args:
            seq: the sequence name (four digits).

        Returns:
            Every labelled object, frames in ``0 … T−1``, ``track_id`` (K,) >= 0 per object
            (−1 for ``DontCare`` regions, whose ``bbox_xyxy_px`` is the image region).

        Raises:
            BevappsError: the sequence has no ground truth.
        """
        ...

    def poses(self, seq: str) -> np.ndarray | None:
        """The ego poses: ``frame0_T_cam`` per frame.

        Args:
            seq: the sequence name (four digits).

        Returns:
            (T, 4, 4) float64 rigid transforms from frame t's camera frame to frame 0's,
            translation in metres; None when unknown (the tracker then runs without ego-motion
            compensation, and forecasts stay in each frame's camera frame).
        """
        ...

    def calibration(self, seq: str) -> Calibration | None:
        """The camera calibration, for projecting boxes into the image.

        Args:
            seq: the sequence name (four digits).

        Returns:
            The :class:`~bevapps.kitti.Calibration` (``P2``: the (3, 4) projection of the camera
            whose images :meth:`image_frames` gives); None when unknown (evaluation then skips
            the ``DontCare`` image regions).
        """
        ...

    def image_frames(self, seq: str) -> dict[int, Path]:
        """The camera images, for the layout network (``--source monolayout``).

        Args:
            seq: the sequence name (four digits).

        Returns:
            ``{frame: image file}`` in frame order (a missing frame is unobserved); empty when
            the source has no images.
        """
        ...
