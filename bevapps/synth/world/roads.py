"""The static world of a synthetic scene: the main road's centreline, lanes, junctions with their
signals, the routes vehicles follow and the parked cars (:func:`build_road_network`).
Described in docs/synthetic.md ("The world")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevapps.synth.config import WorldConfig
from bevapps.synth.world.geometry import (
    ROUTE_DS_M,
    heading_to_rotation_y,
    project_s,
    resample_polyline,
    right_normal,
    tangents,
    wrap_angle,
)
from bevapps.synth.world.vehicles import draw_size, draw_type, uniform

__all__ = ["ALL_RED_S", "Junction", "RoadNetwork", "Route", "build_road_network"]

ALL_RED_S = 3.0  # all-red clearance at the end of each green phase, seconds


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
        """Whether a signal group has green at ``time_s``.

        Group 0 (the main road) is green for ``[0, green_s − 3)`` of each cycle, the cross road
        for ``[green_s, cycle_s − 3)``, the phase shifted by ``offset_s``; the rest is all-red.

        Args:
            group: 0 for the main road, anything else for the cross road.
            time_s: scene time, seconds.

        Returns:
            True on green.
        """
        phase = (time_s + self.offset_s) % self.cycle_s
        if group == 0:
            return phase < self.green_s - ALL_RED_S
        return self.green_s <= phase < self.cycle_s - ALL_RED_S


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
        return tangents(self.centreline)


def _centreline(rng: np.random.Generator, cfg: WorldConfig, length_m: float, first_straight_m: float):
    """Chain of straight pieces and arcs; returns points every ROUTE_DS_M and straight pieces (s0, s1)."""
    line = np.zeros((1, 2))
    heading = math.pi / 2  # atan2(dz, dx): forward = +z
    s = 0.0
    straights = []
    first = True
    while s < length_m:
        L = max(first_straight_m, uniform(rng, cfg.straight_length_m)) if first else uniform(rng, cfg.straight_length_m)
        n = int(L / ROUTE_DS_M)
        d = np.array([math.cos(heading), math.sin(heading)])
        line = np.vstack([line, line[-1] + np.arange(1, n + 1)[:, None] * ROUTE_DS_M * d])
        straights.append((s, s + n * ROUTE_DS_M))
        s += n * ROUTE_DS_M
        first = False
        if s < length_m and rng.random() < cfg.curve_probability:
            R = uniform(rng, cfg.curve_radius_m)
            ang = uniform(rng, cfg.curve_angle_rad) * (1 if rng.random() < 0.5 else -1)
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
    return resample_polyline(centre + right_normal(tangents(centre)) * offset_m)


def _fillet(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray, radius_m: float):
    """Right-turn fillet from line (p1, d1) into line (p2, d2): (T1, arc points, T2)."""
    # intersection p1 + a d1 = p2 + b d2
    A = np.array([d1, -d2]).T
    a, _ = np.linalg.solve(A, p2 - p1)
    X = p1 + a * d1
    theta = math.acos(float(np.clip(np.dot(d1, d2), -1, 1)))
    t = radius_m * math.tan(theta / 2)
    T1, T2 = X - d1 * t, X + d2 * t
    c = T1 + radius_m * right_normal(d1)
    phi1 = math.atan2(d1[1], d1[0])
    n = max(2, int(theta * radius_m / ROUTE_DS_M))
    phis = phi1 - theta * np.arange(n + 1) / n
    arc = c + radius_m * np.stack([-np.sin(phis), np.cos(phis)], axis=1)
    return T1, arc, T2


def _route(points: np.ndarray, stops: list[tuple[float, int, int]], lane, entry: int, limit: float) -> Route:
    pts = resample_polyline(points)
    st = np.array(stops, dtype=np.float64).reshape(-1, 3)
    return Route(pts, tangents(pts), st, lane, entry, limit)


@dataclass(frozen=True, eq=False)
class _CrossSection:
    """The main road as the route builders see it: centreline (M, 2) with its tangents and right
    normals, lane width, lane counts, carriageway widths right / left, and the junctions."""

    centre: np.ndarray
    tang: np.ndarray
    normal: np.ndarray
    lane_width_m: float
    n_fwd: int
    n_back: int
    right_w: float
    left_w: float
    junctions: list[Junction]

    def lane_points(self, direction: int, i: int) -> np.ndarray:
        """Points of lane ``i`` in ``direction`` (+1 forward, −1 oncoming), in its driving direction."""
        pts = _offset_line(self.centre, direction * (i + 0.5) * self.lane_width_m)
        return pts if direction > 0 else pts[::-1].copy()

    def main_stops(self, pts: np.ndarray, direction: int, until_s: float = math.inf) -> list[tuple[float, int, int]]:
        """Stop lines ``(s_m, junction, group 0)`` of a main-road lane ``pts`` before arc length ``until_s``."""
        centre, normal, w = self.centre, self.normal, self.lane_width_m
        out = []
        for j, jn in enumerate(self.junctions):
            k = int(round(jn.s_m / ROUTE_DS_M))
            stop_c = centre[min(len(centre) - 1, max(0, k - direction * int((jn.lane_width_m + 2.5) / ROUTE_DS_M)))]
            s = project_s(pts, stop_c + normal[k] * direction * 0.5 * w)
            if s < until_s:
                out.append((s, j, 0))
        return sorted(out)


def _draw_junctions(rng: np.random.Generator, cfg: WorldConfig, centre: np.ndarray, tang: np.ndarray,
                    normal: np.ndarray, straights: list[tuple[float, float]], total_s: float) -> list[Junction]:
    """Junctions on straight pieces, away from their ends and from the scene's ends."""
    junctions: list[Junction] = []
    for s0, s1 in straights:
        lo, hi = max(s0 + 25.0, 40.0), min(s1 - 25.0, total_s - 60.0)
        if hi <= lo or rng.random() >= cfg.junction_probability:
            continue
        sj = round(uniform(rng, (lo, hi)) / ROUTE_DS_M) * ROUTE_DS_M
        k = int(round(sj / ROUTE_DS_M))
        beta = math.pi / 2 + float(rng.uniform(-1, 1)) * cfg.junction_angle_jitter_rad
        u = math.cos(beta) * tang[k] + math.sin(beta) * normal[k]
        arms = (1, -1) if rng.random() >= cfg.t_junction_share else ((1,) if rng.random() < 0.5 else (-1,))
        cycle = uniform(rng, cfg.signal_cycle_s)
        junctions.append(Junction(
            s_m=sj, centre_xz_m=tuple(centre[k]), direction_xz=tuple(u / np.linalg.norm(u)), arms=arms,
            lane_width_m=uniform(rng, cfg.cross_lane_width_m), sidewalk_width_m=uniform(rng, cfg.sidewalk_width_m),
            speed_limit_mps=uniform(rng, cfg.cross_speed_limit_mps), cycle_s=cycle,
            green_s=cycle * uniform(rng, cfg.main_green_share), offset_s=float(rng.uniform(0, cycle)),
        ))
    return junctions


