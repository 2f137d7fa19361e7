"""Scalar-decay linear attention (Mamba-2 SSD): S_t = e^{g_t} S_{t-1} + k_t v_tᵀ, o_t = S_tᵀ q_t·scale.

FLA conventions: q, k [B, T, H, K], v [B, T, H, V], g a natural-log decay [B, T, H] (<= 0), states
[B, H, K, V] float32, scale defaulting to K^-1/2 (Mamba-2 uses scale=1).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._chunking import causal_, causal_mask, factorizable, scan_decay, to_chunks
from ._common import check_qkv, step_loop, upcast, zero_state
from ._dispatch import fla_op

CHUNK = 64


def _check_g(op: str, q: torch.Tensor, g: torch.Tensor) -> None:
    if tuple(g.shape) != tuple(q.shape[:3]):
        raise ValueError(f"{op}: g must be [B, T, H] = {tuple(q.shape[:3])}; got {tuple(g.shape)}.")


def simple_gla_step(
    state: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, g: torch.Tensor, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token. q, k (B, H, K), v (B, H, V), g (B, H), state (B, H, K, V) fp32 -> (o (B, H, V), state)."""
    state = state * upcast(g).exp()[..., None, None] + upcast(k).unsqueeze(-1) * upcast(v).unsqueeze(-2)
    o = (upcast(q).unsqueeze(-2) * scale) @ state  # (B, H, 1, V)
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
    o, S = _chunk_simple_gla_torch(q, k, v, g, scale, zero_state(q, v, initial_state))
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
    if q.shape[2] > 1 and q.stride(2) == 0 and k.stride(2) == 0:
        # Heads that share q and k (Mamba-2 with one group passes them as a broadcast view).
        return _chunk_shared_qk(q[:, :, 0], k[:, :, 0], v, g, scale, S, chunk)
    T = q.shape[1]
    q, k, v, g = (to_chunks(t, chunk) for t in (q, k, v, g))  # (N, B, H, C, ·); g (N, B, H, C)
    C = q.shape[-2]
    G = g.cumsum(-1)  # chunk-local, (N, B, H, C)
    G_end = G[..., -1:]  # (N, B, H, 1)
    ref = G[..., C // 2 : C // 2 + 1]  # mid-chunk row
    if factorizable(ref, G_end):  # e^{Γ_i − Γ_j} = e^{Γ_i − ref}·e^{ref − Γ_j}, folded into q and k
        q_ref = q * (torch.exp(G - ref) * scale).unsqueeze(-1)  # (N, B, H, C, K)
        A = causal_(q_ref @ (k * torch.exp(ref - G).unsqueeze(-1)).transpose(-1, -2))  # (N, B, H, C, C)
        q_in = q_ref * torch.exp(ref).unsqueeze(-1)  # q·e^{Γ}·scale: what reads the entering state
    else:
        A = (q @ k.transpose(-1, -2)) * (torch.exp(segsum(g)) * scale)  # 0 above the diagonal
        q_in = q * (torch.exp(G) * scale).unsqueeze(-1)
    kT = (k * torch.exp(G_end - G).unsqueeze(-1)).transpose(-1, -2)  # keys decayed to the chunk end
    o, S = scan_decay(S, torch.exp(G_end).unsqueeze(-1), kT, v, q_in, A, T)  # o [B, T, H, V]
    return o, S


def _chunk_shared_qk(q, k, v, g, scale, S, chunk):
    """The chunked form for heads that share q and k (B, T, K); v [B, T, H, V], g [B, T, H].

    Everything stays in the inputs' own time-major layout, with the heads side by side: the shared q kᵀ
    is one matmul per chunk (the decays scale it per head), the chunk updates Kᵀ (V⊙decay) and the
    readouts q S are single matmuls over all heads' values (K × H·V states), and the output comes out
    time-major, so nothing is copied into or out of a chunk layout.
    """
    B, T, H, V = v.shape
    K = q.shape[-1]
    pad = (-T) % chunk
    if pad:
        q, k = (F.pad(t, (0, 0, 0, pad)) for t in (q, k))
        v, g = F.pad(v, (0, 0, 0, 0, 0, pad)), F.pad(g, (0, 0, 0, pad))
    C, N = chunk, (T + pad) // chunk
    qc, kc = upcast(q).reshape(B * N, C, K), upcast(k).reshape(B * N, C, K)
    vc = upcast(v).reshape(B * N, C, H, V)
    gc = upcast(g).reshape(B * N, C, H).mT.contiguous()  # (BN, H, C): per-head rows keep A contiguous
    G = gc.cumsum(-1)  # chunk-local, (BN, H, C)
    G_end = G[..., -1:]  # (BN, H, 1)
    ref = G[..., C // 2 : C // 2 + 1]  # mid-chunk row
    QK = (qc @ kc.mT).unsqueeze(1)  # (BN, 1, C, C), shared by the heads
    if factorizable(ref, G_end):  # e^{Γ_i − Γ_j} = e^{Γ_i − ref}·e^{ref − Γ_j}
        e_q = torch.exp(G - ref) * scale  # (BN, H, C)
        A = causal_(QK * (e_q.unsqueeze(-1) * torch.exp(ref - G).unsqueeze(-2)))  # (BN, H, C, C)
        e_in = e_q * torch.exp(ref)  # e^{Γ}·scale: how each row reads the entering state
    else:
        A = QK * (torch.exp(segsum(gc)) * scale)  # (BN, H, C, C), 0 above the diagonal
        e_in = torch.exp(G) * scale
    intra = torch.stack([A[:, h] @ vc[:, :, h] for h in range(H)], dim=2)  # (BN, C, H, V)
    e_end = torch.exp(G_end - G).mT.unsqueeze(-1)  # (BN, C, H, 1), <= 1
    v_end = (vc * e_end).view(B * N, C, H * V)  # values decayed to the chunk end
    KV = (kc.mT @ v_end).view(B, N, K, H * V)  # each chunk's state update, all heads at once
    decay = torch.exp(G_end).view(B, N, 1, H, 1).expand(B, N, 1, H, V).reshape(B, N, 1, H * V)
    S0 = S.transpose(1, 2).reshape(B, K, H * V)  # (B, K, H·V): the heads' states side by side
    Ss, S = _decay_scan(S0, decay, KV)  # every chunk's entering state (B, N, K, H·V)
    readout = (qc @ Ss.view(B * N, K, H * V)).view(B * N, C, H, V)
    o = torch.addcmul(intra, readout, e_in.mT.unsqueeze(-1))  # (BN, C, H, V), time-major
    return o.view(B, N * C, H, V)[:, :T], S.view(B, K, H, V).transpose(1, 2).contiguous()


def _decay_scan(S0: torch.Tensor, d: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """S_{n+1} = d_n ⊙ S_n + c_n along dim 1 of (B, N, K, W) tensors (d (B, N, 1, W)).

    Returns every entering state (B, N, K, W), laid out for one batched readout, and the final state.
    """
    states, S = [], S0
    for n in range(c.shape[1]):
        states.append(S)
        S = torch.addcmul(c[:, n], S, d[:, n])
    return torch.stack(states, dim=1), S
