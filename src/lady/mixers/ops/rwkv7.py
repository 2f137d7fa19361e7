"""RWKV-7 WKV as a generalized (diagonal-plus-low-rank) delta rule, FLA orientation.

S_t = (diag(e^{w_t}) + b_t a_tᵀ) S_{t-1} + k_t v_tᵀ,  o_t = S_tᵀ r_t·scale.
For RWKV-7: w = log decay (in (−0.6065, 0)), k = k̃ (the replacement key), a = −κ̂, b = κ̂⊙a_icl, scale 1.
Layouts: r, w, k, a, b [B, T, H, K], v [B, T, H, V], states [B, H, K, V] float32 (the transpose of
the official V×K state).
"""

from __future__ import annotations

import torch

from ._chunking import by_segments, factorizable, gated_scores, scan_affine, solve_unit_lower, to_chunks
from ._common import acc, check_qkv, step_loop, zero_state
from ._dispatch import fla_op

CHUNK = 32  # the factorized intra-chunk form stays exact to ~1e-6 here for any RWKV-7 decay


def rwkv7_step(
    state: torch.Tensor,
    r: torch.Tensor,
    w: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    scale: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token. r, w, k, a, b (B, H, K), v (B, H, V), state (B, H, K, V) fp32 -> (o (B, H, V), state).

    The rank-1 term reads the pre-decay state, as the official kernel does.
    """
    sa = (acc(a).unsqueeze(-2) @ state).squeeze(-2)  # aᵀS, (B, H, V)
    state = (
        state * acc(w).exp().unsqueeze(-1)
        + acc(b).unsqueeze(-1) * sa.unsqueeze(-2)
        + acc(k).unsqueeze(-1) * acc(v).unsqueeze(-2)
    )
    o = (acc(r).unsqueeze(-2) * scale) @ state  # (B, H, 1, V)
    return o.squeeze(-2), state


def fused_recurrent_rwkv7(
    r: torch.Tensor,
    w: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    scale: float = 1.0,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Token-by-token loop of :func:`rwkv7_step` (the definition). Same layouts as :func:`chunk_rwkv7`."""
    check_qkv("fused_recurrent_rwkv7", r, k, v, initial_state, w=w, a=a, b=b)
    S = zero_state(r, v, initial_state)
    o, S = step_loop(rwkv7_step, S, v, r, w, k, v, a, b, out_dtype=r.dtype, scale=scale)
    return o, (S if output_final_state else None)


def chunk_rwkv7(
    r: torch.Tensor,
    w: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    scale: float = 1.0,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Chunked RWKV-7 / DPLR delta rule.

    Args:
        r: receptance [B, T, H, K]; w: log decay [B, T, H, K]; k: key [B, T, H, K]; v: [B, T, H, V];
        a: read vector [B, T, H, K]; b: write vector [B, T, H, K]; scale: 1 for RWKV-7.
        initial_state: [B, H, K, V].
    Returns:
        o [B, T, H, V] (r's dtype) and the final state [B, H, K, V] float32 (or None).
    """
    check_qkv("chunk_rwkv7", r, k, v, initial_state, w=w, a=a, b=b)
    fla = fla_op("fla.ops.rwkv7", "chunk_rwkv7", r, w, k, v, a, b)
    if fla is not None:
        # FLA warns that float32 is unsupported on some GPUs; its kernels are tuned for bf16.
        lo = (t.to(torch.bfloat16) for t in (r, w, k, v, a, b))
        h0 = None if initial_state is None else initial_state.float()
        o, ht = fla(*lo, scale=scale, initial_state=h0, output_final_state=output_final_state)
        return o.to(r.dtype), ht
    o, S = by_segments(
        _chunk_rwkv7_torch, CHUNK, zero_state(r, v, initial_state), r, w, k, v, a, b, scale=scale
    )
    return o.to(r.dtype), (S if output_final_state else None)


def _chunk_rwkv7_torch(q, w, k, v, a, b, scale, S, chunk=CHUNK):
    T = q.shape[1]
    q, w, k, v, a, b = (to_chunks(t, chunk) for t in (q, w, k, v, a, b))  # (N, B, H, C, ·)
    C, K = q.shape[-2], q.shape[-1]
    G = w.cumsum(-2)  # inclusive chunk-local log decay, (N, B, H, C, K)
    G_ex = G - w  # exclusive: what the rank-1 read at step i sees
    G_end = G[..., -1:, :]  # (N, B, H, 1, K)
    ref = G[..., C // 2 : C // 2 + 1, :]  # mid-chunk row
    if factorizable(ref, G_end):  # always for RWKV-7 decays at chunk 32
        q_ref, a_ref = q * (torch.exp(G - ref) * scale), a * torch.exp(G_ex - ref)  # (N, B, H, C, K)
        to_ref = torch.exp(ref - G)
        kT, bT = (k * to_ref).transpose(-1, -2), (b * to_ref).transpose(-1, -2)  # (N, B, H, K, C)
        A_qk, A_qb = (q_ref @ kT).tril(), (q_ref @ bT).tril()  # (N, B, H, C, C)
        A_ak, A_ab = (a_ref @ kT).tril(-1), (a_ref @ bT).tril(-1)
        e_ref = torch.exp(ref)
        q_in, a_in = q_ref * e_ref, a_ref * e_ref  # q·e^{Γ}·scale and a·e^{Γ⁻}
    else:
        A_qk = gated_scores(q * scale, G, k, G, strict=False)
        A_qb = gated_scores(q * scale, G, b, G, strict=False)
        A_ak = gated_scores(a, G_ex, k, G, strict=True)
        A_ab = gated_scores(a, G_ex, b, G, strict=True)
        q_in, a_in = q * (torch.exp(G) * scale), a * torch.exp(G_ex)
    # Readouts u_i = a_iᵀ S_{i-1} solve (I − A_ab) u = (a⊙e^{Γ⁻}) S0 + A_ak V: u = W S0 + U.
    eye = torch.eye(C, dtype=q.dtype, device=q.device)
    WU = solve_unit_lower(eye - A_ab, torch.cat([a_in, A_ak @ v], dim=-1))
    W, U = WU[..., :K], WU[..., K:]  # (N, B, H, C, K), (N, B, H, C, V)
    # S_{n+1} = diag(e^{Γ_end}) S_n + K̃ᵀ V + B̃ᵀ (W S_n + U), with K̃, B̃ decayed to the chunk end:
    # an affine map M_n S_n + c_n computed for all chunks at once.
    to_end = torch.exp(G_end - G)  # (N, B, H, C, K), <= 1
    bWU = (b * to_end).transpose(-1, -2) @ WU  # (N, B, H, K, K + V)
    M = bWU[..., :K] + torch.diag_embed(torch.exp(G_end).squeeze(-2))  # (N, B, H, K, K)
    c = bWU[..., K:] + (k * to_end).transpose(-1, -2) @ v  # (N, B, H, K, V)
    # o_n = q_in S_n + A_qk V + A_qb (W S_n + U)
    o, S = scan_affine(S, M, c, q_in + A_qb @ W, A_qk @ v + A_qb @ U, T)  # o [B, T, H, V]
    return o, S
