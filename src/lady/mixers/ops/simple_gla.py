"""Scalar-decay linear attention (Mamba-2 SSD): S_t = e^{g_t} S_{t-1} + k_t v_tᵀ, o_t = S_tᵀ q_t·scale.

FLA conventions: q, k [B, T, H, K], v [B, T, H, V], g a natural-log decay [B, T, H] (<= 0), states
[B, H, K, V] float32, scale defaulting to K^-1/2 (Mamba-2 uses scale=1).
"""

from __future__ import annotations

import torch

from ._chunking import by_segments, causal_, causal_mask, factorizable, scan_decay, to_chunks
from ._common import acc, check_qkv, step_loop, zero_state
from ._dispatch import fla_op

CHUNK = 64


def _check_g(op: str, q: torch.Tensor, g: torch.Tensor) -> None:
    if tuple(g.shape) != tuple(q.shape[:3]):
        raise ValueError(f"{op}: g must be [B, T, H] = {tuple(q.shape[:3])}; got {tuple(g.shape)}.")


def simple_gla_step(
    state: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, g: torch.Tensor, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token. q, k (B, H, K), v (B, H, V), g (B, H), state (B, H, K, V) fp32 -> (o (B, H, V), state)."""
    state = state * acc(g).exp()[..., None, None] + acc(k).unsqueeze(-1) * acc(v).unsqueeze(-2)
    o = (acc(q).unsqueeze(-2) * scale) @ state  # (B, H, 1, V)
    return o.squeeze(-2), state


def fused_recurrent_simple_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    scale: float | None = None,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Token-by-token loop of :func:`simple_gla_step`. Same layouts as :func:`chunk_simple_gla`."""
    check_qkv("fused_recurrent_simple_gla", q, k, v, initial_state)
    _check_g("fused_recurrent_simple_gla", q, g)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    S = zero_state(q, v, initial_state)
    o, S = step_loop(simple_gla_step, S, v, q, k, v, g, out_dtype=q.dtype, scale=scale)
    return o, (S if output_final_state else None)


def chunk_simple_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    scale: float | None = None,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Chunked scalar-decay linear attention.

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V]; g: log decay [B, T, H].
        scale: query scale, default K^-1/2. initial_state: [B, H, K, V].
    Returns:
        o [B, T, H, V] (q's dtype) and the final state [B, H, K, V] float32 (or None).
    """
    check_qkv("chunk_simple_gla", q, k, v, initial_state)
    _check_g("chunk_simple_gla", q, g)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    fla = fla_op("fla.ops.simple_gla", "chunk_simple_gla", q, k, v, g)
    if fla is not None:
        h0 = None if initial_state is None else initial_state.float()
        o, ht = fla(q, k, v, g=g, scale=scale, initial_state=h0, output_final_state=output_final_state)
        return o.to(q.dtype), ht
    o, S = by_segments(
        _chunk_simple_gla_torch, CHUNK, zero_state(q, v, initial_state), q, k, v, g, scale=scale
    )
    return o.to(q.dtype), (S if output_final_state else None)


def segsum(g: torch.Tensor) -> torch.Tensor:
    """(..., C) log decays -> (..., C, C) with [i, j] = Σ_{j<s<=i} g_s on j <= i and -inf above.

    Summed directly over (j, i] rather than as Γ_i − Γ_j, which cancels badly when Γ is large.
    """
    C = g.shape[-1]
    x = g.unsqueeze(-1).expand(*g.shape, C).tril(-1)  # (..., s, j) = g_s where s > j
    x = x.cumsum(dim=-2)  # (..., i, j) = Σ_{j<s<=i} g_s
    return x.masked_fill(~causal_mask(C, False, g.device), float("-inf"))


def _chunk_simple_gla_torch(q, k, v, g, scale, S, chunk=CHUNK):
    T, H = q.shape[1], q.shape[2]
    # Heads that share q and k (Mamba-2 with one group passes them as a broadcast view) share the score
    # matmul too: only the decays differ per head, and they scale the shared q kᵀ row- and column-wise.
    shared = H > 1 and q.stride(2) == 0 and k.stride(2) == 0
    if shared:
        q, k = q[:, :, :1], k[:, :, :1]
    q, k, v, g = (to_chunks(t, chunk) for t in (q, k, v, g))  # (N, B, H, C, ·) (H = 1 for shared q, k)
    C = v.shape[-2]
    G = g.cumsum(-1)  # chunk-local, (N, B, H, C)
    G_end = G[..., -1:]  # (N, B, H, 1)
    ref = G[..., C // 2 : C // 2 + 1]  # mid-chunk row
    if factorizable(ref, G_end):  # e^{Γ_i − Γ_j} = e^{Γ_i − ref}·e^{ref − Γ_j}, folded into q and k
        e_q = torch.exp(G - ref) * scale
        if shared:
            decay = e_q.unsqueeze(-1) * torch.exp(ref - G).unsqueeze(-2)  # (N, B, H, C, C)
            A = causal_((q @ k.transpose(-1, -2)) * decay)
            q_in = q * (e_q * torch.exp(ref)).unsqueeze(-1)
        else:
            q_ref = q * e_q.unsqueeze(-1)  # (N, B, H, C, K)
            A = causal_(q_ref @ (k * torch.exp(ref - G).unsqueeze(-1)).transpose(-1, -2))  # (N, B, H, C, C)
            q_in = q_ref * torch.exp(ref).unsqueeze(-1)  # q·e^{Γ}·scale: what reads the entering state
    else:
        A = (q @ k.transpose(-1, -2)) * (torch.exp(segsum(g)) * scale)  # 0 above the diagonal
        q_in = q * (torch.exp(G) * scale).unsqueeze(-1)
    kT = (k * torch.exp(G_end - G).unsqueeze(-1)).transpose(-1, -2)  # keys decayed to the chunk end
    o, S = scan_decay(S, torch.exp(G_end).unsqueeze(-1), kT, v, q_in, A, T)  # o [B, T, H, V]
    return o, S
