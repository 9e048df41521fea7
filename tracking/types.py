"""The tracking stage's container: blobs of one frame, with track ids once tracked."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from tracking.classes import VEHICLE_CLASSES

_CLASS_NAMES = np.asarray(VEHICLE_CLASSES)

__all__ = ["Detections"]


@dataclass(frozen=True, eq=False)
class Detections:
    """Vehicle instances of one frame, one array per field (length K).

    centre_xz_m: (K, 2) ground-plane centre; size_lw_m: (K, 2) footprint length and width;
    yaw_rad: (K,) heading as KITTI's ``rotation_y`` (0 = length along +x), defined modulo π
    for blobs; score: (K,) mean occupancy of the blob in [0, 1]; area_m2: (K,);
    label_image: (N, N) int32, 0 = none and k+1 = instance k; track_id: (K,) int64, −1
    until a tracker fills it in; class_id: (K,) int64 vehicle class, an index into
    :data:`tracking.classes.VEHICLE_CLASSES` (``Car``, ``Van``, ``Truck``; default all
    ``Car``), from the blob's footprint, and the track's class once tracked. Units: metres,
    m², radians. edge_shift_m / edge_extent_m: (K, 2) or ``None``, set by edge completion
    (:class:`tracking.blobs.BlobConfig`): the ``(dx, dz)`` by which it moved each centre
    away from the grid's border, and, along x and z, the visible extent of a blob that one
    border cuts across that axis, signed towards the hidden part (0 elsewhere); ``None``
    where no blob was completed (or none touches the border).
    Index with a boolean mask or an index array.

    Raises:
        BevappsError: on construction, a field of the wrong shape or dtype, a class index
            out of range, or a negative frame.
    """

    centre_xz_m: np.ndarray
    size_lw_m: np.ndarray
    yaw_rad: np.ndarray
    score: np.ndarray
    area_m2: np.ndarray
    label_image: np.ndarray
    grid: BevGrid = field(default_factory=BevGrid)
    frame: int = 0
    track_id: np.ndarray | None = None
    class_id: np.ndarray | None = None
    edge_shift_m: np.ndarray | None = None
    edge_extent_m: np.ndarray | None = None
    _cells: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        k = len(self.centre_xz_m)
        if self.track_id is None:
            object.__setattr__(self, "track_id", np.full(k, -1, np.int64))
        if self.class_id is None:
            object.__setattr__(self, "class_id", np.zeros(k, np.int64))
        for name, shape in (
            ("centre_xz_m", (k, 2)),
            ("size_lw_m", (k, 2)),
            ("yaw_rad", (k,)),
            ("score", (k,)),
            ("area_m2", (k,)),
            ("track_id", (k,)),
            ("class_id", (k,)),
        ):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != shape:
                raise BevappsError(f"Detections.{name} must have shape {shape}, got {getattr(a, 'shape', type(a))}")
        for name in ("edge_shift_m", "edge_extent_m") if self.edge_shift_m is not None or self.edge_extent_m is not None \
                else ():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != (k, 2):
                raise BevappsError(f"Detections.{name} must be None or have shape {(k, 2)}, got "
                                   f"{getattr(a, 'shape', type(a))}")
        if not isinstance(self.label_image, np.ndarray) or self.label_image.shape != self.grid.shape:
            raise BevappsError(
                f"Detections.label_image must have shape {self.grid.shape}, got {getattr(self.label_image, 'shape', None)}"
            )
        if self.label_image.dtype != np.int32:
            raise BevappsError(f"Detections.label_image must be int32, got {self.label_image.dtype}")
        if self.class_id.dtype.kind not in "iu" or (k and not 0 <= self.class_id.min() <= self.class_id.max() < len(
                VEHICLE_CLASSES)):
            raise BevappsError(f"Detections.class_id must be integers indexing {VEHICLE_CLASSES}, got "
                               f"{self.class_id.tolist()}")
        if isinstance(self.frame, bool) or not isinstance(self.frame, (int, np.integer)) or self.frame < 0:
            raise BevappsError(f"Detections.frame must be a non-negative integer, got {self.frame!r}")

    def __len__(self) -> int:
        return len(self.centre_xz_m)

    @property
    def class_name(self) -> np.ndarray:
        """(K,) str: the vehicle class of each instance (the KITTI ``type`` field)."""
        return _CLASS_NAMES[self.class_id]

    @classmethod
    def empty(cls, grid: BevGrid | None = None, frame: int = 0) -> "Detections":
        """No instances on ``grid`` at ``frame``.

        Args:
            grid: the BEV grid (N × N); None = ``BevGrid()``.
            frame: the frame index.

        Returns:
            Detections with K = 0 and an all-zero (N, N) int32 label image.
        """
        grid = grid or BevGrid()
        return cls(
            centre_xz_m=np.zeros((0, 2)),
            size_lw_m=np.zeros((0, 2)),
            yaw_rad=np.zeros(0),
            score=np.zeros(0),
            area_m2=np.zeros(0),
            label_image=np.zeros(grid.shape, np.int32),
            grid=grid,
            frame=frame,
        )

    def __getitem__(self, index: np.ndarray | list[int] | slice) -> "Detections":
        """Subset by boolean mask or indices; the label image is renumbered to match."""
        keep = np.arange(len(self))[index]
        lut = np.zeros(len(self) + 1, np.int32)
        lut[keep + 1] = np.arange(1, len(keep) + 1, dtype=np.int32)
        return replace(
            self,
            centre_xz_m=self.centre_xz_m[keep],
            size_lw_m=self.size_lw_m[keep],
            yaw_rad=self.yaw_rad[keep],
            score=self.score[keep],
            area_m2=self.area_m2[keep],
            track_id=self.track_id[keep],
            class_id=self.class_id[keep],
            edge_shift_m=None if self.edge_shift_m is None else self.edge_shift_m[keep],
            edge_extent_m=None if self.edge_extent_m is None else self.edge_extent_m[keep],
            label_image=lut[self.label_image],
        )

    def tracked_subset(self, keep: np.ndarray, track_id: np.ndarray, class_id: np.ndarray) -> "Detections":
        """``self[keep]`` with ``track_id`` and ``class_id`` filled in, for a tracker's
        per-frame output, without validating again.

        Args:
            keep: (M,) int64 indices of the instances to keep, increasing.
            track_id: (M,) int64 their track ids.
            class_id: (M,) int64 their classes (indices into ``VEHICLE_CLASSES``).

        Returns:
            New detections; the label image is rebuilt from the kept instances' cells
            (cheaper than relabelling every cell). The caller guarantees the shapes and
            values (use :meth:`with_track_ids` and indexing for checked ones).
        """
        keep = np.asarray(keep, np.int64)
        cells, starts = self.instance_cells()
        counts = self._cells[2][keep]
        new_starts = np.zeros(len(keep), np.int64)
        np.cumsum(counts[:-1], out=new_starts[1:])
        take = np.repeat(starts[keep] - new_starts, counts) + np.arange(int(counts.sum()))
        kept_cells = cells.take(take, 0)  # (take: far cheaper than fancy indexing on rows)
        label_image = np.zeros(self.label_image.shape, np.int32)
        label_image[kept_cells[:, 0], kept_cells[:, 1]] = np.repeat(np.arange(1, len(keep) + 1, dtype=np.int32),
                                                                    counts)
        out = object.__new__(Detections)
        d = out.__dict__
        d.update(self.__dict__)
        for name in ("centre_xz_m", "size_lw_m"):
            d[name] = d[name].take(keep, 0)
        for name in ("yaw_rad", "score", "area_m2"):
            d[name] = d[name][keep]
        if d["edge_shift_m"] is not None:
            d["edge_shift_m"], d["edge_extent_m"] = d["edge_shift_m"].take(keep, 0), d["edge_extent_m"].take(keep, 0)
        d["track_id"], d["class_id"], d["label_image"] = track_id, class_id, label_image
        d["_cells"] = (kept_cells, new_starts, counts)
        return out

    def tracked(self, track_id: np.ndarray, class_id: np.ndarray) -> "Detections":
        """:meth:`with_track_ids` without the checks, for a tracker's own output.

        Args:
            track_id: (K,) int64 track ids.
            class_id: (K,) int64 classes (indices into ``VEHICLE_CLASSES``).

        Returns:
            New detections sharing this one's arrays and label image; the caller
            guarantees the shapes and values.
        """
        out = object.__new__(Detections)
        out.__dict__.update(self.__dict__)
        out.__dict__["track_id"], out.__dict__["class_id"] = track_id, class_id
        return out

    def instance_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """The label image's cells grouped by instance: ``cells (P, 2)`` ``(row, col)`` sorted
        by instance and ``starts (K,)``, where instance k owns ``cells[starts[k]:starts[k+1]]``.
        Computed once per object (``extract_blobs`` hands over what it already has)."""
        if self._cells is None:
            pts = cv2.findNonZero((self.label_image > 0).view(np.uint8))
            pts = np.zeros((0, 2), np.int64) if pts is None else pts.reshape(-1, 2).astype(np.int64)
            lab = self.label_image[pts[:, 1], pts[:, 0]]
            order = np.argsort(lab, kind="stable")
            counts = np.bincount(lab, minlength=len(self) + 1)[1:]
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
            object.__setattr__(self, "_cells", (pts[order][:, ::-1].copy(), starts, counts))
        return self._cells[:2]

    def instance_counts(self) -> np.ndarray:
        """(K,) int64: the cells of each instance (the lengths of :meth:`instance_cells`' groups)."""
        if self._cells is None:
            self.instance_cells()
        return self._cells[2]

    def prime_instance_cells(self, cells: np.ndarray, starts: np.ndarray, counts: np.ndarray | None = None) -> None:
        """Hand over :meth:`instance_cells` (and the cells per instance) when the producer
        already has them.

        Args:
            cells: (P, 2) int64 ``(row, col)`` of the label image's cells, sorted by instance.
            starts: (K,) int64, where instance k's cells start in ``cells``.
            counts: (K,) int64 cells per instance; None = from the differences of ``starts``.

        Raises:
            BevappsError: ``starts`` does not have one entry per instance, or ``cells`` is not (P, 2).
        """
        if len(starts) != len(self) or cells.ndim != 2 or cells.shape[1] != 2:
            raise BevappsError("prime_instance_cells: cells do not match the label image")
        if counts is None:
            counts = np.diff(starts, append=len(cells))
        object.__setattr__(self, "_cells", (cells, starts, np.asarray(counts, np.int64)))

    def with_track_ids(self, track_id: np.ndarray, class_id: np.ndarray | None = None) -> "Detections":
        """The same detections with track ids (and optionally classes) filled in.

        Args:
            track_id: (K,) integer track ids.
            class_id: (K,) integer classes (indices into ``VEHICLE_CLASSES``), optional.

        Returns:
            New detections sharing this one's arrays and label image.

        Raises:
            BevappsError: a wrong shape, or a class index out of range.
        """
        track_id = np.asarray(track_id, dtype=np.int64)
        if track_id.shape != (len(self),):
            raise BevappsError(f"track_id must have shape ({len(self)},), got {track_id.shape}")
        out = copy.copy(self)  # fields are already validated; keeps the instance-cell cache
        object.__setattr__(out, "track_id", track_id)
        if class_id is not None:
            class_id = np.asarray(class_id, dtype=np.int64)
            if class_id.shape != (len(self),) or (len(self) and not 0 <= class_id.min() <= class_id.max() < len(
                    VEHICLE_CLASSES)):
                raise BevappsError(f"class_id must be ({len(self)},) indices into {VEHICLE_CLASSES}")
            object.__setattr__(out, "class_id", class_id)
        return out
