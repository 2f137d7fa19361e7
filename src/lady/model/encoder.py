"""Multi-frame camera + LiDAR encoder: two four-stage branches, a TemporalFusion after each stage,
and a top-down FPN on the LiDAR branch that gives the BEV feature map.

In parallel mode every frame's images go through the branches (as one B*T batch); in streaming
mode only the new frames do, and each stage's fusion carries its mixer state, so the features of
the current frame are the same either way (Contract 1).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from lady.model.backbone import build_backbone
from lady.model.fusion import TemporalFusion


class LidarFPN(nn.Module):
    """Transfuser's top-down path: 1x1 conv to ``channels``, x2 upsample + 3x3 conv, resize to
    ``out_hw`` + 3x3 conv. (B, C4, h, w) -> (B, channels, *out_hw)."""

    def __init__(self, in_channels: int, channels: int, out_hw: tuple[int, int]):
        super().__init__()
        self.out_hw = tuple(out_hw)
        self.reduce = nn.Conv2d(in_channels, channels, 1)
        self.up1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.up2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.reduce(x))
        x = F.relu(self.up1(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)))
        return F.relu(self.up2(F.interpolate(x, size=self.out_hw, mode="bilinear", align_corners=False)))


class MultiFrameEncoder(nn.Module):
    def __init__(
        self,
        backbone: str = "rwkv7",
        image_backbone: str = "resnet34",
        d_model: int = 256,
        n_heads: int = 4,
        fusion_layers: int = 2,
        camera_tokens: tuple[int, int] = (8, 32),
        lidar_tokens: tuple[int, int] = (8, 8),
        cnn_widths: tuple[int, int, int, int] | None = None,
        camera_weights: str | None = None,
        lidar_weights: str | None = None,
        bev_channels: int = 64,
        bev_feature_hw: tuple[int, int] = (64, 64),
        mixer_kwargs: dict[str, Any] | None = None,
        frame_shift: bool = False,
        lidar_sweeps: int = 1,
        fusion_zero_init: bool = True,
    ):
        super().__init__()
        if lidar_sweeps < 1:
            raise ValueError(f"lidar_sweeps must be >= 1, got {lidar_sweeps}")
        self.lidar_sweeps = lidar_sweeps
        self.camera_branch = build_backbone(image_backbone, 3, cnn_widths, camera_weights)
        self.lidar_branch = build_backbone(image_backbone, lidar_sweeps, cnn_widths, lidar_weights)
        cc, lc = self.camera_branch.channels, self.lidar_branch.channels
        self.fusions = nn.ModuleList(
            TemporalFusion(
                cc[i],
                lc[i],
                d_model,
                n_heads,
                fusion_layers,
                backbone,
                camera_tokens,
                lidar_tokens,
                mixer_kwargs,
                update_camera=i < 3,
                frame_shift=frame_shift,
                zero_init=fusion_zero_init,
            )
            for i in range(4)
        )
        self.fpn = LidarFPN(lc[-1], bev_channels, bev_feature_hw)
        self.lidar_channels, self.camera_channels = lc[-1], cc[-1]

    def forward(
        self,
        camera: torch.Tensor,
        lidar: torch.Tensor,
        state: list | None = None,
        keep: str = "last",
        bev: bool = True,
        with_camera: bool = False,
    ) -> tuple[torch.Tensor, ...]:
        """camera (B, T, 3, Hc, Wc), lidar (B, T, 1, Hl, Wl); ``state`` one mixer state per stage, and with
        ``lidar_sweeps`` > 1 a fifth entry: the last ``lidar_sweeps - 1`` LiDAR frames (B, S-1, 1, Hl, Wl).

        Returns the LiDAR branch's last map (N, C4, h, w), the BEV feature (N, bev_channels, *bev_hw)
        and the new states; N = B for ``keep="last"`` (current frame) or B*T for ``"all"``.
        ``bev=False`` skips the FPN (its BEV feature is read by the BEV semantic head only) and returns
        None in its place. ``with_camera`` appends the camera branch's last map (N, C4, hc, wc), kept like
        the LiDAR map (the planner's camera context).
        """
        b, t = camera.shape[:2]
        states = list(state) if state is not None else []
        states += [None] * (4 - len(states))
        if self.lidar_sweeps > 1:
            lidar, sweeps = self._stack_sweeps(lidar, states[4] if len(states) > 4 else None)
            states = states[:4] + [sweeps]
        camera, lidar = camera.flatten(0, 1), lidar.flatten(0, 1)  # (B*T, C, H, W)
        if self.training and camera.device.type == "cpu":
            # Channels-last images: oneDNN keeps every feature map NHWC instead of reordering around each
            # conv, forward and backward (a tiny training step measured ~1.2x faster on CPU). Inference
            # keeps the default layout, so planning outputs are unchanged.
            camera = camera.contiguous(memory_format=torch.channels_last)
            lidar = lidar.contiguous(memory_format=torch.channels_last)
        cam = self.camera_branch.stem(camera)  # (B*T, C0, H, W)
        lid = self.lidar_branch.stem(lidar)  # (B*T, C0, h, w)
        for i, fusion in enumerate(self.fusions):
            cam = self.camera_branch.stages[i](cam)
            lid = self.lidar_branch.stages[i](lid)
            cam, lid, states[i] = fusion(cam, lid, t, states[i])
        if keep == "last":
            lid = lid.reshape(b, t, *lid.shape[1:])[:, -1]  # (B, C4, h, w)
            cam = cam.reshape(b, t, *cam.shape[1:])[:, -1] if with_camera else cam
        elif keep != "all":
            raise ValueError(f"keep must be 'last' or 'all', got {keep!r}")
        out = (lid, (self.fpn(lid) if bev else None), states)
        return (*out, cam) if with_camera else out

    def _stack_sweeps(
        self, lidar: torch.Tensor, past: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Multi-sweep LiDAR input (as LiDAR detectors stack sweeps): each frame's histogram with the
        ``lidar_sweeps - 1`` frames before it as extra channels, newest first, so the first convolution
        sees the scene's motion at full resolution. lidar (B, T, 1, H, W) -> (B, T, S, H, W) and the
        last S - 1 frames for the state (zeros before the first frame, as a zero state equals none)."""
        k = self.lidar_sweeps - 1
        if past is None:
            past = lidar.new_zeros(lidar.shape[0], k, *lidar.shape[2:])
        elif past.shape[1] != k or past.shape[2:] != lidar.shape[2:]:
            raise ValueError(
                f"lidar_sweeps={self.lidar_sweeps}: expected a sweep state of shape (B, {k}, "
                f"{', '.join(map(str, lidar.shape[2:]))}), got {tuple(past.shape)}"
            )
        seq = torch.cat([past, lidar], dim=1)  # (B, k + T, 1, H, W)
        t = lidar.shape[1]
        stacked = torch.cat([seq[:, k - j : k - j + t] for j in range(k + 1)], dim=2)  # (B, T, S, H, W)
        return stacked, seq[:, t:]
