"""Recurrent-state helpers for truncated back-propagation over route chunks.

A model state is a small container of tensors: registered dataclasses (``lady.mixers.state``), tuples,
lists or dicts nested to any depth, each tensor with the batch (one route per row) on its first axis.
These helpers walk any such container (through ``lady.mixers.state.map_state``), so the training loop
does not depend on one mixer's state class.
"""

from __future__ import annotations

from typing import Any

import torch

from lady.mixers.state import map_state, zip_state

__all__ = ["detach_state", "map_state", "reset_rows", "state_batch_size"]


def detach_state(state: Any) -> Any:
    """Cut the graph between chunks: the next chunk starts from the values, not their history."""
    return map_state(lambda t: t.detach(), state)


def state_batch_size(state: Any) -> int | None:
    """The leading (batch) size of the first tensor in ``state``; None for an empty state."""
    found: list[int] = []

    def grab(t: torch.Tensor) -> torch.Tensor:
        if not found and t.dim() > 0:
            found.append(t.shape[0])
        return t

    map_state(grab, state)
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

    return zip_state(pick, state, fresh)
