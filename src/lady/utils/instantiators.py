"""Build callbacks and loggers from config dicts keyed by name (``callbacks.model_checkpoint.monitor=...``
and ``~callbacks.bev_images`` both work on the command line)."""

from __future__ import annotations

import hydra
from lightning import Callback
from lightning.pytorch.loggers import Logger
from omegaconf import DictConfig

from lady.utils.pylogger import RankedLogger

log = RankedLogger(__name__)


def _instantiate_dict(cfg: DictConfig | None, what: str) -> list:
    if not cfg:
        return []
    if not isinstance(cfg, DictConfig):
        raise TypeError(f"the {what} config must be a dict keyed by name, got {type(cfg).__name__}: {cfg!r}")
    built = []
    for name, conf in cfg.items():
        if isinstance(conf, DictConfig) and "_target_" in conf:
            log.info(f"instantiating {what} {name} <{conf._target_}>")
            built.append(hydra.utils.instantiate(conf))
    return built


def instantiate_callbacks(cfg: DictConfig | None) -> list[Callback]:
    """Every entry of ``cfg`` that has a ``_target_``, instantiated, in config order."""
    return _instantiate_dict(cfg, "callback")


def instantiate_loggers(cfg: DictConfig | None) -> list[Logger]:
    """Every entry of ``cfg`` that has a ``_target_``, instantiated, in config order."""
    return _instantiate_dict(cfg, "logger")
