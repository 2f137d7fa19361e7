"""Train, validate and test a planner: ``python -m lady.train [overrides]``.

    python -m lady.train                                     # the demo: synthetic world, CPU, minutes
    python -m lady.train backbone=gla cross=softmax          # any backbone x cross-attention
    python -m lady.train experiment=navsim_paper data.cache_dir=/data/navsim_cache
    python -m lady.train ckpt_path=outputs/train/runs/<stamp>/checkpoints/last.ckpt   # resume
    python -m lady.train --multirun sweep=train_frames       # a paper ablation (conf/sweep/)
    python -m lady.train debug=fdr                           # one batch of each loop

On a fresh clone the default run writes the synthetic cache (``data/``), computes K-means anchors
from its train split, trains, validates, tests the best checkpoint, scores the constant-velocity
baseline on the same logs and prints both side by side. The run directory holds ``checkpoints/``
(``last.ckpt``, ``best.ckpt``), ``tensorboard/``, ``.hydra/`` and ``metrics.json``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from lady.lit.baseline import score_baseline
from lady.lit.checkpoint import LIGHTNING_CKPT_KEYWORDS, check_checkpoint
from lady.lit.checkpoint_io import SafeCheckpointIO
from lady.lit.results import format_results_table
from lady.utils import (
    RankedLogger,
    check_config,
    instantiate_callbacks,
    instantiate_loggers,
    metric_value,
    process_rank,
    register_resolvers,
)
from lady.utils.cli import one_line_errors
from lady.utils.config import CONF_DIR, source_commit
from lady.utils.io import atomic_write_json

log = RankedLogger(__name__)
register_resolvers()


# ----------------------------------------------------------------------------- data preparation


def _wait_for(paths: list[Path], timeout_s: float = 3600.0) -> None:
    """Ranks other than the preparing one wait for its files (torchrun / SLURM start all at once)."""
    start = time.monotonic()
    while not all(p.is_file() for p in paths):
        if time.monotonic() - start > timeout_s:
            raise TimeoutError(f"waited {timeout_s:.0f} s for {[str(p) for p in paths]} from local rank 0")
        time.sleep(2.0)


def prepare_data_and_anchors(cfg: DictConfig, datamodule: L.LightningDataModule) -> Path:
    """Write the cache if missing (``data.prepare_cache``) and the K-means anchors if missing.

    Done before the model is built because the decoder's anchors come from the train split. Only
    local rank 0 writes; other ranks of a ``torchrun`` / ``srun`` job wait for the files. Returns the
    anchor file.
    """
    from lady.data.anchors import compute_anchors, save_anchors
    from lady.data.schema import INDEX_FILE

    anchors_path = Path(cfg.anchors.path)
    cache_dir = Path(cfg.data.cache_dir)
    local_rank = int(os.environ.get("LOCAL_RANK", os.environ.get("SLURM_LOCALID", 0)))
    if local_rank != 0:
        _wait_for([cache_dir / INDEX_FILE, anchors_path])
        return anchors_path
    if not (cache_dir / INDEX_FILE).is_file():
        if cfg.data.get("prepare_cache") is None:
            raise FileNotFoundError(
                f"data.cache_dir={str(cache_dir)!r} has no {INDEX_FILE}; point data.cache_dir at a cache "
                "(build its index with `python -m lady.data.index`) or use data=synthetic"
            )
        log.info(f"writing the synthetic cache to {cache_dir} (first run only)")
    datamodule.prepare_data()
    if not anchors_path.is_file():
        datamodule.setup("fit")
        trajectories = datamodule.train_trajectories(progress=True)  # (N, 8, 3)
        log.info(f"computing {cfg.anchors.k} K-means anchors from {len(trajectories)} train trajectories")
        anchors = compute_anchors(trajectories, cfg.anchors.k, cfg.anchors.seed, progress=True)
        save_anchors(anchors_path, anchors)
        log.info(f"wrote {anchors_path}")
    return anchors_path


# ----------------------------------------------------------------------------- the task


def _check_launch(cfg: DictConfig) -> None:
    """Refuse the DDP + Hydra combination that breaks (lightning-hydra-template#393)."""
    hc = HydraConfig.get() if HydraConfig.initialized() else None
    strategy = str(cfg.trainer.get("strategy", "auto"))
    multirun = hc is not None and str(hc.mode) == "RunMode.MULTIRUN"
    launcher = hc.launcher._target_ if hc is not None and "_target_" in hc.launcher else ""
    if multirun and strategy.startswith("ddp") and "submitit" not in launcher and "spawn" not in strategy:
        raise ValueError(
            f"trainer.strategy={strategy!r} cannot run inside a local --multirun: each DDP rank would "
            "re-launch the sweep. Use hydra/launcher=slurm (one SLURM job per run), "
            "trainer.strategy=ddp_spawn, or run the values one by one"
        )


def _check_resume(cfg: DictConfig) -> None:
    """A resume checkpoint must load weights-only; checked before the data and the model are built."""
    ckpt = cfg.get("ckpt_path")
    if ckpt and str(ckpt) not in LIGHTNING_CKPT_KEYWORDS:
        check_checkpoint(ckpt)
    if ckpt and not cfg.get("train") and not cfg.get("test"):
        raise ValueError("ckpt_path is given but train=false and test=false: nothing would use it")


def train(cfg: DictConfig) -> tuple[dict[str, float], dict[str, Any]]:
    """Fit, test and score the baseline; returns the flat metric dict and the built objects."""
    check_config(cfg)
    _check_launch(cfg)
    _check_resume(cfg)
    if cfg.get("seed") is not None:
        L.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    # The code that runs is the code at start: a checkout that moves on during a long run must not
    # relabel it (metrics.json keeps this commit and notes the one at the end when it differs).
    commit = source_commit()

    log.info(f"instantiating datamodule <{cfg.data._target_}>")
    datamodule = hydra.utils.instantiate(cfg.data)
    prepare_data_and_anchors(cfg, datamodule)

    log.info(f"instantiating model <{cfg.model.net._target_}> ({cfg.backbone.name} x {cfg.cross.name})")
    model = hydra.utils.instantiate(cfg.model)
    # Stored in checkpoints so that lady.lit.load_planner can rebuild the net from one file.
    model.model_config = OmegaConf.to_container(cfg.model.net, resolve=True)

    callbacks = instantiate_callbacks(cfg.get("callbacks"))
    loggers = instantiate_loggers(cfg.get("logger"))
    # Every checkpoint Lightning reads (resume, test) goes through lady.lit.checkpoint.load_checkpoint.
    trainer: L.Trainer = hydra.utils.instantiate(
        cfg.trainer, callbacks=callbacks, logger=loggers or False, plugins=[SafeCheckpointIO()]
    )
    objects = {"cfg": cfg, "datamodule": datamodule, "model": model, "trainer": trainer}

    metrics: dict[str, float] = {}
    start = time.monotonic()
    if cfg.get("train"):
        log.info("training")
        trainer.fit(model=model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"), weights_only=True)
        metrics.update(_floats(trainer.callback_metrics))
    metrics["time/fit_s"] = time.monotonic() - start

    if cfg.get("test"):
        ckpt = _test_checkpoint(cfg, trainer)
        log.info(f"testing {ckpt or 'the current weights'}")
        trainer.test(model=model, datamodule=datamodule, ckpt_path=ckpt, weights_only=True, verbose=False)
        metrics.update({k: v for k, v in _floats(trainer.callback_metrics).items() if k.startswith("test/")})

    baseline: dict[str, float] = {}
    if cfg.get("baseline") and trainer.is_global_zero and model.val_metrics is not None:
        for split in ("val", "test"):
            baseline.update(score_baseline(datamodule, split, hydra.utils.instantiate(cfg.model.metrics)()))
    metrics.update({f"baseline/{k}": v for k, v in baseline.items()})
    metrics["time/total_s"] = time.monotonic() - start

    if trainer.is_global_zero:
        _finish(cfg, trainer, metrics, output_dir, commit)
    return metrics, objects


def _test_checkpoint(cfg: DictConfig, trainer: L.Trainer) -> str | None:
    if not cfg.get("train"):
        return cfg.get("ckpt_path")
    cb = trainer.checkpoint_callback
    if cb is None or getattr(trainer, "fast_dev_run", False):
        return None
    if cfg.get("test_ckpt", "best") == "best" and cb.best_model_path:
        return cb.best_model_path
    last = Path(cb.dirpath or "") / "last.ckpt"
    if last.is_file():
        return str(last)
    log.warning("no checkpoint to test; testing the current weights")
    return None


def _floats(metrics: dict) -> dict[str, float]:
    out = {}
    for k, v in metrics.items():
        if isinstance(v, torch.Tensor) and v.numel() == 1 or isinstance(v, int | float):
            out[k] = float(v)
    return out


def _finish(
    cfg: DictConfig, trainer: L.Trainer, metrics: dict[str, float], output_dir: Path, commit: str | None
) -> None:
    """metrics.json, TensorBoard hparams with the final metrics, and the printed results table.
    ``commit``: the checkout's commit when the run started."""
    payload = {
        "metrics": metrics,
        "backbone": cfg.backbone.name,
        "cross": cfg.cross.name,
        "history_frames": int(cfg.data.history_frames),
        "seed": int(cfg.seed),
        "commit": commit,
        "overrides": list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else [],
        "output_dir": str(output_dir),
    }
    end = source_commit()
    if end != commit:
        log.warning(f"the checkout moved from {commit} to {end} during the run; metrics.json keeps the first")
        payload["commit_at_end"] = end
    output_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(output_dir / "metrics.json", payload, indent=2)
    log_hparams(trainer.loggers, _flat_hparams(cfg), metrics)
    table = format_results_table(metrics)
    if table:
        print("\n" + table + "\n")
    print(f"run dir: {output_dir}")


def _flat_hparams(cfg: DictConfig) -> dict[str, Any]:
    """The swept knobs and the main settings, flat, as TensorBoard's hparams tab wants them."""
    keys = {
        "backbone": cfg.backbone.name,
        "cross": cfg.cross.name,
        "history_frames": cfg.data.history_frames,
        "batch_size": cfg.data.batch_size,
        "lr": cfg.model.optimizer.get("lr"),
        "weight_decay": cfg.model.optimizer.get("weight_decay"),
        "fused_dropout": cfg.fsd.fused_dropout,
        "status_dropout": cfg.fsd.status_dropout,
        "size": cfg.model.net.get("size"),
        "max_epochs": cfg.trainer.get("max_epochs"),
        "seed": cfg.get("seed"),
    }
    return {k: v for k, v in keys.items() if v is not None}


def log_hparams(loggers: list, hparams: dict[str, Any], metrics: dict[str, float]) -> None:
    """Record the run's hyper-parameters, then finalize each logger.

    TensorBoard's HPARAMS tab reads the final ``val/*`` and ``test/*`` values from the scalars the run
    already logged under those tags, so only the hparams session is written there (no second copy of
    the scalars as ``hparams/*``, which ``TensorBoardLogger.log_hyperparams(params, metrics)`` adds).
    """
    from lightning.pytorch.loggers import TensorBoardLogger
    from torch.utils.tensorboard.summary import hparams as hparams_summary

    final = {k: v for k, v in metrics.items() if k.startswith(("val/", "test/"))}
    for lg in loggers:
        if isinstance(lg, TensorBoardLogger) and final:
            # SummaryWriter.add_hparams would write into a new sub-run with its own scalars; this is
            # what Lightning's log_hyperparams writes, without its log_metrics call
            writer = lg.experiment._get_file_writer()
            for summary in hparams_summary(hparams, final):  # experiment, session start, session end
                writer.add_summary(summary)
            writer.flush()
        else:
            lg.log_hyperparams(hparams)
        lg.finalize("success")


def _rank_overrides() -> None:
    """Ranks > 0 started by torchrun / srun compose their own config: keep them from writing a second
    ``.hydra/`` into the shared run dir (Lightning's own launcher passes the same flag)."""
    import sys

    if process_rank() > 0 and not any(a.startswith("hydra.output_subdir") for a in sys.argv):
        sys.argv.append("hydra.output_subdir=null")


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
@one_line_errors
def _hydra_main(cfg: DictConfig) -> float | None:
    metrics, _ = train(cfg)
    return (
        metric_value(metrics, cfg.get("optimized_metric")) if cfg.get("optimized_metric") in metrics else None
    )


# Config groups that select a Hydra plugin of an optional extra: (group=option, plugin module, extra).
_PLUGIN_OPTIONS = (("hparams_search=optuna", "hydra_plugins.hydra_optuna_sweeper", "optuna"),)


def require_plugins(argv: list[str]) -> None:
    """Exit with one line naming the ``pip install`` command when ``argv`` selects a config whose Hydra
    plugin is not installed (Hydra itself only says that ``hydra/sweeper/optuna`` is missing)."""
    import importlib.util
    import sys

    for option, module, extra in _PLUGIN_OPTIONS:
        if not any(a.lstrip("+~") == option for a in argv):
            continue
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:  # the hydra_plugins namespace itself is absent
            found = False
        if not found:
            print(
                f"error: {option} needs the Hydra plugin {module.rpartition('.')[2]}, which is not "
                f'installed; install the extra with `pip install -e ".[{extra}]"` (docs/training.md)',
                file=sys.stderr,
            )
            sys.exit(1)


def main() -> None:
    import sys

    require_plugins(sys.argv[1:])
    _rank_overrides()
    _hydra_main()


if __name__ == "__main__":
    main()
