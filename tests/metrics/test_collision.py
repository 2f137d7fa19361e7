import torch

from lady.metrics.collision import find_contacts, first_per_track
from lady.metrics.geometry import PACIFICA, oriented_boxes_intersect

OFFSETS = (0, 3, 6, 9)


def _dense_contacts(center, heading, speed, objects, valid):
    """Reference: the box test on every (b, m, n, t, k), no broad phase."""
    b, m, t, _ = center.shape
    states = objects.shape[2]  # the tracks may reach past the ego's last state
    half = torch.tensor([PACIFICA.length / 2, PACIFICA.width / 2])
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    found = set()
    for k, off in enumerate(OFFSETS):
        n_t = min(t, states - off)  # ego states whose projection has a track state
        ego = (center + direction * (speed * off * 0.1).unsqueeze(-1))[:, :, :n_t]  # (B, M, T', 2)
        obj = objects[:, :, off : off + n_t]  # (B, N, T', 5)
        ego_heading = heading[:, :, None, :n_t]
        obj = obj[:, None]  # (B, 1, N, T', 5)
        hit = oriented_boxes_intersect(
            ego[:, :, None], ego_heading, half, obj[..., :2], obj[..., 2], obj[..., 3:5] / 2
        )
        hit = hit & valid[:, None, :, off : off + n_t]
        found |= {(*idx, k) for idx in hit.nonzero().tolist()}
    return found


def _assert_contacts_match_dense(center, heading, speed, objects, valid, min_contacts):
    """find_contacts returns exactly the contacts of the every-pair check, each once."""
    got = find_contacts(center, heading, speed, objects, valid, PACIFICA, OFFSETS, 0.1)
    got_set = set(zip(got.b.tolist(), got.m.tolist(), got.n.tolist(), got.t.tolist(), got.k.tolist()))
    want = _dense_contacts(center, heading, speed, objects, valid)
    assert len(want) > min_contacts
    assert got_set == want
    assert len(got_set) == len(got)  # no duplicates


def test_sparse_search_equals_dense_reference():
    g = torch.Generator().manual_seed(0)
    b, m, n, t = 3, 7, 9, 41
    times = torch.arange(t) * 0.1
    speed = torch.rand(b, m, 1, generator=g).expand(b, m, t) * 12
    heading = ((torch.rand(b, m, 1, generator=g) - 0.5) * 0.6).expand(b, m, t)
    center = torch.stack([speed * times * torch.cos(heading), speed * times * torch.sin(heading)], -1)
    objects = torch.zeros(b, n, t, 5)
    objects[..., 0] = torch.rand(b, n, 1, generator=g) * 50 + torch.rand(b, n, 1, generator=g) * 8 * times
    objects[..., 1] = (torch.rand(b, n, 1, generator=g) - 0.5) * 8
    objects[..., 2] = (torch.rand(b, n, 1, generator=g) - 0.5) * 3
    objects[..., 3] = 1 + torch.rand(b, n, 1, generator=g) * 4
    objects[..., 4] = 0.5 + torch.rand(b, n, 1, generator=g) * 2
    valid = torch.rand(b, n, t, generator=g) > 0.1
    _assert_contacts_match_dense(center, heading, speed, objects, valid, min_contacts=50)


def test_first_per_track_marks_the_earliest_event():
    track = torch.tensor([0, 0, 1, 1, 1, 2])
    order = torch.tensor([5, 3, 9, 2, 4, 7])
    assert first_per_track(track, order, 3).tolist() == [False, True, False, True, False, True]


