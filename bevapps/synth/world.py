"""A seeded procedural driving world: roads, junctions, parked cars and lane-following traffic.

Everything is in a 2-D world frame on the ground plane, metres, with the axes of the KITTI
camera seen from above: ``x`` to the right, ``z`` forward (the world is the ego camera's
frame at an arbitrary start; the writer re-bases poses on frame 0). Headings are KITTI
``rotation_y`` angles (length axis along ``(cos ry, −sin ry)`` in ``(x, z)``).

* **Roads.** A main road whose centreline is a chain of straight pieces and circular arcs,
  with 1–4 lanes in the ego's direction, 0–4 oncoming lanes, optional parking strips and
  sidewalks on both sides. Straight pieces may carry an X- or T-junction with a cross road
  (one lane each way) at 90° ± jitter.
* **Routes.** Every moving vehicle follows a *route*, a polyline resampled every
  :data:`ROUTE_DS_M`: a main-road lane, a cross road straight through a junction, or a
  right turn (main → cross arm, cross arm → main), built with circular fillets.
* **Traffic.** The Intelligent Driver Model along each route; the leader of a vehicle is
  the nearest vehicle ahead that overlaps its route laterally and heads the same way,
  whatever route it is on (so merges, turns and lane changes need no special cases).
  Signals at junctions alternate main/cross green with an all-red clearance; vehicles stop
  at stop lines when they can. Lane changes on multi-lane roads when the target lane is
  free; desired speeds drift. Vehicles enter at route starts (Poisson arrivals) and leave
  at route ends; a warm-up precedes frame 0 so that traffic is in a steady state.
* **Ego.** A vehicle in the same simulation, in one of the main road's forward lanes; the
  camera sits ``camera_forward_offset_m`` ahead of its centre, ``camera_height_m`` above
  the ground.

:func:`simulate_scene` returns a :class:`SceneTrajectory`: per frame, the boxes of all
vehicles (moving and parked) in the world frame, and the ego camera pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevapps.synth.config import WorldConfig
from layout.errors import BevappsError

__all__ = [
    "DT_S",
    "ROUTE_DS_M",
    "TYPE_NAMES",
    "Junction",
    "RoadNetwork",
    "Route",
    "SceneTrajectory",
    "build_road_network",
    "heading_to_rotation_y",
    "resample_polyline",
    "simulate_scene",
]

DT_S = 0.1  # KITTI's 10 Hz
ROUTE_DS_M = 0.5
TYPE_NAMES = ("Car", "Van", "Truck")
# KITTI-like mean size (h, w, l) and standard deviation per type, metres
_TYPE_SIZE_HWL_M = np.array([[1.53, 1.63, 3.88], [2.15, 1.90, 5.05], [3.20, 2.55, 9.5]])
_TYPE_SIZE_SIGMA_M = np.array([[0.12, 0.09, 0.40], [0.20, 0.10, 0.50], [0.35, 0.15, 1.8]])
# Intelligent Driver Model parameters
_IDM_ACCEL_MPS2 = 1.6
_IDM_DECEL_MPS2 = 2.2
_IDM_HEADWAY_S = 1.3
_IDM_MIN_GAP_M = 2.0
_MAX_DECEL_MPS2 = 8.0
_LOOKAHEAD_M = 60.0
_WINDOW_STRIDE = 2  # leader search every 2 × ROUTE_DS_M along the route
_ALL_RED_S = 3.0


# -- polylines ------------------------------------------------------------------------------------


def resample_polyline(points_xz_m: np.ndarray, ds_m: float = ROUTE_DS_M) -> np.ndarray:
    """(M, 2) polyline → (M', 2) points every ``ds_m`` of arc length (first and last kept)."""
    p = np.asarray(points_xz_m, dtype=np.float64)
    seg = np.hypot(*np.diff(p, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) < 2:
        raise BevappsError(f"a polyline needs two distinct points, got {len(p)}")
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    n = max(2, int(math.floor(s[-1] / ds_m)) + 1)
    t = np.minimum(np.arange(n) * ds_m, s[-1])
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def _tangents(points: np.ndarray) -> np.ndarray:
    d = np.gradient(points, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _right_normal(d: np.ndarray) -> np.ndarray:
    """Right-hand normal of directions (..., 2) in (x, z): (dx, dz) → (dz, −dx)."""
    return np.stack([d[..., 1], -d[..., 0]], axis=-1)


def heading_to_rotation_y(direction_xz: np.ndarray) -> np.ndarray:
    """KITTI rotation_y of a length axis pointing along ``direction_xz`` (..., 2)."""
    d = np.asarray(direction_xz, dtype=np.float64)
    return np.arctan2(-d[..., 1], d[..., 0])


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _project_s(points: np.ndarray, xz: np.ndarray) -> float:
    """Arc length (resampled polyline ``points``) of the vertex nearest to ``xz``."""
    return float(np.argmin(np.hypot(*(points - xz).T))) * ROUTE_DS_M


# -- network --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Route:
    """A path vehicles follow: points (M, 2) every ROUTE_DS_M, tangents (M, 2).

    ``stops``: (S, 3) rows ``(s_m, junction, group)`` — a stop line at arc length s, obeying
    junction ``junction``'s signal for ``group`` (0 = main road, 1 = cross road).
    ``lane``: (direction ±1, lane index) for plain main-road lanes, else None (no lane changes).
    ``entry``: index of the entry (spawn point) this route starts from.
    """

    points: np.ndarray
    tangents: np.ndarray
    stops: np.ndarray
    lane: tuple[int, int] | None
    entry: int
    speed_limit_mps: float

    @property
    def length_m(self) -> float:
        return (len(self.points) - 1) * ROUTE_DS_M


@dataclass(frozen=True)
class Junction:
    """A junction on the main road at centreline arc length ``s_m``.

    ``arms``: +1 (right arm), −1 (left arm) or both; ``direction_xz`` points along the right
    arm (the left arm is its opposite). Signal: main green for ``[0, green_s − 3)`` of each
    ``cycle_s`` (shifted by ``offset_s``), cross green for ``[green_s, cycle_s − 3)``.
    """

    s_m: float
    centre_xz_m: tuple[float, float]
    direction_xz: tuple[float, float]
    arms: tuple[int, ...]
    lane_width_m: float
    sidewalk_width_m: float
    speed_limit_mps: float
    cycle_s: float
    green_s: float
    offset_s: float

    def green(self, group: int, time_s: float) -> bool:
        phase = (time_s + self.offset_s) % self.cycle_s
        if group == 0:
            return phase < self.green_s - _ALL_RED_S
        return self.green_s <= phase < self.cycle_s - _ALL_RED_S


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """The static world of one scene.

    centreline: (M, 2) main-road centreline every ROUTE_DS_M; lane_width_m; forward_lanes,
    backward_lanes; parking (right, left) booleans; sidewalk_width_m; junctions; routes;
    entries: per entry, (route indices, arrival rate 1/s); ego_route: the ego's route;
    ego_start_s_m: ego's arc length at frame 0; parked cars: parked_xz_m (P, 2),
    parked_rotation_y_rad (P,), parked_type (P,) into TYPE_NAMES, parked_size_hwl_m (P, 3).
    """

    centreline: np.ndarray
    lane_width_m: float
    forward_lanes: int
    backward_lanes: int
    parking: tuple[bool, bool]
    parking_width_m: float
    sidewalk_width_m: float
    speed_limit_mps: float
    junctions: tuple[Junction, ...]
    routes: tuple[Route, ...]
    entries: tuple[tuple[tuple[int, ...], float], ...]
    ego_route: int
    ego_start_s_m: float
    parked_xz_m: np.ndarray
    parked_rotation_y_rad: np.ndarray
    parked_type: np.ndarray
    parked_size_hwl_m: np.ndarray

    @property
    def right_width_m(self) -> float:
        """Carriageway width right of the centreline (forward lanes + parking)."""
        return self.forward_lanes * self.lane_width_m + (self.parking_width_m if self.parking[0] else 0.0)

    @property
    def left_width_m(self) -> float:
        return self.backward_lanes * self.lane_width_m + (self.parking_width_m if self.parking[1] else 0.0)

    @property
    def centreline_tangents(self) -> np.ndarray:
        return _tangents(self.centreline)


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _centreline(rng: np.random.Generator, cfg: WorldConfig, length_m: float, first_straight_m: float):
    """Chain of straight pieces and arcs; returns points every ROUTE_DS_M and straight pieces (s0, s1)."""
    line = np.zeros((1, 2))
    heading = math.pi / 2  # atan2(dz, dx): forward = +z
    s = 0.0
    straights = []
    first = True
    while s < length_m:
        L = max(first_straight_m, _uniform(rng, cfg.straight_length_m)) if first else _uniform(rng, cfg.straight_length_m)
        n = int(L / ROUTE_DS_M)
        d = np.array([math.cos(heading), math.sin(heading)])
        line = np.vstack([line, line[-1] + np.arange(1, n + 1)[:, None] * ROUTE_DS_M * d])
        straights.append((s, s + n * ROUTE_DS_M))
        s += n * ROUTE_DS_M
        first = False
        if s < length_m and rng.random() < cfg.curve_probability:
            R = _uniform(rng, cfg.curve_radius_m)
            ang = _uniform(rng, cfg.curve_angle_rad) * (1 if rng.random() < 0.5 else -1)
            n = max(1, int(abs(ang) * R / ROUTE_DS_M))
            p0 = line[-1]
            left = np.array([-math.sin(heading), math.cos(heading)])
            c = p0 + np.sign(ang) * R * left  # centre on the turning side
            phi0 = math.atan2(p0[1] - c[1], p0[0] - c[0])
            phis = phi0 + (ang / n) * np.arange(1, n + 1)
            line = np.vstack([line, c + R * np.stack([np.cos(phis), np.sin(phis)], axis=1)])
            heading += ang
            s += n * ROUTE_DS_M
    line = resample_polyline(line)
    return line, straights


def _offset_line(centre: np.ndarray, offset_m: float) -> np.ndarray:
    return resample_polyline(centre + _right_normal(_tangents(centre)) * offset_m)


def _fillet(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray, radius_m: float):
    """Right-turn fillet from line (p1, d1) into line (p2, d2): (T1, arc points, T2)."""
    # intersection p1 + a d1 = p2 + b d2
    A = np.array([d1, -d2]).T
    a, _ = np.linalg.solve(A, p2 - p1)
    X = p1 + a * d1
    theta = math.acos(float(np.clip(np.dot(d1, d2), -1, 1)))
    t = radius_m * math.tan(theta / 2)
    T1, T2 = X - d1 * t, X + d2 * t
    c = T1 + radius_m * _right_normal(d1)
    phi1 = math.atan2(d1[1], d1[0])
    n = max(2, int(theta * radius_m / ROUTE_DS_M))
    phis = phi1 - theta * np.arange(n + 1) / n
    arc = c + radius_m * np.stack([-np.sin(phis), np.cos(phis)], axis=1)
    return T1, arc, T2


def _route(points: np.ndarray, stops: list[tuple[float, int, int]], lane, entry: int, limit: float) -> Route:
    pts = resample_polyline(points)
    st = np.array(stops, dtype=np.float64).reshape(-1, 3)
    return Route(pts, _tangents(pts), st, lane, entry, limit)


def build_road_network(rng: np.random.Generator, cfg: WorldConfig, ego_distance_m: float) -> RoadNetwork:
    """Draw one scene's roads, routes, entries and parked cars.

    ``ego_distance_m``: how far the ego may drive during the recorded frames (the roads
    extend 120 m behind its start and 170 m beyond that).
    """
    back_m, ahead_m = 120.0, 170.0
    length = back_m + ego_distance_m + ahead_m
    centre, straights = _centreline(rng, cfg, length, first_straight_m=back_m + 10.0)
    tang = _tangents(centre)
    normal = _right_normal(tang)
    total_s = (len(centre) - 1) * ROUTE_DS_M
    w = _uniform(rng, cfg.lane_width_m)
    n_fwd = int(rng.choice(cfg.forward_lanes_choices))
    n_back = int(rng.choice(cfg.backward_lanes_choices))
    parking = (bool(rng.random() < cfg.parking_probability), bool(rng.random() < cfg.parking_probability))
    sidewalk = _uniform(rng, cfg.sidewalk_width_m)
    limit = _uniform(rng, cfg.speed_limit_mps)

    # junctions on straight pieces, away from their ends and from the scene's ends
    junctions: list[Junction] = []
    for s0, s1 in straights:
        lo, hi = max(s0 + 25.0, 40.0), min(s1 - 25.0, total_s - 60.0)
        if hi <= lo or rng.random() >= cfg.junction_probability:
            continue
        sj = round(_uniform(rng, (lo, hi)) / ROUTE_DS_M) * ROUTE_DS_M
        k = int(round(sj / ROUTE_DS_M))
        beta = math.pi / 2 + float(rng.uniform(-1, 1)) * cfg.junction_angle_jitter_rad
        u = math.cos(beta) * tang[k] + math.sin(beta) * normal[k]
        arms = (1, -1) if rng.random() >= cfg.t_junction_share else ((1,) if rng.random() < 0.5 else (-1,))
        cycle = _uniform(rng, cfg.signal_cycle_s)
        junctions.append(Junction(
            s_m=sj, centre_xz_m=tuple(centre[k]), direction_xz=tuple(u / np.linalg.norm(u)), arms=arms,
            lane_width_m=_uniform(rng, cfg.cross_lane_width_m), sidewalk_width_m=_uniform(rng, cfg.sidewalk_width_m),
            speed_limit_mps=_uniform(rng, cfg.cross_speed_limit_mps), cycle_s=cycle,
            green_s=cycle * _uniform(rng, cfg.main_green_share), offset_s=float(rng.uniform(0, cycle)),
        ))

    routes: list[Route] = []
    entries: list[tuple[list[int], float]] = []
    right_w = n_fwd * w + (cfg.parking_width_m if parking[0] else 0.0)
    left_w = n_back * w + (cfg.parking_width_m if parking[1] else 0.0)

    def lane_points(direction: int, i: int) -> np.ndarray:
        pts = _offset_line(centre, direction * (i + 0.5) * w)
        return pts if direction > 0 else pts[::-1].copy()

    def main_stops(pts: np.ndarray, direction: int, until_s: float = math.inf) -> list[tuple[float, int, int]]:
        out = []
        for j, jn in enumerate(junctions):
            k = int(round(jn.s_m / ROUTE_DS_M))
            stop_c = centre[min(len(centre) - 1, max(0, k - direction * int((jn.lane_width_m + 2.5) / ROUTE_DS_M)))]
            s = _project_s(pts, stop_c + normal[k] * direction * 0.5 * w)
            if s < until_s:
                out.append((s, j, 0))
        return sorted(out)

    ego_route = -1
    for direction, n_lanes in ((1, n_fwd), (-1, n_back)):
        for i in range(n_lanes):
            pts = lane_points(direction, i)
            entry = len(entries)
            group = [len(routes)]
            routes.append(_route(pts, main_stops(pts, direction), (direction, i), entry, limit))
            if direction > 0 and ego_route < 0 and i == int(rng.integers(0, n_lanes)):
                ego_route = group[0]
            # right turns from the outermost lane into the arm on that side
            if i == n_lanes - 1:
                for j, jn in enumerate(junctions):
                    arm = 1 if direction > 0 else -1
                    if arm not in jn.arms:
                        continue
                    u = np.array(jn.direction_xz) * arm
                    q = np.array(jn.centre_xz_m)
                    k = int(round(jn.s_m / ROUTE_DS_M))
                    d1 = tang[k] * direction
                    p1 = centre[k] + normal[k] * direction * (i + 0.5) * w
                    p2 = q + _right_normal(u) * 0.5 * jn.lane_width_m
                    T1, arc, T2 = _fillet(p1, d1, p2, u, cfg.turn_radius_m + (right_w if direction > 0 else left_w) - (i + 0.5) * w)
                    s1 = _project_s(pts, T1)
                    head = pts[: int(s1 / ROUTE_DS_M) + 1]
                    tail = T2 + u * np.linspace(0, cfg.cross_arm_length_m - np.dot(T2 - q, u), 40)[1:, None]
                    r_pts = np.vstack([head, arc, tail])
                    routes.append(_route(r_pts, main_stops(pts, direction, until_s=s1 + 1.0), None, entry, limit))
                    group.append(len(routes) - 1)
            flow = _uniform(rng, cfg.flow_per_lane_vps)
            entries.append((group, flow))
    if ego_route < 0:
        ego_route = 0

    # cross roads: each arm's incoming lane goes straight through (X) or turns right onto the main road
    for j, jn in enumerate(junctions):
        q = np.array(jn.centre_xz_m)
        k = int(round(jn.s_m / ROUTE_DS_M))
        L = cfg.cross_arm_length_m
        for arm in jn.arms:
            u = np.array(jn.direction_xz) * arm  # away from the junction
            d_in = -u
            lane_off = _right_normal(d_in) * 0.5 * jn.lane_width_m
            start = q + u * L + lane_off
            main_w = right_w if arm > 0 else left_w
            stop = (L - main_w - 2.0, j, 1)
            entry = len(entries)
            group = []
            if -arm in jn.arms:  # straight through
                routes.append(_route(np.array([start, q - u * L + lane_off]), [stop], None, entry, jn.speed_limit_mps))
                group.append(len(routes) - 1)
            # right turn: from the right arm onto forward lanes, from the left arm onto backward lanes
            direction = 1 if arm > 0 else -1
            n_lanes = n_fwd if direction > 0 else n_back
            if n_lanes > 0:
                i = n_lanes - 1
                pts = lane_points(direction, i)
                d2 = tang[k] * direction
                p2 = centre[k] + normal[k] * direction * (i + 0.5) * w
                T1, arc, T2 = _fillet(start, d_in, p2, d2, cfg.turn_radius_m)
                s2 = _project_s(pts, T2)
                tail = pts[int(math.ceil(s2 / ROUTE_DS_M)) + 1:]
                r_pts = np.vstack([[start], [T1], arc, tail])
                routes.append(_route(r_pts, [stop], None, entry, limit))
                group.append(len(routes) - 1)
            if group:
                entries.append((group, _uniform(rng, cfg.cross_flow_vps)))

    ego_start = _project_s(routes[ego_route].points, centre[int(back_m / ROUTE_DS_M)])

    # parked cars along the parking strips, not near junctions
    pxz, pyaw, ptype, psize = [], [], [], []
    near_junction = np.zeros(len(centre), bool)
    idx = np.arange(len(centre)) * ROUTE_DS_M
    for jn in junctions:
        near_junction |= np.abs(idx - jn.s_m) < jn.lane_width_m + jn.sidewalk_width_m + 10.0
    for side, present in ((1, parking[0]), (-1, parking[1])):
        if not present:
            continue
        inner = (n_fwd if side > 0 else n_back) * w
        offset = side * (inner + cfg.parking_width_m / 2)
        s = float(rng.uniform(0, 10))
        while s < total_s - 5:
            t = _draw_type(rng, cfg, parked=True)
            size = _draw_size(rng, t)
            s_mid = s + size[2] / 2
            if s_mid >= total_s:
                break
            k = int(s_mid / ROUTE_DS_M)
            if not near_junction[k]:
                facing = side if rng.random() > 0.1 else -side
                pxz.append(centre[k] + normal[k] * (offset + float(rng.normal(0, 0.12))))
                pyaw.append(float(heading_to_rotation_y(tang[k] * facing)) + float(rng.normal(0, 0.04)))
                ptype.append(t)
                psize.append(size)
            gap = _uniform(rng, cfg.parked_gap_m)
            if rng.random() < cfg.parked_empty_probability:
                gap += _uniform(rng, cfg.parked_empty_m)
            s += size[2] + gap

    return RoadNetwork(
        centreline=centre, lane_width_m=w, forward_lanes=n_fwd, backward_lanes=n_back, parking=parking,
        parking_width_m=cfg.parking_width_m, sidewalk_width_m=sidewalk, speed_limit_mps=limit,
        junctions=tuple(junctions), routes=tuple(routes),
        entries=tuple((tuple(g), float(f)) for g, f in entries), ego_route=ego_route, ego_start_s_m=ego_start,
        parked_xz_m=np.array(pxz).reshape(-1, 2), parked_rotation_y_rad=_wrap(np.array(pyaw, dtype=np.float64)),
        parked_type=np.array(ptype, dtype=np.int64), parked_size_hwl_m=np.array(psize).reshape(-1, 3),
    )


def _draw_type(rng: np.random.Generator, cfg: WorldConfig, parked: bool = False) -> int:
    p = np.array([cfg.car_share, cfg.van_share, cfg.truck_share * (0.3 if parked else 1.0)])
    return int(rng.choice(3, p=p / p.sum()))


def _draw_size(rng: np.random.Generator, type_index: int) -> np.ndarray:
    m, sd = _TYPE_SIZE_HWL_M[type_index], _TYPE_SIZE_SIGMA_M[type_index]
    return np.clip(m + sd * rng.standard_normal(3), 0.6 * m, 1.5 * m)


# -- simulation -----------------------------------------------------------------------------------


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
        n = _right_normal(h)
        # during a lane change the body yaws towards its lateral motion
        d_rate = -self.a["d0"] * 6 * u * (1 - u) / lc_duration
        heading = h * np.maximum(self.a["v"], 0.5)[:, None] + n * d_rate[:, None]
        heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-12)
        return p + n * d[:, None], heading


def _idm(v, v0, gap, dv):
    s_star = _IDM_MIN_GAP_M + np.maximum(0.0, v * _IDM_HEADWAY_S + v * dv / (2 * math.sqrt(_IDM_ACCEL_MPS2 * _IDM_DECEL_MPS2)))
    return _IDM_ACCEL_MPS2 * (1 - (v / np.maximum(v0, 0.1)) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)


def simulate_scene(rng: np.random.Generator, cfg: WorldConfig, num_frames: int) -> SceneTrajectory:
    """Build a road network and run traffic for ``num_frames`` frames at 10 Hz (after a warm-up)."""
    if num_frames < 1:
        raise BevappsError(f"num_frames must be >= 1, got {num_frames!r}")
    ego_distance = num_frames * DT_S * cfg.speed_limit_mps[1] * cfg.ego_speed_factor[1] * 1.1 + 20.0
    net = build_road_network(rng, cfg, ego_distance)
    tr = _Traffic(net)
    next_track = 0

    def new_vehicle(route: int, s: float, v0: float, ego: bool = False) -> None:
        nonlocal next_track
        t = 0 if ego else _draw_type(rng, cfg)
        size = np.array([1.5, 1.8, 4.6]) if ego else _draw_size(rng, t)
        tr.add(route=route, s=s, v=min(v0, v0 * 0.9), v0=v0, length=size[2], width=size[1], height=size[0],
               type=t, track=-1 if ego else next_track, d0=0.0, t_lc=-1e9, ego=1.0 if ego else 0.0)
        if not ego:
            next_track += 1

    def desired(route: int) -> float:
        return net.routes[route].speed_limit_mps * max(0.5, 1 + cfg.desired_speed_sigma * float(rng.standard_normal()))

    # initial population along each entry's first route
    for group, flow in net.entries:
        r0 = group[0]
        v_mean = net.routes[r0].speed_limit_mps
        s = float(rng.exponential(v_mean / max(flow, 1e-3)))
        while s < net.routes[r0].length_m - 10:
            new_vehicle(int(rng.choice(group)) if s < 5 else r0, s, desired(r0))
            s += max(10.0, float(rng.exponential(v_mean / max(flow, 1e-3))))

    warm = int(round(cfg.warmup_s / DT_S))
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("track", "type", "size", "xz", "ry", "v")}
    cam_poses, ego_v = [], []
    lanes = {r.lane: i for i, r in enumerate(net.routes) if r.lane is not None}
    for step in range(-warm, num_frames):
        time_s = step * DT_S
        if step == 0:  # insert the ego, clearing its spot
            ego_pos = net.routes[net.ego_route].points[int(net.ego_start_s_m / ROUTE_DS_M)]
            p, _ = tr.pose(time_s, cfg.lane_change_duration_s)
            clear = np.hypot(*(p - ego_pos).T) > 9.0 if len(tr) else np.zeros(0, bool)
            tr.keep(clear)
            ego_v0 = net.speed_limit_mps * _uniform(rng, cfg.ego_speed_factor)
            new_vehicle(net.ego_route, net.ego_start_s_m, ego_v0, ego=True)
        # spawn at entries (always draw, so the stream of random numbers does not depend on the state)
        draws = rng.random(len(net.entries))
        choice = rng.random(len(net.entries))
        p, h = tr.pose(time_s, cfg.lane_change_duration_s)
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
            new_vehicle(r, 0.0, desired(r))
        if not len(tr):
            continue
        p, h = tr.pose(time_s, cfg.lane_change_duration_s)
        a = tr.a
        route = a["route"].astype(np.int64)
        K = len(tr)
        # leaders: nearest vehicle ahead along each one's route that overlaps it laterally,
        # searched among the pairs that are near, ahead and heading the same way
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
        # stop lines at red signals (stops of each vehicle's route, padded with NaN)
        if tr.stops.shape[1]:
            st = tr.stops[route]  # (K, S, 3)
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
        acc = np.clip(acc, -_MAX_DECEL_MPS2, _IDM_ACCEL_MPS2)
        # lane changes on plain multi-lane routes when the target lane is free around the vehicle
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
            la = relo @ _right_normal(net.routes[target].tangents[kk])
            if np.any((np.abs(al) < 14.0 + a["v"][i]) & (np.abs(la) < 1.6)):
                continue
            off = float((p[i] - tp[kk]) @ _right_normal(net.routes[target].tangents[kk]))
            a["route"][i], a["s"][i], a["d0"][i], a["t_lc"][i] = target, kk * ROUTE_DS_M, off, time_s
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
        if step < 0:
            continue
        p, h = tr.pose(time_s + DT_S, cfg.lane_change_duration_s)
        a = tr.a
        ego = int(np.flatnonzero(a["ego"] > 0)[0])
        others = a["ego"] == 0
        cam_xz = p[ego] + h[ego] * cfg.camera_forward_offset_m
        psi = math.atan2(h[ego, 0], h[ego, 1])
        T = np.eye(4)
        c, s_ = math.cos(psi), math.sin(psi)
        T[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]
        T[0, 3], T[2, 3] = cam_xz
        cam_poses.append(T)
        ego_v.append(a["v"][ego])
        n_park = len(net.parked_xz_m)
        rec["track"].append(np.concatenate([a["track"][others].astype(np.int64), 1_000_000 + np.arange(n_park)]))
        rec["type"].append(np.concatenate([a["type"][others].astype(np.int64), net.parked_type]))
        rec["size"].append(np.concatenate([np.stack([a["height"], a["width"], a["length"]], 1)[others],
                                           net.parked_size_hwl_m]))
        rec["xz"].append(np.concatenate([p[others], net.parked_xz_m]))
        rec["ry"].append(np.concatenate([heading_to_rotation_y(h[others]), net.parked_rotation_y_rad]))
        rec["v"].append(np.concatenate([a["v"][others], np.zeros(n_park)]))
    # number tracks 0… by spawn order (moving vehicles), parked cars after them
    all_ids = np.unique(np.concatenate(rec["track"])) if rec["track"] else np.zeros(0, np.int64)
    remap = {int(t): i for i, t in enumerate(all_ids)}
    tracks = [np.array([remap[int(t)] for t in ids], dtype=np.int64) for ids in rec["track"]]
    return SceneTrajectory(
        network=net, track_id=tracks, type_index=rec["type"], size_hwl_m=rec["size"], centre_xz_m=rec["xz"],
        rotation_y_rad=[_wrap(r) for r in rec["ry"]], speed_mps=rec["v"], world_T_cam=np.stack(cam_poses),
        ego_speed_mps=np.array(ego_v), camera_height_m=cfg.camera_height_m,
    )
