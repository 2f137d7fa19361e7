"""TemporalFusion: one encoder stage's camera + LiDAR fusion over all frames with a causal mixer stack.

Per frame the camera map is pooled to ``camera_tokens`` (8x32 in the paper) and the LiDAR map to
``lidar_tokens`` (8x8), both are projected to ``d_model`` and get learnable spatial and modality
embeddings; the frame's [camera; LiDAR] tokens are concatenated, and the frames are laid end to end so
that the mixer sees T * n_tokens tokens in one parallel call. With a state the same call absorbs only
the new frames: the state is the whole history.

``zero_init`` (the default): the projections that add the fused tokens back to the maps start at zero,
so every stage starts as the identity on its branches (ReZero / zero-conv style) and the CNN's features
reach the planner unchanged until the fusion has learned something worth adding.

``frame_shift``: each token also reads the token at its own position in the previous frame through a
zero-initialised projection (RWKV's token shift, one frame apart instead of one token), so the difference
between frames — the motion of what a token sees — is one linear map away. The previous frame's tokens
then join the state (:class:`FusionState`; zeros before the first frame, as a zero state must equal none).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from lady.mixers.state import MixerState
from lady.model.cross_attention import mixer_stack


@dataclasses.dataclass
class FusionState(MixerState):
    """A fusion stage's state with ``frame_shift``: the mixer's state and the last frame's input tokens."""

    mixer: Any
    tokens: torch.Tensor  # (B, n_tokens, D): the last absorbed frame's tokens before the shift


