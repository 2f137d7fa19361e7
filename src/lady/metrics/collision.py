"""Sparse contact search between the ego's footprints and the tracks' boxes, for NC and TTC.

Testing every (candidate, track, state, TTC offset) with the exact box test costs ~40 element-ops per
pair and would dominate the scorer. Instead:

1. broad phase, once for all TTC offsets: at each state t the ego's projected boxes lie in a circle
   around the middle of its constant-speed sweep, and the track's boxes over t ... t + horizon in a
   circle around its middle position. One batched matrix product per sample gives, for all
   candidates x tracks x states, |a - b|^2 - (r_a + r_b)^2 (the positions, radii and validity folded into
   5-vectors), so the broad phase is one GEMM, one comparison and one ``nonzero``;
2. narrow phase on the surviving pairs: per offset a bounding-circle test, then the separating-axis test
   on the few pairs that remain.

The result is a list of contacts; NC and TTC reduce it with scatter operations, never densely.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lady.metrics.geometry import VehicleParameters, oriented_boxes_intersect

# Extra broad-phase reach (m): covers float32 rounding of the GEMM distances (~1e-2 m^2 at 100 m).
BROAD_MARGIN = 0.05


@dataclass
class Contacts:
    """Indices of ego/track box contacts; each field is (P,) int64.

    b, m: sample and candidate; n: track slot; t: ego state; k: index into the offsets, the track being
    taken at state t + offsets[k] and the ego moved ahead by speed * offsets[k] * dt.
    """

    b: Tensor
    m: Tensor
    n: Tensor
    t: Tensor
    k: Tensor

    def select(self, mask: Tensor) -> Contacts:
        return Contacts(self.b[mask], self.m[mask], self.n[mask], self.t[mask], self.k[mask])

    def __len__(self) -> int:
        return int(self.b.numel())


def _sweep_circles(objects: Tensor, valid: Tensor, horizon: int) -> tuple[Tensor, Tensor, Tensor]:
    """Circle around each track's boxes over states t ... t + horizon.

    objects (B, N, T, 5), valid (B, N, T) -> centre (B, N, T, 2), radius (B, N, T), any_valid (B, N, T).
    """
    mid = horizon // 2
    # Windows t ... t + horizon by unfolding; states past the end are padded as invalid.
    padded = torch.nn.functional.pad(objects, (0, 0, 0, horizon))  # (B, N, T + H, 5)
    ok = torch.nn.functional.pad(valid, (0, horizon)).unfold(2, horizon + 1, 1)  # (B, N, T, H + 1)
    xy = padded[..., :2].unfold(2, horizon + 1, 1)  # (B, N, T, 2, H + 1)
    centre = objects[..., :2]
    centre = torch.where(ok[..., mid : mid + 1], xy[..., mid], centre)  # middle state, else the current one
    spread = torch.where(ok, torch.linalg.vector_norm(xy - centre.unsqueeze(-1), dim=-2), 0.0).amax(-1)
    box_radius = torch.where(
        ok, torch.linalg.vector_norm(padded[..., 3:5], dim=-1).unfold(2, horizon + 1, 1) / 2, 0.0
    )
    box_radius = box_radius.amax(-1)
    return centre, spread + box_radius, ok.any(-1)


def find_contacts(
    center: Tensor,
    heading: Tensor,
    speed: Tensor,
    objects: Tensor,
    valid: Tensor,
    vehicle: VehicleParameters,
    offsets: tuple[int, ...],
    dt: float,
) -> Contacts:
    """All (b, m, n, t, k) where the ego box at state t, moved ahead along its heading by
    speed * offsets[k] * dt, meets track n's box at state t + offsets[k] (touching counts).

    center (B, M, T, 2) box centres, heading / speed (B, M, T); objects (B, N, T, 5); valid (B, N, T).
    """
    b, m, t, _ = center.shape
    n = objects.shape[1]
    device, dtype = center.device, center.dtype
    horizon = max(offsets)
    step = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1) * (speed * dt).unsqueeze(-1)

    # ---- broad phase: ego sweep circle (B, M, T) against track sweep circle (B, N, T) via one GEMM.
    e_xy = center + step * (horizon / 2)
    e_r = vehicle.bounding_radius + speed * dt * (horizon / 2) + BROAD_MARGIN
    o_xy, o_r, o_ok = _sweep_circles(objects, valid, horizon)
    # |a - b|^2 - (ra + rb)^2 = [ax, ay, |a|^2 - ra^2, 1, -2 ra] . [-2 bx, -2 by, 1, |b|^2 - rb^2, rb]
    e_vec = torch.cat([e_xy, ((e_xy**2).sum(-1) - e_r**2).unsqueeze(-1), torch.ones_like(e_r).unsqueeze(-1),
                       -2 * e_r.unsqueeze(-1)], dim=-1)  # fmt: skip
    o_const = torch.where(o_ok, (o_xy**2).sum(-1) - o_r**2, torch.finfo(dtype).max / 4)
    o_vec = torch.cat(
        [-2 * o_xy, torch.ones_like(o_r).unsqueeze(-1), o_const.unsqueeze(-1), o_r.unsqueeze(-1)], dim=-1
    )
    e_vec = e_vec.transpose(1, 2).reshape(b * t, m, 5)  # (B*T, M, 5)
    o_vec = o_vec.permute(0, 2, 3, 1).reshape(b * t, 5, n)  # (B*T, 5, N)
    near = (torch.bmm(e_vec, o_vec) <= 0).flatten()  # (B*T*M*N,), index ((b * T + t) * M + m) * N + n
    lin = near.nonzero().squeeze(-1)
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if lin.numel() == 0:
        return Contacts(empty, empty, empty, empty, empty)
    ni, lin = lin % n, lin // n
    mi, lin = lin % m, lin // m
    ti, bi = lin % t, lin // t

    # ---- narrow phase per offset on the near pairs. Row gathers with index_select (much faster on CPU
    # than multi-dimensional advanced indexing) from tables padded in time by the horizon, so t + offset
    # needs no bounds check; padded and invalid states carry a negative squared reach that nothing passes.
    span = t + horizon
    reach2 = torch.where(
        valid, (torch.linalg.vector_norm(objects[..., 3:5], dim=-1) / 2 + vehicle.bounding_radius) ** 2, -1.0
    )
    pad = (0, 0, 0, horizon)
    near_table = torch.nn.functional.pad(
        torch.stack([objects[..., 0], objects[..., 1], reach2], -1), pad, value=-1.0
    )
    box_table = torch.nn.functional.pad(objects[..., 2:5], pad).reshape(-1, 3)  # heading, length, width
    near_table = near_table.reshape(-1, 3)  # (B*N*(T+H), 3): x, y, squared reach
    ego_table = torch.cat([center, step, heading.unsqueeze(-1)], -1).reshape(-1, 5)  # x, y, step x, step y, h
    ego = ego_table.index_select(0, (bi * m + mi) * t + ti)  # (P, 5)
    obj_base = (bi * n + ni) * span + ti
    ego_half = torch.tensor([vehicle.length / 2, vehicle.width / 2], device=device, dtype=dtype)
    found = []
    for k, offset in enumerate(offsets):
        obj_idx = obj_base + offset
        rows = near_table.index_select(0, obj_idx)  # (P, 3)
        dx = (ego[:, 0] - rows[:, 0]).add_(ego[:, 2], alpha=offset)
        dy = (ego[:, 1] - rows[:, 1]).add_(ego[:, 3], alpha=offset)
        sel = (dx.mul_(dx).addcmul_(dy, dy) <= rows[:, 2]).nonzero().squeeze(-1)
        if sel.numel() == 0:
            continue
        e_sel, o_sel = ego.index_select(0, sel), obj_idx.index_select(0, sel)
        box = box_table.index_select(0, o_sel)
        obj_xy = near_table.index_select(0, o_sel)[:, :2]
        hit = oriented_boxes_intersect(
            e_sel[:, :2] + offset * e_sel[:, 2:4], e_sel[:, 4], ego_half, obj_xy, box[:, 0], box[:, 1:3] / 2
        )
        sel = sel.masked_select(hit)
        found.append(tuple(v.index_select(0, sel) for v in (bi, mi, ni, ti)) + (torch.full_like(sel, k),))
    if not found:
        return Contacts(empty, empty, empty, empty, empty)
    return Contacts(*(torch.cat(parts) for parts in zip(*found)))


def first_per_track(track: Tensor, order: Tensor, num_tracks: int) -> Tensor:
    """Mask of the events that come first for their track.

    track (P,) flat track ids in [0, num_tracks), order (P,) int64 event order keys -> bool (P,).
    Ties (one track, one key) are all marked first; callers use keys unique per track.
    """
    first = torch.full((num_tracks,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=track.device)
    first = first.scatter_reduce(0, track, order, reduce="amin")
    return order == first[track]
