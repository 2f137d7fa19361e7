"""Argument checks shared by the op families."""

from __future__ import annotations

import torch


def check_qkv(
    op: str,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    initial_state: torch.Tensor | None,
    **same_as_q: torch.Tensor,
) -> None:
    """Check FLA layouts: q, k and ``same_as_q`` [B, T, H, K], v [B, T, H, V], state [B, H, K, V]."""
    if q.dim() != 4:
        raise ValueError(f"{op}: q must be [B, T, H, K] (4-D); got shape {tuple(q.shape)}.")
    B, T, H, K = q.shape
    for name, t in {"k": k, **same_as_q}.items():
        if tuple(t.shape) != (B, T, H, K):
            raise ValueError(f"{op}: {name} must have q's shape {(B, T, H, K)}; got {tuple(t.shape)}.")
    if v.dim() != 4 or tuple(v.shape[:3]) != (B, T, H):
        raise ValueError(f"{op}: v must be [B, T, H, V] = [{B}, {T}, {H}, V]; got {tuple(v.shape)}.")
    if initial_state is not None and tuple(initial_state.shape) != (B, H, K, v.shape[-1]):
        raise ValueError(
            f"{op}: initial_state must be [B, H, K, V] = {(B, H, K, v.shape[-1])}; "
            f"got {tuple(initial_state.shape)}."
        )


def zero_state(q: torch.Tensor, v: torch.Tensor, initial_state: torch.Tensor | None) -> torch.Tensor:
    """The float32 [B, H, K, V] state to start from."""
    if initial_state is not None:
        return upcast(initial_state)
    B, _, H, K = q.shape
    return q.new_zeros(B, H, K, v.shape[-1], dtype=torch.promote_types(q.dtype, torch.float32))


def upcast(t: torch.Tensor) -> torch.Tensor:
    """t in accumulation precision: half types as float32, float32 and float64 kept (for gradcheck)."""
    return t if t.dtype in (torch.float32, torch.float64) else t.float()


def step_loop(step, state: torch.Tensor, v: torch.Tensor, *per_token: torch.Tensor, out_dtype, scale: float):
    """Run a one-token ``step(state, *token_args, scale) -> (o, state)`` over the time axis.

    per_token: [B, T, ...] tensors sliced at each t and passed in order; v only shapes the empty-T output.
    Returns (o [B, T, H, V] in out_dtype, final state). This is the definition every chunked form matches.
    """
    outs = []
    for t in range(v.shape[1]):
        o, state = step(state, *(x[:, t] for x in per_token), scale)
        outs.append(o)
    o = torch.stack(outs, dim=1) if outs else v.new_zeros(v.shape, dtype=torch.float32)
    return o.to(out_dtype), state
