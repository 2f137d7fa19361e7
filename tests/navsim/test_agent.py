"""LadyAgent: NAVSIM's AbstractAgent around LADY, fed synthetic frames through the devkit's dataclasses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lady.data.cache import load_token
from lady.data.index import read_index
from lady.data.schema import FEATURE_BUILDER

pytestmark = pytest.mark.navsim

HISTORY = 4


def _frames(cache: Path, n: int = HISTORY) -> list[dict[str, torch.Tensor]]:
    """The transfuser features of ``n`` consecutive tokens of the first log, oldest first."""
    index = read_index(cache)
    log, entry = next(iter(index.logs.items()))
    return [load_token(cache, log, tok, (FEATURE_BUILDER,)) for tok in entry.tokens[2 : 2 + n]]


@pytest.fixture
def tiny_net():
    from lady.model import build_lady

    torch.manual_seed(0)
    net = build_lady("tiny", anchors=8, history_frames=HISTORY).eval()
    with torch.no_grad():  # the zero-initialised output layers would make every plan the anchors' own
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return net


def test_feature_builder_gives_the_cached_features_back(navsim_any, tiny_cache):
    from lady.navsim import LadyFeatureBuilder
    from lady.navsim.agent_input import agent_input_from_features, quantised_strip

    frames = _frames(tiny_cache)
    agent_input = agent_input_from_features(frames)
    h, w = frames[0]["camera_feature"].shape[-2:]
    builder = LadyFeatureBuilder((h, w), tuple(frames[0]["lidar_feature"].shape[-2:]), history_frames=6)
    feats = builder.compute_features(agent_input)
    assert feats["camera"].shape == (6, 3, h, w)
    assert feats["valid"].tolist() == [False, False, True, True, True, True]
    assert feats["camera"][:2].abs().sum() == 0
    for k, f in enumerate(frames):
        # uint8 round trip of the camera; the area downscale of 4x4 equal pixels adds float rounding only
        want = quantised_strip(f["camera_feature"])
        torch.testing.assert_close(feats["camera"][2 + k], want, atol=1e-6, rtol=0)
        assert (feats["camera"][2 + k] - f["camera_feature"]).abs().max() <= 0.5 / 255 + 1e-6
        assert torch.equal(feats["lidar"][2 + k], f["lidar_feature"])  # the histogram exactly
        assert torch.equal(feats["status"][2 + k], f["status_feature"])


def test_agent_trajectory_equals_lady_plan_on_the_same_frames(navsim_any, tiny_cache, tiny_net):
    from navsim.common.dataclasses import Trajectory

    from lady.navsim import LadyAgent
    from lady.navsim.agent_input import agent_input_from_features, quantised_strip

    frames = _frames(tiny_cache)
    agent = LadyAgent(net=tiny_net, seed=3)
    agent.initialize()
    assert agent.name() == "lady_agent" and agent.history_frames == HISTORY
    sensors = agent.get_sensor_config()
    assert sensors.cam_f0 == [0, 1, 2, 3] and sensors.lidar_pc == [0, 1, 2, 3] and sensors.cam_b0 is False
    out = agent.compute_trajectory(agent_input_from_features(frames))
    assert isinstance(out, Trajectory) and out.poses.shape == (8, 3)

    # the same frames stepped through LADY.plan from the warm state, the last plan's noise seeded alike
    state = tiny_net.init_state(1)
    for k, f in enumerate(frames):
        frame = {
            "camera": quantised_strip(f["camera_feature"])[None],
            "lidar": f["lidar_feature"][None],
            "status": f["status_feature"][None],
        }
        gen = torch.Generator().manual_seed(3) if k == len(frames) - 1 else None
        plan, _, state = tiny_net.plan(frame, state, generator=gen)
    torch.testing.assert_close(torch.from_numpy(out.poses).float(), plan[0], atol=1e-4, rtol=0)

    # a different history changes the plan : earlier frames are used
    other = agent.compute_trajectory(agent_input_from_features(frames[:1] * 3 + frames[-1:]))
    assert not np.array_equal(other.poses, out.poses)


def test_agent_forward_and_loss_train_the_net(navsim_any, tiny_cache, tiny_net):
    from lady.navsim import LadyAgent
    from lady.navsim.agent_input import agent_input_from_features

    agent = LadyAgent(net=tiny_net)
    agent.initialize()
    (builder,) = agent.get_feature_builders()
    feats = builder.compute_features(agent_input_from_features(_frames(tiny_cache)))
    batch = {k: v[None] for k, v in feats.items()}
    index = read_index(tiny_cache)
    log, entry = next(iter(index.logs.items()))
    targets = load_token(tiny_cache, log, entry.tokens[5], ("transfuser_target",))
    targets = {k: v[None] for k, v in targets.items()}
    agent.train()
    preds = agent.forward(batch)
    loss = agent.compute_loss(batch, targets, preds)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in tiny_net.parameters())
    opt = agent.get_optimizers()
    assert isinstance(opt["optimizer"], torch.optim.Adam) and opt["optimizer"].defaults["lr"] == 1e-4
    sched = opt["lr_scheduler"]["scheduler"]
    assert isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau)
    assert (sched.patience, sched.factor, opt["lr_scheduler"]["monitor"]) == (10, 0.5, "val/loss")


def test_agent_yaml_instantiates_the_agent(navsim_any, tmp_path):
    from importlib.resources import files

    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from lady.navsim import LadyAgent

    path = files("lady.navsim.conf") / "agent" / "lady_agent.yaml"
    cfg = OmegaConf.load(str(path))
    assert cfg._target_ == "lady.navsim.agent.LadyAgent"
    cfg.checkpoint_path = str(tmp_path / "missing.ckpt")
    agent = instantiate(cfg)
    assert isinstance(agent, LadyAgent) and agent.lr == 1e-4
    from lady.lit.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="missing.ckpt"):
        agent.initialize()


def test_agent_without_checkpoint_or_net_is_refused(navsim_any):
    from lady.navsim import LadyAgent

    with pytest.raises(ValueError, match="checkpoint_path"):
        LadyAgent()


def test_navsims_own_pdm_score_config_finds_the_agent(navsim_any, monkeypatch, tmp_path):
    """agent=lady_agent composes in NAVSIM's run_pdm_score config with the package's search path entry
    (the command of docs/navsim.md) and instantiates LadyAgent."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.utils import instantiate

    from lady.navsim import LadyAgent

    monkeypatch.setenv("NAVSIM_EXP_ROOT", str(tmp_path))
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(tmp_path))
    GlobalHydra.instance().clear()
    overrides = [
        "hydra.searchpath=[pkg://navsim.planning.script.config.common,pkg://lady.navsim.conf]",
        "agent=lady_agent",
        f"agent.checkpoint_path={tmp_path / 'last.ckpt'}",
        "experiment_name=lady",
    ]
    with initialize_config_module(
        config_module="navsim.planning.script.config.pdm_scoring", version_base=None
    ):
        cfg = compose("default_run_pdm_score", overrides=overrides)
    GlobalHydra.instance().clear()
    agent = instantiate(cfg.agent)
    assert isinstance(agent, LadyAgent) and agent.checkpoint_path == str(tmp_path / "last.ckpt")
