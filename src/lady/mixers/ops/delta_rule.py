"""Delta rule (DeltaNet): S_t = S_{t-1} + β_t k_t (v_t − S_{t-1}ᵀ k_t)ᵀ, o_t = S_tᵀ q_t·scale.

FLA conventions: q, k [B, T, H, K] (L2-normalised by the caller), v [B, T, H, V], beta [B, T, H],
states [B, H, K, V] float32, scale defaulting to K^-1/2. The chunked form uses the UT/WY transform.
"""

from __future__ import annotations

import torch

from ._chunking import causal_, scan_affine, solve_unit_lower, to_chunks
from ._common import check_qkv, step_loop, upcast, zero_state
from ._dispatch import fla_op

CHUNK = 64


def _check_beta(op: str, q: torch.Tensor, beta: torch.Tensor) -> None:
    if tuple(beta.shape) != tuple(q.shape[:3]):
        raise ValueError(f"{op}: beta must be [B, T, H] = {tuple(q.shape[:3])}; got {tuple(beta.shape)}.")


def delta_rule_step(
    state: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, beta: torch.Tensor, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token. q, k (B, H, K), v (B, H, V), beta (B, H), state (B, H, K, V) fp32 -> (o, state)."""
    k = upcast(k)
    pred = (k.unsqueeze(-2) @ state).squeeze(-2)  # Sᵀk, (B, H, V)
    u = upcast(beta).unsqueeze(-1) * (upcast(v) - pred)  # (B, H, V)
    state = state + k.unsqueeze(-1) * u.unsqueeze(-2)
    o = (upcast(q).unsqueeze(-2) * scale) @ state  # (B, H, 1, V)
    return o.squeeze(-2), state


def fused_recurrent_delta_rule(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    beta: torch.Tensor,
    scale: float | None = None,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Token-by-token loop of :func:`delta_rule_step`. Same layouts as :func:`chunk_delta_rule`."""
    check_qkv("fused_recurrent_delta_rule", q, k, v, initial_state)
    _check_beta("fused_recurrent_delta_rule", q, beta)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    S = zero_state(q, v, initial_state)
    o, S = step_loop(delta_rule_step, S, v, q, k, v, beta, out_dtype=q.dtype, scale=scale)
    return o, (S if output_final_state else None)


def chunk_delta_rule(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    beta: torch.Tensor,
    scale: float | None = None,
    initial_state: torch.Tensor | None = None,
    output_final_state: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Chunked delta rule (UT/WY form).

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V]; beta: [B, T, H]. initial_state: [B, H, K, V].
    Returns:
        o [B, T, H, V] (q's dtype) and the final state [B, H, K, V] float32 (or None).
    """
    check_qkv("chunk_delta_rule", q, k, v, initial_state)
    _check_beta("chunk_delta_rule", q, beta)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    fla = fla_op("fla.ops.delta_rule", "chunk_delta_rule", q, k, v, beta)
    if fla is not None:
        # FLA asserts bfloat16/float16 inputs for this kernel.
        lo = (t.to(torch.bfloat16) for t in (q, k, v, beta))
        h0 = None if initial_state is None else initial_state.float()
        o, ht = fla(*lo, scale=scale, initial_state=h0, output_final_state=output_final_state)
        return o.to(q.dtype), ht
    o, S = _chunk_delta_rule_torch(q, k, v, beta, scale, zero_state(q, v, initial_state))
    return o.to(q.dtype), (S if output_final_state else None)


def _chunk_delta_rule_torch(q, k, v, beta, scale, S, chunk=CHUNK):
    T = q.shape[1]
    q, k, v = (to_chunks(t, chunk) for t in (q, k, v))  # (N, B, H, C, ·)
    beta = to_chunks(beta, chunk).unsqueeze(-1)  # (N, B, H, C, 1)
    C, K = q.shape[-2], q.shape[-1]
    kb = k * beta  # (N, B, H, C, K)
    kT = k.transpose(-1, -2)  # (N, B, H, K, C)
    # (I + strict_tril(diag(β) K Kᵀ)) [W | U] = [βK | βV]: unit lower-triangular, solved in fp32.
    eye = torch.eye(C, dtype=q.dtype, device=q.device)
    w_u = solve_unit_lower(causal_(kb @ kT, strict=True) + eye, torch.cat([kb, v * beta], dim=-1))
    W, U = w_u[..., :K], w_u[..., K:]  # (N, B, H, C, K), (N, B, H, C, V)
    # Pseudo-values V_n = U_n − W_n S_n give S_{n+1} = S_n + K_nᵀ V_n = (I − K_nᵀ W_n) S_n + K_nᵀ U_n.
    k_wu = kT @ w_u  # (N, B, H, K, K + V)
    M = torch.eye(K, dtype=q.dtype, device=q.device) - k_wu[..., :K]
    A = causal_(q @ kT) * scale  # (N, B, H, C, C)
    # o_n = q S_n + A V_n = (q − A W) S_n + A U
    o, S = scan_affine(S, M, k_wu[..., K:], q * scale - A @ W, A @ U, T)  # o [B, T, H, V]
    return o, S
