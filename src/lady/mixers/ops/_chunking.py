"""Shared pieces of the chunked forms: padding to whole chunks and stable intra-chunk gated scores."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._common import acc

# Largest |Γ_i − Γ_ref| for which the factorized (matmul) form is used: e^{2·30} stays far below the
# float32 limit (e^88), so neither factor nor any masked product overflows.
_FACTOR_SPREAD = 30.0
_SUB_CHUNK = 16


def pad_time(x: torch.Tensor, chunk: int) -> torch.Tensor:
    """Zero-pad dim 1 (time) of a [B, T, ...] tensor up to a multiple of ``chunk``."""
    pad = (-x.shape[1]) % chunk
    if pad == 0:
        return x
    widths = [0, 0] * (x.dim() - 2) + [0, pad]
    return F.pad(x, widths)


def to_chunks(x: torch.Tensor, chunk: int) -> torch.Tensor:
    """[B, T, H, ...] (T a multiple of chunk) -> [B, H, N, C, ...] in float32."""
    B, T, H = x.shape[:3]
    x = acc(x).reshape(B, T // chunk, chunk, H, *x.shape[3:])
    return x.transpose(2, 3).transpose(1, 2)  # (B, H, N, C, ...)


def from_chunks(x: torch.Tensor, T: int) -> torch.Tensor:
    """[B, H, N, C, V] -> [B, T, H, V] (dropping the padding)."""
    B, H, N, C, V = x.shape
    return x.permute(0, 2, 3, 1, 4).reshape(B, N * C, H, V)[:, :T]


def causal_mask(C: int, strict: bool, device: torch.device) -> torch.Tensor:
    """(C, C) bool, True where j <= i (or j < i if strict)."""
    return torch.tril(torch.ones(C, C, dtype=torch.bool, device=device), diagonal=-1 if strict else 0)


def gated_scores(
    x: torch.Tensor, gx: torch.Tensor, y: torch.Tensor, gy: torch.Tensor, strict: bool
) -> torch.Tensor:
    """A[i, j] = Σ_d x_id y_jd exp(gx_id − gy_jd) on j <= i (j < i if strict), zero elsewhere.

    x, gx, y, gy: (..., C, K); gx and gy are chunk-local cumulative log decays (so gx_i <= gy_j for
    every kept pair). Returns (..., C, C) float32.

    When the log decays inside every chunk stay within ±30 of the mid-chunk row (always true for RWKV-7,
    whose per-step log decay is > −0.61), the product is factorized around that row into one matmul.
    Otherwise sub-chunks of 16 are used: off-diagonal blocks factorize around the row before the query
    sub-chunk (both factors <= 1), diagonal blocks are evaluated pairwise.
    """
    C = x.shape[-2]
    mask = causal_mask(C, strict, x.device)
    ref = gy[..., C // 2 : C // 2 + 1, :]  # (..., 1, K)
    spread = torch.maximum((gx - ref).abs().amax(), (gy - ref).abs().amax())
    if bool(spread < _FACTOR_SPREAD):
        A = (x * torch.exp(gx - ref)) @ (y * torch.exp(ref - gy)).transpose(-1, -2)  # (..., C, C)
        return A.masked_fill(~mask, 0.0)
    if C <= _SUB_CHUNK:
        return _pairwise(x, gx, y, gy, mask)
    return _sub_chunked(x, gx, y, gy, strict)


def _pairwise(x, gx, y, gy, mask):
    # (..., C, C, K); masked exponents set to -inf before the exp so nothing overflows.
    e = (gx.unsqueeze(-2) - gy.unsqueeze(-3)).masked_fill(~mask.unsqueeze(-1), float("-inf")).exp()
    return torch.einsum("...id,...jd,...ijd->...ij", x, y, e)


def _sub_chunked(x, gx, y, gy, strict):
    C, c = x.shape[-2], _SUB_CHUNK
    assert C % c == 0, f"chunk size {C} must be a multiple of the sub-chunk {c}"
    n = C // c
    lead = x.shape[:-2]
    xs, gxs = x.unflatten(-2, (n, c)), gx.unflatten(-2, (n, c))  # (..., n, c, K)
    # Reference for query sub-chunk I: gy at the last row before it (0 for the first sub-chunk).
    gy_end = gy.unflatten(-2, (n, c))[..., :, -1, :]  # (..., n, K)
    ref = torch.cat([torch.zeros_like(gy_end[..., :1, :]), gy_end[..., :-1, :]], dim=-2)  # (..., n, K)
    xq = xs * torch.exp(gxs - ref.unsqueeze(-2))  # (..., n, c, K), factors <= 1
    # keys scaled per query sub-chunk: (..., n, C, K); entries with j >= start of I are masked below.
    yk = y.unsqueeze(-3) * torch.exp((ref.unsqueeze(-2) - gy.unsqueeze(-3)).clamp(max=0.0))
    off = xq @ yk.transpose(-1, -2)  # (..., n, c, C)
    row_block = torch.arange(C, device=x.device) // c  # sub-chunk of each key
    keep_off = row_block.unsqueeze(0) < torch.arange(n, device=x.device).unsqueeze(1)  # (n, C)
    off = off.masked_fill(~keep_off.unsqueeze(-2), 0.0)
    diag = _pairwise(
        xs, gxs, y.unflatten(-2, (n, c)), gy.unflatten(-2, (n, c)), causal_mask(c, strict, x.device)
    )  # (..., n, c, c)
    eye = torch.eye(n, dtype=torch.bool, device=x.device)
    diag_full = (diag.unsqueeze(-2) * eye.view(n, 1, n, 1).to(diag.dtype)).reshape(*lead, n, c, C)
    return (off + diag_full).reshape(*lead, C, C)
