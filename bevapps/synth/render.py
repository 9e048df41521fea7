"""Pinhole camera renders of synthetic scenes with OpenCV: ground, sky, shaded boxes.

Per frame (:meth:`SceneRenderer.render`): the ground's class raster (road polygons, sidewalks,
lane markings in a top view, which is also the BEV road layout) looked up through the ground
plane's homography, coloured and hazed; sky and skyline above the horizon; vehicles as boxes in
painter's order, near-clipped, shaded by a per-scene sun, with a ``uint16`` id buffer that gives
occlusion and the BEV visibility mask. Described in docs/synthetic.md ("The renderer"); the
camera itself is :mod:`bevapps.synth.camera`. Python loops run only over vehicles and their faces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from bevapps.synth.camera import (
    BOX_FACES,
    KITTI_CALIB_0000,
    KITTI_IMAGE_SIZE_PX,
    Z_NEAR_M,
    PinholeCamera,
    box_corners_cam,
    calibration_text,
    clip_near,
)
from bevapps.synth.config import RenderConfig
from bevapps.synth.world import SceneTrajectory
from bevapps.synth.world.geometry import right_normal, tangents
from layout.raster import box_corners_xz_m

# The camera's names are re-exported: bevapps.synth.camera is their home.
__all__ = [
    "KITTI_CALIB_0000",
    "KITTI_IMAGE_SIZE_PX",
    "FrameRender",
    "PinholeCamera",
    "SceneRenderer",
    "box_corners_cam",
    "calibration_text",
]

_GROUND, _SIDEWALK, _ROAD, _MARKING = 0, 1, 2, 3


@dataclass(frozen=True, eq=False)
class FrameRender:
    """One rendered frame.

    rgb: (H, W, 3) uint8; ids: (H, W) uint16, k+1 where vehicle k of the frame is visible;
    ground_class: top-view class raster (0 ground, 1 sidewalk, 2 road, 3 marking);
    bbox_xyxy_px: (K, 4) 2-D boxes clipped to the image (NaN when off-screen);
    truncation: (K,) share of the projected hull outside the image; visible_px: (K,);
    projected_px: (K,) hull area inside the image; depth_ok: (K,) some part in front.
    """

    rgb: np.ndarray | None
    ids: np.ndarray
    ground_class: np.ndarray
    bbox_xyxy_px: np.ndarray
    truncation: np.ndarray
    visible_px: np.ndarray
    projected_px: np.ndarray
    depth_ok: np.ndarray


class SceneRenderer:
    """Renders the frames of one :class:`~bevapps.synth.world.SceneTrajectory`.

    ``rng`` draws the scene's appearance (palette, sun, haze, exposure, textures) once, when
    the renderer is built.

    Args:
        scene: the simulated scene (camera poses and vehicles per frame).
        config: image scale, ground raster extent and resolution, fog, exposure …
        rng: the random generator of the scene's appearance.
        camera: the camera; default :meth:`PinholeCamera.kitti` at ``config.image_scale``.
    """

    def __init__(self, scene: SceneTrajectory, config: RenderConfig, rng: np.random.Generator,
                 camera: PinholeCamera | None = None):
        self.scene, self.cfg = scene, config
        self.camera = camera or PinholeCamera.kitti(config.image_scale)
        cam_h = scene.camera_height_m
        res = config.ground_res_m
        self.res = res
        self.raster_w = int(math.ceil(2 * config.ground_half_width_m / res))
        self.raster_h = int(math.ceil(config.ground_far_m / res))
        # appearance
        asphalt = rng.uniform(70, 115)
        self.palette = np.array([
            rng.choice([[70, 120, 60], [95, 110, 70], [120, 115, 95], [80, 100, 55]]) * rng.uniform(0.8, 1.15),
            np.array([165, 160, 150]) * rng.uniform(0.8, 1.1),
            np.array([asphalt, asphalt, asphalt * 1.03]),
            np.array([225, 225, 220]) * rng.uniform(0.85, 1.0),
        ], dtype=np.float32)
        self.noise = rng.normal(0, 7, (self.raster_h, self.raster_w)).astype(np.float32)
        self.noise = cv2.GaussianBlur(self.noise, (3, 3), 0) * 1.5
        self.sky_top = np.array([rng.uniform(90, 150), rng.uniform(140, 180), rng.uniform(200, 240)], np.float32)
        self.haze = np.array([rng.uniform(185, 225)] * 3, np.float32) * np.array([1.0, 1.0, 1.03], np.float32)
        self.fog_m = float(rng.uniform(*config.fog_distance_m))
        self.exposure = float(rng.uniform(*config.exposure))
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.1)
        self.sun_world = np.array([math.cos(el) * math.cos(az), -math.sin(el), math.cos(el) * math.sin(az)])
        self.ambient = float(rng.uniform(0.4, 0.6))
        self.shadow_factor = float(rng.uniform(0.45, 0.7))
        n_tracks = 1 + max([int(t.max()) for t in scene.track_id if len(t)] + [0])
        car_colours = np.array([[235, 235, 235], [30, 30, 32], [130, 130, 135], [185, 185, 190], [160, 25, 25],
                                [30, 50, 130], [40, 80, 50], [190, 170, 120], [90, 20, 30]], np.float32)
        self.track_colour = car_colours[rng.integers(0, len(car_colours), n_tracks)] * rng.uniform(
            0.85, 1.1, (n_tracks, 1)).astype(np.float32)
        # skyline: per-column building heights above the horizon (pixels at scale 1)
        cols = self.camera.width_px * 3
        widths = rng.integers(15, 90, 400)
        heights = rng.uniform(0, 60, 400) * (rng.random(400) < 0.8)
        self.skyline_px = np.repeat(heights, widths)[:cols] * (self.camera.height_px / KITTI_IMAGE_SIZE_PX[1])
        self.skyline_grey = np.repeat(rng.uniform(120, 190, 400), widths)[:cols].astype(np.float32)
        # raster metric frame → image homography (ground plane y = camera height)
        A = np.array([[res, 0, -config.ground_half_width_m + 0.5 * res],
                      [0, 0, cam_h],
                      [0, -res, config.ground_far_m - 0.5 * res],
                      [0, 0, 1.0]])
        self.H_img_from_raster = self.camera.P @ A
        # per image row: ground depth and fog
        P = self.camera.P
        v = np.arange(self.camera.height_px, dtype=np.float64)
        cy, f = P[1, 2], P[1, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_row = (f * cam_h + P[1, 3] - v * P[2, 3]) / (v - cy)
        self.ground_row = (v > cy + 0.5) & (z_row > 0)
        fog = np.where(self.ground_row, 1 - np.exp(-np.where(self.ground_row, z_row, 0) / self.fog_m), 1.0)
        self.fog = fog.astype(np.float32)[:, None, None]
        self.clear = (1 - self.fog).astype(np.float32)
        self.haze_fog = (self.haze * self.fog).astype(np.float32)
        t = np.clip(v / max(cy, 1), 0, 1)[:, None]
        self.sky = ((1 - t) * self.sky_top + t * self.haze).astype(np.float32)[:, None, :]
        self.horizon_row = cy
        # image pixel → raster pixel (constant: the raster is fixed to the camera)
        uu, vv = np.meshgrid(np.arange(self.camera.width_px, dtype=np.float64), v, indexing="xy")
        src = np.linalg.inv(self.H_img_from_raster) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = src[0] / src[2], src[1] / src[2]
        bad = ~np.repeat(self.ground_row, self.camera.width_px) | ~np.isfinite(mx) | ~np.isfinite(my)
        mx[bad], my[bad] = -10.0, -10.0
        shape = (self.camera.height_px, self.camera.width_px)
        self.map_x = np.clip(mx, -10, self.raster_w + 10).reshape(shape).astype(np.float32)
        self.map_y = np.clip(my, -10, self.raster_h + 10).reshape(shape).astype(np.float32)
        self._world_geometry()

    # -- static world geometry ------------------------------------------------------------------

    def _world_geometry(self) -> None:
        net = self.scene.network
        c = net.centreline
        n = right_normal(tangents(c))
        rw, lw, sw, w = net.right_width_m, net.left_width_m, net.sidewalk_width_m, net.lane_width_m

        def band(lo: float, hi: float) -> np.ndarray:
            return np.vstack([c + n * lo, (c + n * hi)[::-1]])

        sidewalks, roads, junction_boxes = [band(rw, rw + sw), band(-lw - sw, -lw)], [band(-lw, rw)], []
        lines: list[np.ndarray] = []  # solid marking polylines
        dashes: list[np.ndarray] = []
        stops: list[np.ndarray] = []

        def dashed(line: np.ndarray, dash: float = 3.0, gap: float = 6.0) -> None:
            period = int((dash + gap) / 0.5)
            k = int(dash / 0.5)
            for i in range(0, len(line) - k, period):
                dashes.append(line[i:i + k + 1])

        if net.backward_lanes > 0:
            (lines if net.forward_lanes + net.backward_lanes > 2 else []).append(c)
            if net.forward_lanes + net.backward_lanes <= 2:
                dashed(c)
        else:
            lines.append(c)
        for i in range(1, net.forward_lanes):
            dashed(c + n * i * w)
        for i in range(1, net.backward_lanes):
            dashed(c - n * i * w)
        if net.parking[0]:
            lines.append(c + n * net.forward_lanes * w)
        if net.parking[1] and net.backward_lanes > 0:
            lines.append(c - n * net.backward_lanes * w)
        tang = tangents(c)
        for jn in net.junctions:
            q = np.array(jn.centre_xz_m)
            u = np.array(jn.direction_xz)
            un = right_normal(u)
            k = int(round(jn.s_m / 0.5))
            half = jn.lane_width_m
            for arm in jn.arms:
                d = u * arm
                far = q + d * 70.0
                sidewalks.append(np.array([q + un * (half + jn.sidewalk_width_m), far + un * (half + jn.sidewalk_width_m),
                                           far - un * (half + jn.sidewalk_width_m), q - un * (half + jn.sidewalk_width_m)]))
                roads.append(np.array([q + un * half, far + un * half, far - un * half, q - un * half]))
                edge = rw if arm > 0 else lw
                start = q + d * (edge + 1.0)
                dashed(np.array([start + d * t for t in np.arange(0, 70.0 - edge, 0.5)]))
                # stop line on the incoming half of the arm
                inc = right_normal(-d)
                sp = q + d * (edge + 2.0)
                stops.append(np.array([sp, sp + inc * half]))
            # junction box: the cross road's width across the whole carriageway (clears the markings)
            t = tang[k]
            hw = half / abs(float(np.dot(u, right_normal(t)))) + 0.5
            junction_boxes.append(np.array([q - t * hw - n[k] * lw, q + t * hw - n[k] * lw,
                                            q + t * hw + n[k] * rw, q - t * hw + n[k] * rw]))
            for direction, n_l in ((1, net.forward_lanes), (-1, net.backward_lanes)):
                if n_l:
                    sc = q - t * direction * (hw + 2.0)
                    stops.append(np.array([sc, sc + n[k] * direction * n_l * w]))
        self._sidewalks, self._roads, self._boxes = sidewalks, roads, junction_boxes
        self._lines, self._stops = lines, stops
        self._dashes = np.array(dashes) if dashes else np.zeros((0, 7, 2))

    # -- per frame ------------------------------------------------------------------------------

    def _to_raster(self, pts_world: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray:
        """World (…, 2) x, z → raster pixel coordinates (…, 2) u, v (float)."""
        R, t = world_T_cam[[0, 2]][:, [0, 2]], world_T_cam[[0, 2], 3]
        cam = (pts_world - t) @ R  # R columns are the camera x and z axes in the world
        u = (cam[..., 0] + self.cfg.ground_half_width_m) / self.res - 0.5
        v = (self.cfg.ground_far_m - cam[..., 1]) / self.res - 0.5
        return np.stack([u, v], axis=-1)

    def ground_classes(self, frame: int) -> np.ndarray:
        """(Hr, Wr) uint8 class raster of the ground in front of the camera at ``frame``.

        Classes 0 ground, 1 sidewalk, 2 road, 3 marking. The raster spans ``ground_half_width_m``
        either side of the camera (columns, left to right) and ``ground_far_m`` ahead (rows, far
        at the top), ``ground_res_m`` metres per pixel.

        Args:
            frame: the frame index into the scene.

        Returns:
            (Hr, Wr) uint8, Hr = ceil(ground_far_m / res), Wr = ceil(2 · ground_half_width_m / res).
        """
        T = self.scene.world_T_cam[frame]
        g = np.zeros((self.raster_h, self.raster_w), np.uint8)
        S = 8  # sub-pixel bits = 3

        def fix(p: np.ndarray) -> np.ndarray:
            return np.round(self._to_raster(p, T) * S).astype(np.int32)

        def clip(p: np.ndarray) -> np.ndarray:
            return np.clip(p, -(1 << 26), 1 << 26)

        cv2.fillPoly(g, [clip(fix(p)) for p in self._sidewalks], _SIDEWALK, cv2.LINE_8, 3)
        cv2.fillPoly(g, [clip(fix(p)) for p in self._roads], _ROAD, cv2.LINE_8, 3)
        thick = max(1, int(round(0.15 / self.res)))
        if self._lines:
            cv2.polylines(g, [clip(fix(p)) for p in self._lines], False, _MARKING, thick, cv2.LINE_8, 3)
        if len(self._dashes):
            d = self._to_raster(self._dashes, T)
            ok = ((d[..., 0] > -50) & (d[..., 0] < self.raster_w + 50) & (d[..., 1] > -50)
                  & (d[..., 1] < self.raster_h + 50)).any(axis=1)
            if ok.any():
                cv2.polylines(g, list(np.round(d[ok] * S).astype(np.int32)), False, _MARKING, thick, cv2.LINE_8, 3)
        if self._boxes:
            cv2.fillPoly(g, [clip(fix(p)) for p in self._boxes], _ROAD, cv2.LINE_8, 3)
        if self._stops:
            cv2.polylines(g, [clip(fix(p)) for p in self._stops], False, _MARKING,
                          max(1, int(round(0.4 / self.res))), cv2.LINE_8, 3)
        return g

    def frame_objects_cam(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Vehicles of ``frame`` in the camera frame.

        Args:
            frame: the frame index into the scene.

        Returns:
            ``(location, rotation_y)``: (K, 3) bottom centres ``(x, camera height, z)``, metres
            (the ground is flat), and (K,) KITTI ``rotation_y`` in [−π, π), radians.
        """
        sc = self.scene
        T = sc.world_T_cam[frame]
        R, t = T[[0, 2]][:, [0, 2]], T[[0, 2], 3]
        xz = (sc.centre_xz_m[frame] - t) @ R
        psi = math.atan2(T[0, 2], T[2, 2])
        loc = np.stack([xz[:, 0], np.full(len(xz), sc.camera_height_m), xz[:, 1]], 1)
        ry = (sc.rotation_y_rad[frame] - psi + np.pi) % (2 * np.pi) - np.pi
        return loc, ry

    def render(self, frame: int, colour: bool = True) -> FrameRender:
        """Render ``frame``; with ``colour=False`` only the id buffer and annotations are made.

        Args:
            frame: the frame index into the scene.
            colour: also render the RGB image (the slow part).

        Returns:
            The :class:`FrameRender`: ``rgb`` (H, W, 3) uint8 or None, ``ids`` (H, W) uint16, the
            ground class raster, and per vehicle (K) the 2-D box (px), truncation, visible and
            projected pixel areas and whether some part is in front of the camera.
        """
        cam, cfg, sc = self.camera, self.cfg, self.scene
        W, H = cam.width_px, cam.height_px
        T = sc.world_T_cam[frame]
        psi = math.atan2(T[0, 2], T[2, 2])
        classes = self.ground_classes(frame)
        loc, ry = self.frame_objects_cam(frame)
        size = sc.size_hwl_m[frame]
        K = len(loc)
        corners = box_corners_cam(loc, size, ry)
        order = np.argsort(-np.hypot(loc[:, 0], loc[:, 2]), kind="stable")
        ids = np.zeros((H, W), np.uint16)
        img = None
        if colour:
            img = self._ground_image(classes, loc, size, ry, psi, frame)
        cos_psi, sin_psi = math.cos(psi), math.sin(psi)
        R_cam_from_world = np.array([[cos_psi, 0, -sin_psi], [0, 1, 0], [sin_psi, 0, cos_psi]])
        sun = R_cam_from_world @ self.sun_world
        bbox = np.full((K, 4), np.nan)
        trunc = np.zeros(K)
        proj_px = np.zeros(K)
        depth_ok = np.zeros(K, bool)
        far = cfg.max_label_distance_m * 1.5
        # cull boxes wholly behind the camera, too far, or wholly left / right of the image
        zc = corners[..., 2]
        in_front = zc >= Z_NEAR_M
        with np.errstate(divide="ignore", invalid="ignore"):
            u_c = cam.project(corners)[..., 0]
        all_front = in_front.all(axis=1)
        off_side = all_front & ((u_c < 0).all(axis=1) | (u_c > W).all(axis=1))
        keep = in_front.any(axis=1) & ~off_side & (np.hypot(loc[:, 0], loc[:, 2]) < far + 60)
        normals, facing = self._face_normals(corners, ry)
        for k in order:
            if not keep[k]:
                continue
            box = corners[k]
            pts2d, faces = _box_polygons(box, all_front[k], normals[k], facing[k])
            if not pts2d:
                continue
            depth_ok[k] = True
            extent = self._image_extent(np.vstack(pts2d))
            if extent is None:
                continue
            bbox[k], trunc[k], proj_px[k] = extent
            base = self.track_colour[sc.track_id[frame][k] % len(self.track_colour)]
            self._fill_faces(ids, img, k, faces, box, base, sun, windows=sc.type_index[frame][k] != 2)
        visible = np.bincount(ids.reshape(-1), minlength=K + 1)[1:K + 1].astype(np.float64)
        rgb = None
        if img is not None:
            rgb = np.clip(img * self.exposure, 0, 255).astype(np.uint8)
        return FrameRender(rgb, ids, classes, bbox, trunc, visible, proj_px, depth_ok)

    def _face_normals(self, corners: np.ndarray, ry: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outward normals (K, 5, 3) of the faces of ``BOX_FACES`` and whether each faces the camera (K, 5)."""
        K = len(corners)
        ldir = np.stack([np.cos(ry), np.zeros(K), -np.sin(ry)], 1)
        wdir = np.stack([np.sin(ry), np.zeros(K), np.cos(ry)], 1)
        up = np.broadcast_to(np.array([0.0, -1.0, 0.0]), (K, 3))
        normals = np.stack([ldir, -ldir, -wdir, wdir, up], axis=1)  # (K, 5, 3) in BOX_FACES order
        face_centres = corners[:, [list(f) for f, _ in BOX_FACES]].mean(axis=2)  # (K, 5, 3)
        facing = ((face_centres - self.camera.centre_m) * normals).sum(-1) < 0
        return normals, facing

    def _image_extent(self, points_cam: np.ndarray) -> tuple[tuple[float, float, float, float], float, float] | None:
        """2-D box ``(x1, y1, x2, y2)`` clipped to the image, truncation and area inside the image of
        the convex hull of ``points_cam`` (n, 3); None when nothing of it is inside."""
        cam = self.camera
        W, H = cam.width_px, cam.height_px
        uv = cam.project(points_cam)
        hull = cv2.convexHull(uv.astype(np.float32))
        area_all = float(cv2.contourArea(hull))
        rect = np.array([[0, 0], [W, 0], [W, H], [0, H]], np.float32)
        area_in, inter = cv2.intersectConvexConvex(hull.reshape(-1, 2), rect)
        x1, y1 = np.clip(uv.min(0), 0, [W - 1, H - 1])
        x2, y2 = np.clip(uv.max(0), 0, [W - 1, H - 1])
        if area_in <= 0 or x2 <= x1 or y2 <= y1:
            return None
        return (x1, y1, x2, y2), 1 - area_in / max(area_all, 1e-9), area_in

    def _fill_faces(self, ids: np.ndarray, img: np.ndarray | None, k: int, faces: list, box: np.ndarray,
                    base: np.ndarray, sun: np.ndarray, windows: bool) -> None:
        """Fill vehicle ``k``'s camera-facing faces into the id buffer and, with ``img``, shaded into
        the image, with windows on the faces other than the top (trucks: on the front only)."""
        cam = self.camera
        for poly, normal, kind, idx in faces:
            q = np.round(cam.project(poly) * _SUBPIXEL).astype(np.int32)
            q = np.clip(q, -(1 << 26), 1 << 26)
            cv2.fillConvexPoly(ids, q, int(k + 1), cv2.LINE_8, 3)
            if img is None:
                continue
            shade = self.ambient + (1 - self.ambient) * max(0.0, float(np.dot(normal, sun)))
            col = base * (shade * (1.08 if kind == "top" else 1.0))
            cv2.fillConvexPoly(img, q, tuple(float(x) for x in col), cv2.LINE_8, 3)
            if kind == "top" or (not windows and kind != "front"):
                continue
            self._fill_window(img, box[list(idx)], shade)

    def _fill_window(self, img: np.ndarray, face: np.ndarray, shade: float) -> None:
        """A window on one face (4, 3) — bottom-a, bottom-b, top-b, top-a: the upper band, inset from its edges."""
        p0, p1, p2, p3 = face
        lo, hi, inset = 0.6, 0.9, 0.12
        wa = p0 + (p3 - p0) * lo
        wb = p1 + (p2 - p1) * lo
        wc = p1 + (p2 - p1) * hi
        wd = p0 + (p3 - p0) * hi
        ab = wb - wa
        win = np.array([wa + ab * inset, wb - ab * inset, wc - ab * inset, wd + ab * inset])
        win = clip_near(win)
        if len(win) >= 3:
            wq = np.round(self.camera.project(win) * _SUBPIXEL).astype(np.int32)
            wcol = np.array([35, 40, 50], np.float32) + 0.25 * self.sky_top * shade
            cv2.fillConvexPoly(img, np.clip(wq, -(1 << 26), 1 << 26), tuple(float(x) for x in wcol),
                               cv2.LINE_8, 3)

    def _ground_image(self, classes: np.ndarray, loc, size, ry, psi: float, frame: int) -> np.ndarray:
        """(H, W, 3) float32 ground, haze, sky and skyline for one frame (no vehicles yet)."""
        cam = self.camera
        W = cam.width_px
        T0, T = self.scene.world_T_cam[0], self.scene.world_T_cam[frame]
        travelled = float(np.hypot(*(T[[0, 2], 3] - T0[[0, 2], 3])))
        cls_img = cv2.remap(classes, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=_GROUND)
        # the texture scrolls with the distance driven, so that it moves with the road
        my = self.map_y - np.float32((travelled / self.res) % self.raster_h)
        noise = cv2.remap(self.noise, self.map_x, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        img = self.palette[cls_img] + noise[..., None]
        if len(loc):  # vehicle shadows: footprint swept a little away from the sun, blurred
            fp = box_corners_xz_m(loc[:, [0, 2]], size[:, [2, 1]] + 0.3, ry)  # (K, 4, 2)
            cos_psi, sin_psi = math.cos(psi), math.sin(psi)
            sun_c = np.array([[cos_psi, 0, -sin_psi], [0, 1, 0], [sin_psi, 0, cos_psi]]) @ self.sun_world
            horiz = -sun_c[[0, 2]] / max(1e-3, -sun_c[1]) * 0.5
            horiz = horiz / max(1.0, float(np.linalg.norm(horiz)) / 1.5)
            fp_all = np.concatenate([fp, fp + horiz], axis=1)
            uv = np.stack([(fp_all[..., 0] + self.cfg.ground_half_width_m) / self.res - 0.5,
                           (self.cfg.ground_far_m - fp_all[..., 1]) / self.res - 0.5], -1)
            near = ((uv[..., 0].max(1) > 0) & (uv[..., 0].min(1) < self.raster_w) & (uv[..., 1].max(1) > 0)
                    & (uv[..., 1].min(1) < self.raster_h))
            if near.any():
                mask = np.zeros(classes.shape, np.uint8)
                for poly in uv[near]:
                    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(poly * 8).astype(np.int32)), 255, cv2.LINE_8, 3)
                m = cv2.remap(mask, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                m = cv2.blur(m, (3, 3)).astype(np.float32) * ((1 - self.shadow_factor) / 255.0)
                img *= (1 - m)[..., None]
        img *= self.clear
        img += self.haze_fog
        # sky with a skyline band just above the horizon, panning with the heading
        top_rows = int(math.floor(self.horizon_row)) + 1
        sky = np.repeat(self.sky[:top_rows], W, axis=1)
        shift = int(round(psi * cam.P[0, 0])) % len(self.skyline_px)
        cols = (np.arange(W) + shift) % len(self.skyline_px)
        top = self.horizon_row - self.skyline_px[cols]
        bld = np.arange(top_rows)[:, None] >= top[None, :]
        grey = self.skyline_grey[cols][None, :, None] * np.array([1.0, 0.98, 0.95], np.float32)
        sky = np.where(bld[..., None], 0.55 * grey + 0.45 * self.haze, sky)
        img[:top_rows] = np.where(self.ground_row[:top_rows, None, None], img[:top_rows], sky)
        return img


_SUBPIXEL = 8  # polygons are filled with 3 fractional bits (cv2.fillConvexPoly shift=3)


def _box_polygons(box: np.ndarray, all_front: bool, normals: np.ndarray, facing: np.ndarray
                  ) -> tuple[list[np.ndarray], list[tuple]]:
    """The faces of one box (8, 3), clipped at the near plane unless the box is ``all_front``:
    every polygon for the 2-D hull (the bottom face included), and the camera-facing faces as
    ``(polygon, normal, kind, corner indices)``."""
    pts2d = []
    faces = []
    for fi, (idx, kind) in enumerate(BOX_FACES):
        poly = box[list(idx)] if all_front else clip_near(box[list(idx)])
        if len(poly) < 3:
            continue
        pts2d.append(poly)
        if facing[fi]:
            faces.append((poly, normals[fi], kind, idx))
    bottom = box[[0, 1, 2, 3]] if all_front else clip_near(box[[0, 1, 2, 3]])
    if len(bottom) >= 3:
        pts2d.append(bottom)
    return pts2d, faces
