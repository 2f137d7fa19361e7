"""Plane geometry for the synthetic world: poses, boxes, polylines, ray casting, the driving command.

Conventions (NAVSIM's): x forward, y left, heading counter-clockwise from +x, angles in radians.
A box is ``(x, y, heading, length, width)`` about its centre.
"""

from __future__ import annotations

import math

import numpy as np

COMMAND_LOOKAHEAD_M = 20.0  # OpenScene's driving-command rule
COMMAND_LATERAL_M = 2.0


def clip_scalar(x: float, lo: float, hi: float) -> float:
    """``np.clip(x, lo, hi)`` of float scalars (the same result, signed zeros and NaN included) without
    the ufunc's overhead, for the per-step scalar arithmetic."""
    if x != x or lo != lo or hi != hi:
        return float("nan")
    m = lo if lo > x else x
    return hi if hi < m else m


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def to_local(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., 2) into the frame of ``pose`` = (x, y, heading)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = xy - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def to_world(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (..., 2) in the frame of ``pose`` into the world frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack(
        [pose[0] + c * xy[..., 0] - s * xy[..., 1], pose[1] + s * xy[..., 0] + c * xy[..., 1]], axis=-1
    )


def poses_to_local(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World poses (..., 3) into the frame of ``pose``; headings wrapped to [-pi, pi)."""
    out = np.empty(poses.shape, dtype=np.float64)
    out[..., :2] = to_local(poses[..., :2], pose)
    out[..., 2] = wrap_angle(poses[..., 2] - pose[2])
    return out


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (N, 4, 2) of boxes (N, >=5) = (x, y, heading, length, width), counter-clockwise."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    lx = sx[None] * hl[:, None]  # (N, 4)
    ly = sy[None] * hw[:, None]
    return np.stack(
        [boxes[:, :1] + c[:, None] * lx - s[:, None] * ly, boxes[:, 1:2] + s[:, None] * lx + c[:, None] * ly],
        -1,
    )


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, B) bool: point p lies inside box b. points (P, 2), boxes (B, >=5)."""
    d = points[:, None, :] - boxes[None, :, :2]  # (P, B, 2)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    u = d[..., 0] * c + d[..., 1] * s
    v = -d[..., 0] * s + d[..., 1] * c
    return (np.abs(u) <= boxes[:, 3] / 2) & (np.abs(v) <= boxes[:, 4] / 2)


def boxes_overlap(a: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(B,) bool: box ``a`` (5,) overlaps each of ``boxes`` (B, 5) (separating-axis test)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    ca = box_corners(a[None])[0]  # (4, 2)
    cb = box_corners(boxes)  # (B, 4, 2)
    axes_a = np.array([[np.cos(a[2]), np.sin(a[2])], [-np.sin(a[2]), np.cos(a[2])]])  # (2, 2)
    hb = boxes[:, 2]
    axes_b = np.stack([np.stack([np.cos(hb), np.sin(hb)], -1), np.stack([-np.sin(hb), np.cos(hb)], -1)], 1)
    axes = np.concatenate([np.broadcast_to(axes_a, (len(boxes), 2, 2)), axes_b], 1)  # (B, 4, 2)
    pa = np.einsum("cd,bkd->bkc", ca, axes)  # (B, 4 axes, 4 corners)
    pb = np.einsum("bcd,bkd->bkc", cb, axes)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(-1)


def ray_box_distances(
    origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal entry and exit distances of 2-D rays through boxes (slab method).

    origin (2,), dirs (R, 2) unit vectors, boxes (B, >=5). Returns (t_in, t_out), each (R, B);
    rays that miss a box (or meet it only behind the origin) get t_in = inf.
    """
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    d0 = origin[None] - boxes[:, :2]  # (B, 2)
    ou = d0[:, 0] * c + d0[:, 1] * s  # origin in each box frame, (B,)
    ov = -d0[:, 0] * s + d0[:, 1] * c
    du = dirs[:, :1] * c + dirs[:, 1:] * s  # (R, B)
    dv = -dirs[:, :1] * s + dirs[:, 1:] * c
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        iu = 1.0 / du
        iv = 1.0 / dv
        t1, t2 = (-hl - ou) * iu, (hl - ou) * iu
        t3, t4 = (-hw - ov) * iv, (hw - ov) * iv
    t_in = np.maximum(np.minimum(t1, t2), np.minimum(t3, t4))
    t_out = np.minimum(np.maximum(t1, t2), np.maximum(t3, t4))
    t_in = np.nan_to_num(t_in, nan=np.inf)
    t_out = np.nan_to_num(t_out, nan=-np.inf)
    hit = (t_out >= np.maximum(t_in, 0.0)) & np.isfinite(t_in)
    t_in = np.where(hit, np.maximum(t_in, 0.0), np.inf)
    return t_in, np.where(hit, t_out, np.inf)


class Polyline:
    """A path resampled at uniform arc length ``ds``: points (N, 2), headings (N,), arc length s (N,)."""

    def __init__(self, points: np.ndarray, ds: float = 0.5):
        points = np.asarray(points, dtype=np.float64)
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        points = points[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        n = max(int(np.floor(s[-1] / ds)) + 1, 2)
        self.ds = ds
        self.s = np.arange(n) * ds
        self.points = np.stack([np.interp(self.s, s, points[:, 0]), np.interp(self.s, s, points[:, 1])], -1)
        d = np.gradient(self.points, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.length = float(self.s[-1])

    def interp(self, s: np.ndarray | float) -> np.ndarray:
        """Poses (..., 3) at arc lengths ``s``; linear extrapolation along the end headings."""
        if isinstance(s, float):  # Python and numpy float scalars: the same arithmetic, element by element
            return self._interp_scalar(s)
        s = np.asarray(s, dtype=np.float64)
        f = np.clip(s / self.ds, 0, len(self.s) - 1.000001)
        i = np.floor(f).astype(np.int64)
        w = f - i
        p = self.points[i] * (1 - w)[..., None] + self.points[i + 1] * w[..., None]
        h = self.heading[i] * (1 - w) + self.heading[i + 1] * w
        extra = s - np.clip(s, 0, self.length)  # beyond the ends: continue straight
        p = p + extra[..., None] * np.stack([np.cos(h), np.sin(h)], -1)
        return np.concatenate([p, h[..., None]], -1)

    def _interp_scalar(self, s: float) -> np.ndarray:
        f = clip_scalar(s / self.ds, 0, len(self.s) - 1.000001)
        i = math.floor(f)
        w = f - i
        pts, hd = self.points, self.heading
        x = pts[i, 0] * (1 - w) + pts[i + 1, 0] * w
        y = pts[i, 1] * (1 - w) + pts[i + 1, 1] * w
        h = hd[i] * (1 - w) + hd[i + 1] * w  # a numpy scalar, as in the array path
        extra = s - clip_scalar(s, 0, self.length)
        return np.array([x + extra * np.cos(h), y + extra * np.sin(h), h])

    def curvature(self) -> np.ndarray:
        """(N,) signed curvature, 1/m (computed once)."""
        if getattr(self, "_curvature", None) is None:
            self._curvature = np.gradient(self.heading, self.ds)
        return self._curvature

    def project(
        self, xy: np.ndarray, s_hint: float | None = None, window: float = 30.0
    ) -> tuple[float, float]:
        """Arc length and signed lateral offset (left positive) of point ``xy`` (2,).

        With ``s_hint`` only the stretch within ``window`` metres of it is searched (fast, and it keeps
        a self-approaching path from snapping to the wrong part).
        """
        if s_hint is None:
            lo, hi = 0, len(self.s)
        else:
            # A hint past either end (an ego that turned round behind the start, or drove on past the
            # end) still searches the nearest end's last segment.
            lo = min(max(int((s_hint - window) / self.ds), 0), len(self.s) - 2)
            hi = max(min(int((s_hint + window) / self.ds) + 2, len(self.s)), lo + 2)
        pts = self.points[lo:hi]
        seg = pts[1:] - pts[:-1]  # (M, 2)
        rel = xy[None] - pts[:-1]
        t = np.clip((rel * seg).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-12), 0, 1)
        d2 = ((rel - t[:, None] * seg) ** 2).sum(-1)
        k = int(np.argmin(d2))
        s = (lo + k + t[k]) * self.ds
        if k == 0 and t[k] == 0 and lo == 0:  # before the start: extrapolate
            s = float(((xy - pts[0]) * seg[0]).sum() / np.linalg.norm(seg[0])) if len(seg) else 0.0
        pose = self.interp(s)
        lat = -np.sin(pose[2]) * (xy[0] - pose[0]) + np.cos(pose[2]) * (xy[1] - pose[1])
        return float(s), float(lat)


def driving_command(route: Polyline, xy: np.ndarray, s_hint: float | None = None) -> int:
    """NAVSIM's driving command (index into schema.COMMANDS) from the route: left, straight or right.

    Project the ego onto the route, take the point 20 m further along, express it in the route pose
    frame at the projection: lateral >= +2 m is left, <= -2 m right, else straight.
    """
    s, _ = route.project(np.asarray(xy, dtype=np.float64), s_hint)
    base = route.interp(s)
    ahead = route.interp(s + COMMAND_LOOKAHEAD_M)
    lat = to_local(ahead[:2], base)[1]
    if lat >= COMMAND_LATERAL_M:
        return 0
    if lat <= -COMMAND_LATERAL_M:
        return 2
    return 1
