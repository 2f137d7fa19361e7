"""Sparse contact search between the ego's footprints and the tracks' boxes, for NC and TTC.

Testing every (candidate, track, state, TTC offset) with the exact box test costs ~40 element-ops per
pair and would dominate the scorer. Instead:

1. broad phase, once per (candidate, track, state) for all TTC offsets, on the ego's own separating
   axes. Over t ... t + horizon the ego moves along its heading u, so its lateral axis v is fixed and the
   track's offsets along u and v are intervals (the window's middle value +- half the relative
   displacement +- the track's deviation from its line); the track's extent along u and v is bounded
   through its heading spread. A contact needs both offsets within the summed extents. Squared, with
   (a + b + c)^2 <= a^2 / w0 + b^2 / w1 + c^2 / w2 (w0 + w1 + w2 = 1), each test is a quadratic form in
   the ego's (cos, sin, offsets) and the track's fields: one batched GEMM per (sample, state) over all
   candidates x tracks for both axes, a max, a comparison and one ``nonzero``. It rejects the cars in
   the adjacent lanes alongside the ego (3.5 m apart, 2.15 m of summed half widths), which every
   distance test passes, and traffic moving with the ego costs little more than the summed extents;
2. narrow phase on the pairs left, for all offsets at once: a bounding-circle test, then the
   separating-axis test for oriented rectangles (4 axes) on the few pairs left, from precomputed cos /
   sin tables.
Phase 1 only drops pairs that cannot touch, so the contacts equal the box test on all pairs
(``tests/metrics/test_collision.py`` checks it against the dense reference).

The result is a list of contacts; NC and TTC reduce it with scatter operations, never densely.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn.functional import pad

from lady.metrics.geometry import VehicleParameters, separating_axis_test

# Extra broad-phase reach (m) on each axis: covers float32 rounding of the GEMM's squared offsets
# (~1e-2 m^2 with coordinates of 100 m; they are taken relative to the candidates' mean position).
BROAD_MARGIN = 0.05
# Cauchy-Schwarz weights (extent, heading term, motion term) of the squared axis tests. Laterally the
# heading and motion terms are small for traffic in lanes; longitudinally the relative displacement
# over the window can be as large as the extents (an ego closing in on a stopped car).
LATERAL_WEIGHTS = (0.8, 0.1, 0.1)
LONGITUDINAL_WEIGHTS = (0.6, 0.1, 0.3)
_BLOCK_ELEMENTS = 1 << 20  # float products per block of the broad-phase GEMM
_INT32_INDEX_LIMIT = 2**31  # pair and table indices below this use int32 arithmetic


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
    """Each track over the states t ... t + horizon (the TTC window of ego state t); fields (B, T, N),
    time-major like the pair layout of the broad phase.

    The centre is within ``deviation`` of the line ``middle + (k / horizon - 1/2) motion``;
    ``half_length`` / ``half_width`` bound the boxes' half extents; every heading is within
    ``heading_spread`` of ``heading_ref``. Only valid states count; ``any_valid`` marks windows with one.
    """

    middle_x: Tensor
    middle_y: Tensor
    motion_x: Tensor
    motion_y: Tensor
    deviation: Tensor
    half_length: Tensor
    half_width: Tensor
    heading_ref: Tensor
    heading_spread: Tensor
    any_valid: Tensor


def fit_time_axis(objects: Tensor, valid: Tensor, states: int) -> tuple[Tensor, Tensor]:
    """Tracks on exactly ``states`` time steps: cut, or padded with invalid states (zero boxes).

    objects (B, N, S, 5), valid (B, N, S) -> (B, N, states, 5), (B, N, states).
    """
    have = objects.shape[2]
    if have >= states:
        return objects[:, :, :states], valid[:, :, :states]
    return pad(objects, (0, 0, 0, states - have)), pad(valid, (0, states - have))


def _track_windows(objects: Tensor, valid: Tensor, horizon: int) -> _TrackWindows:
    """Bounds of each track over the windows t ... t + horizon of the ego states t = 0 ... T - 1.

    objects (B, N, T + horizon, 5), valid (B, N, T + horizon): the tracks as far as the last window reaches.

    Where the window's first or last state is missing, motion = 0 and the anchor is the window's middle
    (or current) position, so the deviation is the plain spread. The deviation takes one pass per window
    offset over contiguous time slices (the windows of all t at once, faster here than arithmetic on an
    unfolded (T, horizon + 1) view); the maxima are an ``unfold`` view reduced by ``amax``.
    """
    t = objects.shape[2] - horizon
    mid = horizon // 2
    # Contiguous per-field (B, T + H, N) tensors.
    ok = valid.transpose(1, 2)
    fields = objects.transpose(1, 2)  # (B, T + H, N, 5)
    x, y, h, length, width = (fields[..., i].contiguous() for i in range(5))
    ends = ok[:, :t] & ok[:, horizon:]  # (B, T, N)
    mid_ok = ok[:, mid : mid + t]
    x_now, y_now = x[:, :t], y[:, :t]
    anchor_x = torch.where(ends, x_now, torch.where(mid_ok, x[:, mid : mid + t], x_now))
    anchor_y = torch.where(ends, y_now, torch.where(mid_ok, y[:, mid : mid + t], y_now))
    motion_x = torch.where(ends, x[:, horizon:] - x_now, 0.0)
    motion_y = torch.where(ends, y[:, horizon:] - y_now, 0.0)
    invalid = ~ok
    deviation2 = torch.zeros_like(anchor_x)
    for j in range(horizon + 1):
        dx = (x[:, j : j + t] - anchor_x).sub_(motion_x, alpha=j / horizon)
        dy = (y[:, j : j + t] - anchor_y).sub_(motion_y, alpha=j / horizon)
        d2 = dx.mul_(dx).addcmul_(dy, dy).masked_fill_(invalid[:, j : j + t], 0.0)
        torch.maximum(deviation2, d2, out=deviation2)

    def window_max(v: Tensor) -> Tensor:
        """Max over each window's valid states (-inf where none); (B, T + H, N) -> (B, T, N)."""
        v = v.masked_fill(invalid, -torch.inf)
        return v.unfold(1, horizon + 1, 1).amax(-1)

    # Headings unwrapped along time: |wrap(h_k - h_ref)| <= |u_k - u_ref| since both differ by 2 pi
    # multiples (a jump through an invalid state only loosens the bound).
    step = torch.remainder(torch.diff(h, dim=1) + torch.pi, 2 * torch.pi) - torch.pi
    unwrapped = h[:, :1] + pad(torch.cumsum(step, 1), (0, 0, 1, 0))
    heading_ref = unwrapped[:, mid : mid + t]
    spread = torch.maximum(window_max(unwrapped) - heading_ref, heading_ref + window_max(-unwrapped))
    # The window's middle position on the line, from which the broad phase measures.
    return _TrackWindows(
        middle_x=anchor_x.add_(motion_x, alpha=0.5),
        middle_y=anchor_y.add_(motion_y, alpha=0.5),
        motion_x=motion_x,
        motion_y=motion_y,
        deviation=deviation2.sqrt_(),
        half_length=window_max(length).clamp_min_(0.0).mul_(0.5),
        half_width=window_max(width).clamp_min_(0.0).mul_(0.5),
        heading_ref=heading_ref,
        heading_spread=spread.clamp_min_(0.0),
        any_valid=window_max(ok.float()) > 0,
    )