def _right_turns_off_main(cfg: WorldConfig, road: _CrossSection, direction: int, i: int, pts: np.ndarray,
                          entry: int, limit: float, routes: list[Route]) -> list[int]:
    """Right turns from lane ``i`` (the outermost) into each junction arm on that side; appended to
    ``routes``, their indices returned."""
    centre, tang, normal, w = road.centre, road.tang, road.normal, road.lane_width_m
    added = []
    for jn in road.junctions:
        arm = 1 if direction > 0 else -1
        if arm not in jn.arms:
            continue
        u = np.array(jn.direction_xz) * arm
        q = np.array(jn.centre_xz_m)
        k = int(round(jn.s_m / ROUTE_DS_M))
        d1 = tang[k] * direction
        p1 = centre[k] + normal[k] * direction * (i + 0.5) * w
        p2 = q + right_normal(u) * 0.5 * jn.lane_width_m
        carriageway = road.right_w if direction > 0 else road.left_w
        T1, arc, T2 = _fillet(p1, d1, p2, u, cfg.turn_radius_m + carriageway - (i + 0.5) * w)
        s1 = project_s(pts, T1)
        head = pts[: int(s1 / ROUTE_DS_M) + 1]
        tail = T2 + u * np.linspace(0, cfg.cross_arm_length_m - np.dot(T2 - q, u), 40)[1:, None]
        r_pts = np.vstack([head, arc, tail])
        routes.append(_route(r_pts, road.main_stops(pts, direction, until_s=s1 + 1.0), None, entry, limit))
        added.append(len(routes) - 1)
    return added


