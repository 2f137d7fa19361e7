import math

import numpy as np
import pytest
import torch

from lady.metrics.geometry import (
    PACIFICA,
    box_corners,
    ego_center,
    oriented_boxes_intersect,
    project_to_centerline,
    raster_lookup,
)


def _convex_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Reference: convex polygons (4, 2) meet iff two edges cross or one holds a vertex of the other."""

    def inside(p, poly):
        signs = [np.cross(poly[(i + 1) % 4] - poly[i], p - poly[i]) for i in range(4)]
        return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)

    def cross(p1, p2, q1, q2):
        d1, d2 = np.cross(p2 - p1, q1 - p1), np.cross(p2 - p1, q2 - p1)
        d3, d4 = np.cross(q2 - q1, p1 - q1), np.cross(q2 - q1, p2 - q1)
        return d1 * d2 <= 0 and d3 * d4 <= 0

    if any(inside(p, b) for p in a) or any(inside(p, a) for p in b):
        return True
    return any(cross(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4]) for i in range(4) for j in range(4))


def test_pacifica_dimensions():
    assert PACIFICA.length == pytest.approx(5.176)
    assert PACIFICA.rear_axle_to_center == pytest.approx(1.461)
    centre = ego_center(torch.zeros(2), torch.tensor(math.pi / 2))
    assert torch.allclose(centre, torch.tensor([0.0, 1.461]), atol=1e-6)


def test_corner_order_is_nuplan():
    corners = box_corners(torch.zeros(2), torch.tensor(0.0), 4.0, 2.0)
    expected = torch.tensor([[2.0, 1.0], [-2.0, 1.0], [-2.0, -1.0], [2.0, -1.0]])  # FL, RL, RR, FR
    assert torch.allclose(corners, expected)


def test_separating_axis_matches_polygon_reference():
    g = torch.Generator().manual_seed(0)
    n = 600
    ca, cb = torch.rand(n, 2, generator=g) * 5, torch.rand(n, 2, generator=g) * 5
    ha, hb = (
        (torch.rand(n, generator=g) - 0.5) * 2 * math.pi,
        (torch.rand(n, generator=g) - 0.5) * 2 * math.pi,
    )
    sa, sb = 0.5 + torch.rand(n, 2, generator=g) * 3, 0.5 + torch.rand(n, 2, generator=g) * 3
    got = oriented_boxes_intersect(ca, ha, sa / 2, cb, hb, sb / 2)
    pa = box_corners(ca, ha, sa[:, 0], sa[:, 1]).double().numpy()
    pb = box_corners(cb, hb, sb[:, 0], sb[:, 1]).double().numpy()
    want = torch.tensor([_convex_intersect(pa[i], pb[i]) for i in range(n)])
    assert 0.2 < want.float().mean() < 0.8  # both outcomes well represented
    assert torch.equal(got, want)


def test_raster_lookup_cells_and_outside():
    raster = torch.zeros(1, 4, 6, dtype=torch.bool)
    raster[0, 1, 2] = True  # covers x in [-1, 0), y in [0, 1) for origin (-2, -2), r = 1
    origin = torch.tensor([[-2.0, -2.0, 1.0]])
    pts = torch.tensor([[[-0.5, 0.5], [0.5, 0.5], [-0.5, -0.5], [100.0, 0.5], [-0.999, 0.001]]])
    assert raster_lookup(raster, origin, pts).tolist() == [[True, False, False, False, True]]


def test_centerline_projection_straight_and_corner():
    s = -10 + torch.arange(101.0)
    straight = torch.stack([s, torch.zeros_like(s), torch.zeros_like(s)], -1)[None]
    pts = torch.tensor([[[3.3, 1.2], [0.0, -2.0], [50.25, 0.0]]])
    arc, lateral = project_to_centerline(pts, straight, -10.0, 1.0)
    assert torch.allclose(arc, torch.tensor([[3.3, 0.0, 50.25]]), atol=1e-5)
    assert torch.allclose(lateral, torch.tensor([[1.2, -2.0, 0.0]]), atol=1e-5)
    # A circle of radius 30 m (1 m arc steps): points 1 m inside / outside the curve.
    radius = 30.0
    theta = s / radius
    circle = torch.stack([radius * torch.sin(theta), radius * (1 - torch.cos(theta)), theta], -1)[None]
    q = torch.tensor([12.5, 40.0])
    inner = torch.stack(
        [(radius - 1) * torch.sin(q / radius), radius - (radius - 1) * torch.cos(q / radius)], -1
    )
    arc, lateral = project_to_centerline(inner[None], circle, -10.0, 1.0)
    assert torch.allclose(arc, q[None], atol=0.05)
    assert torch.allclose(lateral, torch.ones(1, 2), atol=0.02)


def test_raster_lookup_non_finite_points_read_off_raster():
    raster = torch.ones(1, 4, 6, dtype=torch.bool)
    origin = torch.tensor([[-2.0, -2.0, 1.0]])
    nan, inf = float("nan"), float("inf")
    pts = torch.tensor([[[nan, 0.5], [0.5, inf], [-inf, 0.5], [0.5, 0.5], [1.99, 3.99], [2.0, 0.0]]])
    assert raster_lookup(raster, origin, pts).tolist() == [[False, False, False, True, True, False]]


def _reference_projection(points, centerline, s_start, s_step, coarse=5, refine=2):
    """The coarse-to-fine projection written plainly with advanced indexing, one point layout."""
    b = points.shape[0]
    pts = points.reshape(b, -1, 2)
    c = centerline.shape[1]
    rows = torch.arange(b)[:, None]
    sparse = centerline[:, ::coarse, :2]
    d2 = ((pts[:, :, None] - sparse[:, None]) ** 2).sum(-1)  # (B, P, V)
    coarse_idx = d2.argmin(-1) * coarse

    def along_lateral(index):
        v = centerline[rows, index]  # (B, P, 3)
        dx, dy = pts[..., 0] - v[..., 0], pts[..., 1] - v[..., 1]
        cos, sin = torch.cos(v[..., 2]), torch.sin(v[..., 2])
        return dx * cos + dy * sin, -dx * sin + dy * cos

    along, _ = along_lateral(coarse_idx)
    guess = (coarse_idx + torch.round(along / s_step).long()).clamp(0, c - 1)
    window = (guess[..., None] + torch.arange(-refine, refine + 1)).clamp(0, c - 1)  # (B, P, W)
    w = centerline[rows[..., None], window]
    d2 = (pts[..., 0:1] - w[..., 0]) ** 2 + (pts[..., 1:2] - w[..., 1]) ** 2
    nearest = window.gather(-1, d2.argmin(-1, keepdim=True)).squeeze(-1)
    along, lateral = along_lateral(nearest)
    return s_start + nearest.float() * s_step + along, lateral


def test_centerline_projection_equals_plain_reference():
    g = torch.Generator().manual_seed(1)
    s = -10 + torch.arange(101.0)
    curvature = torch.tensor([0.0, 1 / 30, -1 / 15])[:, None]  # straight, left and right bends
    theta = s * curvature  # (3, 101)
    x = torch.cumsum(torch.cos(theta), -1) - 10
    y = torch.cumsum(torch.sin(theta), -1)
    centerline = torch.stack([x, y, theta], -1)  # (3, 101, 3)
    pts = torch.rand(3, 7, 41, 2, generator=g) * torch.tensor([90.0, 20.0]) - torch.tensor([15.0, 10.0])
    arc, lateral = project_to_centerline(pts, centerline, -10.0, 1.0)
    want_arc, want_lateral = _reference_projection(pts, centerline, -10.0, 1.0)
    torch.testing.assert_close(arc, want_arc.view(3, 7, 41), atol=1e-4, rtol=0)
    torch.testing.assert_close(lateral, want_lateral.view(3, 7, 41), atol=1e-4, rtol=0)
