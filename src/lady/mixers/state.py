"""Streaming state containers (Contract 1, docs/design.md) and the utilities the model code uses on them.

A state is a dataclass whose fields are tensors with the batch as their first dimension (or nested
states / tuples of states, as in a stack). Every linear mixer's state has a size independent of the
history it has absorbed; the softmax baseline's KV cache is the one exception.

A zero state is by construction identical to ``state=None`` (zero recurrent matrices, zero token
shift and zero-padded conv caches), which is what makes :func:`reset_state_rows` exact.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

import torch
import torch.utils._pytree as pytree

S = TypeVar("S")
T = TypeVar("T")


def register_state(cls: type[T]) -> type[T]:
    """Make the dataclass ``cls`` a node of the state tree (``torch.utils._pytree``): the walkers below
        then reach the tensors in its ``init`` fields. Every :class:`MixerState` subclass is registered on
        definition; other dataclasses are registered the first time a walker meets one (the planner's state
    uses this as a class decorator)."""

    def flatten(obj):
        names = tuple(f.name for f in dataclasses.fields(obj) if f.init)
        return [getattr(obj, n) for n in names], names

    def unflatten(values, names):
        return cls(**dict(zip(names, values)))

    pytree.register_pytree_node(cls, flatten, unflatten)
    return cls


@dataclasses.dataclass
class MixerState:
    """Base class of all mixer states; subclasses are dataclasses of (B, ...) tensors."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        register_state(cls)  # flatten reads the fields when called, after @dataclass has run

    @property
    def batch_size(self) -> int:
        for t in state_tensors(self):
            return t.shape[0]
        raise ValueError(f"{type(self).__name__} holds no tensors.")


def _leaves(state: Any) -> list[Any]:
    # A dataclass whose class is not a tree node yet (a state class of a test or a user) is registered
    # on first sight, so every dataclass is walked into, as containers of tensors are.
    while True:
        leaves = pytree.tree_leaves(state)
        new = {type(x) for x in leaves if dataclasses.is_dataclass(x) and not isinstance(x, type)}
        if not new:
            return leaves
        for cls in new:
            register_state(cls)


def map_state(fn: Callable[[torch.Tensor], torch.Tensor], state: S) -> S:
    """Apply ``fn`` to every tensor of a nested state (registered dataclasses, tuples, lists, dicts,
    None); other leaves are kept as they are. Returns a new state of the same structure."""
    _leaves(state)
    return pytree.tree_map_only(torch.Tensor, fn, state)


def zip_state(fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], a: S, b: Any) -> S:
    """Combine two states of the same structure tensor by tensor: ``fn(a_i, b_i)``; a's other leaves
    are kept, and so is a None of ``a`` whatever ``b`` holds there."""
    _leaves(a)
    return pytree.tree_map(
        lambda x, y: fn(x, y) if isinstance(x, torch.Tensor) else x, a, b, is_leaf=lambda x: x is None
    )


def state_tensors(state: Any) -> list[torch.Tensor]:
    """Every tensor of a nested state, in the tree's order."""
    return [t for t in _leaves(state) if isinstance(t, torch.Tensor)]


def state_nbytes(state: Any) -> int:
    """Total bytes of every tensor in ``state`` (0 for None)."""
    return sum(t.numel() * t.element_size() for t in state_tensors(state))


def detach_state(state: S) -> S:
    """The same state with every tensor detached (truncated backpropagation through time)."""
    return map_state(lambda t: t.detach(), state)


def state_to(state: S, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> S:
    """Move a state to ``device``; cast its floating tensors to ``dtype`` (integer/bool ones keep theirs)."""

    def move(t: torch.Tensor) -> torch.Tensor:
        if dtype is not None and t.is_floating_point():
            return t.to(device=device, dtype=dtype)
        return t.to(device=device)

    return map_state(move, state)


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

    return map_state(clear, state)


def _batch(state: Any) -> int:
    for t in state_tensors(state):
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
