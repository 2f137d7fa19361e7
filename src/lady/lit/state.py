"""Recurrent-state helpers for truncated back-propagation over route chunks.

A model state (DESIGN Contract 1) is a small container of tensors: a dataclass, tuple, list or dict
nested to any depth, each tensor with the batch (one route per row) on its first axis. These helpers
walk any such container, so the training loop does not depend on one mixer's state class.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch


def map_state(state: Any, fn: Callable[[torch.Tensor], torch.Tensor]) -> Any:
    """Apply ``fn`` to every tensor of ``state``; other leaves are kept as they are."""
    if state is None:
        return None
    if isinstance(state, torch.Tensor):
        return fn(state)
    if dataclasses.is_dataclass(state) and not isinstance(state, type):
        return dataclasses.replace(
            state,
            **{f.name: map_state(getattr(state, f.name), fn) for f in dataclasses.fields(state) if f.init},
        )
    if isinstance(state, tuple) and hasattr(state, "_fields"):  # namedtuple
        return type(state)(*(map_state(s, fn) for s in state))
    if isinstance(state, list | tuple):
        return type(state)(map_state(s, fn) for s in state)
    if isinstance(state, dict):
        return {k: map_state(v, fn) for k, v in state.items()}
    return state


def zip_state(a: Any, b: Any, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> Any:
    """Combine two states of the same structure tensor by tensor."""
    if a is None:
        return None
    if isinstance(a, torch.Tensor):
        return fn(a, b)
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return dataclasses.replace(
            a,
            **{
                f.name: zip_state(getattr(a, f.name), getattr(b, f.name), fn)
                for f in dataclasses.fields(a)
                if f.init
            },
        )
    if isinstance(a, tuple) and hasattr(a, "_fields"):
        return type(a)(*(zip_state(x, y, fn) for x, y in zip(a, b, strict=True)))
    if isinstance(a, list | tuple):
        return type(a)(zip_state(x, y, fn) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return {k: zip_state(a[k], b[k], fn) for k in a}
    return a


def detach_state(state: Any) -> Any:
    """Cut the graph between chunks: the next chunk starts from the values, not their history."""
    return map_state(state, lambda t: t.detach())


def state_batch_size(state: Any) -> int | None:
    """The leading (batch) size of the first tensor in ``state``; None for an empty state."""
    found: list[int] = []

    def grab(t: torch.Tensor) -> torch.Tensor:
        if not found and t.dim() > 0:
            found.append(t.shape[0])
        return t

    map_state(state, grab)
    return found[0] if found else None


def reset_rows(state: Any, fresh: Any, mask: torch.Tensor) -> Any:
    """Rows of ``state`` where ``mask`` (B,) is True are replaced by the same rows of ``fresh``.

    ``fresh`` is the model's warm initial state (``init_state``), so a route's first chunk starts
    exactly as a window whose history is zero-filled would.
    """
    mask = mask.bool()

    def pick(old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
        if old.dim() == 0 or old.shape[0] != mask.shape[0]:
            return old
        m = mask.to(old.device).view(-1, *([1] * (old.dim() - 1)))
        return torch.where(m, new.to(old.dtype), old)

    return zip_state(state, fresh, pick)
