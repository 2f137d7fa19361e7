"""Bad caches: each error names the file, the token and what was expected; skip mode counts them."""

from __future__ import annotations

import gzip
import json
import pickle
from pathlib import Path

import pytest
import torch

from lady.data.cache import builder_path, load_token, write_meta
from lady.data.datamodule import DrivingDataModule
from lady.data.errors import (
    CorruptFileError,
    IndexInvalidError,
    IndexMissingError,
    MissingBuilderError,
    NonFiniteError,
    ProfileMismatchError,
    SchemaMismatchError,
)
from lady.data.schema import get_profile


def _first(logs: dict, log: str = "log_003", i: int = 0) -> tuple[str, str]:
    return log, logs[log]["tokens"][i]


def _rewrite(path: Path, **changes: torch.Tensor) -> None:
    with gzip.open(path, "rb") as f:
        data = pickle.load(f)
    data.update(changes)
    with gzip.open(path, "wb", compresslevel=1) as f:
        pickle.dump(data, f)


def _all_batches(dm: DrivingDataModule) -> int:
    dm.setup()
    return sum(len(b["token"]) for split in ("train", "val", "test") for b in dm._loader(split))


def _dm(cache: Path, **kw) -> DrivingDataModule:
    return DrivingDataModule(cache, history_frames=2, batch_size=1, split=(0.6, 0.2, 0.2), **kw)


def test_truncated_gz(fake_cache) -> None:
    cache, logs = fake_cache
    log, tok = _first(logs)
    p = builder_path(cache, log, tok, "transfuser_target")
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    with pytest.raises(CorruptFileError) as e:
        load_token(cache, log, tok)
    assert str(p) in str(e.value) and tok in str(e.value) and "gzip" in str(e.value)


def test_corrupt_pickle_inside_valid_gzip(fake_cache) -> None:
    cache, logs = fake_cache
    log, tok = _first(logs)
    p = builder_path(cache, log, tok, "transfuser_feature")
    p.write_bytes(gzip.compress(b"\x80\x04garbage that is not a pickle"))
    with pytest.raises(CorruptFileError, match="unreadable pickle") as e:
        load_token(cache, log, tok)
    assert str(p) in str(e.value) and tok in str(e.value)


def test_missing_builder_file(fake_cache) -> None:
    cache, logs = fake_cache
    log, tok = _first(logs)
    p = builder_path(cache, log, tok, "transfuser_target")
    p.unlink()
    with pytest.raises(MissingBuilderError) as e:
        load_token(cache, log, tok)
    assert str(p) in str(e.value) and tok in str(e.value)
    # the index names it, so the DataModule refuses at setup, naming the file...
    with pytest.raises(IndexInvalidError, match="transfuser_target.gz") as e:
        _dm(cache).setup()
    assert tok in str(e.value)
    # ...or drops it and says so
    dm = _dm(cache, skip_bad_samples=True)
    assert _all_batches(dm) == sum(len(e["tokens"]) for e in logs.values()) - 1
    assert dm.index.dropped_tokens == ((log, tok),)


@pytest.mark.parametrize(
    ("key", "value", "err", "words"),
    [
        ("agent_states", torch.zeros(30, 4), SchemaMismatchError, ["(30, 4)", "(30, 5)"]),
        (
            "agent_states",
            torch.zeros(30, 5, dtype=torch.float64),
            SchemaMismatchError,
            ["float64", "float32"],
        ),
        ("agent_labels", torch.zeros(30), SchemaMismatchError, ["dtype float32", "bool"]),
        ("agent_states", torch.full((30, 5), float("nan")), NonFiniteError, ["150 NaN/inf"]),
        (
            "trajectory",
            torch.tensor([float("inf")] * 24, dtype=torch.float64).view(8, 3),
            NonFiniteError,
            ["24"],
        ),
    ],
)
def test_wrong_shape_dtype_nan_inf(fake_cache, key, value, err, words) -> None:
    cache, logs = fake_cache
    log, tok = _first(logs)
    p = builder_path(cache, log, tok, "transfuser_target")
    _rewrite(p, **{key: value})
    with pytest.raises(err) as e:
        load_token(cache, log, tok, profile=get_profile("tiny"))
    msg = str(e.value)
    assert str(p) in msg and tok in msg and key in msg
    for w in words:
        assert w in msg
    # through the dataset: raises by default, skipped and counted on request
    dm = _dm(cache, train_logs=[log])
    dm.setup()
    with pytest.raises(err):
        list(dm.train_dataloader())
    dm = _dm(cache, train_logs=[log], skip_bad_samples=True)
    dm.setup()
    batches = list(dm.train_dataloader())
    assert len(batches) == len(logs[log]["tokens"]) and tok not in [b["token"][0] for b in batches]
    assert dm.num_skipped >= 1


