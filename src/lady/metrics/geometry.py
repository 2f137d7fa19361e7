"""Geometry for the PDM scorer: vehicle footprint, oriented-box intersection, raster and centerline lookups.

Conventions (reference/navsim.md §1-3): ego rear-axle frame, x forward, y left, heading counter-clockwise.
Boxes are (centre x, centre y, heading, length, width). Every function broadcasts over leading dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class VehicleParameters:
    """Ego footprint relative to the rear axle, as nuPlan's ``get_pacifica_parameters``."""

    width: float
    front_length: float  # rear axle -> front bumper
    rear_length: float  # rear axle -> rear bumper
    wheel_base: float

    @property
    def length(self) -> float:
        return self.front_length + self.rear_length

    @property
    def rear_axle_to_center(self) -> float:
        return (self.front_length - self.rear_length) / 2.0

    @property
    def bounding_radius(self) -> float:
        return (self.length**2 + self.width**2) ** 0.5 / 2.0


# Chrysler Pacifica, the nuPlan / NAVSIM ego: length 5.176 m, rear axle 1.461 m behind the box centre.
PACIFICA = VehicleParameters(width=2.297, front_length=4.049, rear_length=1.127, wheel_base=3.089)


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap to [-pi, pi)."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


def box_corners(center: Tensor, heading: Tensor, length: Tensor | float, width: Tensor | float) -> Tensor:
    """Corners of oriented boxes in nuPlan's order: front-left, rear-left, rear-right, front-right.

    center (..., 2), heading (...), length / width broadcastable to (...) -> (..., 4, 2).
    """
    cos, sin = torch.cos(heading), torch.sin(heading)
    half_l = torch.as_tensor(length, dtype=center.dtype, device=center.device) / 2
    half_w = torch.as_tensor(width, dtype=center.dtype, device=center.device) / 2
    half_l, half_w = torch.broadcast_tensors(half_l, half_w)
    signs = torch.tensor(
        [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=center.dtype, device=center.device
    )
    lon = signs[:, 0] * half_l.unsqueeze(-1)  # (..., 4)
    lat = signs[:, 1] * half_w.unsqueeze(-1)  # (..., 4)
    x = center[..., 0:1] + lon * cos.unsqueeze(-1) - lat * sin.unsqueeze(-1)
    y = center[..., 1:2] + lon * sin.unsqueeze(-1) + lat * cos.unsqueeze(-1)
    return torch.stack([x, y], dim=-1)  # (..., 4, 2)


def ego_center(rear_axle: Tensor, heading: Tensor, vehicle: VehicleParameters = PACIFICA) -> Tensor:
    """Box centre of the ego from its rear-axle pose. rear_axle (..., 2), heading (...) -> (..., 2)."""
    d = vehicle.rear_axle_to_center
    return rear_axle + d * torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)


def oriented_boxes_intersect(
    center_a: Tensor,
    heading_a: Tensor,
    half_a: Tensor,
    center_b: Tensor,
    heading_b: Tensor,
    half_b: Tensor,
) -> Tensor:
    """Separating-axis test for pairs of oriented rectangles (touching counts as intersecting, as shapely).

    center (..., 2), heading (...), half = (half length, half width) (..., 2); all broadcast -> bool (...).
    A half extent of 0 is allowed: a box of half length 0 is a segment, which is how the ego's front edge
    is tested against a track.
    """
    d = center_b - center_a
    cos_a, sin_a = torch.cos(heading_a), torch.sin(heading_a)
    cos_b, sin_b = torch.cos(heading_b), torch.sin(heading_b)
    rel = heading_b - heading_a
    c, s = torch.cos(rel).abs(), torch.sin(rel).abs()
    la, wa = half_a[..., 0], half_a[..., 1]
    lb, wb = half_b[..., 0], half_b[..., 1]
    # Projections of the centre offset on the four candidate axes (a's and b's own axes).
    d_ua = (d[..., 0] * cos_a + d[..., 1] * sin_a).abs()
    d_va = (-d[..., 0] * sin_a + d[..., 1] * cos_a).abs()
    d_ub = (d[..., 0] * cos_b + d[..., 1] * sin_b).abs()
    d_vb = (-d[..., 0] * sin_b + d[..., 1] * cos_b).abs()
    return (
        (d_ua <= la + lb * c + wb * s)
        & (d_va <= wa + lb * s + wb * c)
        & (d_ub <= lb + la * c + wa * s)
        & (d_vb <= wb + la * s + wa * c)
    )


