"""The block interface every mixer implements (Contracts 1 and 2 in docs/design.md: the carried state,
the block call)."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn as nn

from .state import MixerState, check_state


class MixerBlock(nn.Module):
    """A pre-norm block: x + time_mix(norm(x)), then + channel_mix(norm(·)).

    ``y, state = block(x, state=None)`` with x (B, L, D) -> y (B, L, D). ``ctx`` is a per-call dict that
    a :class:`~lady.mixers.stack.MixerStack` shares between its layers (RWKV-7 puts v_first in it).
    """

    name: ClassVar[str]
    state_cls: ClassVar[type[MixerState]]

    def __init__(self, d_model: int, n_heads: int, layer_id: int = 0, n_layers: int = 1):
        super().__init__()
        if d_model <= 0 or n_heads <= 0 or d_model % n_heads != 0:
            raise ValueError(
                f"{self.name}: d_model={d_model} must be a positive multiple of n_heads={n_heads}; "
                "pick n_heads that divides d_model."
            )
        if not 0 <= layer_id < n_layers:
            raise ValueError(f"{self.name}: layer_id={layer_id} must lie in [0, n_layers={n_layers}).")
        self.d_model, self.n_heads, self.layer_id, self.n_layers = d_model, n_heads, layer_id, n_layers

    def state_shapes(self, batch_size: int) -> dict[str, tuple[int | None, ...]]:
        """Expected shape of each state field for a batch (None: any size)."""
        raise NotImplementedError

    def forward(
        self, x: torch.Tensor, state: MixerState | None = None, ctx: dict[str, Any] | None = None
    ) -> tuple[torch.Tensor, MixerState]:
        """x (B, L, D), state for batch B or None -> (y (B, L, D), state after the L tokens)."""
        if x.dim() != 3 or x.shape[-1] != self.d_model:
            raise ValueError(
                f"{self.name} block: x must be (B, L, D={self.d_model}); got shape {tuple(x.shape)}."
            )
        if x.shape[1] == 0:
            raise ValueError(f"{self.name} block: x has no tokens (L = 0).")
        if state is not None:
            check_state(f"{self.name} block", state, self.state_cls, self.state_shapes(x.shape[0]))
        return self._forward(x, state, {} if ctx is None else ctx)

    def _forward(
        self, x: torch.Tensor, state: MixerState | None, ctx: dict[str, Any]
    ) -> tuple[torch.Tensor, MixerState]:
        raise NotImplementedError

    @staticmethod
    def kept_rows(ctx: dict[str, Any], *xs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The last ``ctx["keep"]`` rows of each (B, L, ...) tensor when the stack asked for only those
        outputs (``MixerStack(keep=...)``), else the tensors unchanged: per-token output sides (output
        projections, FFNs) then skip the rows nobody reads."""
        keep = ctx.get("keep")
        if keep is None or keep >= xs[0].shape[1]:
            return xs
        return tuple(x[:, -keep:] for x in xs)

    def extra_repr(self) -> str:
        return f"d_model={self.d_model}, n_heads={self.n_heads}, layer_id={self.layer_id}/{self.n_layers}"
