"""Traffic in a synthetic scene: the Intelligent Driver Model along routes, signals, lane changes,
arrivals, and the ego camera (:func:`simulate_scene`). Described in docs/synthetic.md ("The world")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevapps.synth.config import WorldConfig
from bevapps.synth.world.geometry import ROUTE_DS_M, heading_to_rotation_y, right_normal, wrap_angle
from bevapps.synth.world.roads import RoadNetwork, build_road_network
from bevapps.synth.world.vehicles import draw_size, draw_type, uniform
from bevcore.constants import KITTI_FRAME_DT_S
from bevcore.errors import BevappsError

__all__ = ["DT_S", "SceneTrajectory", "simulate_scene"]

DT_S = KITTI_FRAME_DT_S  # one simulation step = one KITTI frame (10 Hz)
# Intelligent Driver Model parameters
_IDM_ACCEL_MPS2 = 1.6
_IDM_DECEL_MPS2 = 2.2
_IDM_HEADWAY_S = 1.3
_IDM_MIN_GAP_M = 2.0
_MAX_DECEL_MPS2 = 8.0
_LOOKAHEAD_M = 60.0
_WINDOW_STRIDE = 2  # leader search every 2 × ROUTE_DS_M along the route


@dataclass(frozen=True, eq=False)
class SceneTrajectory:
    """Recorded frames of one scene, world frame.

    Per frame t (lists of length T): ``track_id[t]`` (K,), ``type_index[t]`` (K,) into
    TYPE_NAMES, ``size_hwl_m[t]`` (K, 3), ``centre_xz_m[t]`` (K, 2), ``rotation_y_rad[t]``
    (K,), ``speed_mps[t]`` (K,). ``world_T_cam``: (T, 4, 4) camera poses (rotation about y
    only, ground at y = +camera_height_m). ``colour_index``: (num_tracks,) per track id.
    """

    network: RoadNetwork
    track_id: list[np.ndarray]
    type_index: list[np.ndarray]
    size_hwl_m: list[np.ndarray]
    centre_xz_m: list[np.ndarray]
    rotation_y_rad: list[np.ndarray]
    speed_mps: list[np.ndarray]
    world_T_cam: np.ndarray
    ego_speed_mps: np.ndarray
    camera_height_m: float

    @property
    def num_frames(self) -> int:
        return len(self.track_id)


class _Traffic:
    """Struct-of-arrays state of the moving vehicles (active rows only)."""

    def __init__(self, net: RoadNetwork):
        self.net = net
        m = max(len(r.points) for r in net.routes)
        self.route_pts = np.stack([np.vstack([r.points, np.repeat(r.points[-1:], m - len(r.points), 0)])
                                   for r in net.routes])
        self.route_tan = np.stack([np.vstack([r.tangents, np.repeat(r.tangents[-1:], m - len(r.points), 0)])
                                   for r in net.routes])
        self.route_len = np.array([r.length_m for r in net.routes])
        self.route_limit = np.array([r.speed_limit_mps for r in net.routes])
        n_stops = max(len(r.stops) for r in net.routes)
        self.stops = np.full((len(net.routes), n_stops, 3), np.nan)
        for i, r in enumerate(net.routes):
            self.stops[i, : len(r.stops)] = r.stops
        cols = ("route", "s", "v", "v0", "length", "width", "height", "type", "track", "d0", "t_lc", "ego")
        self.a = {c: np.zeros(0) for c in cols}

    def __len__(self) -> int:
        return len(self.a["s"])

    def add(self, **kw) -> None:
        for c in self.a:
            self.a[c] = np.append(self.a[c], kw.get(c, 0.0))

    def keep(self, mask: np.ndarray) -> None:
        for c in self.a:
            self.a[c] = self.a[c][mask]

    def pose(self, time_s: float, lc_duration: float) -> tuple[np.ndarray, np.ndarray]:
        """Centres (K, 2) and unit headings (K, 2)."""
        r = self.a["route"].astype(np.int64)
        f = np.clip(self.a["s"] / ROUTE_DS_M, 0, self.route_pts.shape[1] - 1)
        i0 = np.minimum(np.floor(f).astype(np.int64), self.route_pts.shape[1] - 2)
        fr = (f - i0)[:, None]
        p = self.route_pts[r, i0] * (1 - fr) + self.route_pts[r, i0 + 1] * fr
        h = self.route_tan[r, i0] * (1 - fr) + self.route_tan[r, i0 + 1] * fr
        h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
        u = np.clip((time_s - self.a["t_lc"]) / lc_duration, 0, 1)
        d = self.a["d0"] * (1 - (3 * u**2 - 2 * u**3))
        n = right_normal(h)
        # during a lane change the body yaws towards its lateral motion
        d_rate = -self.a["d0"] * 6 * u * (1 - u) / lc_duration
        heading = h * np.maximum(self.a["v"], 0.5)[:, None] + n * d_rate[:, None]
        heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-12)
        return p + n * d[:, None], heading


def _idm(v, v0, gap, dv):
    s_star = _IDM_MIN_GAP_M + np.maximum(0.0, v * _IDM_HEADWAY_S + v * dv / (2 * math.sqrt(_IDM_ACCEL_MPS2 * _IDM_DECEL_MPS2)))
    return _IDM_ACCEL_MPS2 * (1 - (v / np.maximum(v0, 0.1)) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)


class _Spawner:
    """Adds vehicles to a :class:`_Traffic`, drawing their types, sizes and desired speeds from the
    scene's generator; numbers the moving vehicles' tracks in spawn order."""

    def __init__(self, rng: np.random.Generator, cfg: WorldConfig, tr: _Traffic) -> None:
        self.rng, self.cfg, self.tr = rng, cfg, tr
        self.next_track = 0

    def add(self, route: int, s: float, v0: float, ego: bool = False) -> None:
        t = 0 if ego else draw_type(self.rng, self.cfg)
        size = np.array([1.5, 1.8, 4.6]) if ego else draw_size(self.rng, t)
        self.tr.add(route=route, s=s, v=min(v0, v0 * 0.9), v0=v0, length=size[2], width=size[1], height=size[0],
                    type=t, track=-1 if ego else self.next_track, d0=0.0, t_lc=-1e9, ego=1.0 if ego else 0.0)
        if not ego:
            self.next_track += 1

    def desired(self, route: int) -> float:
        limit = self.tr.net.routes[route].speed_limit_mps
        return limit * max(0.5, 1 + self.cfg.desired_speed_sigma * float(self.rng.standard_normal()))

    def populate(self) -> None:
        """The initial population along each entry's first route."""
        net, rng = self.tr.net, self.rng
        for group, flow in net.entries:
            r0 = group[0]
            v_mean = net.routes[r0].speed_limit_mps
            s = float(rng.exponential(v_mean / max(flow, 1e-3)))
            while s < net.routes[r0].length_m - 10:
                self.add(int(rng.choice(group)) if s < 5 else r0, s, self.desired(r0))
                s += max(10.0, float(rng.exponential(v_mean / max(flow, 1e-3))))

    def insert_ego(self, time_s: float) -> None:
        """The ego at its start on its route, clearing its spot."""
        net, tr, cfg = self.tr.net, self.tr, self.cfg
        ego_pos = net.routes[net.ego_route].points[int(net.ego_start_s_m / ROUTE_DS_M)]
        p, _ = tr.pose(time_s, cfg.lane_change_duration_s)
        clear = np.hypot(*(p - ego_pos).T) > 9.0 if len(tr) else np.zeros(0, bool)
        tr.keep(clear)
        ego_v0 = net.speed_limit_mps * uniform(self.rng, cfg.ego_speed_factor)
        self.add(net.ego_route, net.ego_start_s_m, ego_v0, ego=True)

    def arrivals(self, time_s: float) -> None:
        """Poisson arrivals at the entries whose start is free (the draws are made whatever the
        state, so the stream of random numbers does not depend on it)."""
        net, tr, cfg, rng = self.tr.net, self.tr, self.cfg, self.rng
        draws = rng.random(len(net.entries))
        choice = rng.random(len(net.entries))
        p, _ = tr.pose(time_s, cfg.lane_change_duration_s)
        for e, (group, flow) in enumerate(net.entries):
            if draws[e] >= flow * DT_S:
                continue
            start = net.routes[group[0]].points[0]
            if len(tr) and np.hypot(*(p - start).T).min() < 15.0:
                continue
            probs = np.array([1 - cfg.turn_probability] + [cfg.turn_probability / max(1, len(group) - 1)] * (len(group) - 1))
            if len(group) == 1:
                probs = np.ones(1)
            r = group[int(np.searchsorted(np.cumsum(probs / probs.sum()), choice[e]))] if len(group) > 1 else group[0]
            self.add(r, 0.0, self.desired(r))


