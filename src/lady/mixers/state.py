"""Streaming state containers (Contract 1) and the utilities the model code uses on them.

A state is a dataclass whose fields are tensors with the batch as their first dimension (or nested
states / tuples of states, as in a stack). Every linear mixer's state has a size independent of the
history it has absorbed; the softmax baseline's KV cache is the one exception.

A zero state is by construction identical to ``state=None`` (zero recurrent matrices, zero token
shift and zero-padded conv caches), which is what makes :func:`reset_state_rows` exact.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import torch

S = TypeVar("S")


@dataclasses.dataclass
class MixerState:
    """Base class of all mixer states; subclasses are dataclasses of (B, ...) tensors."""

    @property
    def batch_size(self) -> int:
        for t in _tensors(self):
            return t.shape[0]
        raise ValueError(f"{type(self).__name__} holds no tensors.")


def _map(obj: Any, fn) -> Any:
    """Apply ``fn`` to every tensor inside ``obj`` (dataclasses, tuples, lists), rebuilding containers."""
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(
            obj, **{f.name: _map(getattr(obj, f.name), fn) for f in dataclasses.fields(obj) if f.init}
        )
    if isinstance(obj, (tuple, list)):
        return type(obj)(_map(o, fn) for o in obj)
    return obj


def _tensors(obj: Any):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _tensors(getattr(obj, f.name))
    elif isinstance(obj, (tuple, list)):
        for o in obj:
            yield from _tensors(o)


def state_nbytes(state: Any) -> int:
    """Total bytes of every tensor in ``state`` (0 for None)."""
    return sum(t.numel() * t.element_size() for t in _tensors(state))


def detach_state(state: S) -> S:
    """The same state with every tensor detached (truncated backpropagation through time)."""
    return _map(state, lambda t: t.detach())


def state_to(state: S, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> S:
    """Move a state to ``device``; cast its floating tensors to ``dtype`` (integer/bool ones keep theirs)."""

    def move(t: torch.Tensor) -> torch.Tensor:
        if dtype is not None and t.is_floating_point():
            return t.to(device=device, dtype=dtype)
        return t.to(device=device)

    return _map(state, move)


def reset_state_rows(state: S, mask: torch.Tensor) -> S:
    """Rows where ``mask`` (B,) is True are cleared so they behave exactly as ``state=None``.

    Used when batch rows stream independent sequences (routes) that start at different steps.
    Returns a new state; nothing is modified in place. A None state is returned as it is.
    """
    if state is None:
        return state
    if mask.dim() != 1:
        raise ValueError(f"reset_state_rows: mask must be (B,); got shape {tuple(mask.shape)}.")
    B = _batch(state)
    if mask.shape[0] != B:
        raise ValueError(f"reset_state_rows: mask has {mask.shape[0]} rows but the state has batch {B}.")
    mask = mask.to(torch.bool)

    def clear(t: torch.Tensor) -> torch.Tensor:
        m = mask.to(t.device).view(-1, *([1] * (t.dim() - 1)))
        return torch.where(m, torch.zeros((), dtype=t.dtype, device=t.device), t)

    return _map(state, clear)


def _batch(state: Any) -> int:
    for t in _tensors(state):
        return t.shape[0]
    raise ValueError("the state holds no tensors.")


def check_state(
    owner: str, state: Any, expected_type: type, shapes: dict[str, tuple[int | None, ...]]
) -> None:
    """Raise a clear error if ``state`` is not a ``expected_type`` with the given field shapes.

    ``None`` in a shape matches any size (the KV cache's time axis).
    """
    if not isinstance(state, expected_type):
        raise TypeError(
            f"{owner}: expected a {expected_type.__name__} (or None) as state; got {type(state).__name__}. "
            "A state can only be passed back to a block of the same mixer type and configuration."
        )
    for name, want in shapes.items():
        got = tuple(getattr(state, name).shape)
        if len(got) != len(want) or any(w is not None and w != g for w, g in zip(want, got)):
            shown = tuple("*" if w is None else w for w in want)
            raise ValueError(
                f"{owner}: state field {name!r} has shape {got}, expected {shown} for this block and batch. "
                "The state comes from a block with other dimensions or another batch size; start from "
                "state=None or reuse the state of this same block."
            )
