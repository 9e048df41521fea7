"""KITTI tracking I/O: labels, tracker results, AB3DMOT detections, calibration, ego poses.

Everything is read into typed, vectorised containers (one numpy array per field); every reader
raises :class:`~bevcore.errors.InputFormatError` naming the file, the 1-based line and what was
expected, and writers go through a temporary file and a rename. Formats and the two dataset
layouts understood by :class:`KittiTracking`: docs/kitti.md.

Modules: :mod:`~bevapps.kitti.objects` (labels, detections, results), :mod:`~bevapps.kitti.calib`,
:mod:`~bevapps.kitti.poses`, :mod:`~bevapps.kitti.dataset` and :mod:`~bevapps.kitti.parsing`
(rows, numbers and limits shared by the readers).
"""

from bevapps.kitti.calib import Calibration, read_calibration
from bevapps.kitti.dataset import (
    SOURCES,
    KittiTracking,
    describe_frames,
    iter_frames,
    normalise_sequence,
    sample_root,
)
from bevapps.kitti.objects import (
    KittiObjects,
    format_results,
    read_detections_ab3dmot,
    read_labels,
    write_results,
)
from bevapps.kitti.parsing import (
    AB3DMOT_TYPES,
    FRAME_RATE_HZ,
    KITTI_TYPES,
    MAX_BOX_SIZE_M,
    MAX_COORDINATE_M,
    MAX_FRAMES,
)
from bevapps.kitti.poses import (
    camera_poses_from_imu,
    check_rigid,
    oxts_to_imu_poses,
    read_orbslam_poses,
    read_oxts,
)

__all__ = [
    "AB3DMOT_TYPES",
    "FRAME_RATE_HZ",
    "KITTI_TYPES",
    "MAX_BOX_SIZE_M",
    "MAX_COORDINATE_M",
    "MAX_FRAMES",
    "SOURCES",
    "Calibration",
    "KittiObjects",
    "KittiTracking",
    "camera_poses_from_imu",
    "check_rigid",
    "format_results",
    "describe_frames",
    "iter_frames",
    "normalise_sequence",
    "oxts_to_imu_poses",
    "read_calibration",
    "read_detections_ab3dmot",
    "read_labels",
    "read_orbslam_poses",
    "read_oxts",
    "sample_root",
    "write_results",
]