def raster_lookup(raster: Tensor, origin_res: Tensor, points: Tensor) -> Tensor:
    """Value of a boolean raster at metric points; points outside the raster read False.

    raster (B, H, W) bool with raster[b, i, j] covering x = x0 + (i + .5) r, y = y0 + (j + .5) r;
    origin_res (B, 3) = [x0, y0, r]; points (B, ..., 2) -> bool (B, ...).
    """
    b, h, w = raster.shape
    lead = points.shape[1:-1]
    pts = points.reshape(b, -1, 2)  # (B, P, 2)
    x0, y0, r = origin_res[:, 0:1], origin_res[:, 1:2], origin_res[:, 2:3]  # (B, 1)
    i = torch.floor((pts[..., 0] - x0) / r).long()  # (B, P)
    j = torch.floor((pts[..., 1] - y0) / r).long()
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    flat = i.clamp(0, h - 1) * w + j.clamp(0, w - 1)  # (B, P)
    values = torch.gather(raster.reshape(b, h * w), 1, flat)
    return (values & inside).reshape(b, *lead)


def _nearest_vertex(pts: Tensor, vertices: Tensor) -> Tensor:
    """Nearest vertex per point, argmin of |c|^2 - 2 p.c as one GEMM. (B, P, 2), (B, C, 2) -> (B, P)."""
    lhs = torch.cat([pts, torch.ones_like(pts[..., :1])], dim=-1)  # (B, P, 3)
    rhs = torch.cat([-2 * vertices, (vertices**2).sum(-1, keepdim=True)], dim=-1)  # (B, C, 3)
    return torch.bmm(lhs, rhs.transpose(1, 2)).argmin(dim=-1)


def project_to_centerline(
    points: Tensor, centerline: Tensor, s_start: float, s_step: float, coarse: int = 5, refine: int = 2
) -> tuple[Tensor, Tensor]:
    """Arc position and signed lateral offset (left positive) of points on a route centerline.

    points (B, ..., 2); centerline (B, C, 3) of (x, y, heading) sampled every s_step metres from s_start.
    Returns s (B, ...) and lateral (B, ...). Coarse to fine: the nearest of every `coarse`-th vertex, its
    tangent's estimate of the arc position, then the nearest of the 2 * refine + 1 vertices around that
    estimate; the point is projected on that vertex's tangent. At 1 m spacing this is exact on straight
    stretches and within millimetres on smooth curves; points beyond either end extrapolate linearly.
    """
    b = points.shape[0]
    lead = points.shape[1:-1]
    pts = points.reshape(b, -1, 2)  # (B, P, 2)
    c = centerline.shape[1]
    cx, cy, ch = (centerline[..., i].contiguous() for i in range(3))  # (B, C)
    base = (torch.arange(b, device=pts.device) * c)[:, None]  # (B, 1) offsets into the flat vertices

    def vertex(index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        flat = (index + base.view(b, *([1] * (index.ndim - 1)))).reshape(-1)
        return tuple(v.reshape(-1).index_select(0, flat).view(index.shape) for v in (cx, cy, ch))

    def along_lateral(index: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        vx, vy, vh = vertex(index)
        dx, dy = p[..., 0] - vx, p[..., 1] - vy
        return dx * torch.cos(vh) + dy * torch.sin(vh), -dx * torch.sin(vh) + dy * torch.cos(vh)

    coarse_idx = _nearest_vertex(pts, centerline[:, ::coarse, :2].contiguous()) * coarse  # (B, P)
    along, _ = along_lateral(coarse_idx, pts)
    guess = (coarse_idx + torch.round(along / s_step).long()).clamp(0, c - 1)  # (B, P)
    window = (guess.unsqueeze(-1) + torch.arange(-refine, refine + 1, device=pts.device)).clamp(0, c - 1)
    wx, wy, _ = vertex(window)  # (B, P, W)
    d2 = (pts[..., 0:1] - wx) ** 2 + (pts[..., 1:2] - wy) ** 2
    nearest = window.gather(-1, d2.argmin(dim=-1, keepdim=True)).squeeze(-1)  # (B, P)
    along, lateral = along_lateral(nearest, pts)
    s = s_start + nearest.to(pts.dtype) * s_step + along
    return s.reshape(b, *lead), lateral.reshape(b, *lead)


def relative_angle(pose: Tensor, heading: Tensor, target: Tensor) -> Tensor:
    """Absolute angle between a pose's heading and the direction to a target point (nuPlan's
    ``get_agent_relative_angle``). pose (..., 2), heading (...), target (..., 2) -> (...) in [0, pi]."""
    d = target - pose
    return wrap_angle(torch.atan2(d[..., 1], d[..., 0]) - heading).abs()