def _following_accelerations(tr: _Traffic, p: np.ndarray, h: np.ndarray) -> np.ndarray:
    """IDM accelerations (K,) behind each vehicle's leader: the nearest vehicle ahead along its route
    that overlaps it laterally, searched among the pairs that are near, ahead and heading the same way."""
    a = tr.a
    route = a["route"].astype(np.int64)
    K = len(tr)
    rel = p[None, :, :] - p[:, None, :]
    along = (rel * h[:, None, :]).sum(-1)
    aligned = (h[:, None, :] * h[None, :, :]).sum(-1) > 0.3
    pair = aligned & (along > -1.0) & (along < _LOOKAHEAD_M + 10.0) & (np.abs(rel).max(-1) < _LOOKAHEAD_M + 10.0)
    np.fill_diagonal(pair, False)
    acc = _idm(a["v"], a["v0"], np.full(K, 1e6), np.zeros(K))
    pi, pj = np.nonzero(pair)
    if len(pi):
        win = (a["s"][pi] / ROUTE_DS_M).astype(np.int64)[:, None] + np.arange(0, int(_LOOKAHEAD_M / ROUTE_DS_M),
                                                                            _WINDOW_STRIDE)
        win = np.minimum(win, tr.route_pts.shape[1] - 1)
        dist = np.linalg.norm(tr.route_pts[route[pi, None], win] - p[pj, None, :], axis=-1)  # (P, W)
        kmin = dist.argmin(axis=1)
        lat = dist[np.arange(len(pi)), kmin]
        half_l = (a["length"][pi] + a["length"][pj]) / 2
        gap = np.where(kmin == 0, along[pi, pj], kmin * _WINDOW_STRIDE * ROUTE_DS_M) - half_l
        cand = (lat < (a["width"][pi] + a["width"][pj]) / 2 + 0.3) & (along[pi, pj] > 0)
        if cand.any():
            ci, cj = pi[cand], pj[cand]
            acc_pair = _idm(a["v"][ci], a["v0"][ci], gap[cand], a["v"][ci] - a["v"][cj])
            np.minimum.at(acc, ci, acc_pair)
    return acc