class TemporalFusion(nn.Module):
    def __init__(
        self,
        camera_channels: int,
        lidar_channels: int,
        d_model: int,
        n_heads: int,
        n_layers: int,
        mixer: str = "rwkv7",
        camera_tokens: tuple[int, int] = (8, 32),
        lidar_tokens: tuple[int, int] = (8, 8),
        mixer_kwargs: dict[str, Any] | None = None,
        update_camera: bool = True,
        frame_shift: bool = False,
        zero_init: bool = True,
    ):
        super().__init__()
        self.camera_tokens = tuple(camera_tokens)
        self.lidar_tokens = tuple(lidar_tokens)
        self.n_camera = camera_tokens[0] * camera_tokens[1]
        self.n_lidar = lidar_tokens[0] * lidar_tokens[1]
        self.camera_in = nn.Linear(camera_channels, d_model)
        self.lidar_in = nn.Linear(lidar_channels, d_model)
        # Spatial embedding per token position plus one modality embedding per branch.
        self.camera_pos = nn.Parameter(torch.randn(1, self.n_camera, d_model) * 0.02)
        self.lidar_pos = nn.Parameter(torch.randn(1, self.n_lidar, d_model) * 0.02)
        self.modality = nn.Parameter(torch.randn(2, d_model) * 0.02)
        self.mixer = mixer_stack(mixer, d_model, n_heads, n_layers, **dict(mixer_kwargs or {}))
        self.norm = nn.LayerNorm(d_model)
        # The last stage's camera map is read by nothing downstream (the BEV comes from LiDAR), so
        # that stage adds back to LiDAR only and has no dead parameters.
        self.camera_out = nn.Linear(d_model, camera_channels) if update_camera else None
        self.lidar_out = nn.Linear(d_model, lidar_channels)
        if zero_init:
            # The fused features are added back to every pixel of the maps; zero projections make each
            # stage the identity at initialisation, so the CNN's features reach the planner unchanged until
            # the fusion has learned something to add (ReZero / zero-conv style). Measured: no change in
            # the planner's scores against PyTorch's default init (docs/results.md, "The fusion's add-back").
            for out in (self.camera_out, self.lidar_out):
                if out is not None:
                    nn.init.zeros_(out.weight)
                    nn.init.zeros_(out.bias)
        self.frame_shift = None
        if frame_shift:
            # Zero at initialisation: the stage starts as the one without the shift.
            self.frame_shift = nn.Linear(d_model, d_model, bias=False)
            nn.init.zeros_(self.frame_shift.weight)

    @property
    def tokens_per_frame(self) -> int:
        return self.n_camera + self.n_lidar

    def _tokens(self, fmap: torch.Tensor, hw: tuple[int, int], proj: nn.Linear) -> torch.Tensor:
        pooled = F.adaptive_avg_pool2d(fmap, hw)  # (BT, C, h, w)
        return proj(pooled.flatten(2).transpose(1, 2))  # (BT, h*w, D)

    def _back(
        self, tokens: torch.Tensor, hw: tuple[int, int], proj: nn.Linear, fmap: torch.Tensor
    ) -> torch.Tensor:
        """The fused tokens as a map of ``fmap``'s shape and memory layout, (BT, C, H, W)."""
        bt = tokens.shape[0]
        # The transposed projection is a channels-last view; the upsampled map takes its input's layout,
        # so the grid is laid out like the map it is added to (an NCHW map plus an NHWC one copies the
        # full-resolution map: ~6 % of a paper-size frame).
        layout = (
            torch.channels_last
            if not fmap.is_contiguous() and fmap.is_contiguous(memory_format=torch.channels_last)
            else torch.contiguous_format
        )
        grid = proj(tokens).transpose(1, 2).reshape(bt, -1, *hw).contiguous(memory_format=layout)
        return F.interpolate(grid, size=fmap.shape[-2:], mode="bilinear", align_corners=False)

    def forward(
        self, camera: torch.Tensor, lidar: torch.Tensor, n_frames: int, state: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor, Any]:
        """camera (B*T, Cc, Hc, Wc), lidar (B*T, Cl, Hl, Wl), frames in time order per row.

        Returns both maps with the fused features added back to every frame (the next stage of every
        frame reads them), and the mixer state after the last frame.
        """
        bt = camera.shape[0]
        b, t = bt // n_frames, n_frames
        cam = self._tokens(camera, self.camera_tokens, self.camera_in) + self.camera_pos + self.modality[0]
        lid = self._tokens(lidar, self.lidar_tokens, self.lidar_in) + self.lidar_pos + self.modality[1]
        x = torch.cat([cam, lid], dim=1)  # (BT, n, D)
        if self.frame_shift is None:
            return self._fuse(camera, lidar, x.reshape(b, t * self.tokens_per_frame, -1), t, state)
        x, state = self._shift(x.reshape(b, t, self.tokens_per_frame, -1), state)
        camera, lidar, mixer_state = self._fuse(camera, lidar, x.flatten(1, 2), t, state.mixer)
        return camera, lidar, dataclasses.replace(state, mixer=mixer_state)

    def _shift(self, x: torch.Tensor, state: Any) -> tuple[torch.Tensor, FusionState]:
        """x (B, T, n, D) -> x plus the projected same-position tokens of each previous frame, and the
        state whose ``tokens`` are the last frame's (its ``mixer`` still the incoming one)."""
        if state is not None and not isinstance(state, FusionState):
            raise TypeError(
                "TemporalFusion(frame_shift=True): expected a FusionState or None; got "
                f"{type(state).__name__} (a state from a model without frame_shift)."
            )
        prev = x.new_zeros(x[:, :1].shape) if state is None else state.tokens.unsqueeze(1)
        out = x + self.frame_shift(torch.cat([prev, x[:, :-1]], dim=1))
        return out, FusionState(None if state is None else state.mixer, x[:, -1])

    def _fuse(
        self, camera: torch.Tensor, lidar: torch.Tensor, x: torch.Tensor, t: int, state: Any
    ) -> tuple[torch.Tensor, torch.Tensor, Any]:
        bt = camera.shape[0]
        if self.camera_out is None and t == 1:
            # One frame into a stage that adds back to LiDAR only: the LiDAR tokens come last, so the
            # mixer's last layer forms only their outputs (the state is the same).
            y, state = self.mixer(x, state=state, keep=self.n_lidar)  # (B, n_lidar, D)
            return camera, lidar + self._back(self.norm(y), self.lidar_tokens, self.lidar_out, lidar), state
        y, state = self.mixer(x, state=state)  # (B, T*n, D)
        y = self.norm(y).reshape(bt, self.tokens_per_frame, -1)  # (BT, n, D)
        if self.camera_out is not None:
            camera = camera + self._back(y[:, : self.n_camera], self.camera_tokens, self.camera_out, camera)
        lidar = lidar + self._back(y[:, self.n_camera :], self.lidar_tokens, self.lidar_out, lidar)
        return camera, lidar, state