def _main_road_routes(rng: np.random.Generator, cfg: WorldConfig, road: _CrossSection, limit: float,
                      routes: list[Route], entries: list[tuple[list[int], float]]) -> int:
    """One route per main-road lane (plus the right turns off the outermost lanes), one entry per
    lane; appended to ``routes`` and ``entries``. Returns the ego's route."""
    ego_route = -1
    for direction, n_lanes in ((1, road.n_fwd), (-1, road.n_back)):
        for i in range(n_lanes):
            pts = road.lane_points(direction, i)
            entry = len(entries)
            group = [len(routes)]
            routes.append(_route(pts, road.main_stops(pts, direction), (direction, i), entry, limit))
            if direction > 0 and ego_route < 0 and i == int(rng.integers(0, n_lanes)):
                ego_route = group[0]
            if i == n_lanes - 1:
                group += _right_turns_off_main(cfg, road, direction, i, pts, entry, limit, routes)
            flow = uniform(rng, cfg.flow_per_lane_vps)
            entries.append((group, flow))
    return ego_route if ego_route >= 0 else 0


def _cross_road_routes(rng: np.random.Generator, cfg: WorldConfig, road: _CrossSection, limit: float,
                       routes: list[Route], entries: list[tuple[list[int], float]]) -> None:
    """Each junction arm's incoming lane goes straight through (X junctions) or turns right onto
    the main road; appended to ``routes``, one entry per arm to ``entries``."""
    centre, tang, normal, w = road.centre, road.tang, road.normal, road.lane_width_m
    for j, jn in enumerate(road.junctions):
        q = np.array(jn.centre_xz_m)
        k = int(round(jn.s_m / ROUTE_DS_M))
        L = cfg.cross_arm_length_m
        for arm in jn.arms:
            u = np.array(jn.direction_xz) * arm  # away from the junction
            d_in = -u
            lane_off = right_normal(d_in) * 0.5 * jn.lane_width_m
            start = q + u * L + lane_off
            main_w = road.right_w if arm > 0 else road.left_w
            stop = (L - main_w - 2.0, j, 1)
            entry = len(entries)
            group = []
            if -arm in jn.arms:  # straight through
                routes.append(_route(np.array([start, q - u * L + lane_off]), [stop], None, entry, jn.speed_limit_mps))
                group.append(len(routes) - 1)
            # right turn: from the right arm onto forward lanes, from the left arm onto backward lanes
            direction = 1 if arm > 0 else -1
            n_lanes = road.n_fwd if direction > 0 else road.n_back
            if n_lanes > 0:
                i = n_lanes - 1
                pts = road.lane_points(direction, i)
                d2 = tang[k] * direction
                p2 = centre[k] + normal[k] * direction * (i + 0.5) * w
                T1, arc, T2 = _fillet(start, d_in, p2, d2, cfg.turn_radius_m)
                s2 = project_s(pts, T2)
                tail = pts[int(math.ceil(s2 / ROUTE_DS_M)) + 1:]
                r_pts = np.vstack([[start], [T1], arc, tail])
                routes.append(_route(r_pts, [stop], None, entry, limit))
                group.append(len(routes) - 1)
            if group:
                entries.append((group, uniform(rng, cfg.cross_flow_vps)))


