"""Named LADY configurations (a registry, DiT-style): ``paper`` is the published model, ``tiny`` every
part at small widths and the ``tiny`` data profile's resolutions, for CPU training in minutes."""

from __future__ import annotations

from typing import Any

from lady.data.schema import get_profile
from lady.model.lady import LADY

_NAVSIM = get_profile("navsim")
_TINY = get_profile("tiny")

MODEL_CONFIGS: dict[str, dict[str, Any]] = {
    "paper": dict(
        image_backbone="resnet34",
        d_model=256,
        n_heads=4,
        fusion_layers=2,
        query_layers=3,
        decoder_layers=2,
        camera_hw=_NAVSIM.camera_hw,
        lidar_hw=_NAVSIM.lidar_hw,
        bev_hw=_NAVSIM.bev_hw,
        camera_tokens=(8, 32),
        lidar_tokens=(8, 8),
        bev_tokens=(8, 8),
        bev_channels=64,
        bev_feature_hw=(64, 64),
        agent_hidden=1024,
        anchors=100,
        history_frames=10,
    ),
    "tiny": dict(
        image_backbone="tiny_cnn",
        cnn_widths=(16, 32, 64, 128),
        d_model=64,
        n_heads=2,
        fusion_layers=1,
        query_layers=1,
        decoder_layers=2,
        camera_hw=_TINY.camera_hw,
        lidar_hw=_TINY.lidar_hw,
        bev_hw=_TINY.bev_hw,
        camera_tokens=(2, 8),
        lidar_tokens=(4, 4),
        bev_tokens=(4, 4),
        bev_channels=32,
        bev_feature_hw=(16, 16),
        agent_hidden=128,
        anchors=20,
        history_frames=4,
    ),
}


def build_lady(size: str = "tiny", backbone: str = "rwkv7", cross: str = "lica", **overrides: Any) -> LADY:
    """The named configuration with ``overrides`` applied to its constructor arguments."""
    if size not in MODEL_CONFIGS:
        raise ValueError(f"unknown model size {size!r}; expected one of {sorted(MODEL_CONFIGS)}")
    return LADY(backbone=backbone, cross=cross, **{**MODEL_CONFIGS[size], **overrides})
