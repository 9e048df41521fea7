"""Re-identification of lost tracks by their predicted position on the ground.

A confirmed track that coasted longer than ``max_age`` (it left the grid, or was hidden)
is not forgotten: :class:`LostTracks` keeps its last Kalman state in a fixed ground frame
(the first step's camera frame, carried along by the ego motion the tracker is given) and
predicts it forward when a new track is confirmed:

* a **parked** car (its squared speed within the 99 % gate of its velocity variance,
  ``|v|² ≤ χ²₂(0.99) c``) stays where it was: only the ego motion moves it in the camera
  frame, and its position variance stays ``a``, the filter's at the loss;
* a **moving** one goes on at its last ground velocity, with the variance the Kalman filter
  would give it with no process noise, ``a + 2bΔt + cΔt²`` (Δt the time since the loss): the
  gate grows with the error of the velocity estimate.

A newly confirmed track takes a lost track's id (instead of a new one) when

1. its centre lies within the 99 % gate of the prediction (squared distance ≤ χ²₂(0.99)
   times the two position variances added),
2. its velocity lies within the 99 % gate of the lost track's (the two velocity variances
   added; a parked one's velocity is zero),
3. it has the same footprint class (:mod:`tracking.classes`), and
4. the prediction lies on the grid: a car predicted out of view is not the one that came
   into view. This ends the claims of the cars that drove away and of the parked cars the
   ego has passed, however wide their gates have grown.

When several compete, one optimal assignment on the squared Mahalanobis distances of the
centres decides. Nothing here is tuned: the gates are the filter's covariances at the 99 %
quantile of χ² with 2 degrees of freedom, the class rule is the footprint's.

Cost: a frame appends its ego warp to a list; a loss writes one table row; a confirmation
with lost tracks in the table is a dozen array operations over the table (in the ground
frame, so the table itself is never moved), the rest in Python floats for the few lost
tracks within the position gate.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from layout.grid import BevGrid

__all__ = ["CHI2_2DOF_99", "LostTracks"]

#: χ² quantile of 2 degrees of freedom at 0.99: the squared Mahalanobis gate (ground plane).
CHI2_2DOF_99 = 9.21034037197618

# a lost track, as kept: its ground position at time 0 on its straight line (position −
# velocity × time of the loss, so that the prediction at time T is x0 + v T) and its ground
# velocity (0 for a parked car), the position variance terms (a, and 2b, c as they grow the
# gate: 0 for a parked car), its velocity variance, the time of the loss (s), its class
_X0, _Z0, _VX, _VZ, _A, _B2, _C, _VAR_V, _TIME, _CLASS = range(10)
# rule 1 for all lost tracks at once: |x0 + vT − g|² − χ² (a + 2bΔt + cΔt²) is a polynomial in
# (T, g) whose coefficients depend on the lost track only, so one matrix product over a
# (lost, 8) table of them against (1, T, T², gx, gz, T gx, T gz, |g|²) per new track gives
# every lost track's gate test (the exact test is redone in floats for the few that pass)
_NUM_COEF = 8
_SLACK_M2 = 1e-6  # the product's rounding (~1e-9 m² here) must never drop a pair the exact test keeps


class LostTracks:
    """The confirmed tracks that ended, in a fixed ground frame, for re-identification.

    Args:
        dt_s: the time of one tracker step, seconds (positive).
        grid: the tracker's BEV grid: a lost track is claimed only while its predicted
            centre lies on it.
    """

    def __init__(self, dt_s: float, grid: BevGrid):
        self.dt_s = float(dt_s)
        self._bounds = (grid.x_min_m, grid.x_max_m, grid.z_min_m, grid.z_max_m)
        self.reset()

    def reset(self) -> None:
        """Forget every lost track and the ego motion."""
        self._warps: list[tuple[float, ...] | None] = []  # the warp into step s is _warps[s − 1]
        self._pose = (1.0, 0.0, 0.0, 1.0, 0.0, 0.0)  # cur_T_ground at _pose_step: (a00, a01, a10, a11, c0, c1)
        self._pose_step = 0
        self._coef = np.zeros((8, _NUM_COEF))  # rule 1's polynomial per lost track (rows beyond _used unused)
        self._lost: list[tuple[float, ...]] = []  # per lost track: the values named above
        self._rows: list[np.ndarray] = []  # per lost track: the tracker's row (counters, votes)
        self._ints: list[np.ndarray] = []  # per lost track: the tracker's (uid, id, confirmed at)
        self._live = 0  # lost tracks not claimed yet (a claimed one's polynomial is +inf)

    def __len__(self) -> int:
        return self._live

    def advance(self, warp: tuple[float, ...] | None) -> None:
        """Record one tracker step's ego motion.

        Args:
            warp: ``(r00, r01, r10, r11, ox, oz)``: a ground point ``p`` of the previous step
                lands at ``R p + o`` in this one (m); None for no motion.
        """
        self._warps.append(warp)

    def _current_pose(self) -> tuple[float, ...]:
        """cur_T_ground at the latest step: the warps since the cached step composed on."""
        a00, a01, a10, a11, c0, c1 = self._pose
        for w in self._warps[self._pose_step:]:
            if w is not None:
                r00, r01, r10, r11, ox, oz = w
                a00, a01, a10, a11 = (r00 * a00 + r01 * a10, r00 * a01 + r01 * a11,
                                      r10 * a00 + r11 * a10, r10 * a01 + r11 * a11)
                c0, c1 = r00 * c0 + r01 * c1 + ox, r10 * c0 + r11 * c1 + oz
        self._pose, self._pose_step = (a00, a01, a10, a11, c0, c1), len(self._warps)
        return self._pose

    def _to_ground(self, x: float, z: float, vx: float, vz: float) -> tuple[float, float, float, float]:
        """A camera-frame position and velocity of the latest step in the ground frame."""
        a00, a01, a10, a11, c0, c1 = self._current_pose()
        det = a00 * a11 - a01 * a10
        i00, i01, i10, i11 = a11 / det, -a01 / det, -a10 / det, a00 / det
        x, z = x - c0, z - c1
        return i00 * x + i01 * z, i10 * x + i11 * z, i00 * vx + i01 * vz, i10 * vx + i11 * vz

    def add(self, rows: np.ndarray, ints: np.ndarray, classes: np.ndarray) -> None:
        """Keep tracks that ended at the latest step.

        Args:
            rows: (L, ≥ 7) float the tracker's rows, ``[x, z, vx, vz, a, b, c, …]`` in the
                current camera frame (m, m/s, m², m²/s, m²/s²); kept whole and not copied
                (:meth:`claim` hands them back): pass an array that is not modified later.
            ints: (L, 3) int64 ``(uid, track id, confirmed at)`` of each (kept as well).
            classes: (L,) int64 footprint class of each.
        """
        time_s = len(self._warps) * self.dt_s
        chi2 = CHI2_2DOF_99
        for k, (row, cls) in enumerate(zip(rows[:, :7].tolist(), classes.tolist())):
            x, z, vx, vz, a, b, c = row
            gx, gz, gvx, gvz = self._to_ground(x, z, vx, vz)
            parked = gvx * gvx + gvz * gvz <= chi2 * c
            gvx, gvz, b2, cg = (0.0, 0.0, 0.0, 0.0) if parked else (gvx, gvz, 2 * b, c)
            x0, z0, tl = gx - gvx * time_s, gz - gvz * time_s, time_s
            if len(self._lost) == len(self._coef):
                self._coef = np.concatenate([self._coef, np.zeros_like(self._coef)])
            self._coef[len(self._lost)] = (
                x0 * x0 + z0 * z0 - chi2 * (a - b2 * tl + cg * tl * tl), 2 * (x0 * gvx + z0 * gvz) - chi2 * (b2 - 2 * cg * tl),
                gvx * gvx + gvz * gvz - chi2 * cg, -2 * x0, -2 * z0, -2 * gvx, -2 * gvz, 1.0)
            self._lost.append((x0, z0, gvx, gvz, a, b2, cg, c, tl, cls))
            self._rows.append(rows[k])
            self._ints.append(ints[k])
            self._live += 1

    def claim(self, state: np.ndarray, cov: np.ndarray, classes: np.ndarray):
        """Match new tracks to the lost ones (rules 1–4 of the module) and take the matched
        ones out of the table.

        Args:
            state: (N, 4) float the new tracks' Kalman states ``(x, z, vx, vz)`` in the current
                camera frame, m and m/s.
            cov: (N, 3) float their covariance terms ``(a, b, c)``: position variance m²,
                position–velocity covariance m²/s, velocity variance m²/s² (per axis).
            classes: (N,) int64 their footprint classes.

        Returns:
            ``(new (M,), rows (M, C), ints (M, 3))``: the indices of the new tracks that
            re-identify a lost track, and that lost track's tracker row and ``(uid, id,
            confirmed at)``; ``new`` is empty when none does (``rows`` and ``ints`` are then
            None).
        """
        if self._live == 0 or len(state) == 0:
            return _NONE
        time_s = len(self._warps) * self.dt_s
        new = []  # per new track: ground position and velocity, variances, class
        for (x, z, vx, vz), (a_new, _, c_new), cls in zip(state.tolist(), cov.tolist(), classes.tolist()):
            new.append((*self._to_ground(x, z, vx, vz), a_new, c_new, cls))
        t = time_s
        features = np.array([(1.0, t, t * t, gx, gz, t * gx, t * gz, gx * gx + gz * gz) for gx, gz, *_ in new]).T
        bound = np.array([CHI2_2DOF_99 * n[4] + _SLACK_M2 for n in new])
        j_cand, n_cand = np.nonzero(np.dot(self._coef[:len(self._lost)], features) <= bound)
        pairs = []
        for j, n in zip(j_cand.tolist(), n_cand.tolist()):
            cost = self._compatible(self._lost[j], time_s, new[n])
            if cost is not None:
                pairs.append((n, j, cost))
        if not pairs:
            return _NONE
        n_idx, j_idx, cost = np.array(pairs).T
        n_idx, j_idx = n_idx.astype(np.int64), j_idx.astype(np.int64)
        if len(set(n_idx.tolist())) < len(pairs) or len(set(j_idx.tolist())) < len(pairs):  # competing claims
            sub_n, n_pos = np.unique(n_idx, return_inverse=True)
            sub_j, j_pos = np.unique(j_idx, return_inverse=True)
            big = np.full((len(sub_n), len(sub_j)), 1e12)
            big[n_pos, j_pos] = cost
            r, c = linear_sum_assignment(big)
            ok = big[r, c] < 1e12
            n_idx, j_idx = sub_n[r][ok], sub_j[c][ok]
        self._coef[j_idx, 0] = np.inf  # claimed: never within a gate again
        self._live -= len(j_idx)
        return n_idx, np.stack([self._rows[j] for j in j_idx.tolist()]), np.stack([self._ints[j] for j in j_idx.tolist()])

    def _compatible(self, lost: tuple, time_s: float, new: tuple) -> float | None:
        """Rules 1–4 exactly, in floats, for one lost track and one new track (ground
        position and velocity, position and velocity variance, class): the squared
        Mahalanobis distance of the centres when they hold, else None."""
        x0, z0, vx, vz, a, b2, c, var_v, t_loss, cls = lost
        gx, gz, gvx, gvz, a_new, c_new, cls_new = new
        if cls != cls_new:
            return None
        dt = time_s - t_loss
        px, pz = x0 + vx * time_s, z0 + vz * time_s
        ex, ez = px - gx, pz - gz
        var = a + dt * (b2 + c * dt) + a_new
        d2 = ex * ex + ez * ez
        if d2 > CHI2_2DOF_99 * var:
            return None
        dvx, dvz = gvx - vx, gvz - vz
        if dvx * dvx + dvz * dvz > CHI2_2DOF_99 * (var_v + c_new):
            return None
        a00, a01, a10, a11, c0, c1 = self._pose
        x, z = a00 * px + a01 * pz + c0, a10 * px + a11 * pz + c1
        x_min, x_max, z_min, z_max = self._bounds
        return d2 / var if x_min <= x < x_max and z_min < z <= z_max else None


_NONE = (np.zeros(0, np.int64), None, None)
