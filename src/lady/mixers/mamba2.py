"""Mamba-2 block (``mamba_ssm.modules.mamba2.Mamba2`` ≡ FLA ``Mamba2``) plus a SwiGLU channel mix.

Pre-norm RMSNorm -> in_proj [z | x | B | C | dt] -> depthwise causal conv + SiLU on xBC -> SSD
(scalar-decay linear attention: q = C, k = B, v = Δ·x, g = Δ·A, scale 1) + D·x -> gated RMSNorm
(norm(y·silu(z))) -> out_proj -> residual; then RMSNorm -> SwiGLU -> residual (``mlp=False`` gives the
pure Mamba-2 block). Init: dt log-uniform in [1e-3, 1e-1] through an inverse-softplus bias,
A ~ U[1, 16], D = 1, out_proj rescaled by 1/√(residuals·n_layers).
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import MixerBlock
from .layers import GatedRMSNorm, ShortConv, SwiGLU, run_core
from .ops import chunk_simple_gla, simple_gla_step
from .state import MixerState


@dataclasses.dataclass
class Mamba2State(MixerState):
    """ssm (B, H, N, P) fp32 (the transpose of mamba's h); conv (B, W-1, d_inner + 2·G·N)."""

    ssm: torch.Tensor
    conv: torch.Tensor


class Mamba2Block(MixerBlock):
    """Mamba-2 block; n_heads SSM heads of size expand·d_model/n_heads. kwargs: d_state (128), expand
    (2), n_groups (1), conv_size (4), dt_min (1e-3), dt_max (1e-1), dt_init_floor (1e-4), norm_eps
    (1e-5), mlp (True)."""

    name = "mamba2"
    state_cls = Mamba2State

    def __init__(
        self,
        d_model,
        n_heads,
        *,
        layer_id=0,
        n_layers=1,
        d_state: int = 128,
        expand: int = 2,
        n_groups: int = 1,
        conv_size: int = 4,
        dt_min: float = 1e-3,
        dt_max: float = 1e-1,
        dt_init_floor: float = 1e-4,
        norm_eps: float = 1e-5,
        mlp: bool = True,
    ):
        super().__init__(d_model, n_heads, layer_id, n_layers)
        d_inner = self.d_inner = expand * d_model
        if d_inner % n_heads or n_heads % n_groups:
            raise ValueError(
                f"mamba2: d_inner={d_inner} must be a multiple of n_heads={n_heads}, and n_heads of "
                f"n_groups={n_groups}."
            )
        self.head_dim, self.d_state, self.n_groups, self.conv_size = (
            d_inner // n_heads,
            d_state,
            n_groups,
            conv_size,
        )
        self.conv_dim = d_inner + 2 * n_groups * d_state
        self.norm = nn.RMSNorm(d_model, eps=norm_eps)
        self.in_proj = nn.Linear(d_model, 2 * d_inner + 2 * n_groups * d_state + n_heads, bias=False)
        self.conv = ShortConv(self.conv_dim, conv_size, bias=True)
        # dt = softplus(dt_bias) at init lies log-uniformly in [dt_min, dt_max].
        dt = torch.exp(torch.rand(n_heads) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus
        self.A_log = nn.Parameter(torch.log(torch.empty(n_heads).uniform_(1, 16)))
        self.D = nn.Parameter(torch.ones(n_heads))
        for p in (self.dt_bias, self.A_log, self.D):
            p._no_weight_decay = True  # mamba_ssm's marker for the optimiser
        self.out_norm = GatedRMSNorm(d_inner, group=d_inner // n_groups, eps=norm_eps, norm_before_gate=False)
        self.out_proj = nn.Linear(d_inner, d_model, bias=False)
        self.mlp_norm = nn.RMSNorm(d_model, eps=norm_eps) if mlp else None
        self.mlp = SwiGLU(d_model) if mlp else None
        # mamba_ssm's prenorm-residual rescale of every output projection.
        n_res = 2 if mlp else 1
        with torch.no_grad():
            for lin in (self.out_proj, *([self.mlp.down] if mlp else [])):
                lin.weight /= math.sqrt(n_res * n_layers)

    def state_shapes(self, batch_size):
        B = batch_size
        return {
            "ssm": (B, self.n_heads, self.d_state, self.head_dim),
            "conv": (B, self.conv_size - 1, self.conv_dim),
        }

    def _forward(self, x, state, ctx):
        B, L, _ = x.shape
        H, P, N, G, Di = self.n_heads, self.head_dim, self.d_state, self.n_groups, self.d_inner
        zxbcdt = self.in_proj(self.norm(x))
        z, xBC, dt = torch.split(zxbcdt, [Di, self.conv_dim, H], dim=-1)
        xBC, conv_cache = self.conv(xBC, None if state is None else state.conv)
        xs, Bm, Cm = torch.split(xBC, [Di, G * N, G * N], dim=-1)
        xs = xs.unflatten(-1, (H, P))  # (B, L, H, P)
        # Head h reads group h // (H / G) (repeat_interleave, as mamba_ssm), as a broadcast view: the
        # op copies its inputs into the chunk layout anyway (a copy here only when 1 < G < H).
        Bm, Cm = (t.unflatten(-1, (G, 1, N)).expand(B, L, G, H // G, N).reshape(B, L, H, N) for t in (Bm, Cm))
        dt = F.softplus(dt + self.dt_bias)  # Δ, (B, L, H)
        g = dt * -torch.exp(self.A_log)  # log decay Δ·A, (B, L, H)
        v = xs * dt.unsqueeze(-1)  # (B, L, H, P)
        S = None if state is None else state.ssm
        y, S = run_core(
            simple_gla_step, chunk_simple_gla, S, Cm, Bm, v, g, v_dim=P, scale=1.0
        )  # (B, L, H, P)
        y, xs, z, x = self.kept_rows(ctx, y, xs, z, x)  # the FFN and the output side are per token
        y = torch.addcmul(y, xs, self.D.view(H, 1))  # + D·x
        x = x + self.out_proj(self.out_norm(y.reshape(B, y.shape[1], Di), z))
        if self.mlp is not None:
            x = x + self.mlp(self.mlp_norm(x))
        return x, Mamba2State(S, conv_cache)
