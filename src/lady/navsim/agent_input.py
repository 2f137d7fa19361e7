"""NAVSIM ``AgentInput`` from cached frames: sensor stand-ins that NAVSIM's Transfuser builder turns
back into the cached features.

A NAVSIM training cache (and the synthetic world's) holds the stitched camera strip and the LiDAR
histogram, not the raw images and point clouds. To run a NAVSIM agent (``LadyAgent``, NAVSIM's
``pdm_score``) on such a cache, each frame is put back into the devkit's dataclasses:

* cameras: the strip, scaled by whole pixels to Transfuser's 256 x 1024 and quantised to uint8, is
  cut into l0 / f0 / r0 images (256 / 512 / 256 columns) padded by exactly the rows and columns
  Transfuser crops (28 rows top and bottom, 416 side columns), so crop + stitch gives it back;
* LiDAR: ``round(5 v)`` points 1 m above the ground at the centre of each histogram cell of value v
  (Transfuser's histogram counts points above 0.2 m, capped at 5 per cell, divided by 5);
* ego status: the command, velocity and acceleration of ``status_feature``; the pose (unused by LADY)
  is the one given, or the origin.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from lady.navsim import require_devkit

require_devkit()

from navsim.common.dataclasses import AgentInput, Camera, Cameras, EgoStatus, Lidar  # noqa: E402

from lady.navsim.agent import TRANSFUSER_CAMERA_HW  # noqa: E402

CROP_ROWS, CROP_SIDE_COLS = 28, 416  # what TransfuserFeatureBuilder cuts off each image
STRIP_COLS = (256, 512, 256)  # l0, f0, r0 columns of the 1024-wide strip
LIDAR_HIST_MAX = 5
POINT_HEIGHT_M = 1.0


def camera_images(strip: torch.Tensor) -> dict[str, np.ndarray]:
    """strip (3, h, w) in [0, 1] -> uint8 HWC images of cam_l0, cam_f0, cam_r0."""
    c, h, w = strip.shape
    H, W = TRANSFUSER_CAMERA_HW
    if H % h or W % w:
        raise ValueError(f"camera strip {tuple(strip.shape)} does not scale by whole pixels to {H} x {W}")
    big = strip.repeat_interleave(H // h, dim=1).repeat_interleave(W // w, dim=2)  # (3, H, W)
    img = (big.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()  # (H, W, 3)
    parts = np.split(img, np.cumsum(STRIP_COLS)[:-1], axis=1)
    out = {}
    for name, part, side in zip(("cam_l0", "cam_f0", "cam_r0"), parts, (True, False, True), strict=True):
        pad_cols = CROP_SIDE_COLS if side else 0
        out[name] = np.pad(part, ((CROP_ROWS, CROP_ROWS), (pad_cols, pad_cols), (0, 0)))
    return out


def quantised_strip(strip: torch.Tensor) -> torch.Tensor:
    """The strip as the agent reads it back: uint8-quantised, (3, h, w) float32."""
    return (strip.clamp(0, 1) * 255).round().to(torch.uint8).float().div(255)


def lidar_points(hist: torch.Tensor, range_m: float = 32.0) -> np.ndarray:
    """hist (1, H, W) Transfuser histogram (rows = x forward, cols = y left) -> (6, n) point cloud."""
    counts = (hist[0].double() * LIDAR_HIST_MAX).round().long().numpy()  # (H, W)
    h, w = counts.shape
    i, j = np.nonzero(counts)
    reps = counts[i, j]
    x = -range_m + (np.repeat(i, reps) + 0.5) * (2 * range_m / h)
    y = -range_m + (np.repeat(j, reps) + 0.5) * (2 * range_m / w)
    pts = np.zeros((6, len(x)), np.float32)
    pts[0], pts[1], pts[2] = x, y, POINT_HEIGHT_M
    return pts


def agent_input_from_features(
    frames: Sequence[Mapping[str, torch.Tensor]],
    ego_poses: np.ndarray | None = None,
    lidar_range_m: float = 32.0,
) -> AgentInput:
    """frames: oldest first, each with camera_feature (3, h, w), lidar_feature (1, H, W),
    status_feature (8,) -> an ``AgentInput`` of len(frames) history frames. ego_poses (T, 3) in the
    current frame's ego frame, or None (origin)."""
    statuses, cameras, lidars = [], [], []
    for k, f in enumerate(frames):
        status = f["status_feature"].float().numpy()
        pose = np.zeros(3) if ego_poses is None else np.asarray(ego_poses[k], np.float64)
        statuses.append(
            EgoStatus(
                ego_pose=pose.astype(np.float32),
                ego_velocity=status[4:6].copy(),
                ego_acceleration=status[6:8].copy(),
                driving_command=status[0:4].copy(),
            )
        )
        images = camera_images(f["camera_feature"].float())
        cams = {name: Camera(image=images.get(name)) for name in Cameras.__dataclass_fields__}
        cameras.append(Cameras(**cams))
        lidars.append(Lidar(lidar_points(f["lidar_feature"], lidar_range_m)))
    return AgentInput(statuses, cameras, lidars)
