"""Traffic statistics of a KITTI tracking dataset (real or synthetic), for realism checks.

Computed from the label files and ego poses only, the same way for both:

* ``cars_per_frame``: labelled boxes of the class per frame (all frames, empty ones too);
* ``roi_share``: share of those boxes whose ground point ``(x, z)`` lies in the 40 m × 40 m
  region ``x ∈ [−20, 20], z ∈ [0, 40]`` (bounds inclusive, as in the shared data's README);
* track lengths: boxes per track (frames it is labelled in);
* speeds: each track's median ground speed in the world frame (box positions moved into
  frame 0 with the ego poses, differenced over consecutive frames), m/s; a track is
  *moving* when that median exceeds ``moving_threshold_mps``;
* ``ego_speed_mean_mps``: mean ego speed from the poses.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bevapps.kitti import FRAME_RATE_HZ, KittiObjects
from bevapps.sequence_source import SequenceSource

__all__ = ["TrafficStatistics", "dataset_statistics", "sequence_track_speeds"]


@dataclass(frozen=True)
class TrafficStatistics:
    """Traffic statistics of a dataset (see the module docstring for how each is computed).

    Counts: sequences, frames, boxes, tracks. cars_per_frame: boxes / frames; roi_share: share
    of boxes in the 40 m region, in [0, 1]; track lengths in frames (median, mean);
    moving_track_share: share of tracks whose median speed exceeds the threshold, in [0, 1];
    moving speeds (median, 90th percentile) and the mean ego speed, m/s.
    """

    sequences: int
    frames: int
    boxes: int
    tracks: int
    cars_per_frame: float
    roi_share: float
    track_length_median_frames: float
    track_length_mean_frames: float
    moving_track_share: float
    moving_speed_median_mps: float
    moving_speed_p90_mps: float
    ego_speed_mean_mps: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def format(self) -> str:
        return (f"{self.sequences} seq, {self.frames} frames, {self.boxes} boxes, {self.tracks} tracks: "
                f"{self.cars_per_frame:.2f} per frame, {100 * self.roi_share:.0f}% in the 40 m ROI, track length "
                f"median {self.track_length_median_frames:.0f} / mean {self.track_length_mean_frames:.1f} frames, "
                f"{100 * self.moving_track_share:.0f}% of tracks moving, moving speed median "
                f"{self.moving_speed_median_mps:.1f} m/s (p90 {self.moving_speed_p90_mps:.1f}), ego "
                f"{self.ego_speed_mean_mps:.1f} m/s")


def sequence_track_speeds(objects: KittiObjects, frame0_T_cam: np.ndarray | None) -> dict[int, float]:
    """Median world-frame ground speed of each track with ≥ 2 consecutive boxes, m/s.

    Box positions are moved into frame 0 with the ego poses, then differenced over
    consecutive frames of the same track (10 Hz).

    Args:
        objects: one sequence's labelled boxes, with track ids.
        frame0_T_cam: (T, 4, 4) ``frame0_T_cam`` ego poses, metres; None to difference the
            camera-frame positions (a standing ego).

    Returns:
        ``{track_id: median speed, m/s}``; tracks never labelled in two consecutive frames are
        left out.
    """
    out: dict[int, float] = {}
    if not len(objects):
        return out
    xyz = objects.location_xyz_m
    if frame0_T_cam is not None:
        T = frame0_T_cam[np.clip(objects.frame, 0, len(frame0_T_cam) - 1)]
        xyz = np.einsum("kij,kj->ki", T[:, :3, :3], xyz) + T[:, :3, 3]
    order = np.lexsort((objects.frame, objects.track_id))
    tid, fr, p = objects.track_id[order], objects.frame[order], xyz[order][:, [0, 2]]
    step = (tid[1:] == tid[:-1]) & (fr[1:] - fr[:-1] == 1)
    v = np.hypot(*(p[1:] - p[:-1]).T) * FRAME_RATE_HZ
    for t in np.unique(tid[1:][step]):
        out[int(t)] = float(np.median(v[step & (tid[1:] == t)]))
    return out


def dataset_statistics(
    dataset: SequenceSource,
    sequences: list[str] | None = None,
    classes: tuple[str, ...] = ("Car",),
    moving_threshold_mps: float = 1.5,
) -> TrafficStatistics:
    """Statistics of ``classes`` over ``sequences`` of ``dataset`` (see the module docstring).

    Only boxes with a track id >= 0 count.

    Args:
        dataset: a KITTI-format tracking dataset (real or synthetic).
        sequences: the sequence ids; None for all of the dataset's ``sequences()``.
        classes: the KITTI types counted (``("Car",)``).
        moving_threshold_mps: a track whose median speed exceeds this is moving, m/s.

    Returns:
        The :class:`TrafficStatistics` (counts, shares in [0, 1], lengths in frames, speeds in
        m/s; 0 where there is nothing to measure).

    Raises:
        InputFormatError: a sequence's labels, poses or length cannot be read.
    """
    seqs = sequences if sequences is not None else dataset.sequences()
    frames = boxes = in_roi = 0
    lengths: list[int] = []
    speeds: list[float] = []
    ego: list[float] = []
    for seq in seqs:
        objs = dataset.labels(seq)
        objs = objs[np.isin(objs.type, list(classes)) & (objs.track_id >= 0)]
        n = dataset.num_frames(seq)
        poses = dataset.poses(seq)
        frames += n
        boxes += len(objs)
        x, z = objs.location_xyz_m[:, 0], objs.location_xyz_m[:, 2]
        in_roi += int(((x >= -20) & (x <= 20) & (z >= 0) & (z <= 40)).sum())
        _, counts = np.unique(objs.track_id, return_counts=True)
        lengths.extend(int(c) for c in counts)
        speeds.extend(sequence_track_speeds(objs, poses).values())
        if poses is not None and len(poses) > 1:
            ego.append(float(np.hypot(*np.diff(poses[:, [0, 2], 3], axis=0).T).sum()) * FRAME_RATE_HZ)
    sp = np.array(speeds)
    moving = sp[sp > moving_threshold_mps]
    return TrafficStatistics(
        sequences=len(seqs),
        frames=frames,
        boxes=boxes,
        tracks=len(lengths),
        cars_per_frame=boxes / max(frames, 1),
        roi_share=in_roi / max(boxes, 1),
        track_length_median_frames=float(np.median(lengths)) if lengths else 0.0,
        track_length_mean_frames=float(np.mean(lengths)) if lengths else 0.0,
        moving_track_share=len(moving) / max(len(sp), 1),
        moving_speed_median_mps=float(np.median(moving)) if len(moving) else 0.0,
        moving_speed_p90_mps=float(np.percentile(moving, 90)) if len(moving) else 0.0,
        ego_speed_mean_mps=float(np.sum(ego) / max(frames - len(seqs), 1)),
    )
