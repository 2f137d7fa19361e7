"""Core recurrences with FLA's names, argument order and layouts ([B, T, H, K], log decays,
[B, H, K, V] float32 states). Each family has a chunked form (``chunk_*``; FLA Triton kernel on CUDA
when available, a pure-PyTorch twin otherwise), a one-token ``*_step`` and a ``fused_recurrent_*``
token loop that defines it.
"""

from ._dispatch import KERNEL_MODES, kernel_mode, kernel_path
from .delta_rule import chunk_delta_rule, delta_rule_step, fused_recurrent_delta_rule
from .gla import chunk_gla, fused_recurrent_gla, gla_step
from .rwkv7 import chunk_rwkv7, fused_recurrent_rwkv7, rwkv7_step
from .simple_gla import chunk_simple_gla, fused_recurrent_simple_gla, simple_gla_step

__all__ = [
    "KERNEL_MODES",
    "chunk_delta_rule",
    "chunk_gla",
    "chunk_rwkv7",
    "chunk_simple_gla",
    "delta_rule_step",
    "fused_recurrent_delta_rule",
    "fused_recurrent_gla",
    "fused_recurrent_rwkv7",
    "fused_recurrent_simple_gla",
    "gla_step",
    "kernel_mode",
    "kernel_path",
    "rwkv7_step",
    "simple_gla_step",
]
