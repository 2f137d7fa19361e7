"""The config tree composes for every group option, fails clearly on bad input, and instantiates."""

from __future__ import annotations

from pathlib import Path

import hydra
import pytest
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import OmegaConf

from lady.utils.config import check_config
from tests.conftest import CONF_DIR, compose_train

BACKBONES = ["rwkv7", "gla", "mamba2", "deltanet", "transformer"]
CROSS = ["lica", "softmax"]
EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))
SWEEPS = sorted(p.stem for p in (Path(CONF_DIR) / "sweep").glob("*.yaml"))


def test_groups_have_the_documented_options():
    root = Path(CONF_DIR)
    assert sorted(p.stem for p in (root / "backbone").glob("*.yaml")) == sorted(BACKBONES)
    assert sorted(p.stem for p in (root / "cross").glob("*.yaml")) == sorted(CROSS)
    assert EXPERIMENTS == ["b2d_paper", "demo", "navsim_diffusiondrive", "navsim_paper", "synth_reference"]
    assert SWEEPS == [
        "backbones", "cross", "fsd", "reference_cross", "reference_history", "reference_mistakes",
        "reference_mode_cls", "reference_recovery", "train_frames",
    ]  # fmt: skip
    # The config tree is package data: it lives inside the installed package.
    assert root.parent.name == "lady" and (root.parent / "__init__.py").is_file()


def test_default_is_the_demo(tmp_path):
    cfg = compose_train([], tmp_path)
    assert cfg.tags == ["demo"] and cfg.model.net.size == "tiny" and cfg.trainer.accelerator == "cpu"
    assert cfg.model.net.backbone == "rwkv7" and cfg.model.net.cross == "lica"
    assert Path(cfg.data.cache_dir).parent == Path(cfg.paths.data_dir)
    # The world's version is part of the cache name: a changed world never reuses an old cache.
    from lady.synth.generate import WORLD_VERSION

    assert Path(cfg.data.cache_dir).name == f"synthetic_tiny_70x30_seed0_w{WORLD_VERSION}_gzip"
    assert cfg.callbacks.model_checkpoint.monitor == "val/pdms"
    assert cfg.callbacks.model_checkpoint.dirpath == str(tmp_path / "checkpoints")
    assert cfg.logger.tensorboard.save_dir == str(tmp_path / "tensorboard")


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("cross", CROSS)
def test_every_backbone_and_cross_composes(backbone, cross, tmp_path):
    cfg = compose_train([f"backbone={backbone}", f"cross={cross}"], tmp_path)
    assert (cfg.model.net.backbone, cfg.model.net.cross) == (backbone, cross)


def test_paper_experiment_is_the_paper_setting(tmp_path):
    cfg = compose_train(["experiment=navsim_paper", "data.cache_dir=/data/navsim"], tmp_path)
    assert cfg.data.history_frames == 10 and cfg.anchors.k == 100 and cfg.model.net.size == "paper"
    assert cfg.data.batch_size == 1 and cfg.trainer.devices == 4 and cfg.trainer.strategy == "ddp"
    assert cfg.model.optimizer._target_ == "torch.optim.Adam" and cfg.model.optimizer.lr == pytest.approx(
        1e-4
    )
    assert cfg.model.scheduler._target_ == "torch.optim.lr_scheduler.ReduceLROnPlateau"
    assert (cfg.model.scheduler.factor, cfg.model.scheduler.patience, cfg.model.scheduler.mode) == (
        0.5,
        10,
        "max",
    )
    assert cfg.model.scheduler_monitor == "val/pdms" and cfg.model.scheduler_interval == "epoch"
    assert cfg.trainer.max_epochs == 100 and cfg.model.image_encoder_lr_mult == 1.0
    assert (cfg.data.split, cfg.data.test_split) == ("navtrain", "navtest")


def test_diffusiondrive_experiment_keeps_its_recipe(tmp_path):
    cfg = compose_train(["experiment=navsim_diffusiondrive", "data.cache_dir=/data/navsim"], tmp_path)
    assert cfg.data.history_frames == 10 and cfg.anchors.k == 100 and cfg.model.net.size == "paper"
    assert cfg.data.batch_size == 64 and cfg.trainer.devices == 8 and cfg.trainer.strategy == "ddp"
    assert cfg.model.optimizer._target_ == "torch.optim.AdamW"
    assert cfg.model.optimizer.lr == pytest.approx(
        6e-4
    ) and cfg.model.optimizer.weight_decay == pytest.approx(1e-4)
    assert cfg.model.scheduler.warmup == 3 and cfg.model.scheduler_interval == "epoch"
    assert cfg.trainer.max_epochs == 100 and cfg.model.image_encoder_lr_mult == pytest.approx(0.5)


def test_b2d_experiment_follows_the_paper(tmp_path):
    cfg = compose_train(["experiment=b2d_paper"], tmp_path)
    assert (
        cfg.data.mode == "windows" and cfg.data.history_frames == 10 and cfg.data.expected_profile == "navsim"
    )
    assert (
        cfg.anchors.k == 100 and cfg.trainer.max_epochs == 100 and cfg.model.scheduler_monitor == "val/pdms"
    )
    routes = compose_train(["experiment=b2d_paper", "data.mode=routes"], tmp_path)
    assert routes.data.mode == "routes" and routes.data.chunk_frames == 10


