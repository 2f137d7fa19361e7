"""Route streaming: chunk order, first-chunk flags, row continuation, worker and rank splits."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader

from lady.data.datasets import TokenReader
from lady.data.index import read_index
from lady.data.routes import RouteChunkDataset, split_routes
from lady.data.schema import get_profile


def _routes(cache, B: int, L: int, **kw) -> RouteChunkDataset:
    index = read_index(cache)
    reader = TokenReader(cache, get_profile("tiny"), has_metric=kw.pop("metric", False))
    return RouteChunkDataset(reader, index, sorted(index.logs), B, L, **kw)


def test_split_routes_cuts_at_gaps(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro
    routes = split_routes(read_index(cache), ["log_000", "log_001", "log_002"])
    assert [(r.log, r.start, r.end) for r in routes] == [
        ("log_000", 0, 6),
        ("log_001", 0, 4),
        ("log_001", 4, 10),
        ("log_002", 0, 3),
    ]


def _replay(batches) -> dict[int, list[list[str]]]:
    """Per row, the token sequence of each route it played, checking flags as it goes."""
    rows: dict[int, list[list[str]]] = {}
    for batch in batches:
        B, L = batch["valid"].shape
        for b in range(B):
            if batch["first_chunk"][b]:
                rows.setdefault(b, []).append([])
                assert batch["frame_index"][b, 0] == 0
            valid = batch["valid"][b].tolist()
            # valid frames come first in a chunk (padding only at a route's end)
            assert valid == sorted(valid, reverse=True)
            toks = [t for t, v in zip(batch["token"][b], valid) if v]
            if toks:
                rows[b][-1].extend(toks)
                fi = batch["frame_index"][b, : len(toks)].tolist()
                assert fi == list(range(fi[0], fi[0] + len(toks)))
            if not any(valid):
                assert batch["log"][b] == "" and not batch["first_chunk"][b]
    return rows


def test_chunks_in_time_order_with_first_chunk_flags(fake_cache_ro) -> None:
    cache, logs = fake_cache_ro
    ds = _routes(cache, B=2, L=4, metric=True)
    batches = list(DataLoader(ds, batch_size=None))
    assert len(batches) == len(ds)
    b0 = batches[0]
    assert b0["camera"].shape == (2, 4, 3, 64, 256) and b0["trajectory"].shape == (2, 4, 8, 3)
    assert b0["metric"]["objects"].shape == (2, 4, 64, 50, 5) and b0["first_chunk"].tolist() == [True, True]
    assert b0["trajectory"].dtype == torch.float32 and b0["bev_semantic_map"].dtype == torch.long
    played = [seq for seqs in _replay(batches).values() for seq in seqs]
    expected = [list(logs[r.log]["tokens"][r.start : r.end]) for r in ds.routes]
    assert sorted(played) == sorted(expected)  # every route exactly once, each in time order


def test_workers_reproduce_the_single_process_sequence(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro
    ds = _routes(cache, B=2, L=3, shuffle=True, seed=3)
    ref = [b["token"] for b in DataLoader(ds, batch_size=None)]
    par = [b["token"] for b in DataLoader(ds, batch_size=None, num_workers=2)]
    assert par == ref
    ds.set_epoch(1)
    assert [b["token"] for b in DataLoader(ds, batch_size=None)] != ref  # reshuffled per epoch


def test_ranks_get_disjoint_routes_and_equal_lengths(fake_cache_ro) -> None:
    cache, logs = fake_cache_ro
    per_rank = [_routes(cache, B=1, L=4, rank=r, world_size=2) for r in range(2)]
    plans = [ds.plan() for ds in per_rank]
    assert len(plans[0]) == len(plans[1])
    routes = [{(c[0].log, c[0].start) for batch in p for c in batch if c is not None} for p in plans]
    assert routes[0].isdisjoint(routes[1])
    assert len(routes[0] | routes[1]) == len(per_rank[0].routes) == 6


def test_datamodule_route_loader_reshuffles_each_pass(fake_cache_ro) -> None:
    from lady.data.datamodule import DrivingDataModule

    cache, _ = fake_cache_ro
    dm = DrivingDataModule(
        cache, mode="routes", batch_size=1, chunk_frames=12, split=(1, 0, 0), load_metric=False
    )
    dm.setup()
    loader = dm.train_dataloader()
    ds = dm.datasets["train"]
    expected = [cell[0].log for (cell,) in ds.plan()]  # epoch 0; every route fits one chunk
    first = [b["log"][0] for b in loader]
    assert ds.epoch == 0 and first == expected
    second = [b["log"][0] for b in loader]
    assert ds.epoch == 1 and sorted(first) == sorted(second) and first != second