def test_sparse_search_equals_dense_reference_with_turning_tracks_and_adjacent_lanes():
    """Tracks that turn, change size and drop out, and cars alongside in the adjacent lanes (which the
    ego-frame axis tests must reject without losing a contact)."""
    g = torch.Generator().manual_seed(3)
    b, m, n, t = 2, 8, 14, 41
    speed = torch.rand(b, m, t, generator=g) * 12 * (torch.rand(b, m, 1, generator=g) > 0.2)
    turn = torch.cumsum((torch.rand(b, m, t, generator=g) - 0.5) * 0.3, -1)
    heading = (torch.rand(b, m, 1, generator=g) - 0.5) * 6.5 + turn
    step = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * (speed * 0.1).unsqueeze(-1)
    center = torch.cumsum(step, 2) + torch.randn(b, m, 1, 2, generator=g) * 2
    objects = torch.zeros(b, n, t, 5)
    obj_heading = (torch.rand(b, n, 1, generator=g) - 0.5) * 6.5
    obj_heading = obj_heading + torch.cumsum((torch.rand(b, n, t, generator=g) - 0.5) * 0.4, -1)
    obj_heading = obj_heading + (torch.rand(b, n, t, generator=g) - 0.5) * 0.8  # heading jitter
    obj_speed = torch.rand(b, n, 1, generator=g) * 10
    objects[..., 0] = (torch.rand(b, n, 1, generator=g) - 0.3) * 40
    objects[..., 0] += torch.cumsum(obj_speed * 0.1 * torch.cos(obj_heading), -1)
    objects[..., 1] = (torch.rand(b, n, 1, generator=g) - 0.5) * 20
    objects[..., 1] += torch.cumsum(obj_speed * 0.1 * torch.sin(obj_heading), -1)
    objects[..., 2] = obj_heading
    objects[..., 3] = 0.5 + torch.rand(b, n, t, generator=g) * 6
    objects[..., 4] = 0.3 + torch.rand(b, n, t, generator=g) * 2.5
    # The last four tracks drive alongside the first candidate, 3.2-3.6 m to its side.
    side = torch.tensor([3.2, -3.3, 3.6, -3.5])
    normal = torch.stack([-torch.sin(heading[0, 0]), torch.cos(heading[0, 0])], -1)  # (T, 2)
    objects[0, -4:, :, :2] = center[0, 0] + side[:, None, None] * normal
    objects[0, -4:, :, 2] = heading[0, 0]
    objects[0, -4:, :, 3:5] = torch.tensor([4.5, 2.0])
    valid = torch.rand(b, n, t, generator=g) > 0.2
    got = find_contacts(center, heading, speed, objects, valid, PACIFICA, OFFSETS, 0.1)
    got_set = set(zip(got.b.tolist(), got.m.tolist(), got.n.tolist(), got.t.tolist(), got.k.tolist()))
    want = _dense_contacts(center, heading, speed, objects, valid)
    assert len(want) > 50
    assert got_set == want
    assert len(got_set) == len(got)
    # Alongside (3.2 m and more apart, 2.15 m of half widths) the neighbours never touch the ego itself.
    assert not any(c[:2] == (0, 0) and c[2] >= n - 4 and c[4] == 0 for c in want)


def test_sparse_search_equals_dense_reference_in_dense_traffic():
    """Many overlaps: candidates fanning into tracks packed around them (stopped, slow, crossing and
    oncoming ones, odd sizes, gaps in validity), so most broad-phase pairs are real contacts."""
    g = torch.Generator().manual_seed(7)
    b, m, n, t = 3, 12, 16, 41
    times = torch.arange(t) * 0.1
    speed = (torch.rand(b, m, 1, generator=g) * 14).expand(b, m, t).contiguous()
    speed[:, :2] = 0.0  # candidates at rest: no TTC projection, contacts at every offset
    lateral = (torch.rand(b, m, 1, generator=g) - 0.5) * 8
    heading = torch.atan2(lateral * 2 * times / 16, speed.clamp_min(0.1))
    center = torch.stack([speed * times, lateral * (times / 4) ** 2], -1)
    objects = torch.zeros(b, n, t, 5)
    kind = torch.arange(n) % 4  # 0 stopped, 1 following, 2 crossing, 3 oncoming
    obj_speed = torch.where(kind == 0, 0.0, 2 + torch.rand(n, generator=g) * 10)
    obj_heading = torch.where(kind == 2, torch.pi / 2, torch.where(kind == 3, torch.pi, 0.0))[:, None]
    obj_heading = obj_heading + (torch.rand(b, n, 1, generator=g) - 0.5) * 0.4  # (B, N, 1)
    start_x = torch.rand(b, n, 1, generator=g) * 40 - 5
    start_y = (torch.rand(b, n, 1, generator=g) - 0.5) * 7 - torch.where(kind == 2, 10.0, 0.0)[:, None]
    objects[..., 0] = start_x + (obj_speed[:, None] * torch.cos(obj_heading)) * times
    objects[..., 1] = start_y + (obj_speed[:, None] * torch.sin(obj_heading)) * times
    objects[..., 2] = obj_heading
    objects[..., 3] = 0.5 + torch.rand(b, n, 1, generator=g) * 6
    objects[..., 4] = 0.5 + torch.rand(b, n, 1, generator=g) * 2
    valid = torch.rand(b, n, t, generator=g) > 0.05
    _assert_contacts_match_dense(center, heading, speed, objects, valid, min_contacts=2000)


