"""Sensors and targets of one frame, rendered from a world :class:`~lady.synth.world.Snapshot`.

- Camera: NAVSIM's stitched ``[l0 | f0 | r0]`` strip. Each pixel has a fixed
  ray in the ego frame; below the horizon it meets the ground, whose colour is looked up in the ground
  raster; boxes are ray-cast per image column (a pinhole camera without roll has one azimuth per
  column) and z-buffered, so nearer objects hide farther ones.
- LiDAR: beams on an azimuth x elevation grid, ray-cast against the boxes (2-D slab test per azimuth,
  then the beam's height along the ray), so an occluded object returns no points; the points above
  the split height go into NAVSIM's BEV histogram (index [0, i = x-bin, j = y-bin], clip 5, / 5).
- BEV semantic map, agent boxes and the metric record's drivable raster, as NAVSIM lays them out.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from lady.data.schema import NUM_AGENTS, ObjectType, Profile, get_profile
from lady.synth.geometry import driving_command, points_in_boxes, ray_box_distances, to_local, to_world
from lady.synth.roads import GRASS, MARK_WHITE, MARK_YELLOW, ROAD, SIDEWALK, STRIPE, Route

# nuPlan camera geometry (1920x1080 images, NAVSIM crops rows 28:-28 and the side views' columns 416:-416)
CAM_FOCAL_PX = 1545.0
CAM_SIDE_YAW = np.deg2rad(55.0)
CAM_POS = (1.5, 0.0, 1.8)  # in the ego (rear-axle) frame
LIDAR_POS = (1.0, 0.0, 1.9)
LIDAR_ELEVATION_DEG = (-22.0, 6.0)
LIDAR_SPLIT_HEIGHT = 0.2  # NAVSIM keeps points above it
LIDAR_HIST_MAX = 5
CAM_FAR_M = 120.0

SURFACE_RGB = np.zeros((256, 3), np.float32)
SURFACE_RGB[GRASS] = (70, 115, 55)
SURFACE_RGB[ROAD] = (72, 72, 78)
SURFACE_RGB[SIDEWALK] = (165, 160, 150)
SURFACE_RGB[MARK_WHITE] = (235, 235, 235)
SURFACE_RGB[MARK_YELLOW] = (230, 190, 40)
SURFACE_RGB[STRIPE] = (240, 240, 240)
SURFACE_RGB /= 255.0
SKY_RGB = np.array([150, 190, 235], np.float32) / 255.0
HAZE_RGB = np.array([170, 180, 185], np.float32) / 255.0
BEV_STATIC, BEV_VEHICLE, BEV_PED = 4, 5, 6
BEV_OF_SURFACE = np.zeros(256, np.int64)  # ground code -> BEV class (road 1, walkway 2, else 0)
BEV_OF_SURFACE[[ROAD, MARK_WHITE, MARK_YELLOW, STRIPE]] = 1
BEV_OF_SURFACE[SIDEWALK] = 2
BEV_OF_TYPE = np.zeros(max(ObjectType) + 1, np.int64)  # ObjectType -> BEV class of its boxes
BEV_OF_TYPE[[ObjectType.STATIC, ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.BICYCLE]] = (
    BEV_STATIC,
    BEV_VEHICLE,
    BEV_PED,
    BEV_PED,
)


def _interval_hits(
    t_in: np.ndarray,
    t_out: np.ndarray,
    h: float,
    slope: np.ndarray,
    z0: np.ndarray | float,
    z1: np.ndarray | float,
    up: np.ndarray | None = None,
) -> np.ndarray:
    """Horizontal distance where a ray z = h + slope * t first lies inside [z0, z1] within [t_in, t_out].

    Broadcasts; inf where it never does. ``up``: ``slope > 0``, for slopes none of which is 0 (the
    sensors' fixed rays; then the two ends need no test for level rays).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.subtract(z0, h) / slope
        b = np.subtract(z1, h) / slope
    if up is None:
        level_in = (h >= z0) & (h <= z1)
        lo = np.where(slope > 0, a, np.where(slope < 0, b, np.where(level_in, -np.inf, np.inf)))
        hi = np.where(slope > 0, b, np.where(slope < 0, a, np.where(level_in, np.inf, -np.inf)))
    else:
        lo = np.where(up, a, b)
        hi = np.where(up, b, a)
    start = np.maximum(t_in, lo)
    end = np.minimum(t_out, hi)
    np.copyto(start, np.inf, where=~(start <= end))
    return start


def _column_boxes(
    t_in: np.ndarray, t_out: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The boxes each ray meets, padded: rays (C,) that meet any box, their boxes' indices (C, K) in
    increasing order and their entry and exit distances (C, K), inf for the padding.

    t_in, t_out (R, B) from :func:`ray_box_distances` (t_in = inf where a ray misses a box).
    """
    met = np.isfinite(t_in)
    counts = met.sum(1)
    rays = np.flatnonzero(counts)
    met, counts = met[rays], counts[rays]
    k = int(counts.max()) if len(rays) else 0
    idx = np.argsort(~met, axis=1, kind="stable")[:, :k]  # the met boxes first, in index order
    pad = np.arange(k) >= counts[:, None]
    t_in = np.where(pad, np.inf, np.take_along_axis(t_in[rays], idx, 1))
    t_out = np.where(pad, np.inf, np.take_along_axis(t_out[rays], idx, 1))
    return rays, idx, t_in, t_out


class Renderer:
    """Precomputed rays and grids of one resolution profile."""

    def __init__(self, profile: Profile):
        self.profile = p = profile
        h, w = p.camera_hw
        scale = 4096 / w
        col = (np.arange(w) + 0.5) * scale  # column in the 4096-wide stitched strip
        view_yaw = np.where(col < 1088, CAM_SIDE_YAW, np.where(col < 3008, 0.0, -CAM_SIDE_YAW))
        u = np.where(col < 1088, col - 544, np.where(col < 3008, col - 1088 - 960, col - 3008 - 544))
        v = 28 + (np.arange(h) + 0.5) * (1024 / h) - 540
        tu = u / CAM_FOCAL_PX
        self.cam_az = view_yaw - np.arctan(tu)  # (W,) ego-frame azimuth of each column
        self.cam_dirs = np.stack([np.cos(self.cam_az), np.sin(self.cam_az)], 1)
        self.cam_slope = -(v[:, None] / CAM_FOCAL_PX) / np.sqrt(
            1 + tu[None] ** 2
        )  # (H, W) dz per horizontal m
        with np.errstate(divide="ignore"):
            dist = np.where(self.cam_slope < 0, CAM_POS[2] / -self.cam_slope, np.inf)
        self.ground_mask = dist < CAM_FAR_M
        self.ground_dist = dist
        self.ground_depth = np.where(self.ground_mask, dist, np.inf)  # what a box must be nearer than
        gd = np.where(self.ground_mask, dist, 0.0)
        self.ground_xy = np.stack(
            [CAM_POS[0] + gd * self.cam_dirs[None, :, 0], CAM_POS[1] + gd * self.cam_dirs[None, :, 1]], -1
        )
        self.haze = np.clip(np.where(self.ground_mask, dist, CAM_FAR_M) / CAM_FAR_M, 0, 1)[..., None] ** 1.5
        # the ground pixels only (flat indices), with their haze blend split into its two terms
        self._ground_px = np.flatnonzero(self.ground_mask)
        self._ground_xy_px = self.ground_xy.reshape(-1, 2)[self._ground_px]
        haze_px = self.haze.reshape(-1, 1)[self._ground_px]
        self._keep_px = 1 - haze_px
        self._haze_px = HAZE_RGB * haze_px
        self._ground_x = np.ascontiguousarray(self._ground_xy_px[:, 0])
        self._ground_y = np.ascontiguousarray(self._ground_xy_px[:, 1])
        # the colour of each ground pixel for each distinct surface colour, hazed and rounded to float32
        # once (the frame only picks one per pixel): (3, P * S), column p * S + slot
        palette, slot = np.unique(SURFACE_RGB, axis=0, return_inverse=True)  # (S, 3), (256,)
        self._surface_slot = slot.reshape(-1).astype(np.intp)
        lut = palette[None] * self._keep_px[:, None] + self._haze_px[:, None]  # (P, S, 3)
        self._ground_lut = np.ascontiguousarray(lut.reshape(-1, 3).T, dtype=np.float32)
        self._ground_lut_row = np.arange(len(self._ground_px), dtype=np.intp) * len(palette)
        self._sky = np.empty((3, h * w), np.float32)
        self._sky[:] = SKY_RGB[:, None]
        self._cam_up = self.cam_slope > 0 if np.all(self.cam_slope != 0) else None
        # LiDAR beams
        n_az, n_el = (2048, 32) if max(p.lidar_hw) >= 128 else (720, 16)
        az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
        self.lidar_dirs = np.stack([np.cos(az), np.sin(az)], 1)
        self.lidar_slope = np.tan(np.deg2rad(np.linspace(*LIDAR_ELEVATION_DEG, n_el)))  # (E,)
        self._lidar_up = self.lidar_slope > 0 if np.all(self.lidar_slope != 0) else None
        # BEV pixel centres: row = floor(x / px), col = floor(y / px + W / 2)
        bh, bw = p.bev_hw
        px = p.bev_pixel_size_m
        r, c = np.meshgrid(np.arange(bh), np.arange(bw), indexing="ij")
        self.bev_xy = np.stack([(r + 0.5) * px, (c + 0.5 - bw / 2) * px], -1)  # (Hb, Wb, 2)
        k = max(int(round(px / 0.5)), 1)  # centerlines are 0.5 m wide: any hit among k x k sub-samples
        off = (np.arange(k) + 0.5) / k * px - px / 2
        sub = np.stack(np.meshgrid(off, off, indexing="ij"), -1).reshape(-1, 2)
        self.bev_sub = self.bev_xy[:, :, None, :] + sub[None, None]  # (Hb, Wb, k*k, 2)
        # the same points as grids of broadcasting coordinates: x (Hb, 1), y (1, Wb); sub-samples
        # x (Hb, 1, k, 1), y (1, Wb, 1, k)
        self._bev_x, self._bev_y = self.bev_xy[:, :1, 0], self.bev_xy[:1, :, 1]
        self._bev_sub_x = (self._bev_x[:, 0, None] + off)[:, None, :, None]
        self._bev_sub_y = (self._bev_y[0, :, None] + off)[None, :, None, :]
        dh, dw = p.drivable_hw
        x0, y0 = p.drivable_origin_m
        res = p.drivable_resolution_m
        i, j = np.meshgrid(np.arange(dh), np.arange(dw), indexing="ij")
        self.drivable_xy = np.stack([x0 + (i + 0.5) * res, y0 + (j + 0.5) * res], -1)
        self._drivable_x, self._drivable_y = self.drivable_xy[:, :1, 0], self.drivable_xy[:1, :, 1]

    @staticmethod
    @lru_cache(maxsize=4)
    def get(profile: str) -> Renderer:
        return Renderer(get_profile(profile))

    # ------------------------------------------------------------------ camera
    def camera(self, snap, ground, return_ids: bool = False):
        """(3, H, W) float32 RGB, an 8-bit image / 255 (k / 255 exactly, as NAVSIM's camera strip); with
        ``return_ids`` also (H, W) int64 object ids (-1 none)."""
        pose = snap.ego_pose
        cam_w = to_world(np.array(CAM_POS[:2]), pose)
        code = ground.sample_local(self._ground_x, self._ground_y, pose)
        img = self._sky.copy()  # (3, H * W)
        img[:, self._ground_px] = self._ground_lut.take(self._ground_lut_row + self._surface_slot[code], 1)
        img = img.reshape(3, *self.ground_mask.shape)
        boxes = np.concatenate([snap.boxes, snap.extras_boxes])
        z = np.concatenate([snap.z, snap.extras_z])
        colours = np.concatenate([snap.colours, snap.extras_colours]).astype(np.float32) / 255.0
        ids = np.concatenate([snap.ids, np.full(len(snap.extras_boxes), -1)])
        near = np.linalg.norm(boxes[:, :2] - cam_w, axis=1) < CAM_FAR_M
        boxes, z, colours, ids = boxes[near], z[near], colours[near], ids[near]
        id_buf = np.full(self.cam_slope.shape, -1, np.int64)
        if len(boxes):
            dirs = to_world(self.cam_dirs, np.array([0.0, 0.0, pose[2]]))
            t_in, t_out = ray_box_distances(cam_w, dirs, boxes)  # (W, B)
            cols, idx, ti, to = _column_boxes(t_in, t_out)  # (C,), (C, K): the boxes each column meets
            if len(cols):
                # all boxes at once: a pixel shows the first nearest box that is nearer than the ground
                up = None if self._cam_up is None else self._cam_up[:, cols, None]
                hit = _interval_hits(
                    ti, to, CAM_POS[2], self.cam_slope[:, cols, None], z[idx, 0], z[idx, 1], up
                )  # (H, C, K)
                k = hit.argmin(2)  # first minimum: the lowest box index wins a tie, as drawn in order
                best = np.take_along_axis(hit, k[..., None], 2)[..., 0]
                r, c = np.nonzero(best < self.ground_depth[:, cols])
                b = idx[c, k[r, c]]
                # shade by the angle between the ray and the box axis, a cheap stand-in for face normals
                shade = 0.65 + 0.35 * np.abs(np.cos(self.cam_az[cols[c]] + pose[2] - boxes[b, 2]))
                img[:, r, cols[c]] = (colours[b] * shade[:, None]).T  # rounded to float32 here
                id_buf[r, cols[c]] = ids[b]
        out = to_8bit_image(img)
        return (out, id_buf) if return_ids else out

    # ------------------------------------------------------------------ lidar
    def lidar_points(self, snap) -> tuple[np.ndarray, np.ndarray]:
        """Returned points (P, 3) in the ego frame and the id of the object each one hit (P,)."""
        pose = snap.ego_pose
        origin = to_world(np.array(LIDAR_POS[:2]), pose)
        near = (
            np.linalg.norm(snap.boxes[:, :2] - origin, axis=1) < 50.0
            if len(snap.boxes)
            else np.zeros(0, bool)
        )
        boxes, z, ids = snap.boxes[near], snap.z[near], snap.ids[near]
        if len(boxes) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64)
        dirs = to_world(self.lidar_dirs, np.array([0.0, 0.0, pose[2]]))
        t_in, t_out = ray_box_distances(origin, dirs, boxes)  # (A, B)
        best = np.full((len(dirs), len(self.lidar_slope)), np.inf)  # (A, E)
        owner = np.full(best.shape, -1, np.int64)
        rows, idx, ti, to = _column_boxes(t_in, t_out)  # (R,), (R, K): the boxes each azimuth meets
        if len(rows):
            hit = _interval_hits(
                ti[..., None],
                to[..., None],
                LIDAR_POS[2],
                self.lidar_slope,
                z[idx, 0, None],
                z[idx, 1, None],
                self._lidar_up,
            )  # (R, K, E)
            k = hit.argmin(1)  # first minimum: the lowest box index wins a tie
            best[rows] = np.take_along_axis(hit, k[:, None], 1)[:, 0]
            owner[rows] = np.where(np.isfinite(best[rows]), ids[np.take_along_axis(idx, k, 1)], -1)
        a, e = np.nonzero(np.isfinite(best))
        t = best[a, e]
        xy_local = np.array(LIDAR_POS[:2]) + t[:, None] * self.lidar_dirs[a]
        zz = LIDAR_POS[2] + self.lidar_slope[e] * t
        return np.concatenate([xy_local, zz[:, None]], 1), owner[a, e]

    def lidar(self, snap) -> np.ndarray:
        """(1, H, W) float32 NAVSIM BEV histogram of the points above the split height."""
        pts, _ = self.lidar_points(snap)
        return self.lidar_histogram(pts)

    def lidar_histogram(self, pts: np.ndarray) -> np.ndarray:
        p = self.profile
        h, w = p.lidar_hw
        r = p.lidar_range_m
        pts = pts[(pts[:, 2] > LIDAR_SPLIT_HEIGHT) & (pts[:, 2] < 100.0)]
        i = np.floor((pts[:, 0] + r) * h / (2 * r)).astype(np.int64)
        j = np.floor((pts[:, 1] + r) * w / (2 * r)).astype(np.int64)
        ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        hist = np.bincount(i[ok] * w + j[ok], minlength=h * w).reshape(h, w)
        return (np.minimum(hist, LIDAR_HIST_MAX) / LIDAR_HIST_MAX).astype(np.float32)[None]

    # ------------------------------------------------------------------ targets
    def bev_semantic(self, snap, ground) -> np.ndarray:
        """(Hb, Wb) int64 NAVSIM BEV classes; later classes overwrite earlier ones."""
        pose = snap.ego_pose
        code = ground.sample_local(self._bev_x, self._bev_y, pose)
        bev = BEV_OF_SURFACE[code]
        bev[ground.sample_local(self._bev_sub_x, self._bev_sub_y, pose, "centerline").any((-2, -1))] = 3
        if len(snap.boxes):
            local = snap.boxes.copy()
            local[:, :2] = to_local(snap.boxes[:, :2], pose)
            local[:, 2] = snap.boxes[:, 2] - pose[2]
            near = (np.abs(local[:, 0] - 16) < 24) & (np.abs(local[:, 1]) < 40)
            flat = self.bev_xy.reshape(-1, 2)
            box_cls = BEV_OF_TYPE[snap.types]
            for cls in (BEV_STATIC, BEV_VEHICLE, BEV_PED):  # later classes overwrite earlier ones
                sel = near & (box_cls == cls)
                if sel.any():
                    inside = points_in_boxes(flat, local[sel]).any(1).reshape(bev.shape)
                    bev[inside] = cls
        return bev

    def agents(self, snap) -> tuple[np.ndarray, np.ndarray]:
        """(30, 5) float32 vehicle boxes within 32 m (nearest first) and (30,) bool labels."""
        states = np.zeros((NUM_AGENTS, 5), np.float32)
        labels = np.zeros(NUM_AGENTS, bool)
        sel = snap.types == int(ObjectType.VEHICLE)
        if sel.any():
            b = snap.boxes[sel].copy()
            b[:, :2] = to_local(b[:, :2], snap.ego_pose)
            b[:, 2] = (b[:, 2] - snap.ego_pose[2] + np.pi) % (2 * np.pi) - np.pi
            b = b[(np.abs(b[:, 0]) <= 32) & (np.abs(b[:, 1]) <= 32)]
            b = b[np.argsort(np.hypot(b[:, 0], b[:, 1]), kind="stable")][:NUM_AGENTS]
            states[: len(b)] = b
            labels[: len(b)] = True
        return states, labels

    def drivable(self, snap, ground) -> np.ndarray:
        """(Hd, Wd) bool drivable area of the metric record."""
        return ground.sample_local(self._drivable_x, self._drivable_y, snap.ego_pose, "drivable").astype(bool)

    def features(self, snap, world) -> dict:
        """transfuser_feature of the current state (torch tensors), as a planner in the loop sees it."""
        return {
            "camera_feature": torch.from_numpy(self.camera(snap, world.ground)),
            "lidar_feature": torch.from_numpy(self.lidar(snap)),
            "status_feature": torch.from_numpy(status_vector(snap, world.route)),
        }


def to_8bit_image(rgb: np.ndarray) -> np.ndarray:
    """float RGB in [0, 1] -> the nearest 8-bit image, as float32 ``k / 255`` (k in 0..255).

    NAVSIM's camera is an 8-bit image divided by 255 in float32 (``ToTensor``); rounding to that grid
    makes the synthetic camera one too, so it packs losslessly into 8 bits (``lady.data.pack``).
    """
    codes = np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.divide(codes, np.float32(255.0), dtype=np.float32)


def status_vector(snap, route: Route) -> np.ndarray:
    """(8,) float32 [command one-hot (left, straight, right, unknown), vx, vy, ax, ay]."""
    out = np.zeros(8, np.float32)
    out[driving_command(route.lanes[snap.home_lane].path, snap.ego_pose[:2])] = 1.0
    out[4:] = snap.ego_dynamics
    return out
