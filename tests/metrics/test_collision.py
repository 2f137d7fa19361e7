import torch

from lady.metrics.collision import find_contacts, first_per_track
from lady.metrics.geometry import PACIFICA, oriented_boxes_intersect

OFFSETS = (0, 3, 6, 9)


def _dense_contacts(center, heading, speed, objects, valid):
    """Reference: the box test on every (b, m, n, t, k), no broad phase."""
    b, m, t, _ = center.shape
    half = torch.tensor([PACIFICA.length / 2, PACIFICA.width / 2])
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    found = set()
    for k, off in enumerate(OFFSETS):
        ego = (center + direction * (speed * off * 0.1).unsqueeze(-1))[:, :, : t - off]  # (B, M, T', 2)
        obj = objects[:, :, off:]  # (B, N, T', 5)
        ego_heading = heading[:, :, None, : t - off]
        obj = obj[:, None]  # (B, 1, N, T', 5)
        hit = oriented_boxes_intersect(
            ego[:, :, None], ego_heading, half, obj[..., :2], obj[..., 2], obj[..., 3:5] / 2
        )
        hit = hit & valid[:, None, :, off:]
        found |= {(*idx, k) for idx in hit.nonzero().tolist()}
    return found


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
    got = find_contacts(center, heading, speed, objects, valid, PACIFICA, OFFSETS, 0.1)
    got_set = set(zip(got.b.tolist(), got.m.tolist(), got.n.tolist(), got.t.tolist(), got.k.tolist()))
    want = _dense_contacts(center, heading, speed, objects, valid)
    assert len(want) > 50
    assert got_set == want
    assert len(got_set) == len(got)  # no duplicates


def test_first_per_track_marks_the_earliest_event():
    track = torch.tensor([0, 0, 1, 1, 1, 2])
    order = torch.tensor([5, 3, 9, 2, 4, 7])
    assert first_per_track(track, order, 3).tolist() == [False, True, False, True, False, True]