def test_int64_index_path_and_small_gemm_blocks_give_the_same_contacts(monkeypatch):
    import lady.metrics.collision as collision

    g = torch.Generator().manual_seed(5)
    b, m, n, t = 2, 6, 8, 41
    times = torch.arange(t) * 0.1
    speed = (torch.rand(b, m, 1, generator=g) * 10).expand(b, m, t)
    heading = ((torch.rand(b, m, 1, generator=g) - 0.5) * 0.4).expand(b, m, t)
    center = torch.stack([speed * times * torch.cos(heading), speed * times * torch.sin(heading)], -1)
    objects = torch.zeros(b, n, t, 5)
    objects[..., 0] = torch.rand(b, n, 1, generator=g) * 40 + torch.rand(b, n, 1, generator=g) * 6 * times
    objects[..., 1] = (torch.rand(b, n, 1, generator=g) - 0.5) * 6
    objects[..., 3:5] = torch.tensor([4.5, 2.0])
    valid = torch.ones(b, n, t, dtype=torch.bool)

    def contacts():
        c = find_contacts(center, heading, speed, objects, valid, PACIFICA, OFFSETS, 0.1)
        return torch.stack([c.b, c.m, c.n, c.t, c.k], -1)

    want = contacts()
    assert len(want) > 20 and want.dtype == torch.int64
    monkeypatch.setattr(collision, "_INT32_INDEX_LIMIT", 0)
    monkeypatch.setattr(collision, "_BLOCK_ELEMENTS", 1)  # one (sample, state) row per GEMM block
    assert torch.equal(contacts(), want)


def test_tracks_past_the_last_ego_state_are_met_by_the_projections():
    """Tracks on 50 states (the record's 4.9 s) for 41 ego states: the TTC projections of the last ego
    states meet tracks at states 41 ... 49, exactly as the dense test on every pair."""
    g = torch.Generator().manual_seed(3)
    b, m, n, t, s = 2, 6, 10, 41, 50
    ego_times, times = torch.arange(t) * 0.1, torch.arange(s) * 0.1
    speed = (4 + torch.rand(b, m, 1, generator=g) * 10).expand(b, m, t)
    heading = ((torch.rand(b, m, 1, generator=g) - 0.5) * 0.2).expand(b, m, t)
    center = torch.stack([speed * ego_times * torch.cos(heading), speed * ego_times * torch.sin(heading)], -1)
    objects = torch.zeros(b, n, s, 5)
    # parked or slow boxes ahead, reached late in the horizon
    objects[..., 0] = (
        30 + torch.rand(b, n, 1, generator=g) * 30 + torch.rand(b, n, 1, generator=g) * 2 * times
    )
    objects[..., 1] = (torch.rand(b, n, 1, generator=g) - 0.5) * 4
    objects[..., 3] = 4.5
    objects[..., 4] = 2.0
    valid = torch.rand(b, n, s, generator=g) > 0.1
    _assert_contacts_match_dense(center, heading, speed, objects, valid, min_contacts=50)
    got = find_contacts(center, heading, speed, objects, valid, PACIFICA, OFFSETS, 0.1)
    late = got.t + torch.tensor(OFFSETS)[got.k]
    assert (late > t - 1).any()  # some contacts are with track states past the ego's last one
    # cut to the ego's 41 states, those contacts are gone and the rest stay
    short = find_contacts(center, heading, speed, objects[:, :, :t], valid[:, :, :t], PACIFICA, OFFSETS, 0.1)
    keep = late <= t - 1
    key = lambda c, i: tuple(int(v[i]) for v in (c.b, c.m, c.n, c.t, c.k))  # noqa: E731
    assert {key(got, i) for i in keep.nonzero().squeeze(-1).tolist()} == {
        key(short, i) for i in range(len(short))
    }
