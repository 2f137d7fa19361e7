"""Sequence mixers behind one streaming interface (Contracts 1 and 2).

``build_mixer(name, d_model, n_heads)`` returns a block with ``y, state = block(x, state=None)``;
``MixerStack`` stacks them. Names: rwkv7, gla, mamba2, deltanet, transformer.
"""

from .base import MixerBlock
from .deltanet import DeltaNetBlock, DeltaNetState
from .gla import GLABlock, GLAState
from .mamba2 import Mamba2Block, Mamba2State
from .registry import MIXERS, build_mixer, mixer_class
from .rwkv7 import RWKV7Block, RWKV7State
from .stack import MixerStack, StackState, build_mixer_stack
from .state import MixerState, detach_state, reset_state_rows, state_nbytes, state_to
from .transformer import KVCacheState, TransformerBlock

__all__ = [
    "MIXERS",
    "DeltaNetBlock",
    "DeltaNetState",
    "GLABlock",
    "GLAState",
    "KVCacheState",
    "Mamba2Block",
    "Mamba2State",
    "MixerBlock",
    "MixerStack",
    "MixerState",
    "RWKV7Block",
    "RWKV7State",
    "StackState",
    "TransformerBlock",
    "build_mixer",
    "build_mixer_stack",
    "detach_state",
    "mixer_class",
    "reset_state_rows",
    "state_nbytes",
    "state_to",
]