def _parked_cars(rng: np.random.Generator, cfg: WorldConfig, road: _CrossSection, parking: tuple[bool, bool],
                 total_s: float) -> tuple[list, list, list, list]:
    """Parked cars along the parking strips, not near junctions: centres, rotation_y, types, sizes."""
    centre, tang, normal, w = road.centre, road.tang, road.normal, road.lane_width_m
    pxz, pyaw, ptype, psize = [], [], [], []
    near_junction = np.zeros(len(centre), bool)
    idx = np.arange(len(centre)) * ROUTE_DS_M
    for jn in road.junctions:
        near_junction |= np.abs(idx - jn.s_m) < jn.lane_width_m + jn.sidewalk_width_m + 10.0
    for side, present in ((1, parking[0]), (-1, parking[1])):
        if not present:
            continue
        inner = (road.n_fwd if side > 0 else road.n_back) * w
        offset = side * (inner + cfg.parking_width_m / 2)
        s = float(rng.uniform(0, 10))
        while s < total_s - 5:
            t = draw_type(rng, cfg, parked=True)
            size = draw_size(rng, t)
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
            gap = uniform(rng, cfg.parked_gap_m)
            if rng.random() < cfg.parked_empty_probability:
                gap += uniform(rng, cfg.parked_empty_m)
            s += size[2] + gap
    return pxz, pyaw, ptype, psize


def build_road_network(rng: np.random.Generator, cfg: WorldConfig, ego_distance_m: float) -> RoadNetwork:
    """Draw one scene's roads, routes, entries and parked cars.

    Args:
        rng: the scene's generator; the draws happen in a fixed order (centreline, cross-section,
            junctions, main-road routes, cross-road routes, parked cars), so a seed gives one scene.
        cfg: the world's ranges and probabilities.
        ego_distance_m: how far the ego may drive during the recorded frames, metres (the roads
            extend 120 m behind its start and 170 m beyond that).

    Returns:
        The :class:`RoadNetwork`.
    """
    back_m, ahead_m = 120.0, 170.0
    length = back_m + ego_distance_m + ahead_m
    centre, straights = _centreline(rng, cfg, length, first_straight_m=back_m + 10.0)
    tang = tangents(centre)
    normal = right_normal(tang)
    total_s = (len(centre) - 1) * ROUTE_DS_M
    w = uniform(rng, cfg.lane_width_m)
    n_fwd = int(rng.choice(cfg.forward_lanes_choices))
    n_back = int(rng.choice(cfg.backward_lanes_choices))
    parking = (bool(rng.random() < cfg.parking_probability), bool(rng.random() < cfg.parking_probability))
    sidewalk = uniform(rng, cfg.sidewalk_width_m)
    limit = uniform(rng, cfg.speed_limit_mps)
    junctions = _draw_junctions(rng, cfg, centre, tang, normal, straights, total_s)
    road = _CrossSection(centre, tang, normal, w, n_fwd, n_back,
                         right_w=n_fwd * w + (cfg.parking_width_m if parking[0] else 0.0),
                         left_w=n_back * w + (cfg.parking_width_m if parking[1] else 0.0), junctions=junctions)
    routes: list[Route] = []
    entries: list[tuple[list[int], float]] = []
    ego_route = _main_road_routes(rng, cfg, road, limit, routes, entries)
    _cross_road_routes(rng, cfg, road, limit, routes, entries)
    ego_start = project_s(routes[ego_route].points, centre[int(back_m / ROUTE_DS_M)])
    pxz, pyaw, ptype, psize = _parked_cars(rng, cfg, road, parking, total_s)
    return RoadNetwork(
        centreline=centre, lane_width_m=w, forward_lanes=n_fwd, backward_lanes=n_back, parking=parking,
        parking_width_m=cfg.parking_width_m, sidewalk_width_m=sidewalk, speed_limit_mps=limit,
        junctions=tuple(junctions), routes=tuple(routes),
        entries=tuple((tuple(g), float(f)) for g, f in entries), ego_route=ego_route, ego_start_s_m=ego_start,
        parked_xz_m=np.array(pxz).reshape(-1, 2), parked_rotation_y_rad=wrap_angle(np.array(pyaw, dtype=np.float64)),
        parked_type=np.array(ptype, dtype=np.int64), parked_size_hwl_m=np.array(psize).reshape(-1, 3),
    )
