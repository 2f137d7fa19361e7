"""Fixtures for the model tests: random batches of the data contract's shapes and a ``micro`` model.

``micro`` is ``tiny`` shrunk further (widths, resolutions, anchors, history) for the default test
suite only: it keeps every part of the model and every code path, at a fraction of the cost.
"""

from __future__ import annotations

import pytest
import torch

from lady.data.schema import (
    METRIC_NUM_STATES,
    NUM_AGENTS,
    NUM_BEV_CLASSES,
    NUM_POSES,
    NUM_STATUS,
    get_profile,
)
from lady.model import build_lady

LINEAR_BACKBONES = ("rwkv7", "gla", "mamba2", "deltanet")
BACKBONES = (*LINEAR_BACKBONES, "transformer")

# Overrides of MODEL_CONFIGS["tiny"]; the image shapes give 2x8 camera and 2x2 LiDAR maps at stage 4.
MICRO = dict(
    cnn_widths=(8, 8, 16, 16),
    d_model=32,
    n_heads=2,
    camera_hw=(32, 128),
    lidar_hw=(32, 32),
    bev_hw=(16, 32),
    camera_tokens=(2, 8),
    lidar_tokens=(2, 2),
    bev_tokens=(2, 2),
    bev_channels=8,
    bev_feature_hw=(8, 8),
    agent_hidden=32,
    anchors=8,
    history_frames=3,
)


def build_micro(backbone: str = "rwkv7", cross: str = "lica", **overrides):
    """The ``tiny`` configuration with the ``MICRO`` overrides (and ``overrides``) applied."""
    return build_lady("tiny", backbone=backbone, cross=cross, **{**MICRO, **overrides})


def _shapes(profile: str) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    if profile == "micro":
        return MICRO["camera_hw"], MICRO["lidar_hw"], MICRO["bev_hw"]
    p = get_profile(profile)
    return p.camera_hw, p.lidar_hw, p.bev_hw


def make_batch(
    profile: str = "micro",
    b: int = 2,
    t: int = 4,
    seed: int = 0,
    route_len: int | None = None,
    distinct: bool = False,
):
    """A random batch with the collated shapes of Contract 3 (route targets get an L axis) at the
    image resolutions of ``profile`` (a data profile, or ``micro`` for the ``MICRO`` model).

    ``distinct``: rows drive at different speeds and curvatures and their BEV maps are blocky, as
    real samples are (a batch that can be memorised without fitting per-pixel noise).
    """
    g = torch.Generator().manual_seed(seed)
    camera_hw, lidar_hw, bev_hw = _shapes(profile)
    lead = (b,) if route_len is None else (b, route_len)
    labels = torch.rand(*lead, NUM_AGENTS, generator=g) < 0.3
    states = torch.cat(
        [
            (torch.rand(*lead, NUM_AGENTS, 2, generator=g) - 0.5) * 40,
            (torch.rand(*lead, NUM_AGENTS, 1, generator=g) - 0.5) * 2,
            torch.rand(*lead, NUM_AGENTS, 2, generator=g) * 3 + 1,
        ],
        dim=-1,
    )
    xs = torch.linspace(1, 16, NUM_POSES)
    traj = torch.stack(
        [xs.expand(*lead, -1), torch.zeros(*lead, NUM_POSES), torch.zeros(*lead, NUM_POSES)], -1
    )
    traj = traj + torch.randn(*lead, NUM_POSES, 3, generator=g) * 0.3
    bev = torch.randint(0, NUM_BEV_CLASSES, (*lead, *bev_hw), generator=g)
    if distinct:
        speed = torch.linspace(0.5, 1.5, b).view(b, *([1] * (len(lead) - 1)), 1)  # (B, [L,] 1)
        curve = torch.linspace(-0.1, 0.1, b).view_as(speed)
        traj = traj.clone()
        traj[..., 0] = xs * speed
        traj[..., 1] = curve * traj[..., 0] ** 2 / 4
        traj[..., 2] = torch.atan(curve * traj[..., 0] / 2)
        bev = bev[..., ::8, ::8].repeat_interleave(8, -2).repeat_interleave(8, -1)
    return {
        "camera": torch.rand(b, t, 3, *camera_hw, generator=g),
        "lidar": torch.rand(b, t, 1, *lidar_hw, generator=g),
        "status": torch.randn(b, t, NUM_STATUS, generator=g),
        "valid": torch.ones(b, t, dtype=torch.bool),
        "trajectory": traj,
        "agent_states": states * labels[..., None],
        "agent_labels": labels,
        "bev_semantic_map": bev,
    }


def wake_zero_inits(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Fill zero-initialised parameters (RWKV-7 / attention output projections, FiLM) with small noise.

    At their initialisation several blocks pass no information between tokens, which would make a
    streaming-equivalence test vacuous; trained weights are never all zero.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.numel() > 1 and not p.any():
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return model


class FakeScorer:
    """Duck-typed PDM scorer: deterministic sub-scores in [0, 1] from the candidates' endpoints."""

    def __call__(self, trajectories, metric):
        end = trajectories[:, :, -1, :2]  # (B, M, 2)
        lateral = torch.sigmoid(2 - end[..., 1].abs())
        forward = torch.sigmoid(end[..., 0] / 10)
        out = {"nc": lateral, "dac": lateral, "ttc": forward, "ep": forward, "c": torch.ones_like(forward)}
        out["pdms"] = out["nc"] * out["dac"] * (5 * out["ttc"] + 5 * out["ep"] + 2 * out["c"]) / 12
        out["on_road"], out["on_route"] = lateral, forward
        return out


@pytest.fixture
def batch():
    return make_batch()


@pytest.fixture
def scorer():
    return FakeScorer()


def moving_objects(gt_states: torch.Tensor, gt_valid: torch.Tensor, speed: float = 5.0, slots: int = 64):
    """A metric record whose first A objects sit at the GT boxes and drive along +x at ``speed``."""
    n, a = gt_valid.shape
    t = torch.arange(METRIC_NUM_STATES, dtype=torch.float32) * 0.1  # (41,)
    objects = torch.zeros(n, slots, METRIC_NUM_STATES, 5)
    objects[:, :a] = gt_states[:, :, None, :].float()
    objects[:, :a, :, 0] += speed * t
    valid = torch.zeros(n, slots, METRIC_NUM_STATES, dtype=torch.bool)
    valid[:, :a] = gt_valid[:, :, None]
    return {"objects": objects, "objects_valid": valid}