def _stop_at_red(tr: _Traffic, acc: np.ndarray, time_s: float) -> None:
    """Lower ``acc`` (K,) in place for vehicles that can stop at a red signal's stop line ahead
    (the stops of each vehicle's route, padded with NaN)."""
    if not tr.stops.shape[1]:
        return
    a, net = tr.a, tr.net
    st = tr.stops[a["route"].astype(np.int64)]  # (K, S, 3)
    green = np.array([[jn.green(0, time_s), jn.green(1, time_s)] for jn in net.junctions] or [[True, True]])
    jn_i = np.nan_to_num(st[..., 1]).astype(np.int64)
    gr_i = np.nan_to_num(st[..., 2]).astype(np.int64)
    dist_m = st[..., 0] - a["s"][:, None] - a["length"][:, None] / 2
    red = ~green[jn_i, gr_i] & np.isfinite(st[..., 0])
    can_stop = dist_m >= a["v"][:, None] ** 2 / (2 * 4.0) - 1.0
    active = red & can_stop & (dist_m >= -0.5) & (dist_m <= 80.0)
    if active.any():
        ks, ss = np.nonzero(active)
        acc_stop = _idm(a["v"][ks], a["v0"][ks], np.maximum(dist_m[ks, ss], 0.1), a["v"][ks])
        np.minimum.at(acc, ks, acc_stop)


