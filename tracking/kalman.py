"""Constant-velocity Kalman filter on the ground plane, over all tracks at once.

The state of a track is ``(x, z, vx, vz)`` (m, m/s). The model is isotropic: the same
white-noise acceleration on both axes (``process_noise``, m²/s³), the same position noise
(``measurement_noise_m``) on both measured coordinates, and a diagonal initial
covariance with equal position and equal velocity variances. Its covariance then always
has the form ``P = [[a, b], [b, c]] ⊗ I₂`` (in the order x, z, vx, vz): predict and update
act on both axes alike and never couple them, and a rotation of the ground plane (ego
motion) leaves it unchanged. So three numbers per track, ``(a, b, c)``, carry the whole
4 × 4 covariance, and a frame's predict and update are a few array operations over the
stacked tracks instead of one filterpy call per track. The equations are filterpy's
(``filterpy.kalman.predict`` / ``update``, the test suite checks them against it); the
covariance update ``P − K H P`` equals filterpy's Joseph form for the optimal gain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevcore.errors import BevappsError

__all__ = ["RIGID_TOL", "ConstantVelocityModel", "check_rigid_motion", "ground_rotation", "ground_to_world",
           "world_to_ground"]

#: Tolerance of an ego motion's rigidity (as the KITTI pose reader's, bevapps.kitti.poses).
RIGID_TOL = 1e-3


def check_rigid_motion(cur_T_prev: np.ndarray | list, name: str = "cur_T_prev") -> list[list[float]]:
    """Refuse a (4, 4) transform that is not a rigid motion.

    The tracker checks every frame's ego motion, so the check runs on Python floats (a dozen
    products; numpy's small-array calls cost more than the tracking step they guard).

    Args:
        cur_T_prev: (4, 4) float transform (an array or nested lists).
        name: how the message names it.

    Returns:
        The transform's rows as Python floats.

    Raises:
        BevappsError: another shape, non-finite values, a rotation part with ``|RᵀR − I|`` or
            ``|det R − 1|`` beyond :data:`RIGID_TOL`, or a last row other than ``0 0 0 1``.
    """
    m = np.asarray(cur_T_prev, np.float64)
    if m.shape != (4, 4):
        raise BevappsError(f"{name} must be a finite (4, 4) transform, got shape {m.shape}")
    rows = m.tolist()
    (a, b, c, _), (d, e, f, _), (g, h, i, _), last = rows
    if not math.isfinite(sum(rows[0]) + sum(rows[1]) + sum(rows[2]) + sum(last)):  # NaN and inf spread
        raise BevappsError(f"{name} must be a finite (4, 4) transform, got non-finite values")
    # RᵀR − I: the columns' norms minus one and their dot products
    err = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0), abs(c * c + f * f + i * i - 1.0),
              abs(a * b + d * e + g * h), abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    off = max(abs(last[0]), abs(last[1]), abs(last[2]), abs(last[3] - 1.0))
    if err > RIGID_TOL or abs(det - 1.0) > RIGID_TOL or off > RIGID_TOL:
        raise BevappsError(f"{name} must be a rigid transform (rotation with |RᵀR − I| and |det R − 1| within "
                           f"{RIGID_TOL:g}, last row 0 0 0 1); got |RᵀR − I| {err:.3g}, det {det:.6g}, last row "
                           f"{last}")
    return rows


def ground_rotation(cur_T_prev: np.ndarray, camera_height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Ego motion between two camera frames, restricted to the ground plane.

    A ground point ``(x, h, z)`` of the previous camera frame (``h`` = camera height above the
    road) lands at ``R_xz (x, z) + offset_xz_m`` in the current one; the y row is dropped.

    Args:
        cur_T_prev: (4, 4) float rigid transform from the previous camera frame to the
            current one, translation in metres.
        camera_height_m: camera height above the road, metres.

    Returns:
        ``(R_xz, offset_xz_m)``: the (2, 2) rotation of ``(x, z)`` and the (2,) offset in metres.
    """
    R, t = cur_T_prev[:3, :3], cur_T_prev[:3, 3]
    return R[np.ix_([0, 2], [0, 2])], R[[0, 2], 1] * camera_height_m + t[[0, 2]]


