"""History windows at log starts, gaps and ends: zero-filled fronts, never a jump across a gap."""

from __future__ import annotations

import torch

from lady.data.cache import load_token
from lady.data.datasets import TokenReader
from lady.data.index import LogEntry, read_index
from lady.data.schema import get_profile
from lady.data.windows import HistoryWindowDataset, history_lengths


def test_follows_previous_and_history_lengths() -> None:
    us = 500_000
    entry = LogEntry(
        tokens=tuple("abcdefg"), timestamps_us=(0, us, 2 * us, 4 * us, 5 * us, 5 * us + 700_000, 6 * us)
    )
    follows = entry.follows_previous(0.5)
    # 1.0 s step = gap; 0.7 s <= 0.75 s = no gap; 0.3 s is too short and also breaks the chain
    assert follows == [False, True, True, False, True, True, False]
    assert history_lengths(follows) == [0, 1, 2, 0, 1, 2, 0]


def _dataset(cache, T: int, **kw) -> HistoryWindowDataset:
    index = read_index(cache)
    reader = TokenReader(cache, get_profile("tiny"), has_metric=True)
    return HistoryWindowDataset(reader, index, sorted(index.logs), T, **kw)


def test_window_composition_at_start_gap_and_end(fake_cache_ro) -> None:
    cache, logs = fake_cache_ro
    T = 4
    ds = _dataset(cache, T)
    assert len(ds) == sum(len(e["tokens"]) for e in logs.values())
    tokens = logs["log_001"]["tokens"]  # 10 frames, gap before frame 4
    expect_valid = {0: 1, 1: 2, 2: 3, 3: 4, 4: 1, 5: 2, 6: 3, 7: 4, 8: 4, 9: 4}
    by_token = {ds.samples[i][:2]: i for i in range(len(ds))}
    for pos, n_valid in expect_valid.items():
        s = ds[by_token[("log_001", pos)]]
        assert s["token"] == tokens[pos] and s["log"] == "log_001"
        assert s["valid"].tolist() == [False] * (T - n_valid) + [True] * n_valid
        assert s["camera"].shape == (T, 3, 64, 256) and s["status"].shape == (T, 8)
        for t in range(T):
            if t < T - n_valid:  # zero-filled front
                assert not s["camera"][t].any() and not s["lidar"][t].any() and not s["status"][t].any()
            else:  # frame t is the token T-1-t steps back, never across the gap
                ref = load_token(cache, "log_001", tokens[pos - (T - 1 - t)])
                assert torch.equal(s["camera"][t], ref["camera_feature"])
                assert torch.equal(s["status"][t], ref["status_feature"])
        cur = load_token(cache, "log_001", tokens[pos], ("transfuser_target", "lady_metric"))
        assert torch.equal(s["trajectory"], cur["trajectory"].float())
        assert torch.equal(s["metric"]["objects"], cur["objects"])
    # the last frame of a log is a sample with full history and nothing after it is read
    last = ds[by_token[("log_004", 11)]]
    assert last["valid"].all() and last["token"] == logs["log_004"]["tokens"][11]


def test_single_frame_windows_and_scenario_filter(fake_cache_ro) -> None:
    cache, logs = fake_cache_ro
    ds = _dataset(cache, 1)
    assert ds[0]["camera"].shape == (1, 3, 64, 256) and ds[0]["valid"].tolist() == [True]
    ds = _dataset(cache, 3, scenarios=["merging"])
    n_merging = sum(s == "merging" for e in logs.values() for s in e["scenario"])
    assert len(ds) == n_merging and all(ds[i]["scenario"] == "merging" for i in range(len(ds)))
    # filtering keeps history: the earlier frames of a merging token are read whatever their tag
    assert any(ds[i]["valid"].sum() == 3 for i in range(len(ds)))


class _CountingReader(TokenReader):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.reads: list[str] = []

    def _read(self, log, token, builder):
        self.reads.append(builder)
        return super()._read(log, token, builder)


def test_frame_cache_decodes_each_frame_once_in_order(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro
    index = read_index(cache)
    counts = {}
    for size in (0, 8):
        reader = _CountingReader(cache, get_profile("tiny"), has_metric=False, frame_cache=size)
        ds = HistoryWindowDataset(reader, index, ["log_004"], 4)
        samples = [ds[i] for i in range(len(ds))]
        counts[size] = reader.reads.count("transfuser_feature")
        assert [int(s["valid"].sum()) for s in samples] == [1, 2, 3] + [4] * 9
    assert counts == {0: 1 + 2 + 3 + 4 * 9, 8: 12}
