"""Gated Linear Attention block (FLA ``GatedLinearAttention`` inside a GLA model block).

Pre-norm RMSNorm -> GLA (low-rank forget gate, per-head gated RMSNorm output) -> residual ->
RMSNorm -> SwiGLU -> residual. Init: every Linear N(0, 0.02), biases zero (log α ≈ −0.043 at start).
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import MixerBlock
from .layers import GatedRMSNorm, ShortConv, SwiGLU, init_normal_, run_core, split_heads
from .ops import chunk_gla, gla_step
from .state import MixerState


@dataclasses.dataclass
class GLAState(MixerState):
    """recurrent (B, H, K, V) fp32; conv_q/k/v (B, W-1, D·) pre-conv caches, (B, 0, ·) without short conv."""

    recurrent: torch.Tensor
    conv_q: torch.Tensor
    conv_k: torch.Tensor
    conv_v: torch.Tensor


class GLABlock(MixerBlock):
    """GLA block; kwargs: expand_k (0.5), expand_v (1.0), gate_low_rank_dim (16),
    gate_logit_normalizer (16), use_short_conv (False), conv_size (4), norm_eps (1e-5)."""

    name = "gla"
    state_cls = GLAState

    def __init__(
        self,
        d_model,
        n_heads,
        *,
        layer_id=0,
        n_layers=1,
        expand_k: float = 0.5,
        expand_v: float = 1.0,
        gate_low_rank_dim: int = 16,
        gate_logit_normalizer: float = 16.0,
        use_short_conv: bool = False,
        conv_size: int = 4,
        norm_eps: float = 1e-5,
    ):
        super().__init__(d_model, n_heads, layer_id, n_layers)
        self.key_dim, self.value_dim = int(d_model * expand_k), int(d_model * expand_v)
        if self.key_dim % n_heads or self.value_dim % n_heads:
            raise ValueError(
                f"gla: key dim {self.key_dim} and value dim {self.value_dim} must be multiples of "
                f"n_heads={n_heads}; change expand_k / expand_v."
            )
        self.head_k, self.head_v = self.key_dim // n_heads, self.value_dim // n_heads
        self.gate_logit_normalizer = gate_logit_normalizer
        self.conv_size = conv_size if use_short_conv else 1
        self.attn_norm = nn.RMSNorm(d_model, eps=norm_eps)
        self.q_proj = nn.Linear(d_model, self.key_dim, bias=False)
        self.k_proj = nn.Linear(d_model, self.key_dim, bias=False)
        self.v_proj = nn.Linear(d_model, self.value_dim, bias=False)
        self.convs = (
            nn.ModuleList(ShortConv(d, conv_size) for d in (self.key_dim, self.key_dim, self.value_dim))
            if use_short_conv
            else None
        )
        self.gk_proj = nn.Sequential(
            nn.Linear(d_model, gate_low_rank_dim, bias=False), nn.Linear(gate_low_rank_dim, self.key_dim)
        )
        self.g_proj = nn.Linear(d_model, self.value_dim, bias=False)
        self.g_norm = GatedRMSNorm(self.head_v, eps=norm_eps, norm_before_gate=True)
        self.o_proj = nn.Linear(self.value_dim, d_model, bias=False)
        self.mlp_norm = nn.RMSNorm(d_model, eps=norm_eps)
        self.mlp = SwiGLU(d_model)
        init_normal_(self)

    def state_shapes(self, batch_size):
        B, W = batch_size, self.conv_size - 1
        return {
            "recurrent": (B, self.n_heads, self.head_k, self.head_v),
            "conv_q": (B, W, self.key_dim),
            "conv_k": (B, W, self.key_dim),
            "conv_v": (B, W, self.value_dim),
        }

    def _forward(self, x, state, ctx):
        B, L, _ = x.shape
        h = self.attn_norm(x)
        q, k, v = self.q_proj(h), self.k_proj(h), self.v_proj(h)
        caches = (None, None, None) if state is None else (state.conv_q, state.conv_k, state.conv_v)
        if self.convs is not None:
            (q, cq), (k, ck), (v, cv) = (conv(t, c) for conv, t, c in zip(self.convs, (q, k, v), caches))
        else:
            cq, ck, cv = (x.new_zeros(B, 0, d) for d in (self.key_dim, self.key_dim, self.value_dim))
        gk = F.logsigmoid(self.gk_proj(h)) / self.gate_logit_normalizer  # log α, (B, L, Dk)
        H = self.n_heads
        q, k, v, gk = (split_heads(t, H) for t in (q, k, v, gk))  # (B, L, H, ·)
        S = None if state is None else state.recurrent
        scale = self.head_k**-0.5
        o, S = run_core(gla_step, chunk_gla, S, q, k, v, gk, v_dim=self.head_v, scale=scale)  # (B, L, H, Dv)
        o, h, x = self.kept_rows(ctx, o, h, x)  # the FFN and the output side are per token
        o = self.g_norm(o, split_heads(self.g_proj(h), H)).reshape(B, o.shape[1], self.value_dim)
        x = x + self.o_proj(o)
        x = x + self.mlp(self.mlp_norm(x))
        return x, GLAState(S, cq, ck, cv)
