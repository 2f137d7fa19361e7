"""Sparse contact search between the ego's footprints and the tracks' boxes, for NC and TTC.

Testing every (candidate, track, state, TTC offset) with the exact box test costs ~40 element-ops per
pair and would dominate the scorer. Instead:

1. broad phase, once for all TTC offsets, in relative motion: over t ... t + horizon the ego's projection
   moves linearly and each track is a line plus a radius, so a contact needs the gap at the window's
   middle to be within that radius plus half the relative displacement. A sufficient quadratic form of
   that test is one batched matrix product per (sample, state) over all candidates x tracks (positions,
   displacements, radii and validity folded into 6-vectors): one GEMM, one comparison, one ``nonzero``;
2. mid phase, once per surviving pair over the whole window: the separating axes of the ego (lateral
   first, then longitudinal) in the ego's own frame, with interval bounds for the track's motion and
   extent; this rejects the cars alongside in the adjacent lanes, which pass every distance test;
3. narrow phase on the pairs left: per offset a bounding-circle test, then the separating-axis test.
   Phases 1 and 2 only drop pairs that cannot touch, so the contacts equal the narrow phase on all pairs.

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


@dataclass
class _TrackWindows:
    """Each track over the states t ... t + horizon (the TTC window of ego state t); fields (B, N, T, ...).

    The centre is on the line anchor + (k / horizon) motion within ``deviation``; ``radius`` bounds the
    boxes' half diagonals, ``half_length`` / ``half_width`` their half extents; every heading is within
    ``heading_spread`` of ``heading_ref``. Only valid states count; ``any_valid`` marks windows with one.
    """

    anchor: Tensor  # (B, N, T, 2)
    motion: Tensor  # (B, N, T, 2)
    deviation: Tensor
    radius: Tensor
    half_length: Tensor
    half_width: Tensor
    heading_ref: Tensor
    heading_spread: Tensor
    any_valid: Tensor


def _track_windows(objects: Tensor, valid: Tensor, horizon: int) -> _TrackWindows:
    """Bounds of each track over the windows t ... t + horizon. objects (B, N, T, 5), valid (B, N, T).

    Where the window's first or last state is missing, motion = 0 and the anchor is the window's middle
    (or current) position, so the deviation is the plain spread. One pass per window offset over
    contiguous time slices (the windows of all t at once), never a (T, horizon + 1) unfolded tensor.
    """
    t = objects.shape[2]
    mid = horizon // 2
    # Contiguous per-field (B, N, T + H) tensors; states past the end are padded as invalid.
    ok = torch.nn.functional.pad(valid, (0, horizon))
    x, y, h, length, width = (torch.nn.functional.pad(objects[..., i], (0, horizon)) for i in range(5))
    ends = ok[:, :, :t] & ok[:, :, horizon:]  # (B, N, T)
    mid_ok = ok[:, :, mid : mid + t]
    anchor_x = torch.where(ends, x[:, :, :t], torch.where(mid_ok, x[:, :, mid : mid + t], objects[..., 0]))
    anchor_y = torch.where(ends, y[:, :, :t], torch.where(mid_ok, y[:, :, mid : mid + t], objects[..., 1]))
    motion_x = torch.where(ends, x[:, :, horizon:] - x[:, :, :t], 0.0)
    motion_y = torch.where(ends, y[:, :, horizon:] - y[:, :, :t], 0.0)
    invalid = ~ok
    deviation2 = torch.zeros_like(anchor_x)
    for j in range(horizon + 1):
        dx = (x[:, :, j : j + t] - anchor_x).sub_(motion_x, alpha=j / horizon)
        dy = (y[:, :, j : j + t] - anchor_y).sub_(motion_y, alpha=j / horizon)
        d2 = dx.mul_(dx).addcmul_(dy, dy).masked_fill_(invalid[:, :, j : j + t], 0.0)
        deviation2 = torch.maximum(deviation2, d2)

    def window_max(v: Tensor) -> Tensor:
        """Max over each window's valid states (-inf where none); (B, N, T + H) -> (B, N, T)."""
        v = v.masked_fill(invalid, -torch.inf)
        return torch.nn.functional.max_pool1d(v.flatten(0, 1)[:, None], horizon + 1, 1)[:, 0].view(
            *v.shape[:2], t
        )

    # Headings unwrapped along time: |wrap(h_k - h_ref)| <= |u_k - u_ref| since both differ by 2 pi
    # multiples (a jump through an invalid state only loosens the bound).
    unwrapped = h[:, :, :1] + torch.nn.functional.pad(
        torch.cumsum(torch.remainder(torch.diff(h, dim=-1) + torch.pi, 2 * torch.pi) - torch.pi, -1), (1, 0)
    )
    heading_ref = unwrapped[:, :, mid : mid + t]
    spread = torch.maximum(window_max(unwrapped) - heading_ref, heading_ref + window_max(-unwrapped))
    return _TrackWindows(
        anchor=torch.stack([anchor_x, anchor_y], -1),
        motion=torch.stack([motion_x, motion_y], -1),
        deviation=deviation2.sqrt_(),
        radius=window_max(torch.hypot(length, width) / 2).clamp_min_(0.0),
        half_length=window_max(length / 2).clamp_min_(0.0),
        half_width=window_max(width / 2).clamp_min_(0.0),
        heading_ref=heading_ref,
        heading_spread=spread.clamp_min_(0.0),
        any_valid=window_max(ok.float()) > 0,
    )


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

    # ---- broad phase in relative motion. Over the offsets k = 0 ... H the gap between track and ego is
    # d_k = d_mid + (k / H - 1/2) D + e_k with D the relative displacement over H steps and |e_k| within
    # the track's radius R, so a contact needs |d_mid| <= R + |D| / 2. (x + y)^2 <= (1 + l) x^2 +
    # (1 + 1/l) y^2 turns it into a quadratic form, one GEMM: |d_mid|^2 - c |D|^2 - (1 + l) R^2 <= 0 with
    # l = 1/2, c = (1 + 1/l) / 4. Traffic moving with the ego then needs only ~1.2 R of reach, not the
    # sweep of both vehicles' travel.
    lam = 0.5
    c = (1 + 1 / lam) / 4
    win = _track_windows(objects, valid, horizon)
    anchor, motion, o_ok = win.anchor, win.motion, win.any_valid
    o_r = win.deviation + win.radius
    reach = o_r + vehicle.bounding_radius + BROAD_MARGIN  # (B, N, T)
    p_mid = anchor + motion / 2  # track at the middle of the window
    q_mid = center + step * (horizon / 2)  # ego projection at the middle
    e_move = step * horizon
    # [Q, 2c B, |Q|^2 - c |B|^2, 1] . [-2 P, A, 1, |P|^2 - c |A|^2 - (1 + l) R^2]
    e_const = (q_mid**2).sum(-1) - c * (e_move**2).sum(-1)
    e_vec = torch.cat([q_mid, 2 * c * e_move, e_const[..., None], torch.ones_like(speed)[..., None]], dim=-1)
    o_const = (p_mid**2).sum(-1) - c * (motion**2).sum(-1) - (1 + lam) * reach**2
    o_const = torch.where(o_ok, o_const, torch.finfo(dtype).max / 4)
    o_vec = torch.cat([-2 * p_mid, motion, torch.ones_like(o_r)[..., None], o_const[..., None]], dim=-1)
    e_vec = e_vec.transpose(1, 2).reshape(b * t, m, 6)  # (B*T, M, 6)
    o_vec = o_vec.permute(0, 2, 3, 1).reshape(b * t, 6, n)  # (B*T, 6, N)
    near = (torch.bmm(e_vec, o_vec) <= 0).flatten()  # (B*T*M*N,), index ((b * T + t) * M + m) * N + n
    lin = near.nonzero().squeeze(-1)
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if lin.numel() == 0:
        return Contacts(empty, empty, empty, empty, empty)
    # Tables are laid out time-major like the GEMM output, so the pair's ego row is lin // N and its
    # track row follows with one more division; (b, m, t) are decoded for the hits only.
    ego_row = lin // n  # (b * T + t) * M + m
    ni = lin - ego_row * n
    bt = ego_row // m  # b * T + t

    # ---- mid phase: separating axes of the ego, over the whole window, in the ego's own frame. The ego
    # moves along its own heading u, so its lateral axis v is fixed over the window and the track's
    # offsets on u and v are intervals: the middle value +- half the relative displacement +- the track's
    # deviation from its line. The track's extent along the ego's axes is bounded through its heading
    # spread (|sin(h_k - h_a)| <= |sin(h_ref - h_a)| + spread). This rejects the cars in the adjacent lanes
    # alongside the ego, which the distance tests above cannot, before any per-offset work.
    # Lateral axis first (it rejects most pairs), from few gathered fields: ego (cos, sin, v . q), track
    # (mid x, mid y, motion x, motion y, cos, sin, half length, rest of the reach). Bounds: the track's
    # extent on v is <= hl * (|sin(h_ref - h_a)| + spread) + hw, on u <= hl + hw * (|sin| + spread).
    cos_a, sin_a = torch.cos(heading), torch.sin(heading)  # (B, M, T)
    e_lat = torch.stack([cos_a, sin_a, center[..., 1] * cos_a - center[..., 0] * sin_a], -1)
    slack = win.deviation + BROAD_MARGIN
    spread = win.heading_spread
    o_lat = torch.stack(
        [p_mid[..., 0], p_mid[..., 1], motion[..., 0], motion[..., 1], torch.cos(win.heading_ref),
         torch.sin(win.heading_ref), win.half_length,
         win.half_length * spread + win.half_width + (vehicle.width / 2) + slack], -1,
    )  # fmt: skip
    e_lat = e_lat.transpose(1, 2).reshape(-1, 3)  # (B*T*M, 3) time-major like ego_row
    o_lat = o_lat.transpose(1, 2).reshape(-1, 8)  # (B*T*N, 8) time-major, row bt * N + n
    o_row = bt * n + ni
    ec, es, vq = e_lat.index_select(0, ego_row).unbind(-1)
    px, py, ax, ay, oc, os_, hl, lat_reach = o_lat.index_select(0, o_row).unbind(-1)
    sin_rel = (os_ * ec).sub_(oc * es).abs_()
    lat = (py * ec).sub_(px * es).sub_(vq).abs_()
    lat.sub_((ay * ec).sub_(ax * es).abs_(), alpha=0.5).sub_(hl.mul_(sin_rel))
    keep = (lat <= lat_reach).nonzero().squeeze(-1)
    if keep.numel() == 0:
        return Contacts(empty, empty, empty, empty, empty)
    ego_row, o_row, sin_rel = ego_row.index_select(0, keep), o_row.index_select(0, keep), sin_rel[keep]
    ni, bt = ni.index_select(0, keep), bt.index_select(0, keep)
    # Then the longitudinal axis, u . (p - q) over the window, the ego travelling `travel` along u.
    e_lon = torch.stack(
        [cos_a, sin_a, center[..., 0] * cos_a + center[..., 1] * sin_a, speed * (dt * horizon)], -1
    )
    o_lon = torch.stack(
        [p_mid[..., 0], p_mid[..., 1], motion[..., 0], motion[..., 1], win.half_width,
         win.half_length + win.half_width * spread + (vehicle.length / 2) + slack], -1,
    )  # fmt: skip
    ec, es, uq, travel = e_lon.transpose(1, 2).reshape(-1, 4).index_select(0, ego_row).unbind(-1)
    px, py, ax, ay, hw, lon_reach = o_lon.transpose(1, 2).reshape(-1, 6).index_select(0, o_row).unbind(-1)
    lon = (px * ec).add_(py * es).sub_(uq).sub_(travel, alpha=0.5).abs_()
    lon.sub_((ax * ec).add_(ay * es).sub_(travel).abs_(), alpha=0.5).sub_(hw.mul_(sin_rel))
    keep = lon <= lon_reach
    keep = keep.nonzero().squeeze(-1)
    if keep.numel() == 0:
        return Contacts(empty, empty, empty, empty, empty)
    ego_row, ni, bt = ego_row.index_select(0, keep), ni.index_select(0, keep), bt.index_select(0, keep)
    bi = bt // t

    # ---- narrow phase per offset on the near pairs. Row gathers with index_select (much faster on CPU
    # than multi-dimensional advanced indexing) from tables padded in time by the horizon, so t + offset
    # needs no bounds check; padded and invalid states carry a negative squared reach that nothing passes.
    radius = torch.linalg.vector_norm(objects[..., 3:5], dim=-1) / 2 + vehicle.bounding_radius
    reach2 = torch.where(valid, radius**2, -1.0)
    pad = (0, 0, 0, 0, 0, horizon)
    fields = torch.stack([objects[..., 0], objects[..., 1], reach2], -1).transpose(1, 2)  # (B, T, N, 3)
    near_table = torch.nn.functional.pad(fields, pad, value=-1.0).reshape(-1, 3)  # (B*(T+H)*N, 3)
    box_table = torch.nn.functional.pad(objects[..., 2:5].transpose(1, 2), pad).reshape(-1, 3)  # h, l, w
    ego_table = torch.cat([center, step, heading.unsqueeze(-1)], -1).transpose(1, 2).reshape(-1, 5)
    ego = ego_table.index_select(0, ego_row)  # (P, 5): x, y, step x, step y, heading
    obj_base = (bt + bi * horizon) * n + ni  # row of (b, t, n) in the padded (B, T+H, N) table
    ego_half = torch.tensor([vehicle.length / 2, vehicle.width / 2], device=device, dtype=dtype)
    found = []
    for k, offset in enumerate(offsets):
        obj_idx = obj_base + offset * n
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
        row, bt_hit = ego_row.index_select(0, sel), bt.index_select(0, sel)
        found.append((bt_hit // t, row % m, ni.index_select(0, sel), bt_hit % t, torch.full_like(sel, k)))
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
