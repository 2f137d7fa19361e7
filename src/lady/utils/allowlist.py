"""Configs read from files someone else wrote are data: instantiate only this project's classes.

``hydra.utils.instantiate`` calls whatever ``_target_`` a config names. A config typed on the command
line is the user's own; a config read from a checkpoint (``lady_model_config``) or from a run dir
(``<run>/.hydra/config.yaml`` beside a checkpoint) is not: ``{_target_: torch.load, f: x.pkl,
weights_only: false}`` in such a file would run code. :func:`check_targets` walks a config and
refuses every ``_target_`` outside :data:`ALLOWED_TARGETS` (and torch optimisers / LR schedulers)
*before* anything is built; :func:`instantiate_allowed` checks, then instantiates.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterable, Mapping
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

__all__ = ["ALLOWED_TARGETS", "UnsafeConfigError", "check_targets", "instantiate_allowed"]

# Every ``_target_`` of the project's own configs (src/lady/conf) that a stored config can hold,
# under the names the configs use and the defining modules' names.
ALLOWED_TARGETS: frozenset[str] = frozenset(
    {
        "lady.model.build_lady",
        "lady.model.lady.build_lady",
        "lady.lit.LadyModule",
        "lady.lit.module.LadyModule",
        "lady.lit.schedules.WarmupCosineLR",
        "lady.data.DrivingDataModule",
        "lady.data.datamodule.DrivingDataModule",
        "lady.synth.generate",
        "lady.synth.generate.generate",
        # The synthetic world's package before it left ``lady.data`` (checkpoints written until then).
        "lady.data.synth.generate",
        "lady.data.synth.generate.generate",
        "lady.metrics.PDMScorer",
        "lady.metrics.DrivingMetrics",
        "lady.metrics.ConstantVelocityPlanner",
        "lady.metrics.EgoStatusMLP",
        # closed-loop planners (conf/planner/*.yaml, `closed_loop`)
        "lady.sim.planners.ExpertPlanner",
        "lady.sim.planners.ConstantVelocityPlanner",
        "lady.sim.planners.StandStillPlanner",
        "lady.sim.lady_planner.LadyPlanner",
    }
)

# Old names of allowed targets, rewritten on instantiation so that stored configs still load.
RENAMED_TARGETS: dict[str, str] = {
    "lady.data.synth.generate": "lady.synth.generate",
    "lady.data.synth.generate.generate": "lady.synth.generate.generate",
}

# Module prefixes whose classes are admitted when they subclass one of the bases (checked on import).
_TORCH_CLASS_FAMILIES = (
    ("torch.optim.", "torch.optim", "Optimizer"),
    ("torch.optim.lr_scheduler.", "torch.optim.lr_scheduler", "LRScheduler"),
)


class UnsafeConfigError(ValueError):
    """A stored config names a ``_target_`` outside the allow-list; nothing was built."""

    def __init__(self, message: str, *, source: str, key: str, target: str):
        super().__init__(f"[{source}] {message}")
        self.source, self.key, self.target = source, key, target


def _torch_class_allowed(target: str) -> bool:
    for prefix, module_name, base_name in _TORCH_CLASS_FAMILIES:
        if not target.startswith(prefix):
            continue
        module_path, _, name = target.rpartition(".")
        # Only classes defined right in torch.optim / torch.optim.lr_scheduler, no deeper attribute path.
        if module_path not in ("torch.optim", module_name) or name.startswith("_"):
            continue
        module = importlib.import_module(module_path)
        obj = getattr(module, name, None)
        base = getattr(importlib.import_module(module_name), base_name)
        if isinstance(obj, type) and issubclass(obj, base):
            return True
    return False


def target_allowed(target: Any, extra: Iterable[str] = ()) -> bool:
    """Whether ``target`` (a ``_target_`` value) may be instantiated from a stored config."""
    if not isinstance(target, str):
        return False
    return target in ALLOWED_TARGETS or target in set(extra) or _torch_class_allowed(target)


def _walk(node: Any, key: str):
    if isinstance(node, Mapping | DictConfig):
        items = node.items_ex(resolve=False) if isinstance(node, DictConfig) else node.items()
        for k, v in items:
            yield from _walk(v, f"{key}.{k}" if key else str(k))
        if "_target_" in node:
            yield key, node["_target_"]
    elif isinstance(node, list | tuple | ListConfig):
        for i, v in enumerate(node):
            yield from _walk(v, f"{key}[{i}]")


def check_targets(cfg: Any, *, source: str | os.PathLike, extra: Iterable[str] = ()) -> None:
    """Raise :class:`UnsafeConfigError` naming the key and target of the first ``_target_`` in ``cfg``
    (at any depth, lists included) that is not allowed. ``source`` names the file the config came from."""
    extra = tuple(extra)
    for key, target in _walk(cfg, ""):
        if not target_allowed(target, extra):
            where = f"key {key + '._target_' if key else '_target_'}"
            raise UnsafeConfigError(
                f"refused to instantiate {where} = {target!r}: a config read from a checkpoint or run dir "
                "may only build this project's classes and torch optimisers / LR schedulers (nothing "
                "was built). If you trust the file, pass the settings on the command line instead",
                source=str(source),
                key=key,
                target=str(target),
            )


def instantiate_allowed(
    cfg: Any, *, source: str | os.PathLike, extra: Iterable[str] = (), **kwargs: Any
) -> Any:
    """``hydra.utils.instantiate(cfg, **kwargs)`` after :func:`check_targets`."""
    import hydra

    if isinstance(cfg, DictConfig | ListConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    check_targets(cfg, source=source, extra=extra)
    return hydra.utils.instantiate(_renamed(cfg), **kwargs)


def _renamed(node: Any) -> Any:
    """``node`` with every ``_target_`` found in :data:`RENAMED_TARGETS` replaced by its new name."""
    if isinstance(node, Mapping):
        out = {k: _renamed(v) for k, v in node.items()}
        if isinstance(out.get("_target_"), str):
            out["_target_"] = RENAMED_TARGETS.get(out["_target_"], out["_target_"])
        return out
    if isinstance(node, list | tuple):
        return [_renamed(v) for v in node]
    return node
