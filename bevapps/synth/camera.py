"""The synthetic camera: KITTI's image size and calibration, the pinhole projection, box corners
in the camera frame and near-plane clipping (docs/synthetic.md, "Rendering")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "BOX_FACES",
    "KITTI_CALIB_0000",
    "KITTI_IMAGE_SIZE_PX",
    "Z_NEAR_M",
    "PinholeCamera",
    "box_corners_cam",
    "calibration_text",
    "clip_near",
]

#: KITTI image_02 size (width, height), pixels.
KITTI_IMAGE_SIZE_PX = (1242, 375)
#: Calibration of KITTI tracking sequences 0000–0013 (2011-09-26), copied from
#: ``bevapps/data/kitti_sample/calib/0000.txt`` (a test checks the two agree).
KITTI_CALIB_0000 = {
    "P0": (7.215377e02, 0.0, 6.095593e02, 0.0, 0.0, 7.215377e02, 1.728540e02, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P1": (7.215377e02, 0.0, 6.095593e02, -3.875744e02, 0.0, 7.215377e02, 1.728540e02, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P2": (7.215377e02, 0.0, 6.095593e02, 4.485728e01, 0.0, 7.215377e02, 1.728540e02, 2.163791e-01, 0.0, 0.0, 1.0,
           2.745884e-03),
    "P3": (7.215377e02, 0.0, 6.095593e02, -3.395242e02, 0.0, 7.215377e02, 1.728540e02, 2.199936e00, 0.0, 0.0, 1.0,
           2.729905e-03),
    "R0_rect": (9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03, 7.402527e-03,
                4.351614e-03, 9.999631e-01),
    "Tr_velo_to_cam": (7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03, 1.480249e-02, 7.280733e-04,
                       -9.998902e-01, -7.631618e-02, 9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01),
    "Tr_imu_to_velo": (9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01, -7.854027e-04, 9.998898e-01,
                       -1.482298e-02, 3.195559e-01, 2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01),
}

Z_NEAR_M = 0.1  # near clipping plane of the renderer, metres


def calibration_text(image_scale: float = 1.0) -> str:
    """KITTI calibration file text of sequences 0000–0013, for an image scaled by ``image_scale``.

    Rows 0–1 of P0…P3 (focal lengths, principal point) are multiplied by ``image_scale``; the
    other matrices are as KITTI's.

    Args:
        image_scale: image size / KITTI's 1242 × 375 px.

    Returns:
        ``"<key>: v0 … v11"`` lines (``%.12e``), newline-terminated.
    """
    lines = []
    for key, values in KITTI_CALIB_0000.items():
        v = np.array(values, dtype=np.float64)
        if key.startswith("P"):
            v = v.reshape(3, 4)
            v[:2] *= image_scale
            v = v.reshape(-1)
        lines.append(f"{key}: " + " ".join(f"{x:.12e}" for x in v))
    return "\n".join(lines) + "\n"


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """P: (3, 4) projection of rectified-camera points into the image; width_px, height_px."""

    P: np.ndarray
    width_px: int
    height_px: int

    @classmethod
    def kitti(cls, image_scale: float = 1.0) -> "PinholeCamera":
        """KITTI's ``image_02`` camera (sequences 0000–0013), the image scaled by ``image_scale``.

        Args:
            image_scale: image size / KITTI's 1242 × 375 px.

        Returns:
            The camera: ``P2`` with rows 0–1 scaled, and the rounded image size in px (at least 8).
        """
        P = np.array(KITTI_CALIB_0000["P2"], dtype=np.float64).reshape(3, 4)
        P[:2] *= image_scale
        w, h = KITTI_IMAGE_SIZE_PX
        return cls(P, max(8, int(round(w * image_scale))), max(8, int(round(h * image_scale))))

    @property
    def centre_m(self) -> np.ndarray:
        """(3,) optical centre in the rectified camera frame."""
        return -np.linalg.solve(self.P[:, :3], self.P[:, 3])

    def project(self, xyz_m: np.ndarray) -> np.ndarray:
        """Camera points → pixels.

        Args:
            xyz_m: (..., 3) points in the rectified camera frame, metres (z > 0 in front).

        Returns:
            (..., 2) float64 pixel coordinates ``(u, v)``.
        """
        h = np.asarray(xyz_m, dtype=np.float64) @ self.P[:, :3].T + self.P[:, 3]
        return h[..., :2] / h[..., 2:3]


def box_corners_cam(location_xyz_m: np.ndarray, size_hwl_m: np.ndarray, rotation_y_rad: np.ndarray) -> np.ndarray:
    """KITTI boxes → (K, 8, 3) corners: 0–3 bottom, 4–7 top, in the order of ``BOX_FACES``.

    Args:
        location_xyz_m: (K, 3) bottom centres in the rectified camera frame, metres (y down).
        size_hwl_m: (K, 3) height, width, length, metres.
        rotation_y_rad: (K,) KITTI ``rotation_y`` (yaw about the camera's y axis), radians.

    Returns:
        (K, 8, 3) float64 corners, metres; the top corners at y − h.
    """
    loc = np.asarray(location_xyz_m, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size_hwl_m, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y_rad, dtype=np.float64).reshape(-1)
    ldir = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], 1)
    wdir = np.stack([np.sin(ry), np.zeros_like(ry), np.cos(ry)], 1)
    a = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    b = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    c = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)
    return (loc[:, None, :] + (a[None, :, None] * size[:, None, 2:3] / 2) * ldir[:, None, :]
            + (b[None, :, None] * size[:, None, 1:2] / 2) * wdir[:, None, :]
            - (c[None, :, None] * size[:, None, 0:1]) * np.array([0, 1, 0.0]))


# faces: corner indices (outward normal by the right-hand rule seen from outside) and kind
BOX_FACES = (
    ((0, 1, 5, 4), "front"),  # +length
    ((2, 3, 7, 6), "back"),  # −length
    ((1, 2, 6, 5), "side"),  # −width
    ((3, 0, 4, 7), "side"),  # +width
    ((4, 5, 6, 7), "top"),
)


def clip_near(poly: np.ndarray, z_near: float = Z_NEAR_M) -> np.ndarray:
    """Sutherland–Hodgman clip of a 3-D polygon to the half-space z ≥ ``z_near``.

    Args:
        poly: (n, 3) polygon vertices in the camera frame, metres, in order.
        z_near: the near plane, metres.

    Returns:
        (m, 3) the clipped polygon (m = 0 when it lies wholly in front of the near plane).
    """
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        pin, qin = p[2] >= z_near, q[2] >= z_near
        if pin:
            out.append(p)
        if pin != qin:
            t = (z_near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 3)
