"""Geometry for the PDM scorer: vehicle footprint, oriented-box intersection, raster and centerline lookups.

Conventions (NAVSIM's): ego rear-axle frame, x forward, y left, heading counter-clockwise.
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
    along = torch.stack([half_l * cos, half_l * sin], dim=-1)  # (..., 2) centre -> front edge
    across = torch.stack([-(half_w * sin), half_w * cos], dim=-1)  # centre -> left edge
    front, rear = center + along, center - along
    return torch.stack([front + across, rear + across, rear - across, front - across], dim=-2)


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
    return separating_axis_test(
        d[..., 0], d[..., 1], torch.cos(heading_a), torch.sin(heading_a), half_a[..., 0], half_a[..., 1],
        torch.cos(heading_b), torch.sin(heading_b), half_b[..., 0], half_b[..., 1],
    )  # fmt: skip


def separating_axis_test(
    dx: Tensor,
    dy: Tensor,
    cos_a: Tensor,
    sin_a: Tensor,
    la: Tensor | float,
    wa: Tensor | float,
    cos_b: Tensor,
    sin_b: Tensor,
    lb: Tensor | float,
    wb: Tensor | float,
) -> Tensor:
    """``oriented_boxes_intersect`` from precomputed cos / sin of both headings: box a with half extents
    (la, wa), box b with (lb, wb) at offset (dx, dy) = centre_b - centre_a. All broadcast -> bool (...)."""
    dx, dy, cos_a, sin_a, cos_b, sin_b, la, wa, lb, wb = torch.broadcast_tensors(
        *(
            torch.as_tensor(v, dtype=dx.dtype, device=dx.device)
            for v in (dx, dy, cos_a, sin_a, cos_b, sin_b, la, wa, lb, wb)
        )
    )
    # Every intermediate has the broadcast shape, so the in-place updates below are safe.
    c = (cos_a * cos_b).add_(sin_a * sin_b).abs_()  # |cos(h_b - h_a)|
    s = (sin_b * cos_a).sub_(cos_b * sin_a).abs_()  # |sin(h_b - h_a)|
    # Projections of the centre offset on the four candidate axes (a's and b's own axes), each against
    # the two half extents projected on it.
    hit = (dx * cos_a).add_(dy * sin_a).abs_() <= (lb * c).add_(wb * s).add_(la)
    hit &= (dy * cos_a).sub_(dx * sin_a).abs_() <= (lb * s).add_(wb * c).add_(wa)
    hit &= (dx * cos_b).add_(dy * sin_b).abs_() <= (la * c).add_(wa * s).add_(lb)
    hit &= (dy * cos_b).sub_(dx * sin_b).abs_() <= (la * s).add_(wa * c).add_(wb)
    return hit


def raster_lookup(raster: Tensor, origin_res: Tensor, points: Tensor) -> Tensor:
    """Value of a boolean raster at metric points; points outside the raster read False.

    raster (B, H, W) bool with raster[b, i, j] covering x = x0 + (i + .5) r, y = y0 + (j + .5) r;
    origin_res (B, 3) = [x0, y0, r]; points (B, ..., 2) -> bool (B, ...).
    """
    b, h, w = raster.shape
    lead = points.shape[1:-1]
    pts = points.reshape(b, -1, 2)  # (B, P, 2)
    # A False border around the raster: every point off it reads a border cell. Rows and columns are
    # clamped apart (in float, which handles +-inf); the final clamp keeps a NaN point's index in range.
    framed = raster.new_zeros(b, h + 2, w + 2)
    framed[:, 1:-1, 1:-1] = raster
    x0, y0, r = origin_res[:, 0:1], origin_res[:, 1:2], origin_res[:, 2:3]  # (B, 1)
    i = ((pts[..., 0] - x0) / r).floor_().add_(1).clamp_(0, h + 1)  # (B, P)
    j = ((pts[..., 1] - y0) / r).floor_().add_(1).clamp_(0, w + 1)
    flat = i.mul_(w + 2).add_(j).long().clamp_(0, (h + 2) * (w + 2) - 1)  # exact: integers below 2^24
    return torch.gather(framed.reshape(b, -1), 1, flat).reshape(b, *lead)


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
    px, py = pts[..., 0].reshape(-1), pts[..., 1].reshape(-1)  # (B * P,)
    c = centerline.shape[1]
    heading = centerline[..., 2]
    # Field-major vertex tables (F, B * C), read with one index_select along dim 1 per lookup.
    vertices = torch.stack([centerline[..., 0], centerline[..., 1], torch.cos(heading), torch.sin(heading)])
    vertices = vertices.reshape(4, -1)  # x, y, cos, sin
    base = torch.arange(b, device=pts.device)[:, None] * c  # (B, 1) offsets into the flat vertices
    # The window of vertex i: x and y of vertices clamp(i - refine ... i + refine) of the same sample.
    shift = torch.arange(-refine, refine + 1, device=pts.device)  # (W,)
    around = (torch.arange(c, device=pts.device)[:, None] + shift).clamp(0, c - 1) + base[:, :, None]
    window_xy = vertices[:2][:, around.reshape(-1)].view(2, b * c, -1).permute(0, 2, 1).reshape(-1, b * c)

    def rows(index: Tensor) -> Tensor:
        return (index + base).view(-1)  # (B, P) vertex indices -> flat rows

    def along_lateral(index: Tensor) -> tuple[Tensor, Tensor]:
        vx, vy, vc, vs = vertices.index_select(1, rows(index))  # (B * P,) each
        dx, dy = px - vx, py - vy
        return dx * vc + dy * vs, -dx * vs + dy * vc

    # Nearest of every coarse-th vertex: argmin of |v|^2 - 2 p.v, one GEMM (B, V, 3) x (B, 3, P).
    sparse = centerline[:, ::coarse, :2]
    rhs = torch.cat([-2 * sparse, (sparse**2).sum(-1, keepdim=True)], dim=-1)  # (B, V, 3)
    lhs = torch.stack([pts[..., 0], pts[..., 1], torch.ones_like(pts[..., 0])], dim=1)  # (B, 3, P)
    coarse_idx = torch.bmm(rhs, lhs).min(dim=1).indices * coarse  # (B, P); min: the first of ties, as argmin
    along, _ = along_lateral(coarse_idx)
    guess = (coarse_idx + torch.round(along / s_step).long().view(b, -1)).clamp(0, c - 1)  # (B, P)
    wx, wy = window_xy.index_select(1, rows(guess)).view(2, len(shift), -1)  # (W, B * P) each
    d2 = (px - wx) ** 2 + (py - wy) ** 2
    nearest = (guess + d2.min(dim=0).indices.view(b, -1) - refine).clamp(0, c - 1)  # = window[argmin]
    along, lateral = along_lateral(nearest)
    s = s_start + nearest.view(-1).to(pts.dtype) * s_step + along
    return s.reshape(b, *lead), lateral.reshape(b, *lead)


def relative_angle(pose: Tensor, heading: Tensor, target: Tensor) -> Tensor:
    """Absolute angle between a pose's heading and the direction to a target point (nuPlan's
    ``get_agent_relative_angle``). pose (..., 2), heading (...), target (..., 2) -> (...) in [0, pi]."""
    d = target - pose
    return wrap_angle(torch.atan2(d[..., 1], d[..., 0]) - heading).abs()