def ground_to_world(centre_xz_m: np.ndarray, world_T_cam: np.ndarray, camera_height_m: float) -> np.ndarray:
    """World points of ground points ``(x, camera_height_m, z)`` of a camera frame.

    Args:
        centre_xz_m: (N, 2) float ``(x, z)`` on the road in the camera frame, metres.
        world_T_cam: (N, 4, 4) rigid poses, one per point, or one (4, 4) pose for all; metres.
        camera_height_m: the camera's height above the road, metres (the points' ``y``).

    Returns:
        (N, 3) float64 world points, metres.
    """
    xz = np.asarray(centre_xz_m, np.float64)
    cam = np.stack([xz[:, 0], np.full(len(xz), camera_height_m), xz[:, 1]], axis=1)
    return np.einsum("...ij,...j->...i", world_T_cam[..., :3, :3], cam) + world_T_cam[..., :3, 3]


def world_to_ground(world: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray:
    """Camera-frame ``(x, z)`` of world points: the inverse of :func:`ground_to_world` on x and z.

    Args:
        world: (N, 3) float world points, metres.
        world_T_cam: (N, 4, 4) rigid poses, one per point, or one (4, 4) pose for all; metres.

    Returns:
        (N, 2) float64 ``(x, z)`` in the camera frame(s), metres.
    """
    cam = np.einsum("...ji,...j->...i", world_T_cam[..., :3, :3], world - world_T_cam[..., :3, 3])  # R^T (w - t)
    return cam[:, [0, 2]]


@dataclass(frozen=True)
class ConstantVelocityModel:
    """dt_s: time step; process_noise: acceleration spectral density (m²/s³);
    measurement_noise_m: position noise standard deviation; initial_speed_sd_m_s: the
    velocity standard deviation of a new track."""

    dt_s: float = 0.1
    process_noise: float = 4.0
    measurement_noise_m: float = 0.15
    initial_speed_sd_m_s: float = 10.0

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and self.process_noise > 0 and self.measurement_noise_m > 0
                and self.initial_speed_sd_m_s > 0):
            raise BevappsError("dt_s, process_noise, measurement_noise_m and initial_speed_sd_m_s must be positive")
        dt, q = self.dt_s, self.process_noise
        object.__setattr__(self, "_cov_step", np.array([[1.0, 2 * dt, dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]).T)
        object.__setattr__(self, "_cov_noise", q * np.array([dt**3 / 3, dt**2 / 2, dt]))

    # -- the 4 × 4 matrices (filterpy's arguments; the reference) -------------------------

    @property
    def F(self) -> np.ndarray:
        dt = self.dt_s
        return np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)

    @property
    def Q(self) -> np.ndarray:
        dt = self.dt_s
        block = self.process_noise * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        return np.kron(block, np.eye(2))

    @property
    def H(self) -> np.ndarray:
        return np.array([[1, 0, 0, 0], [0, 1, 0, 0]], dtype=float)

    @property
    def R(self) -> np.ndarray:
        return np.eye(2) * self.measurement_noise_m**2

    @staticmethod
    def full_covariance(cov: np.ndarray) -> np.ndarray:
        """Expand the stacked ``(a, b, c)`` terms to full 4 × 4 covariances ``[[a, b], [b, c]] ⊗ I₂``.

        Args:
            cov: (T, 3) float ``(a, b, c)`` per track (any shape with 3·T entries is reshaped):
                position variance (m²), position–velocity covariance (m²/s), velocity variance
                (m²/s²).

        Returns:
            (T, 4, 4) float64 covariance in the state order ``(x, z, vx, vz)``.
        """
        cov = np.asarray(cov, np.float64).reshape(-1, 3)
        a, b, c = cov[:, 0], cov[:, 1], cov[:, 2]
        block = np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)  # (T, 2, 2)
        return np.einsum("tij,kl->tikjl", block, np.eye(2)).reshape(-1, 4, 4)

    # -- stacked operations ----------------------------------------------------------------

    def initial(self, centre_xz_m: np.ndarray) -> np.ndarray:
        """Filter rows of new tracks, at rest.

        Position variance = measurement variance (``measurement_noise_m²``), velocity variance =
        ``initial_speed_sd_m_s²``, no position–velocity covariance.

        Args:
            centre_xz_m: (K, 2) float first measured positions ``(x, z)``, metres.

        Returns:
            (K, 7) float64 rows ``[x, z, vx, vz, a, b, c]`` (m, m, m/s, m/s, m², m²/s, m²/s²).
        """
        rows = np.zeros((len(centre_xz_m), 7))
        rows[:, :2] = centre_xz_m
        rows[:, 4] = self.measurement_noise_m**2
        rows[:, 6] = self.initial_speed_sd_m_s**2
        return rows

    def predict_map(self, R_xz=None, offset_xz_m=None) -> tuple[np.ndarray, np.ndarray]:
        """The affine map of one predict step on the stacked rows: ``predicted = rows @ B + b``.

        For rows ``[x, z, vx, vz, a, b, c]``: warp into the current ego frame (positions and
        velocities rotate by ``R_xz``, positions shift by ``offset_xz_m``), then step with ``F``,
        and add ``Q`` to the covariance terms. Without ``R_xz`` there is no ego motion.

        Args:
            R_xz: (2, 2) float ground-plane rotation of :func:`ground_rotation`, or ``None`` (no
                ego motion; ``offset_xz_m`` is then ignored).
            offset_xz_m: (2,) float ground-plane offset of :func:`ground_rotation`, metres; needed
                when ``R_xz`` is given.

        Returns:
            ``(B, b)``: the (7, 7) matrix and the (7,) offset, float64.
        """
        B = np.zeros((7, 7))
        b = np.zeros(7)
        F = self.F
        if R_xz is None:
            B[:4, :4] = F.T
        else:
            J = np.zeros((4, 4))
            J[:2, :2] = R_xz
            J[2:, 2:] = R_xz
            B[:4, :4] = (F @ J).T
            b[:2] = offset_xz_m  # F leaves a pure position offset unchanged
        B[4:, 4:] = self._cov_step
        b[4:] = self._cov_noise
        return B, b

    def predict(self, rows: np.ndarray, R_xz=None, offset_xz_m=None) -> np.ndarray:
        """Predict the rows one time step ``dt_s`` ahead; see :meth:`predict_map`.

        Args:
            rows: (T, 7) float rows ``[x, z, vx, vz, a, b, c]`` (m, m/s, and covariance terms).
            R_xz: (2, 2) float ground-plane rotation of :func:`ground_rotation`, or ``None``.
            offset_xz_m: (2,) float ground-plane offset, metres, used with ``R_xz``.

        Returns:
            (T, 7) float64 predicted rows (a new array; ``rows`` is not modified).
        """
        B, b = self.predict_map(R_xz, offset_xz_m)
        return rows @ B + b

    def update(self, rows: np.ndarray, z_xz_m: np.ndarray) -> None:
        """Update the rows in place with measured positions.

        Gain ``K = [k_pos I; k_vel I]``, ``(k_pos, k_vel) = (a, b) / (a + r²)`` with ``r`` =
        ``measurement_noise_m``; state −= ``K (H x − z)`` (= += ``K y`` for the innovation
        ``y = z − (x, z)``), and ``(a, b, c) −= (k_pos a, k_pos b, k_vel b)`` (= ``P − K H P``).
        All seven columns change in one subtraction, ``rows[:, :7] −= g ⊙ (u − w)`` with
        ``g = (k_pos, k_pos, k_vel, k_vel, k_pos, k_pos, k_vel)``, ``u = (x, z, x, z, a, b, b)``
        and ``w = (z_x, z_z, z_x, z_z, 0, 0, 0)``: the same IEEE results as ``x + k y`` and
        ``a − k a`` (negation is exact), on contiguous copies of the columns, which numpy
        handles at a fraction of the cost of strided column slices.

        Args:
            rows: (M, ≥ 7) float rows ``[x, z, vx, vz, a, b, c, …]``, modified in place; columns
                after the seventh are left alone.
            z_xz_m: (M, 2) float measured positions ``(x, z)``, metres, one per row.

        Returns:
            ``None``.
        """
        m = len(rows)
        gain = rows.take(_A_B, axis=1)  # (M, 2): a, b → k_pos, k_vel
        den = rows.take(_A_A, axis=1)
        den += self.measurement_noise_m**2
        gain /= den
        u = rows.take(_U, axis=1)
        w = np.zeros((m, 7))
        w[:, 0:2] = z_xz_m
        w[:, 2:4] = z_xz_m
        u -= w
        u *= gain.take(_G, axis=1)
        rows[:, 0:7] -= u


# the columns (of a row [x, z, vx, vz, a, b, c]) and gains of the update, see ConstantVelocityModel.update
_A_B, _A_A = np.array([4, 5]), np.array([4, 4])
_U = np.array([0, 1, 0, 1, 4, 5, 5])
_G = np.array([0, 0, 1, 1, 0, 0, 1])