@pytest.mark.parametrize("sweep, key, values", [
    ("train_frames", "data.history_frames", "1,4,10"),
    ("cross", "cross", "lica,softmax"),
    ("backbones", "backbone", "rwkv7,gla,mamba2,deltanet,transformer"),
    ("fsd", "fsd", "enabled,disabled"),
])  # fmt: skip
def test_sweeps_define_their_params(sweep, key, values, tmp_path):
    cfg = compose_train([f"sweep={sweep}"], tmp_path)
    assert OmegaConf.to_container(cfg.hydra.sweeper.params) == {key: values}
    assert str(cfg.hydra.mode) == "RunMode.MULTIRUN"


@pytest.mark.parametrize("sweep, params", [
    ("reference_history", {"data.history_frames": "1,4", "seed": "0,1"}),
    ("reference_cross", {"cross": "lica,softmax"}),
    ("reference_recovery", {"data.prepare_cache.recovery": "0.0,0.3"}),
    ("reference_mistakes", {"data.prepare_cache.mistakes": "0.0,0.3", "seed": "0,1"}),
    ("reference_mode_cls", {"model.net.cls_loss": "focal,soft_ce", "seed": "0,1"}),
])  # fmt: skip
def test_reference_sweeps_use_the_reference_recipe(sweep, params, tmp_path):
    cfg = compose_train([f"sweep={sweep}"], tmp_path)
    assert OmegaConf.to_container(cfg.hydra.sweeper.params) == params
    assert cfg.tags == ["synth_reference"] and cfg.task_name == f"sweep_{sweep}"


def test_reference_recipe_and_the_recovery_cache_name(tmp_path):
    from lady.synth.generate import WORLD_VERSION

    cfg = compose_train(["experiment=synth_reference"], tmp_path)
    assert cfg.data.prepare_cache.logs == 200 and list(cfg.data.split) == [0.7, 0.1, 0.2]
    assert cfg.trainer.max_epochs == 4 and cfg.model.net.size == "tiny"
    assert Path(cfg.data.cache_dir).name == f"synthetic_tiny_200x30_seed0_w{WORLD_VERSION}_rec0.3_gzip"
    cfg = compose_train(["experiment=synth_reference", "data.prepare_cache.recovery=0.0"], tmp_path)
    assert Path(cfg.data.cache_dir).name == f"synthetic_tiny_200x30_seed0_w{WORLD_VERSION}_gzip"
    cfg = compose_train(["sweep=reference_mistakes", "data.prepare_cache.mistakes=0.3"], tmp_path)
    assert cfg.data.prepare_cache.recovery == 0.0
    assert Path(cfg.data.cache_dir).name == f"synthetic_tiny_200x30_seed0_w{WORLD_VERSION}_mis0.3_gzip"


def test_unknown_option_lists_the_choices(tmp_path):
    with pytest.raises(MissingConfigException) as err:
        compose_train(["backbone=rwkv8"], tmp_path)
    for name in BACKBONES:
        assert name in str(err.value)


def test_unknown_key_fails(tmp_path):
    with pytest.raises(ConfigCompositionException, match="trainer.max_epoch"):
        compose_train(["trainer.max_epoch=3"], tmp_path)


@pytest.mark.parametrize("override, key", [
    ("data.history_frames=0", "data.history_frames"),
    ("data.batch_size=-2", "data.batch_size"),
    ("model.optimizer.lr=-0.1", "model.optimizer.lr"),
    ("model.scheduler_interval=batch", "model.scheduler_interval"),
    ("trainer.precision=17", "trainer.precision"),
    ("trainer.max_epochs=0", "trainer.max_epochs"),
])  # fmt: skip
def test_bad_values_fail_with_the_key_and_expectation(override, key, tmp_path):
    cfg = compose_train([override], tmp_path)
    with pytest.raises(ValueError, match="expected") as err:
        check_config(cfg)
    assert key in str(err.value)


def test_default_config_passes_checks_and_instantiates(cfg_train):
    check_config(cfg_train)
    dm = hydra.utils.instantiate(cfg_train.data)
    assert dm.history_frames == 2 and dm.batch_size == 2
    module = hydra.utils.instantiate(cfg_train.model)
    assert module.net.history_frames == 2 and module.val_metrics is not module.test_metrics
    trainer = hydra.utils.instantiate(cfg_train.trainer, logger=False)
    assert trainer.max_epochs == 1


def test_one_knob_makes_the_head_the_teacher_and_the_val_metric_v2(tiny_cache, tiny_anchors, tmp_path):
    from tests.conftest import ci_overrides

    default = compose_train(ci_overrides(tiny_cache, tiny_anchors), tmp_path)
    assert default.model.scorer.version == "v1" and default.model.scorer.tracker == "none"
    assert default.model.net.score_version == "v1" and default.model.metrics.scorer.version == "v1"
    assert default.callbacks.model_checkpoint.monitor == default.optimized_metric == "val/pdms"
    cfg = compose_train(ci_overrides(tiny_cache, tiny_anchors) + ["model.scorer.version=v2"], tmp_path)
    check_config(cfg)
    assert cfg.model.net.score_version == "v2" and cfg.model.metrics.scorer.version == "v2"
    assert cfg.callbacks.model_checkpoint.monitor == cfg.optimized_metric == "val/epdms"  # best.ckpt by EPDMS
    module = hydra.utils.instantiate(cfg.model)
    assert module.net.score_version == "v2" and module.scorer.version == "v2"
    assert module.net.decoder.layers[0].scores[-1].out_features == 8
    assert module.val_metrics.scorer.version == "v2" and module.scorer.tracker == "none"
