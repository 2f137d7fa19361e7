"""A stack of mixer blocks with one state per layer; threads RWKV-7's v_first between layers."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn as nn

from .registry import build_mixer
from .state import MixerState


@dataclasses.dataclass
class StackState(MixerState):
    """One state per layer, in order."""

    layers: tuple[MixerState, ...]


class MixerStack(nn.Module):
    """``n_layers`` blocks of mixer ``name``. ``y, state = stack(x (B, L, D), state=None)``.

    v_first (RWKV-7's layer-0 values) is per token within one call and is not carried across calls:
    the state holds only the per-layer recurrent matrices and token-shift / conv caches.
    """

    def __init__(self, name: str, d_model: int, n_heads: int, n_layers: int, **kw: Any):
        super().__init__()
        if n_layers < 1:
            raise ValueError(f"MixerStack: n_layers must be >= 1; got {n_layers}.")
        self.name, self.d_model, self.n_layers = name, d_model, n_layers
        self.blocks = nn.ModuleList(
            build_mixer(name, d_model, n_heads, layer_id=i, n_layers=n_layers, **kw) for i in range(n_layers)
        )

    def forward(self, x: torch.Tensor, state: StackState | None = None) -> tuple[torch.Tensor, StackState]:
        """x (B, L, D), state from this stack or None -> (y (B, L, D), new state)."""
        if state is not None:
            if not isinstance(state, StackState):
                raise TypeError(
                    f"MixerStack({self.name}): expected a StackState or None; got {type(state).__name__}."
                )
            if len(state.layers) != self.n_layers:
                raise ValueError(
                    f"MixerStack({self.name}): the state has {len(state.layers)} layers, this stack "
                    f"{self.n_layers}; pass the state this stack returned."
                )
        ctx: dict[str, Any] = {}
        states = []
        for i, block in enumerate(self.blocks):
            x, s = block(x, None if state is None else state.layers[i], ctx)
            states.append(s)
        return x, StackState(tuple(states))


def build_mixer_stack(name: str, d_model: int, n_heads: int, n_layers: int, **kw: Any) -> MixerStack:
    """Same as ``MixerStack(name, d_model, n_heads, n_layers, **kw)``."""
    return MixerStack(name, d_model, n_heads, n_layers, **kw)