def _axis_forms(win: _TrackWindows, ref: Tensor, vehicle: VehicleParameters, dtype: torch.dtype) -> Tensor:
    """Track coefficients of the squared lateral and longitudinal axis tests -> (B, T, 13, 2 N): lateral
    in the first N columns, longitudinal in the last N.

    ref (B, T, 2): the origin of the pair's coordinates. The ego feature vector is
    [c^2, c s, s^2, vq s, vq c, vq^2, uq c, uq s, uq^2, tau c, tau s, tau^2, 1] (see ``find_contacts``).
    """
    px, py = win.middle_x - ref[..., :1], win.middle_y - ref[..., 1:]  # (B, T, N)
    mx, my = win.motion_x, win.motion_y
    oc, os_ = torch.cos(win.heading_ref), torch.sin(win.heading_ref)
    hl, hw, slack = win.half_length, win.half_width, win.deviation + BROAD_MARGIN
    spread = win.heading_spread
    big = torch.finfo(dtype).max / 4  # windows without a valid state: nothing passes
    zero, one = torch.zeros_like(px), torch.ones_like(px)
    pxpy, oco, mxy = px * py, os_ * oc, mx * my

    # Lateral, on v = (-s, c): (v.p - vq)^2 <= Cv^2 / w0 + (hl S)^2 / w1 + (v.m / 2)^2 / w2 with
    # S = sin(h_ref - h_ego) = os c - oc s and Cv the summed half widths plus the heading-spread term.
    w0, w1, w2 = LATERAL_WEIGHTS
    a, k = hl * hl / w1, 1 / (4 * w2)
    cv = hl * spread + hw + (vehicle.width / 2) + slack
    lat_const = torch.where(win.any_valid, -cv * cv / w0, big)
    lat = [py * py - a * os_ * os_ - k * my * my, 2 * (a * oco + k * mxy - pxpy),
           px * px - a * oc * oc - k * mx * mx, 2 * px, -2 * py, one,
           zero, zero, zero, zero, zero, zero, lat_const]  # fmt: skip
    # Longitudinal, on u = (c, s): (u.p - uq)^2 <= Cu^2 / w0 + (hw S)^2 / w1 + ((u.m - tau) / 2)^2 / w2.
    w0, w1, w2 = LONGITUDINAL_WEIGHTS
    a, k = hw * hw / w1, 1 / (4 * w2)
    cu = hw * spread + hl + (vehicle.length / 2) + slack
    lon_const = torch.where(win.any_valid, -cu * cu / w0, big)
    lon = [px * px - a * os_ * os_ - k * mx * mx, 2 * (pxpy + a * oco - k * mxy),
           py * py - a * oc * oc - k * my * my, zero, zero, zero,
           -2 * px, -2 * py, one, (2 * k) * mx, (2 * k) * my, -k * one, lon_const]  # fmt: skip
    return torch.stack([torch.cat([a, o], -1) for a, o in zip(lat, lon)], 2)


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

    center (B, M, T, 2) box centres, heading / speed (B, M, T); objects (B, N, S, 5), valid (B, N, S): the
    tracks at states 0 ... S - 1, those past the record (S < T + max(offsets)) meet nothing.
    """
    b, m, t, _ = center.shape
    n = objects.shape[1]
    device, dtype = center.device, center.dtype
    horizon = max(offsets)
    objects, valid = fit_time_axis(objects, valid, t + horizon)
    empty = torch.zeros(0, dtype=torch.long, device=device)

    # Ego fields, time-major (B, T, M) like the pair layout.
    cx = center[..., 0].transpose(1, 2).contiguous()
    cy = center[..., 1].transpose(1, 2).contiguous()
    h = heading.transpose(1, 2).contiguous()
    cos_a, sin_a = torch.cos(h), torch.sin(h)
    step = speed.transpose(1, 2) * dt  # (B, T, M): distance per state along the heading

    # ---- broad phase: the ego's axes over the whole window, as two quadratic forms in one GEMM each.
    # Coordinates relative to the candidates' mean position per (sample, state) keep the expanded
    # squares small in float32.
    ref = torch.stack([cx.mean(-1), cy.mean(-1)], -1)  # (B, T, 2)
    rx, ry = cx - ref[..., :1], cy - ref[..., 1:]
    tau = step * horizon  # ego travel over the window
    vq = cos_a * ry - sin_a * rx  # v . q (the ego moves along u, so v . q is fixed over the window)
    uq = (cos_a * rx).addcmul_(sin_a, ry).add_(tau, alpha=0.5)  # u . q at the window's middle
    # Feature-major (B, T, 13, M), written in place: [c^2, c s, s^2, vq s, vq c, vq^2, uq c, uq s, uq^2,
    # tau c, tau s, tau^2, 1].
    ego = cx.new_empty(b, t, 13, m)
    for row, (left, right) in enumerate(
        [(cos_a, cos_a), (cos_a, sin_a), (sin_a, sin_a), (vq, sin_a), (vq, cos_a), (vq, vq), (uq, cos_a),
         (uq, sin_a), (uq, uq), (tau, cos_a), (tau, sin_a), (tau, tau)]
    ):  # fmt: skip
        torch.mul(left, right, out=ego[:, :, row])
    ego[:, :, 12] = 1.0
    win = _track_windows(objects, valid, horizon)
    forms = _axis_forms(win, ref, vehicle, dtype).view(b * t, 13, 2 * n).transpose(1, 2)  # (B*T, 2N, 13)
    # Feature-major ego (B*T, 13, M), so the GEMM's two halves (both axes) are contiguous blocks.
    ego = ego.view(b * t, 13, m)
    near = torch.empty(b * t, n, m, dtype=torch.bool, device=device)  # (B*T, N, M)
    # In blocks of (sample, state) rows, so the float products stay a few MB (one reused allocation).
    block = max(1, _BLOCK_ELEMENTS // (2 * n * m))
    for i in range(0, b * t, block):
        q = torch.bmm(forms[i : i + block], ego[i : i + block])  # (rows, 2N, M)
        torch.le(torch.maximum(q[:, :n], q[:, n:], out=q[:, :n]), 0, out=near[i : i + block])
    lin = near.view(-1).nonzero().squeeze(-1)  # ((b * T + t) * N + n) * M + m
    if lin.numel() == 0:
        return Contacts(empty, empty, empty, empty, empty)
    # Index arithmetic in int32 where it fits (int64 division is several times slower on CPU); the
    # track tables have B (T + H) N rows.
    largest = max(near.numel() * len(offsets), b * (t + horizon) * n)  # (K, P) offsets, track tables
    index = torch.int32 if largest < _INT32_INDEX_LIMIT else torch.long
    lin = lin.to(index)
    obj_row = lin // m  # (b * T + t) * N + n
    mi = lin - obj_row * m
    bt = obj_row // n
    ni = obj_row - bt * n
    bi = bt // t
    ti = bt - bi * t
    ego_row = bt * m + mi  # row of (b, t, m) in the time-major ego tables
    obj_base = obj_row + bi * (horizon * n)  # row of (b, t, n) in the (B, T+H, N) track tables

    # ---- narrow phase on the near pairs. Row gathers with index_select (much faster on CPU than
    # multi-dimensional advanced indexing) from tables that reach the horizon past the last ego state, so
    # t + offset needs no bounds check; invalid states carry a negative squared reach that nothing passes.
    ex, ey = cx.view(-1).index_select(0, ego_row), cy.view(-1).index_select(0, ego_row)
    ec, es = cos_a.view(-1).index_select(0, ego_row), sin_a.view(-1).index_select(0, ego_row)
    e_step = step.reshape(-1).index_select(0, ego_row)
    sx, sy = e_step * ec, e_step * es  # the ego's step per state, as the reference (speed * dt) * heading
    track = objects.transpose(1, 2)  # (B, T + H, N, 5)
    ok = valid.transpose(1, 2)  # (B, T + H, N)
    radius = torch.linalg.vector_norm(track[..., 3:5], dim=-1) / 2 + vehicle.bounding_radius
    tables = {
        "x": track[..., 0],
        "y": track[..., 1],
        "reach2": torch.where(ok, radius * radius, -1.0),
        "cos": torch.cos(track[..., 2]),
        "sin": torch.sin(track[..., 2]),
        "half_length": track[..., 3] / 2,
        "half_width": track[..., 4] / 2,
    }
    tables = {key: v.reshape(-1) for key, v in tables.items()}
    la, wa = vehicle.length / 2, vehicle.width / 2
    # All offsets at once, offset-major (K, P): a bounding-circle test, then the box test on the rest.
    koff = torch.tensor(offsets, device=device)
    obj_idx = (obj_base + (koff * n).to(index)[:, None]).view(-1)  # (K * P,)
    kf = koff.to(dtype)[:, None]
    num = lin.numel()
    dx = tables["x"].index_select(0, obj_idx).view(-1, num).sub_(ex + kf * sx)  # (K, P) track - ego
    dy = tables["y"].index_select(0, obj_idx).view(-1, num).sub_(ey + kf * sy)
    d2 = dx.view(-1).square().addcmul_(dy.view(-1), dy.view(-1))
    sel = (d2 <= tables["reach2"].index_select(0, obj_idx)).nonzero().squeeze(-1)  # into (K * P)
    if sel.numel() == 0:
        return Contacts(empty, empty, empty, empty, empty)
    sel = sel.to(index)
    ki = sel // num
    pair = sel - ki * num
    o_sel = obj_idx.index_select(0, sel)
    hit = separating_axis_test(
        dx.view(-1).index_select(0, sel), dy.view(-1).index_select(0, sel), ec.index_select(0, pair),
        es.index_select(0, pair), la, wa, tables["cos"].index_select(0, o_sel),
        tables["sin"].index_select(0, o_sel), tables["half_length"].index_select(0, o_sel),
        tables["half_width"].index_select(0, o_sel),
    ).nonzero().squeeze(-1)  # fmt: skip
    pair = pair.index_select(0, hit)
    return Contacts(
        *(v.index_select(0, pair).long() for v in (bi, mi, ni, ti)), ki.index_select(0, hit).long()
    )


def first_per_track(track: Tensor, order: Tensor, num_tracks: int) -> Tensor:
    """Mask of the events that come first for their track.

    track (P,) flat track ids in [0, num_tracks), order (P,) int64 event order keys -> bool (P,).
    Ties (one track, one key) are all marked first; callers use keys unique per track.
    """
    first = torch.full((num_tracks,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=track.device)
    first = first.scatter_reduce(0, track, order, reduce="amin")
    return order == first.index_select(0, track)
