"""Constants of the datasets the project is built for (KITTI), defined once.

Config files that carry one of these values as a default (``configs/*.toml``) say so beside it.
"""

from __future__ import annotations

__all__ = ["KITTI_CAMERA_HEIGHT_M", "KITTI_FRAME_DT_S", "KITTI_FRAME_RATE_HZ"]

#: Height of KITTI's rectified camera (``cam 2``) above the road, metres (the KITTI set-up
#: paper: cameras 1.65 m above the ground). The y coordinate of ground points in the camera frame.
KITTI_CAMERA_HEIGHT_M = 1.65

#: Frame rate of KITTI's tracking sequences (images, labels, poses), frames per second.
KITTI_FRAME_RATE_HZ = 10.0

#: Time between two KITTI frames, seconds (``1 / KITTI_FRAME_RATE_HZ`` = 0.1 exactly).
KITTI_FRAME_DT_S = 1.0 / KITTI_FRAME_RATE_HZ
