"""The synthetic world's fast paths give exactly (bit for bit) what their plain versions give."""

import itertools

import numpy as np
import pytest

from lady.synth.geometry import Polyline, clip_scalar, ray_box_distances, to_world
from lady.synth.render import (
    CAM_POS,
    LIDAR_POS,
    SKY_RGB,
    SURFACE_RGB,
    Renderer,
    _interval_hits,
    to_8bit_image,
)
from lady.synth.world import World


def _bits(x) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


def test_clip_scalar_is_np_clip():
    vals = [-0.0, 0.0, 1.0, -1.0, 1.5, np.inf, -np.inf, np.nan, 1e-300, -2.5]
    for x, lo, hi in itertools.product(vals, repeat=3):
        assert _bits(clip_scalar(x, lo, hi)) == _bits(np.clip(x, lo, hi)), (x, lo, hi)


def test_scalar_interp_is_the_array_path():
    t = np.linspace(0, 3, 40)
    line = Polyline(np.stack([20 * np.cos(t), 15 * np.sin(t)], 1))
    s = np.concatenate([np.random.default_rng(0).uniform(-10, line.length + 10, 300), [0.0, line.length]])
    array_path = line.interp(s)
    for k, sk in enumerate(s):
        assert line.interp(float(sk)).tobytes() == array_path[k].tobytes()
        assert line.interp(sk).tobytes() == array_path[k].tobytes()  # numpy scalar


def test_sample_local_is_sample_of_the_world_points():
    world = World.from_seed(5, families=["give_way"])
    g = world.ground
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-40, 80, (50, 1)), rng.uniform(-50, 50, (1, 60))
    for pose in (world.ego_pose, np.array([3.0, -2.0, 2.5]), np.array([0.0, 0.0, -np.pi / 2])):
        xy = np.stack(np.broadcast_arrays(x, y), -1)
        for layer in ("surface", "centerline", "drivable"):
            want = g.sample(to_world(xy, pose), layer)
            np.testing.assert_array_equal(g.sample_local(x, y, pose, layer), want)
            np.testing.assert_array_equal(g.sample_local(xy[..., 0], xy[..., 1], pose, layer), want)


def _camera_box_by_box(r: Renderer, snap, ground):
    """The camera as first written: ground colour per pixel, then boxes drawn one at a time."""
    pose = snap.ego_pose
    cam_w = to_world(np.array(CAM_POS[:2]), pose)
    code = ground.sample(to_world(r._ground_xy_px, pose))
    img = np.empty((*r.ground_mask.shape, 3))
    img[:] = SKY_RGB
    img.reshape(-1, 3)[r._ground_px] = SURFACE_RGB[code] * r._keep_px + r._haze_px
    boxes = np.concatenate([snap.boxes, snap.extras_boxes])
    z = np.concatenate([snap.z, snap.extras_z])
    colours = np.concatenate([snap.colours, snap.extras_colours]).astype(np.float32) / 255.0
    near = np.linalg.norm(boxes[:, :2] - cam_w, axis=1) < 120.0
    boxes, z, colours = boxes[near], z[near], colours[near]
    t_in, t_out = ray_box_distances(cam_w, to_world(r.cam_dirs, np.array([0.0, 0.0, pose[2]])), boxes)
    depth = np.where(r.ground_mask, r.ground_dist, np.inf)
    for b in range(len(boxes)):
        cols = np.flatnonzero(np.isfinite(t_in[:, b]))
        hit = _interval_hits(
            t_in[cols, b][None], t_out[cols, b][None], CAM_POS[2], r.cam_slope[:, cols], z[b, 0], z[b, 1]
        )
        sub = depth[:, cols]
        m = hit < sub
        depth[:, cols] = np.where(m, hit, sub)
        shade = 0.65 + 0.35 * np.abs(np.cos(r.cam_az[cols] + pose[2] - boxes[b, 2]))
        img[:, cols] = np.where(m[..., None], colours[b][None, None] * shade[None, :, None], img[:, cols])
    return to_8bit_image(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32))


def _lidar_box_by_box(r: Renderer, snap):
    pose = snap.ego_pose
    origin = to_world(np.array(LIDAR_POS[:2]), pose)
    near = np.linalg.norm(snap.boxes[:, :2] - origin, axis=1) < 50.0
    boxes, z, ids = snap.boxes[near], snap.z[near], snap.ids[near]
    t_in, t_out = ray_box_distances(origin, to_world(r.lidar_dirs, np.array([0.0, 0.0, pose[2]])), boxes)
    best = np.full((len(r.lidar_dirs), len(r.lidar_slope)), np.inf)
    owner = np.full(best.shape, -1, np.int64)
    for b in range(len(boxes)):
        rows = np.flatnonzero(np.isfinite(t_in[:, b]))
        hit = _interval_hits(
            t_in[rows, b][:, None],
            t_out[rows, b][:, None],
            LIDAR_POS[2],
            r.lidar_slope[None],
            z[b, 0],
            z[b, 1],
        )
        m = hit < best[rows]
        best[rows] = np.where(m, hit, best[rows])
        owner[rows] = np.where(m, ids[b], owner[rows])
    a, e = np.nonzero(np.isfinite(best))
    t = best[a, e]
    xy = np.array(LIDAR_POS[:2]) + t[:, None] * r.lidar_dirs[a]
    return np.concatenate([xy, (LIDAR_POS[2] + r.lidar_slope[e] * t)[:, None]], 1), owner[a, e]


@pytest.mark.parametrize("family", ["traffic_light", "merging", "emergency_brake"])
def test_sensors_cast_all_boxes_at_once_as_one_by_one(family):
    world = World.from_seed(2, families=[family])
    r = Renderer.get("tiny")
    for step in range(60):
        world.step(events=False)
        if step % 20 == 19:
            snap = world.snapshot()
            assert (
                r.camera(snap, world.ground).tobytes() == _camera_box_by_box(r, snap, world.ground).tobytes()
            )
            pts, owner = r.lidar_points(snap)
            want_pts, want_owner = _lidar_box_by_box(r, snap)
            assert len(pts) > 0 and (owner >= 0).all()
            assert pts.tobytes() == want_pts.tobytes()
            np.testing.assert_array_equal(owner, want_owner)
