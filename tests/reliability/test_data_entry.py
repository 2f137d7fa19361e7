"""Probes 6-8 on the data door: values that load but are wrong, index paths that leave the cache, and
the errors a user sees; every one is reported by ``python -m lady.data.index --check``."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch

from lady.data.cache import builder_path, dump_builder, load_token, read_builder
from lady.data.errors import (
    CorruptFileError,
    IndexInvalidError,
    IndexMissingError,
    NonFiniteError,
    OutOfRangeError,
    ProfileMismatchError,
    UnsafePathError,
)
from lady.data.index import profile_from_meta, read_index, read_meta
from lady.data.index.build import build_index
from lady.data.index.cli import main
from lady.data.random_cache import write_random_cache
from lady.data.schema import get_profile


@pytest.fixture
def cache(tmp_path) -> tuple[Path, dict]:
    root = tmp_path / "cache"
    logs = write_random_cache(root, "tiny", n_logs=2, frames_per_log=3, metric=True)
    return root, logs


def _rewrite(cache: Path, log: str, tok: str, builder: str, **values: torch.Tensor) -> Path:
    path = builder_path(cache, log, tok, builder)
    data = read_builder(path)
    data.update(values)
    dump_builder(path, data)
    return path


def _index(cache: Path) -> dict:
    return json.loads((cache / "index.json").read_text())


def _write_index(cache: Path, raw: dict) -> None:
    (cache / "index.json").write_text(json.dumps(raw))


F64 = torch.float64
JUMPS = torch.zeros(8, 3, dtype=F64)
JUMPS[:, 0] = torch.arange(1, 9) * 150.0  # 150 m per 0.5 s
TARGET, FEATURE, METRIC = "transfuser_target", "transfuser_feature", "lady_metric"
BAD_VALUES = [
    # (builder, key, value, error, words): each loads, and each broke training or scoring before.
    (TARGET, "trajectory", torch.full((8, 3), 1e39, dtype=F64), NonFiniteError, "float32"),
    (TARGET, "bev_semantic_map", torch.full((32, 64), 99.0), OutOfRangeError, "class ids"),
    (TARGET, "bev_semantic_map", torch.full((32, 64), -1.0), OutOfRangeError, "class ids"),
    (TARGET, "bev_semantic_map", torch.full((32, 64), 2.5), OutOfRangeError, "whole numbers"),
    (FEATURE, "status_feature", torch.full((8,), 3e38), OutOfRangeError, "expected within"),
    (TARGET, "agent_states", torch.full((30, 5), 1e30), OutOfRangeError, "expected within"),
    (METRIC, "objects_type", torch.full((64,), 1000, dtype=torch.int64), OutOfRangeError, "class ids"),
    (TARGET, "trajectory", JUMPS, OutOfRangeError, "step of 150.0 m"),
]


@pytest.mark.parametrize(("builder", "key", "value", "err", "words"), BAD_VALUES,
                         ids=[f"{b[1]}-{i}" for i, b in enumerate(BAD_VALUES)])  # fmt: skip
def test_values_that_load_but_are_wrong_are_caught_where_they_enter(cache, builder, key, value, err, words,
                                                                    capsys):  # fmt: skip
    root, logs = cache
    tok = logs["log_001"]["tokens"][1]
    path = _rewrite(root, "log_001", tok, builder, **{key: value})
    builders = ("transfuser_feature", "transfuser_target", "lady_metric")
    with pytest.raises(err, match=words) as info:
        load_token(root, "log_001", tok, builders, profile=get_profile("tiny"))
    assert str(path) in str(info.value) and key in str(info.value)
    # ... and --check names it.
    assert main(["--cache", str(root), "--check"]) == 1
    out = capsys.readouterr().out
    assert "checked 6 tokens: 1 bad" in out and tok in out and key in out


def test_a_sound_cache_checks_clean(cache, capsys):
    root, _ = cache
    assert main(["--cache", str(root), "--check"]) == 0
    assert "checked 6 tokens: 0 bad" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["../log_000", "/etc", "a/b", "..", "."])
@pytest.mark.parametrize("field", ["token", "log"])
def test_index_names_that_leave_their_directory_are_refused(cache, field, name, capsys):
    root, _ = cache
    raw = _index(root)
    if field == "token":
        raw["logs"]["log_001"]["tokens"][0] = name
    else:
        raw["logs"][name] = raw["logs"].pop("log_001")
    _write_index(root, raw)
    with pytest.raises(UnsafePathError, match="plain directory name"):
        read_index(root)
    assert main(["--cache", str(root), "--check"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err and "Traceback" not in err


def test_a_symlink_leaving_the_cache_root_is_refused(cache, tmp_path):
    root, logs = cache
    outside = tmp_path / "outside"
    tok = logs["log_001"]["tokens"][0]
    (root / "log_001" / tok).rename(outside)
    (root / "log_001" / tok).symlink_to(outside, target_is_directory=True)
    with pytest.raises(UnsafePathError, match="outside the cache root"):
        read_index(root)
    # A symlinked cache root itself is fine: confinement is to the resolved root.
    link = tmp_path / "link"
    link.symlink_to(root, target_is_directory=True)
    (root / "log_001" / tok).unlink()
    outside.rename(root / "log_001" / tok)
    assert read_index(link).num_tokens == 6


def test_a_token_listed_by_two_logs_is_refused(cache):
    root, logs = cache
    raw = _index(root)
    raw["logs"]["log_001"]["tokens"][0] = logs["log_000"]["tokens"][0]
    _write_index(root, raw)
    with pytest.raises(IndexInvalidError, match="in log 'log_000' and in log 'log_001'"):
        read_index(root)
    raw["logs"]["log_001"]["tokens"][1] = raw["logs"]["log_001"]["tokens"][2]
    raw["logs"]["log_001"]["tokens"][0] = logs["log_001"]["tokens"][0]
    _write_index(root, raw)
    with pytest.raises(IndexInvalidError, match="twice in"):
        read_index(root)


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda r: r["logs"]["log_000"].update(timestamps_us=["9", "10", "11"]), "list of integers"),
        (lambda r: r["logs"]["log_000"].update(timestamps_us=[True, 2, 3]), "list of integers"),
        (lambda r: r["logs"]["log_000"].update(tokens=7), "list of strings"),
        (lambda r: r["logs"]["log_000"].update(tokens=[1, 2, 3]), "list of strings"),
        (lambda r: r["logs"]["log_000"].update(scenario=[None, None, None]), "list of strings"),
        (lambda r: r.update(frame_interval_s="half"), "frame_interval_s"),
        (lambda r: r.update(frame_interval_s=-1), "frame_interval_s"),
    ],
    ids=[
        "string-stamps",
        "bool-stamp",
        "tokens-int",
        "int-tokens",
        "null-scenario",
        "interval-str",
        "interval-neg",
    ],
)
def test_index_field_types_are_checked(cache, edit, words):
    root, _ = cache
    raw = _index(root)
    edit(raw)
    _write_index(root, raw)
    with pytest.raises(IndexInvalidError, match=words):
        read_index(root)


def test_deeply_nested_index_json_is_a_clear_error(cache):
    root, _ = cache
    (root / "index.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CorruptFileError, match="not valid JSON"):
        read_index(root)


def test_missing_cache_dir_is_named_as_such(tmp_path):
    with pytest.raises(IndexMissingError, match="does not exist"):
        read_meta(tmp_path / "nope")


def test_unregistered_profile_mismatch_names_both(cache):
    root, _ = cache
    meta = read_meta(root)
    meta.update(profile="custom", camera_hw=[32, 128], name="tiny")
    with pytest.raises(ProfileMismatchError, match=r"profile 'custom' \(unregistered.*camera_hw \(32, 128\)"):
        profile_from_meta(meta, "tiny")


def test_a_non_pickle_log_file_is_named(cache, tmp_path):
    root, _ = cache
    bad = tmp_path / "logs" / "log_000.pkl"
    bad.parent.mkdir()
    bad.write_bytes(b"this is not a pickle at all")
    with pytest.raises(CorruptFileError, match="not a readable log pickle") as info:
        build_index(root, [bad.parent], progress=False)
    assert str(bad) in str(info.value)
    bad.write_bytes(pickle.dumps([{"token": "t"}]))
    with pytest.raises(CorruptFileError, match="lacks token / timestamp / log_name"):
        build_index(root, [bad], progress=False)


def test_index_cli_prints_one_line_and_a_traceback_with_debug(tmp_path, capsys):
    (tmp_path / "c").mkdir()
    assert main(["--cache", str(tmp_path / "c"), "--check"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("python -m lady.data.index: error:") and err.count("\n") == 1
    with pytest.raises(IndexMissingError):
        main(["--cache", str(tmp_path / "c"), "--check", "--debug"])