def test_bad_history_frame_ends_the_history(fake_cache) -> None:
    cache, logs = fake_cache
    log, tok = _first(logs, "log_004", 3)
    _rewrite(builder_path(cache, log, tok, "transfuser_feature"), camera_feature=torch.zeros(3, 64, 255))
    dm = DrivingDataModule(cache, history_frames=4, train_logs=[log], skip_bad_samples=True)
    dm.setup()
    ds = dm.datasets["train"]
    sample = ds[5]  # history 4, 3, 2 of which 3 is bad: only 4 survives
    assert sample["token"] == logs[log]["tokens"][5]
    assert sample["valid"].tolist() == [False, False, True, True]
    assert ds.skipped.count == 1 and "(3, 64, 255)" in ds.skipped.reasons[0]


def test_cache_without_index(fake_cache) -> None:
    cache, _ = fake_cache
    (cache / "index.json").unlink()
    with pytest.raises(IndexMissingError, match="python -m lady.data.index") as e:
        _dm(cache).setup()
    assert str(cache / "index.json") in str(e.value)


def test_prepare_cache_is_called_when_index_missing(tmp_path: Path) -> None:
    from lady.data.random_cache import write_random_cache

    calls = []

    def prepare(path: Path) -> None:
        calls.append(path)
        write_random_cache(path, "tiny", n_logs=3, frames_per_log=2)

    dm = DrivingDataModule(tmp_path / "new", prepare_cache=prepare, batch_size=1)
    dm.prepare_data()
    dm.prepare_data()  # the index exists now: not called again
    dm.setup()
    assert calls == [tmp_path / "new"] and dm.index.num_tokens == 6


def test_index_naming_missing_tokens(fake_cache) -> None:
    cache, logs = fake_cache
    index = json.loads((cache / "index.json").read_text())
    index["logs"]["log_000"]["tokens"][2] = "0123456789abcdef"
    (cache / "index.json").write_text(json.dumps(index))
    with pytest.raises(IndexInvalidError) as e:
        _dm(cache).setup()
    assert "0123456789abcdef" in str(e.value) and "log_000" in str(e.value)
    dm = _dm(cache, skip_bad_samples=True)
    dm.setup()
    assert dm.index.dropped_tokens == (("log_000", "0123456789abcdef"),)


def test_corrupt_or_empty_index_json(fake_cache) -> None:
    cache, _ = fake_cache
    (cache / "index.json").write_text('{"logs": {"a": ')
    with pytest.raises(CorruptFileError, match="not valid JSON"):
        _dm(cache).setup()
    (cache / "index.json").write_text('{"version": 1, "logs": {}}')
    with pytest.raises(IndexInvalidError, match="no readable token"):
        _dm(cache).setup()


def test_profile_mismatch(fake_cache) -> None:
    cache, _ = fake_cache
    with pytest.raises(ProfileMismatchError) as e:
        _dm(cache, expected_profile="navsim").setup()
    msg = str(e.value)
    assert "meta.json" in msg and "(64, 256)" in msg and "(256, 1024)" in msg
    _dm(cache, expected_profile="tiny").setup()
    # meta.json claims navsim but the tokens are tiny: the first read names file, token and shapes
    write_meta(cache, "navsim")
    dm = _dm(cache, expected_profile="navsim")
    dm.setup()
    with pytest.raises(SchemaMismatchError, match=r"shape \(32, 64\), expected \(128, 256\)"):
        next(iter(dm.train_dataloader()))


def test_check_cache_lists_every_bad_token(fake_cache, capsys) -> None:
    from lady.data.index.cli import main as index_main

    cache, logs = fake_cache
    assert index_main(["--cache", str(cache), "--check"]) == 0
    (log_a, tok_a), (log_b, tok_b) = _first(logs, "log_000", 1), _first(logs, "log_002", 2)
    p = builder_path(cache, log_a, tok_a, "lady_metric")
    p.write_bytes(p.read_bytes()[:100])
    builder_path(cache, log_b, tok_b, "transfuser_feature").unlink()
    capsys.readouterr()
    assert index_main(["--cache", str(cache), "--check"]) == 1
    out = capsys.readouterr().out
    assert f"checked {sum(len(e['tokens']) for e in logs.values())} tokens: 2 bad" in out
    assert tok_a in out and "lady_metric.gz" in out and f"{log_b}/{tok_b}" in out


def test_routes_turn_a_bad_frame_into_an_invalid_one(fake_cache) -> None:
    cache, logs = fake_cache
    log, tok = _first(logs, "log_002", 1)
    builder_path(cache, log, tok, "transfuser_target").write_bytes(b"not gzip")
    kw = dict(mode="routes", batch_size=1, chunk_frames=3, train_logs=[log], load_metric=False)
    dm = DrivingDataModule(cache, **kw)
    dm.setup()
    with pytest.raises(CorruptFileError, match=tok):
        next(iter(dm.train_dataloader()))
    dm = DrivingDataModule(cache, skip_bad_samples=True, **kw)
    dm.setup()
    (batch,) = list(dm.train_dataloader())
    assert batch["valid"].tolist() == [[True, False, True]] and batch["token"][0][1] == ""
    assert dm.num_skipped == 1
