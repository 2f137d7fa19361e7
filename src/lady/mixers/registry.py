"""Name -> block class registry and the builder used by the model code and configs."""

from __future__ import annotations

from typing import Any

from .base import MixerBlock
from .deltanet import DeltaNetBlock
from .gla import GLABlock
from .mamba2 import Mamba2Block
from .rwkv7 import RWKV7Block
from .transformer import TransformerBlock

MIXERS: dict[str, type[MixerBlock]] = {
    cls.name: cls for cls in (RWKV7Block, GLABlock, Mamba2Block, DeltaNetBlock, TransformerBlock)
}


def mixer_class(name: str) -> type[MixerBlock]:
    """The block class registered as ``name``; a KeyError listing the valid names otherwise."""
    try:
        return MIXERS[name]
    except KeyError:
        raise KeyError(f"unknown mixer {name!r}; valid names are {sorted(MIXERS)}.") from None


def build_mixer(name: str, d_model: int, n_heads: int, *, layer_id: int = 0, n_layers: int = 1, **kw: Any):
    """Build one pre-norm block (time mix + channel mix + residuals) of mixer ``name``.

    ``kw`` are the mixer's own options (see each class). Returns a :class:`MixerBlock`:
    ``y, state = block(x (B, L, d_model), state=None)``.
    """
    cls = mixer_class(name)
    try:
        return cls(d_model, n_heads, layer_id=layer_id, n_layers=n_layers, **kw)
    except TypeError as e:
        raise TypeError(
            f"build_mixer({name!r}): bad option ({e}); see {cls.__qualname__} for its options."
        ) from e
