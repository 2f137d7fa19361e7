"""DeltaNet block (FLA ``DeltaNet`` layer inside a GLA-style model block).

Pre-norm RMSNorm -> q/k/v projections, short causal convs with SiLU, L2-normalised q and k,
β = σ(W_β x), delta rule, per-head RMSNorm, output projection -> residual -> RMSNorm -> SwiGLU ->
residual. Init: Linear N(0, 0.02), biases zero; convs PyTorch default.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn

from .base import MixerBlock
from .layers import ShortConv, SwiGLU, init_normal_, rms_norm, run_core, split_heads
from .ops import chunk_delta_rule, delta_rule_step
from .state import MixerState


@dataclasses.dataclass
class DeltaNetState(MixerState):
    """recurrent (B, H, K, V) fp32; conv_q/k/v (B, W-1, D) pre-conv caches."""

    recurrent: torch.Tensor
    conv_q: torch.Tensor
    conv_k: torch.Tensor
    conv_v: torch.Tensor


def _l2norm(x: torch.Tensor) -> torch.Tensor:
    # FLA's in-kernel form x/√(Σx² + 1e-6) rather than F.normalize's max(‖x‖, eps), written as the
    # fused RMS norm x/√(mean x² + 1e-6/K) divided by √K.
    K = x.shape[-1]
    return rms_norm(x, x.new_tensor(K**-0.5), 1e-6 / K)


class DeltaNetBlock(MixerBlock):
    """DeltaNet block; kwargs: conv_size (4), norm_eps (1e-5), allow_neg_eigval (False)."""

    name = "deltanet"
    state_cls = DeltaNetState

    def __init__(
        self,
        d_model,
        n_heads,
        *,
        layer_id=0,
        n_layers=1,
        conv_size: int = 4,
        norm_eps: float = 1e-5,
        allow_neg_eigval: bool = False,
    ):
        super().__init__(d_model, n_heads, layer_id, n_layers)
        D = d_model
        self.head_dim, self.conv_size, self.allow_neg_eigval = D // n_heads, conv_size, allow_neg_eigval
        self.attn_norm = nn.RMSNorm(D, eps=norm_eps)
        self.q_proj, self.k_proj, self.v_proj = (nn.Linear(D, D, bias=False) for _ in range(3))
        self.convs = nn.ModuleList(ShortConv(D, conv_size) for _ in range(3))
        self.b_proj = nn.Linear(D, n_heads, bias=False)
        self.o_norm = nn.RMSNorm(self.head_dim, eps=norm_eps)
        self.o_proj = nn.Linear(D, D, bias=False)
        self.mlp_norm = nn.RMSNorm(D, eps=norm_eps)
        self.mlp = SwiGLU(D)
        init_normal_(self)

    def state_shapes(self, batch_size):
        B, W, D, H, K = batch_size, self.conv_size - 1, self.d_model, self.n_heads, self.head_dim
        return {"recurrent": (B, H, K, K), "conv_q": (B, W, D), "conv_k": (B, W, D), "conv_v": (B, W, D)}

    def _forward(self, x, state, ctx):
        B, L, D = x.shape
        H = self.n_heads
        h = self.attn_norm(x)
        caches = (None, None, None) if state is None else (state.conv_q, state.conv_k, state.conv_v)
        (q, cq), (k, ck), (v, cv) = (
            conv(proj(h), c)
            for conv, proj, c in zip(self.convs, (self.q_proj, self.k_proj, self.v_proj), caches)
        )
        q, k, v = (split_heads(t, H) for t in (q, k, v))  # (B, L, H, K)
        q, k = _l2norm(q), _l2norm(k)
        beta = torch.sigmoid(self.b_proj(h))  # (B, L, H)
        if self.allow_neg_eigval:
            beta = beta * 2
        S = None if state is None else state.recurrent
        scale = self.head_dim**-0.5
        o, S = run_core(delta_rule_step, chunk_delta_rule, S, q, k, v, beta, v_dim=self.head_dim, scale=scale)
        o, x = self.kept_rows(ctx, o, x)  # the FFN and the output side are per token
        x = x + self.o_proj(self.o_norm(o).reshape(B, o.shape[1], D))
        x = x + self.mlp(self.mlp_norm(x))
        return x, DeltaNetState(S, cq, ck, cv)
