"""Shared fixtures: one tiny synthetic cache per test session and the real train config composed
with CI-safe overrides (lightning-hydra-template style)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, open_dict

from lady.utils.config import CONF_DIR  # also registers the lady.* resolvers


@pytest.fixture(autouse=True)
def _torch_threads_unchanged(request):
    """Fail the test that changes torch's thread count (and restore it for the tests after it).

    Later tests would otherwise run, and round, differently than when run alone: a leaked
    ``torch.set_num_threads(2)`` once made an overfit test pass only inside the full suite.
    """
    before = torch.get_num_threads()
    yield
    after = torch.get_num_threads()
    if after != before:
        torch.set_num_threads(before)
        pytest.fail(f"{request.node.nodeid} left torch.get_num_threads() at {after} (was {before})")


# Which official NAVSIM devkit is importable: "v1.1", "v2" or None. Both devkits hold a package named
# ``navsim``, so one process sees at most one; .ci/run runs ``pytest -m navsim`` once with each.
try:
    import navsim as _navsim  # noqa: F401

    NAVSIM_DEVKIT: str | None = (
        "v2" if importlib.util.find_spec("navsim.traffic_agents_policies") is not None else "v1.1"
    )
except ImportError:
    NAVSIM_DEVKIT = None


def require_navsim(version: str | None = None) -> None:
    """Skip the calling test unless the NAVSIM devkit (of ``version``, if given) is importable."""
    if NAVSIM_DEVKIT is None:
        pytest.skip(
            "the NAVSIM devkit is not importable: pip install -e '.[navsim]' and put a navsim checkout and "
            "the nuplan-devkit on PYTHONPATH (docs/navsim.md)"
        )
    if version is not None and version != NAVSIM_DEVKIT:
        pytest.skip(f"needs the NAVSIM {version} devkit; the {NAVSIM_DEVKIT} one is on the path")


@pytest.fixture
def navsim_v1():
    """The test needs the NAVSIM v1.1 devkit (PDMS)."""
    require_navsim("v1.1")


@pytest.fixture
def navsim_v2():
    """The test needs the NAVSIM v2 devkit (EPDMS)."""
    require_navsim("v2")


@pytest.fixture
def navsim_any():
    """The test needs a NAVSIM devkit, either version."""
    require_navsim()


# Small enough to write in seconds, big enough that every split has a log: 8 logs x 8 frames.
TINY_LOGS = 8
TINY_FRAMES = 8
TINY_ANCHORS = 8


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory) -> Path:
    """A tiny-profile synthetic window cache with metric records (written once per session)."""
    from lady.synth import generate

    out = tmp_path_factory.mktemp("synthetic_tiny")
    generate(out, logs=TINY_LOGS, frames_per_log=TINY_FRAMES, profile="tiny", seed=0, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_routes(tmp_path_factory) -> Path:
    """A tiny-profile synthetic route cache: 5 routes of 12 frames."""
    from lady.synth import generate

    out = tmp_path_factory.mktemp("synthetic_routes")
    generate(out, logs=0, routes=5, frames_per_route=12, profile="tiny", seed=0, progress=False)
    return out


def ci_overrides(cache: Path, anchors: Path) -> list[str]:
    """Overrides that make the real config run in seconds on a CPU."""
    return [
        f"data.cache_dir={cache}",
        "data.prepare_cache=null",
        "data.batch_size=2",
        "data.history_frames=2",
        "data.num_workers=0",
        f"anchors.path={anchors}",
        f"anchors.k={TINY_ANCHORS}",
        "trainer=cpu",
        "trainer.max_epochs=1",
        "+trainer.limit_train_batches=2",
        "+trainer.limit_val_batches=1",
        "+trainer.limit_test_batches=1",
        "trainer.log_every_n_steps=1",
        "callbacks.bev_images.num_samples=1",
        "callbacks.progress_bar.refresh_rate=0",
        "~callbacks.model_summary",
        "baseline=false",
    ]


def compose_train(overrides: list[str], output_dir: Path | None = None) -> DictConfig:
    """The real train config with ``overrides``; ``paths.output_dir`` pointed at ``output_dir``."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        cfg = compose(config_name="train", overrides=overrides, return_hydra_config=True)
    if output_dir is not None:
        with open_dict(cfg):
            cfg.paths.output_dir = str(output_dir)
            cfg.paths.log_dir = str(output_dir)
            cfg.paths.work_dir = str(output_dir)
            cfg.hydra.runtime.output_dir = str(output_dir)
            cfg.hydra.job.num = 0
    return cfg


@pytest.fixture(scope="session")
def tiny_anchors(tiny_cache, tmp_path_factory) -> Path:
    """K-means anchors of the tiny cache's train split."""
    from lady.data.anchors import compute_anchors, save_anchors
    from lady.data.datamodule import DrivingDataModule

    dm = DrivingDataModule(tiny_cache, load_metric=False)
    dm.setup()
    path = tmp_path_factory.mktemp("anchors") / "anchors.npy"
    save_anchors(path, compute_anchors(dm.train_trajectories(progress=False), TINY_ANCHORS, 0))
    return path


@pytest.fixture
def cfg_train(tiny_cache, tiny_anchors, tmp_path) -> DictConfig:
    """The default train config on the tiny cache, writing into ``tmp_path``."""
    cfg = compose_train(ci_overrides(tiny_cache, tiny_anchors), tmp_path)
    yield cfg
    GlobalHydra.instance().clear()
