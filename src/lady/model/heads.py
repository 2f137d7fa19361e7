"""Perception side of the planner: the context tokens, the ego/agent query decoder and the
agent and BEV-semantic heads (Transfuser's)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from lady.data.schema import NUM_AGENTS, NUM_BEV_CLASSES, NUM_STATUS
from lady.mixers.layers import fast_path, fused_weights, parameter_list
from lady.model.cross_attention import build_cross_attention


class ContextEncoder(nn.Module):
    """BEV tokens of the LiDAR branch's last map + one ego-status token + a learned positional
    embedding, with feature state dropout in training.

    Feature state dropout (DRAMA): dropout after the positional embedding, with a low rate on the
    fused BEV tokens and a high one on the ego-status token, so the planner cannot lean on the ego
    status alone. (N, C4, h, w), (N, 8) -> (N, h*w + 1, D).

    ``camera_channels`` (with ``camera_tokens``) adds the camera branch's last map as tokens between the BEV
    tokens and the status token, pooled to ``camera_tokens`` and with their own positional embedding: a direct
    path from the image (lane markings, the road's curve) to the planner; (N, C4c, hc, wc) as a third input.

    ``status_kinematics=False`` zeroes the status's velocity and acceleration (entries 4-7) in training
    and inference alike, so only the driving command enters: the ego's motion is then visible only
    across frames (a diagnostic of whether the temporal fusion can learn it).
    """

    def __init__(
        self,
        in_channels: int,
        d_model: int,
        bev_tokens: tuple[int, int],
        fused_dropout: float = 0.1,
        status_dropout: float = 0.5,
        status_kinematics: bool = True,
        camera_channels: int | None = None,
        camera_tokens: tuple[int, int] | None = None,
    ):
        super().__init__()
        self.status_kinematics = status_kinematics
        self.bev_tokens = tuple(bev_tokens)
        self.n_tokens = bev_tokens[0] * bev_tokens[1] + 1
        self.camera_tokens = None
        if camera_channels:
            if camera_tokens is None:
                raise ValueError("ContextEncoder: camera_channels needs camera_tokens (rows, columns)")
            self.camera_tokens = tuple(camera_tokens)
            self.cam_proj = nn.Conv2d(camera_channels, d_model, 1)
            self.cam_pos = nn.Parameter(torch.randn(1, camera_tokens[0] * camera_tokens[1], d_model) * 0.02)
        self.bev_proj = nn.Conv2d(in_channels, d_model, 1)
        self.status_proj = nn.Linear(NUM_STATUS, d_model)
        self.pos = nn.Parameter(torch.randn(1, self.n_tokens, d_model) * 0.02)
        self.fused_dropout = nn.Dropout(fused_dropout)
        self.status_dropout = nn.Dropout(status_dropout)

    def forward(
        self, lidar_map: torch.Tensor, status: torch.Tensor, camera_map: torch.Tensor | None = None
    ) -> torch.Tensor:
        bev = F.adaptive_avg_pool2d(self.bev_proj(lidar_map), self.bev_tokens)  # (N, D, h, w)
        bev = bev.flatten(2).transpose(1, 2) + self.pos[:, :-1]  # (N, h*w, D)
        if self.camera_tokens is not None:
            if camera_map is None:
                raise ValueError("ContextEncoder was built with camera tokens: pass the camera map")
            cam = F.adaptive_avg_pool2d(self.cam_proj(camera_map), self.camera_tokens)  # (N, D, hc, wc)
            cam = cam.flatten(2).transpose(1, 2)
            bev = torch.cat([bev, cam + self.cam_pos], dim=1)  # (N, h*w + hc*wc, D)
        if not self.status_kinematics:
            status = torch.cat([status[:, :4], torch.zeros_like(status[:, 4:])], dim=1)  # command only
        ego = self.status_proj(status)[:, None] + self.pos[:, -1:]  # (N, 1, D)
        return torch.cat([self.fused_dropout(bev), self.status_dropout(ego)], dim=1)


class EgoMotionHead(nn.Module):
    """The ego's velocity and acceleration (status entries 4-7) from the mean of the fused BEV tokens: an
    auxiliary target that asks the encoder to see the ego's motion in its frames. (N, n, D) -> (N, 4), in
    units of ``SCALE`` (5 m/s, 5 m/s, 1 m/s², 1 m/s²), so that the loss compares numbers of order one."""

    SCALE = (5.0, 5.0, 1.0, 1.0)

    def __init__(self, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.LayerNorm(d_model), nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, NUM_STATUS - 4)
        )
        self.register_buffer("scale", torch.tensor(self.SCALE), persistent=False)

    def forward(self, bev_tokens: torch.Tensor) -> torch.Tensor:
        """The prediction in metric units (m/s, m/s²)."""
        return self.mlp(bev_tokens.mean(dim=1)) * self.scale

    def loss(self, pred: torch.Tensor, status: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean squared error in ``SCALE`` units against status (N, 8), and the speed's L1 in m/s."""
        target = status[:, 4:].float()
        mse = (((pred - target) / self.scale) ** 2).mean()
        return mse, (pred[:, 0] - target[:, 0]).abs().mean().detach()


class QueryDecoder(nn.Module):
    """1 ego + 30 agent learned queries refined by ``n_layers`` cross-attention blocks to the context.

    (N, n_ctx, D) -> ego (N, 1, D), agents (N, 30, D).
    """

    def __init__(self, d_model: int, n_heads: int, n_layers: int, cross: str, mixer: str, mixer_kwargs=None):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, 1 + NUM_AGENTS, d_model) * 0.02)
        self.layers = nn.ModuleList(
            build_cross_attention(cross, d_model, n_heads, mixer, mixer_kwargs) for _ in range(n_layers)
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = context.shape[0]
        if fast_path():  # the first layer encodes the learned queries alone: the same every frame
            q = self.layers[0].attend(self._first_encoding().expand(n, -1, -1), context)
        else:
            q = self.layers[0](self.queries.expand(n, -1, -1), context)  # (N, 31, D)
        for layer in self.layers[1:]:
            q = layer(q, context)
        q = self.norm(q)
        return q[:, :1], q[:, 1:]

    def _first_encoding(self) -> torch.Tensor:
        """The first layer's query encoding of the learned queries (1, 31, D), cached until the weights
        change."""
        first = self.layers[0]
        params = [self.queries, *parameter_list(first.query_encoder)]
        return fused_weights(self, params, lambda: first.encode(self.queries))


class AgentHead(nn.Module):
    """Boxes (x, y, heading, length, width) with x, y = 32 tanh and heading = pi tanh, plus a
    presence logit. (N, 30, D) -> (N, 30, 5), (N, 30)."""

    def __init__(self, d_model: int, hidden: int, xy_range_m: float = 32.0):
        super().__init__()
        self.xy_range_m = xy_range_m
        self.box = nn.Sequential(nn.Linear(d_model, hidden), nn.ReLU(), nn.Linear(hidden, 5))
        self.logit = nn.Linear(d_model, 1)

    def forward(self, agents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.box(agents)  # (N, 30, 5)
        xy = torch.tanh(raw[..., :2]) * self.xy_range_m
        heading = torch.tanh(raw[..., 2:3]) * math.pi
        return torch.cat([xy, heading, raw[..., 3:]], dim=-1), self.logit(agents).squeeze(-1)


class BEVSemanticHead(nn.Module):
    """3x3 conv, ReLU, 1x1 conv to the 7 classes, bilinear resize of the whole map to ``out_hw``
    (as Transfuser: the spatial correspondence is learned). (N, C, h, w) -> (N, 7, *out_hw).
    ``out_channels`` other than 7 makes the same head for another dense target (BEVMotionHead)."""

    def __init__(self, channels: int, out_hw: tuple[int, int], out_channels: int = NUM_BEV_CLASSES):
        super().__init__()
        self.out_hw = tuple(out_hw)
        self.net = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(), nn.Conv2d(channels, out_channels, 1)
        )

    def forward(self, bev_feature: torch.Tensor) -> torch.Tensor:
        return F.interpolate(self.net(bev_feature), size=self.out_hw, mode="bilinear", align_corners=False)


class BEVMotionHead(BEVSemanticHead):
    """The agents' velocity (vx, vy) in m/s on the BEV semantic grid (``lady.model.prediction.
    motion_targets``), from the same LiDAR FPN map. (N, C, h, w) -> (N, 2, *out_hw). The last layer starts
    at zero (every agent standing); outputs are in units of ``scale`` m/s."""

    def __init__(self, channels: int, out_hw: tuple[int, int], scale: float = 5.0):
        super().__init__(channels, out_hw, out_channels=2)
        self.scale = scale
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, bev_feature: torch.Tensor) -> torch.Tensor:
        return super().forward(bev_feature) * self.scale
