"""Gated linear attention (per-channel decay): S_t = diag(e^{g_t}) S_{t-1} + k_t v_tᵀ, o_t = S_tᵀ q_t·scale.

FLA conventions: q, k, g [B, T, H, K], v [B, T, H, V], g a natural-log decay (<= 0), states
[B, H, K, V] float32, scale defaulting to K^-1/2.
"""

from __future__ import annotations

import torch

from ._chunking import causal_, factorizable, gated_scores, scan_decay, to_chunks
from ._common import check_qkv, step_loop, upcast, zero_state
from ._dispatch import fla_op

CHUNK = 64


def gla_step(
    state: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, g: torch.Tensor, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token. q, k, g (B, H, K), v (B, H, V), state (B, H, K, V) fp32 -> (o (B, H, V) fp32, state)."""
    state = state * upcast(g).exp().unsqueeze(-1) + upcast(k).unsqueeze(-1) * upcast(v).unsqueeze(-2)
    o = (upcast(q).unsqueeze(-2) * scale) @ state  # (B, H, 1, V)
    return o.squeeze(-2), state


def fused_recurrent_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    gk: torch.Tensor,
    scale: float | None = None,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Token-by-token loop of :func:`gla_step` (the definition). Same layouts as :func:`chunk_gla`."""
    check_qkv("fused_recurrent_gla", q, k, v, initial_state, g=gk)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    S = zero_state(q, v, initial_state)
    o, S = step_loop(gla_step, S, v, q, k, v, gk, out_dtype=q.dtype, scale=scale)
    return o, (S if output_final_state else None)


def chunk_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    scale: float | None = None,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Chunked GLA.

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V]; g: log decay [B, T, H, K].
        scale: query scale, default K^-1/2. initial_state: [B, H, K, V].
    Returns:
        o [B, T, H, V] (q's dtype) and the final state [B, H, K, V] float32 (or None).
    """
    check_qkv("chunk_gla", q, k, v, initial_state, g=g)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    fla = fla_op("fla.ops.gla", "chunk_gla", q, k, v, g)
    if fla is not None:
        h0 = None if initial_state is None else initial_state.float()
        o, ht = fla(q, k, v, g, scale=scale, initial_state=h0, output_final_state=output_final_state)
        return o.to(q.dtype), ht
    o, S = _chunk_gla_torch(q, k, v, g, scale, zero_state(q, v, initial_state))
    return o.to(q.dtype), (S if output_final_state else None)


def _chunk_gla_torch(q, k, v, g, scale, S, chunk=CHUNK):
    T = q.shape[1]
    q, k, v, g = (to_chunks(t, chunk) for t in (q, k, v, g))  # (N, B, H, C, ·)
    C = q.shape[-2]
    G = g.cumsum(-2)  # chunk-local inclusive cumsum, (N, B, H, C, K)
    G_end = G[..., -1:, :]  # (N, B, H, 1, K)
    ref = G[..., C // 2 : C // 2 + 1, :]  # mid-chunk row
    if factorizable(ref, G_end):
        q_ref = q * (torch.exp(G - ref) * scale)  # (N, B, H, C, K)
        A = causal_(q_ref @ (k * torch.exp(ref - G)).transpose(-1, -2))  # (N, B, H, C, C)
        q_in = q_ref * torch.exp(ref)  # q·e^{Γ}·scale: what reads the entering state
    else:
        A = gated_scores(q * scale, G, k, G, strict=False)
        q_in = q * (torch.exp(G) * scale)
    kT = (k * torch.exp(G_end - G)).transpose(-1, -2)  # keys decayed to the chunk end, (N, B, H, K, C)
    o, S = scan_decay(S, torch.exp(G_end).transpose(-1, -2), kT, v, q_in, A, T)  # o [B, T, H, V]
    return o, S