def _lane_changes(rng: np.random.Generator, cfg: WorldConfig, tr: _Traffic, lanes: dict[tuple[int, int], int],
                  p: np.ndarray, time_s: float) -> None:
    """Lane changes on plain multi-lane routes when the target lane is free around the vehicle
    (updates the traffic state in place)."""
    a, net = tr.a, tr.net
    route = a["route"].astype(np.int64)
    K = len(tr)
    lc_draw = rng.random(K)
    lc_dir = rng.choice([-1, 1], size=K)
    for i in np.flatnonzero((lc_draw < cfg.lane_change_rate_per_s * DT_S) & (a["ego"] == 0)):
        lane = net.routes[route[i]].lane
        if lane is None or time_s - a["t_lc"][i] < cfg.lane_change_duration_s * 2:
            continue
        target = lanes.get((lane[0], lane[1] + int(lc_dir[i])))
        if target is None:
            continue
        tp = net.routes[target].points
        k0 = int(a["s"][i] / ROUTE_DS_M)
        lo, hi = max(0, k0 - 40), min(len(tp), k0 + 40)
        kk = lo + int(np.argmin(np.hypot(*(tp[lo:hi] - p[i]).T)))
        if kk >= len(tp) - 40:
            continue
        others = np.delete(np.arange(K), i)
        relo = p[others] - tp[kk]
        al = relo @ net.routes[target].tangents[kk]
        la = relo @ right_normal(net.routes[target].tangents[kk])
        if np.any((np.abs(al) < 14.0 + a["v"][i]) & (np.abs(la) < 1.6)):
            continue
        off = float((p[i] - tp[kk]) @ right_normal(net.routes[target].tangents[kk]))
        a["route"][i], a["s"][i], a["d0"][i], a["t_lc"][i] = target, kk * ROUTE_DS_M, off, time_s


def _step(rng: np.random.Generator, cfg: WorldConfig, tr: _Traffic, lanes: dict[tuple[int, int], int],
          time_s: float) -> None:
    """Advance the moving vehicles by one step: accelerations (leaders, red signals), lane changes,
    drifting desired speeds, integration; vehicles past their route's end leave."""
    p, h = tr.pose(time_s, cfg.lane_change_duration_s)
    acc = _following_accelerations(tr, p, h)
    _stop_at_red(tr, acc, time_s)
    acc = np.clip(acc, -_MAX_DECEL_MPS2, _IDM_ACCEL_MPS2)
    _lane_changes(rng, cfg, tr, lanes, p, time_s)
    a = tr.a
    K = len(tr)
    # desired speeds drift
    sc = rng.random(K) < cfg.speed_change_rate_per_s * DT_S
    fac = 1 + cfg.desired_speed_sigma * rng.standard_normal(K)
    change = sc & (a["ego"] == 0)
    lim = tr.route_limit[a["route"].astype(np.int64)]
    a["v0"] = np.where(change, lim * np.maximum(0.5, fac), a["v0"])
    # integrate
    a["v"] = np.maximum(0.0, a["v"] + acc * DT_S)
    a["s"] = a["s"] + a["v"] * DT_S
    tr.keep((a["s"] < tr.route_len[a["route"].astype(np.int64)] - 1.0) | (a["ego"] > 0))


def _camera_pose(ego_xz_m: np.ndarray, ego_heading: np.ndarray, forward_offset_m: float) -> np.ndarray:
    """(4, 4) ``world_T_cam`` of the ego camera: ``forward_offset_m`` ahead of the ego's centre,
    rotated about y only."""
    cam_xz = ego_xz_m + ego_heading * forward_offset_m
    psi = math.atan2(ego_heading[0], ego_heading[1])
    T = np.eye(4)
    c, s_ = math.cos(psi), math.sin(psi)
    T[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]
    T[0, 3], T[2, 3] = cam_xz
    return T


