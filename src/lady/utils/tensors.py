"""Tensor trees: batches and outputs as nested dicts / lists / tuples of tensors and other leaves."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

import torch
from torch.utils import _pytree as pytree

T = TypeVar("T")


def to_device(tree: T, device: torch.device | str) -> T:
    """``tree`` with every tensor moved to ``device``; strings, numbers and None are kept as they are."""
    return pytree.tree_map_only(torch.Tensor, lambda t: t.to(device), tree)


def flatten_metrics(values: Any, prefix: str = "") -> dict[str, torch.Tensor]:
    """A metric's ``compute()`` result as flat ``name -> 0-d tensor`` (nested dicts join with ``/``)."""
    if isinstance(values, torch.Tensor) and values.numel() == 1:
        return {prefix or "value": values.reshape(())}
    if isinstance(values, int | float):
        return {prefix or "value": torch.tensor(float(values))}
    out: dict[str, torch.Tensor] = {}
    if isinstance(values, Mapping):
        for k, v in values.items():
            out.update(flatten_metrics(v, f"{prefix}/{k}" if prefix else str(k)))
    return out


__all__ = ["to_device", "flatten_metrics"]
