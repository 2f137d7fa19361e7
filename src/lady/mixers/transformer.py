"""Causal softmax attention block (the baseline): RMSNorm -> MHA with RoPE -> residual -> RMSNorm ->
SwiGLU -> residual. Its state is a KV cache that grows with the history (the deliberate exception to
Contract 1's constant-size state), with a per-row validity mask and position offset so that batch
rows can be reset independently.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import MixerBlock
from .layers import SwiGLU, init_normal_
from .state import MixerState


@dataclasses.dataclass
class KVCacheState(MixerState):
    """k, v (B, H, T_cache, Dh); valid (B, T_cache) bool; pos (B,) long: tokens seen since the row's start."""

    k: torch.Tensor
    v: torch.Tensor
    valid: torch.Tensor
    pos: torch.Tensor


def rope(x: torch.Tensor, pos: torch.Tensor, theta: float = 10000.0) -> torch.Tensor:
    """Rotary embedding (half-split). x (B, H, L, Dh), pos (B, L) -> (B, H, L, Dh)."""
    half = x.shape[-1] // 2
    freqs = theta ** (-torch.arange(half, dtype=torch.float32, device=x.device) / half)  # (Dh/2,)
    ang = pos.to(torch.float32).unsqueeze(-1) * freqs  # (B, L, Dh/2)
    cos, sin = ang.cos().unsqueeze(1).to(x.dtype), ang.sin().unsqueeze(1).to(x.dtype)  # (B, 1, L, Dh/2)
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


class TransformerBlock(MixerBlock):
    """Causal softmax MHA block; kwargs: rope_theta (1e4), norm_eps (1e-5)."""

    name = "transformer"
    state_cls = KVCacheState

    def __init__(self, d_model, n_heads, *, layer_id=0, n_layers=1, rope_theta: float = 1e4, norm_eps=1e-5):
        super().__init__(d_model, n_heads, layer_id, n_layers)
        self.head_dim, self.rope_theta = d_model // n_heads, rope_theta
        if self.head_dim % 2:
            raise ValueError(f"transformer: head dim {self.head_dim} must be even for RoPE; change n_heads.")
        self.attn_norm = nn.RMSNorm(d_model, eps=norm_eps)
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.o_proj = nn.Linear(d_model, d_model, bias=False)
        self.mlp_norm = nn.RMSNorm(d_model, eps=norm_eps)
        self.mlp = SwiGLU(d_model)
        init_normal_(self)

    def state_shapes(self, batch_size):
        B, H, Dh = batch_size, self.n_heads, self.head_dim
        return {"k": (B, H, None, Dh), "v": (B, H, None, Dh), "valid": (B, None), "pos": (B,)}

    def _forward(self, x, state, ctx):
        B, L, D = x.shape
        H, Dh = self.n_heads, self.head_dim
        q, k, v = self.qkv(self.attn_norm(x)).view(B, L, 3, H, Dh).permute(2, 0, 3, 1, 4)  # (B, H, L, Dh)
        if state is None:
            state = KVCacheState(
                k=x.new_zeros(B, H, 0, Dh),
                v=x.new_zeros(B, H, 0, Dh),
                valid=torch.zeros(B, 0, dtype=torch.bool, device=x.device),
                pos=torch.zeros(B, dtype=torch.long, device=x.device),
            )
        elif state.valid.shape[1] != state.k.shape[2]:
            raise ValueError("transformer block: KV cache and its validity mask disagree in length.")
        pos = state.pos.unsqueeze(1) + torch.arange(L, device=x.device)  # (B, L)
        q, k = rope(q, pos, self.rope_theta), rope(k, pos, self.rope_theta)
        k_all = torch.cat([state.k.to(k.dtype), k], dim=2)  # (B, H, Tc+L, Dh)
        v_all = torch.cat([state.v.to(v.dtype), v], dim=2)
        causal = torch.ones(L, L, dtype=torch.bool, device=x.device).tril()  # (L, L)
        allowed = torch.cat([state.valid.unsqueeze(1).expand(B, L, -1), causal.expand(B, L, L)], dim=2)
        o = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=allowed.unsqueeze(1))  # (B, H, L, Dh)
        x = x + self.o_proj(o.transpose(1, 2).reshape(B, L, D))
        x = x + self.mlp(self.mlp_norm(x))
        valid = torch.cat([state.valid, torch.ones(B, L, dtype=torch.bool, device=x.device)], dim=1)
        return x, KVCacheState(k_all, v_all, valid, state.pos + L)
