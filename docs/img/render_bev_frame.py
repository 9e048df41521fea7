"""Render docs/img/bev_frame.png: one BEV frame of the bundled sample, drawn like a replay.

Sequence 0000, PointRCNN detections rasterised on the 128 × 128 grid (orange), tracked with the
default preset (outlines and trails in each track's colour, labelled with its id) and a 3 s
constant-velocity forecast per track (magenta); positions are in each frame's own camera frame,
so trails and forecasts show motion relative to the ego. Run: ``python docs/img/render_bev_frame.py``.
"""

from pathlib import Path

import cv2
import numpy as np

from bevapps.kitti import KittiTracking, sample_root
from bevapps.sources import rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, track_sequence
from bevapps.viz import track_colours
from forecast.baselines import constant_velocity
from layout.grid import BevGrid
from layout.raster import box_corners_xz_m

SEQ, FRAME, SCALE = "0000", 137, 4
grid, config = BevGrid(), RUN_PRESETS["default"]
dataset = KittiTracking(sample_root())
raster = rasterise_sequence(dataset, SEQ, "detections", grid, config.raster)
res = track_sequence(dataset, SEQ, "detections", config, grid, raster=raster).results


def px(xz_m: np.ndarray) -> np.ndarray:
    """(…, 2) x, z metres → (…, 2) int32 image (col, row) pixels."""
    return np.round(grid.metres_to_continuous(xz_m)[..., ::-1] * SCALE).astype(np.int32)


img = np.full((grid.size, grid.size, 3), 28, np.uint8)
img[raster.vehicle[FRAME] > 0.5] = (255, 150, 40)
img = cv2.resize(img, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)
now = res[res.frame == FRAME]
for k, tid in enumerate(now.track_id):
    colour = tuple(int(c) for c in track_colours(np.array([tid]))[0])
    past = res[(res.track_id == tid) & (res.frame <= FRAME) & (res.frame > FRAME - 10)]
    xz = past.location_xyz_m[:, [0, 2]]
    cv2.polylines(img, [px(xz)], False, colour, 1, cv2.LINE_AA)
    if len(xz) >= 2:
        future = constant_velocity(xz[-10:], steps=30)
        cv2.polylines(img, [px(np.vstack([xz[-1:], future]))], False, (230, 60, 220), 1, cv2.LINE_AA)
    lw = now.size_hwl_m[k, [2, 1]]
    centre = now.location_xyz_m[k : k + 1, [0, 2]]
    corners = box_corners_xz_m(centre, lw[None], now.rotation_y_rad[k : k + 1])[0]
    cv2.polylines(img, [px(corners)], True, colour, 2, cv2.LINE_AA)
    c = px(now.location_xyz_m[k, [0, 2]])
    cv2.putText(img, str(int(tid)), (int(c[0]) + 8, int(c[1]) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                cv2.LINE_AA)
cv2.putText(img, f"KITTI {SEQ} frame {FRAME}: detections, tracks, 3 s forecasts (40 m x 40 m)", (6, 16),
            cv2.FONT_HERSHEY_SIMPLEX, 0.4, (235, 235, 235), 1, cv2.LINE_AA)
out = Path(__file__).with_name("bev_frame.png")
cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
print(f"{out}: {out.stat().st_size} bytes, {len(now)} tracks")