def _record(rec: dict[str, list[np.ndarray]], tr: _Traffic, p: np.ndarray, h: np.ndarray) -> None:
    """Append one frame's moving vehicles (not the ego) and parked cars to ``rec``."""
    a, net = tr.a, tr.net
    others = a["ego"] == 0
    n_park = len(net.parked_xz_m)
    rec["track"].append(np.concatenate([a["track"][others].astype(np.int64), 1_000_000 + np.arange(n_park)]))
    rec["type"].append(np.concatenate([a["type"][others].astype(np.int64), net.parked_type]))
    rec["size"].append(np.concatenate([np.stack([a["height"], a["width"], a["length"]], 1)[others],
                                       net.parked_size_hwl_m]))
    rec["xz"].append(np.concatenate([p[others], net.parked_xz_m]))
    rec["ry"].append(np.concatenate([heading_to_rotation_y(h[others]), net.parked_rotation_y_rad]))
    rec["v"].append(np.concatenate([a["v"][others], np.zeros(n_park)]))


def simulate_scene(rng: np.random.Generator, cfg: WorldConfig, num_frames: int) -> SceneTrajectory:
    """Build a road network and run traffic for ``num_frames`` frames at 10 Hz (after a warm-up).

    Args:
        rng: the scene's generator (the network is drawn first, then the traffic, in a fixed order).
        cfg: the world's ranges and probabilities.
        num_frames: frames to record (≥ 1); the ego is inserted at frame 0, after
            ``cfg.warmup_s`` of traffic.

    Returns:
        The :class:`SceneTrajectory`, world frame.

    Raises:
        BevappsError: if ``num_frames`` < 1.
    """
    if num_frames < 1:
        raise BevappsError(f"num_frames must be >= 1, got {num_frames!r}")
    ego_distance = num_frames * DT_S * cfg.speed_limit_mps[1] * cfg.ego_speed_factor[1] * 1.1 + 20.0
    net = build_road_network(rng, cfg, ego_distance)
    tr = _Traffic(net)
    spawner = _Spawner(rng, cfg, tr)
    spawner.populate()
    warm = int(round(cfg.warmup_s / DT_S))
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("track", "type", "size", "xz", "ry", "v")}
    cam_poses, ego_v = [], []
    lanes = {r.lane: i for i, r in enumerate(net.routes) if r.lane is not None}
    for step in range(-warm, num_frames):
        time_s = step * DT_S
        if step == 0:
            spawner.insert_ego(time_s)
        spawner.arrivals(time_s)
        if not len(tr):
            continue
        _step(rng, cfg, tr, lanes, time_s)
        if step < 0:
            continue
        p, h = tr.pose(time_s + DT_S, cfg.lane_change_duration_s)
        ego = int(np.flatnonzero(tr.a["ego"] > 0)[0])
        cam_poses.append(_camera_pose(p[ego], h[ego], cfg.camera_forward_offset_m))
        ego_v.append(tr.a["v"][ego])
        _record(rec, tr, p, h)
    # number tracks 0… by spawn order (moving vehicles), parked cars after them
    all_ids = np.unique(np.concatenate(rec["track"])) if rec["track"] else np.zeros(0, np.int64)
    remap = {int(t): i for i, t in enumerate(all_ids)}
    tracks = [np.array([remap[int(t)] for t in ids], dtype=np.int64) for ids in rec["track"]]
    return SceneTrajectory(
        network=net, track_id=tracks, type_index=rec["type"], size_hwl_m=rec["size"], centre_xz_m=rec["xz"],
        rotation_y_rad=[wrap_angle(r) for r in rec["ry"]], speed_mps=rec["v"], world_T_cam=np.stack(cam_poses),
        ego_speed_mps=np.array(ego_v), camera_height_m=cfg.camera_height_m,
    )
