"""The planner's streaming state (DESIGN Contract 1) and generic helpers over nested states."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch


def map_state(fn: Callable[[torch.Tensor], torch.Tensor], state: Any) -> Any:
    """Apply ``fn`` to every tensor of a nested state (dataclasses, lists, tuples, dicts)."""
    if torch.is_tensor(state):
        return fn(state)
    if dataclasses.is_dataclass(state) and not isinstance(state, type):
        return dataclasses.replace(
            state,
            **{f.name: map_state(fn, getattr(state, f.name)) for f in dataclasses.fields(state) if f.init},
        )
    if isinstance(state, (list, tuple)):
        return type(state)(map_state(fn, s) for s in state)
    if isinstance(state, dict):
        return {k: map_state(fn, v) for k, v in state.items()}
    return state


def zip_state(fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], a: Any, b: Any) -> Any:
    """Apply ``fn`` to matching tensors of two states of the same structure."""
    if torch.is_tensor(a):
        return fn(a, b)
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return dataclasses.replace(
            a,
            **{
                f.name: zip_state(fn, getattr(a, f.name), getattr(b, f.name))
                for f in dataclasses.fields(a)
                if f.init
            },
        )
    if isinstance(a, (list, tuple)):
        return type(a)(zip_state(fn, x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return {k: zip_state(fn, a[k], b[k]) for k in a}
    return a


def state_tensors(state: Any) -> list[torch.Tensor]:
    found: list[torch.Tensor] = []
    map_state(lambda t: found.append(t) or t, state)
    return found


@dataclass
class LADYState:
    """One mixer state per encoder stage plus the number of frames absorbed.

    Its size does not depend on ``frames`` for the linear backbones (the ``transformer`` baseline's
    KV cache grows by design).
    """

    fusion: list[Any] = field(default_factory=lambda: [None] * 4)
    frames: int = 0

    def detach(self) -> LADYState:
        """The same state cut from the autograd graph (truncated BPTT across route chunks)."""
        return map_state(lambda t: t.detach(), self)

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in state_tensors(self.fusion))
