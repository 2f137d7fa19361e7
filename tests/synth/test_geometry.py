"""Geometry and rendering conventions of the synthetic world."""

import numpy as np
import pytest

from lady.data.schema import ObjectType, get_profile
from lady.synth.geometry import Polyline, driving_command, points_in_boxes, ray_box_distances
from lady.synth.render import LIDAR_POS, Renderer
from lady.synth.world import Snapshot


def _snapshot(boxes, types, heights, ids=None) -> Snapshot:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    n = len(boxes)
    return Snapshot(
        t=0.0,
        ego_pose=np.zeros(3),
        ego_dynamics=np.zeros(4),
        ego_s=0.0,
        home_lane=0,
        ids=np.arange(1, n + 1) if ids is None else np.asarray(ids),
        types=np.asarray(types, dtype=np.int64),
        boxes=boxes,
        z=np.stack([np.zeros(n), np.asarray(heights, dtype=np.float64)], 1),
        colours=np.full((n, 3), 200, np.uint8),
        extras_boxes=np.zeros((0, 5)),
        extras_z=np.zeros((0, 2)),
        extras_colours=np.zeros((0, 3), np.uint8),
        family="car_following",
    )


def test_ray_box_entry_distance():
    t_in, t_out = ray_box_distances(
        np.zeros(2), np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[10.0, 0, 0, 4, 2]])
    )
    assert t_in[0, 0] == pytest.approx(8.0) and t_out[0, 0] == pytest.approx(12.0)
    assert np.isinf(t_in[1, 0])  # the ray to the left misses


@pytest.mark.parametrize("profile", ["tiny", "navsim"])
def test_occluded_box_returns_no_lidar_points(profile):
    r = Renderer.get(profile)
    # a van (taller than the sensors) with a narrower, lower car straight behind it
    front = [10.0 + LIDAR_POS[0], 0.0, 0.0, 5.5, 2.2]
    behind = [20.0 + LIDAR_POS[0], 0.0, 0.0, 4.6, 1.6]
    pts, owner = r.lidar_points(_snapshot([front, behind], [0, 0], [2.6, 1.5]))
    assert (owner == 1).sum() > 20
    assert (owner == 2).sum() == 0
    # alone, the far box is seen
    _, owner = r.lidar_points(_snapshot([behind], [0], [1.5], ids=[2]))
    assert (owner == 2).sum() > 5
    # and it hides from the camera too, which sees it alone
    _, ids = r.camera(_snapshot([front, behind], [0, 0], [2.6, 1.5]), _FlatGround(), return_ids=True)
    assert (ids == 1).sum() > 0 and (ids == 2).sum() == 0
    _, ids = r.camera(_snapshot([behind], [0], [1.5], ids=[2]), _FlatGround(), return_ids=True)
    assert (ids == 2).sum() > 0


class _FlatGround:
    """Road everywhere, no centerlines."""

    def sample(self, xy, layer="surface"):
        return np.full(xy.shape[:-1], 0 if layer == "centerline" else 1, np.uint8)

    def sample_local(self, x, y, pose, layer="surface"):
        return np.full(
            np.broadcast_shapes(np.shape(x), np.shape(y)), 0 if layer == "centerline" else 1, np.uint8
        )


@pytest.mark.parametrize("profile", ["tiny", "navsim"])
def test_lidar_histogram_layout(profile):
    """index [0, i = x-bin, j = y-bin]; i = 0 at x = -32 (rear), j = 0 at y = -32 (right); clip 5, / 5."""
    p = get_profile(profile)
    r = Renderer.get(profile)
    pts = np.array([[10.1, -20.1, 1.0]] * 7 + [[-31.9, 31.9, 1.0], [0.0, 0.0, 0.1]])
    hist = r.lidar_histogram(pts)
    ppm = p.lidar_pixels_per_meter
    assert hist.shape == (1, *p.lidar_hw) and hist.dtype == np.float32
    assert hist[0, int((10.1 + 32) * ppm), int((-20.1 + 32) * ppm)] == 1.0  # 7 points clip at 5 -> 1
    assert hist[0, 0, p.lidar_hw[1] - 1] == pytest.approx(0.2)
    assert hist.sum() == pytest.approx(1.2)  # the point below the split height is dropped


@pytest.mark.parametrize("profile", ["tiny", "navsim"])
def test_bev_pixel_convention(profile):
    """row = floor(x / px), col = floor(y / px + W / 2); classes 4 static, 5 vehicle, 6 pedestrian."""
    p = get_profile(profile)
    r = Renderer.get(profile)
    px, (h, w) = p.bev_pixel_size_m, p.bev_hw
    snap = _snapshot(
        [[10.0, 8.0, 0, 2.0, 2.0], [20.0, -12.0, 0, 2.0, 2.0], [5.0, 3.0, 0, 1.5, 1.5]],
        [ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.STATIC],
        [1.6, 1.7, 1.0],
    )
    bev = r.bev_semantic(snap, _FlatGround())
    assert bev.shape == (h, w)
    assert bev[int(10.0 / px), int(8.0 / px + w / 2)] == 5
    assert bev[int(20.0 / px), int(-12.0 / px + w / 2)] == 6
    assert bev[int(5.0 / px), int(3.0 / px + w / 2)] == 4
    assert bev[int(10.0 / px), int(-8.0 / px + w / 2)] == 1  # mirrored in y: road only
    assert points_in_boxes(np.array([[0.9, 0.0]]), np.array([[0, 0, 0, 2, 1]]))[0, 0]


def test_driving_command_rule():
    """20 m ahead along the route: lateral >= 2 m left, <= -2 m right, else straight (navsim.md §1)."""
    straight = Polyline(np.stack([np.linspace(-20, 100, 241), np.zeros(241)], 1))
    assert driving_command(straight, np.array([0.0, 0.5])) == 1
    a = np.linspace(0, np.pi / 2, 200)
    left = Polyline(
        np.concatenate(
            [
                np.stack([np.linspace(-20, 0, 41), np.zeros(41)], 1),
                np.stack([15 * np.sin(a), 15 - 15 * np.cos(a)], 1),
            ]
        )
    )
    assert driving_command(left, np.array([0.0, 0.0])) == 0
    right = Polyline(left.points * [1, -1])
    assert driving_command(right, np.array([0.0, 0.0])) == 2
    # on a circle, 20 m of arc end R (1 - cos(20 / R)) to the side: ~2.5 m at R = 80, ~1.3 m at R = 150
    for radius, sign, cmd in ((80.0, 1, 0), (150.0, 1, 1), (80.0, -1, 2)):
        a = np.linspace(0, 1.0, 400)
        arc = np.stack([radius * np.sin(a), sign * radius * (1 - np.cos(a))], 1)
        assert driving_command(Polyline(arc, ds=0.25), np.array([0.0, 0.0])) == cmd


@pytest.mark.parametrize("s_hint", [-80.0, -31.0, 500.0, 10_000.0])
def test_project_with_a_hint_past_either_end(s_hint):
    """A hint beyond the route's ends (an ego that turned round behind the start, or drove on past the
    end, in closed loop) still projects, onto the nearest end, as without a hint."""
    line = Polyline(np.stack([np.linspace(0, 100, 201), np.zeros(201)], 1))
    for xy in (np.array([-50.0, 3.0]), np.array([150.0, -2.0])):
        near_end = (xy[0] < 0) == (s_hint < 0)
        s, d = line.project(xy, s_hint)
        assert np.isfinite(s) and np.isfinite(d)
        if near_end:
            assert (s, d) == pytest.approx(line.project(xy))
