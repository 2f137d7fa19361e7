"""Official NAVSIM splits (scene-filter YAML + train/val/test log lists) as the datamodule's stages."""

from __future__ import annotations

import logging

import pytest
import yaml

from lady.data.datamodule import DrivingDataModule
from lady.data.index import read_index
from lady.data.splits import official_split, read_log_split, read_scene_filter


def _write_splits(tmp_path, cache):
    """A scene-filter folder and a log-split file over the tiny cache's logs (as NAVSIM writes them)."""
    index = read_index(cache)
    logs = sorted(index.logs)
    toks = {lg: index.logs[lg].tokens for lg in logs}
    folder = tmp_path / "scene_filter"
    folder.mkdir()
    # "mini": 4 logs, every other token, plus 3 tokens the cache does not hold
    mini = {
        "_target_": "navsim.common.dataclasses.SceneFilter",
        "num_history_frames": 4,
        "log_names": logs[:4],
        "tokens": [t for lg in logs[:4] for t in toks[lg][::2]] + ["gone_a", "gone_b", "gone_c"],
    }
    (folder / "mini.yaml").write_text(yaml.safe_dump(mini))
    (folder / "later.yaml").write_text(yaml.safe_dump({"log_names": logs[4:6], "tokens": None}))
    log_split = tmp_path / "log_split.yaml"
    log_split.write_text(
        yaml.safe_dump({"train_logs": logs[:2] + logs[4:], "val_logs": logs[2:3], "test_logs": logs[3:4]})
    )
    return folder, log_split, logs, toks


def test_a_split_name_divides_the_filter_by_the_log_lists(tiny_cache, tmp_path, caplog):
    folder, log_split, logs, toks = _write_splits(tmp_path, tiny_cache)
    dm = DrivingDataModule(tiny_cache, history_frames=2, split="mini", split_dir=folder, log_split=log_split)
    with caplog.at_level(logging.WARNING):
        dm.setup()
    assert dm.split_logs == {"train": logs[:2], "val": logs[2:3], "test": logs[3:4]}
    want_train = {t for lg in logs[:2] for t in toks[lg][::2]}
    assert dm.split_tokens["train"] == want_train
    assert {dm.datasets["train"][i]["token"] for i in range(len(dm.datasets["train"]))} == want_train
    assert len(dm.datasets["val"]) == len(toks[logs[2]][::2])
    # history frames still come from every token of the log, also those the split leaves out
    sample = dm.datasets["train"][1]
    assert sample["valid"].all()
    assert dm.split_missing == {"mini": 3}
    assert "3 of" in caplog.text and "gone_a" in caplog.text


def test_a_mapping_takes_each_stage_from_its_filter(tiny_cache, tmp_path):
    folder, log_split, logs, toks = _write_splits(tmp_path, tiny_cache)
    index = read_index(tiny_cache)
    # a log list that puts the same log in two stages makes them share tokens
    (tmp_path / "overlap.yaml").write_text(
        yaml.safe_dump({"train_logs": logs[4:5], "val_logs": [], "test_logs": logs[4:5]})
    )
    split = official_split({"train": "mini", "val": "mini", "test": "later"}, index, folder, log_split)
    assert split.logs["test"] == logs[4:6]  # named once: all its logs, every token (tokens: null)
    assert split.tokens["test"] == {t for lg in logs[4:6] for t in toks[lg]}
    assert split.logs["train"] == logs[:2] and split.logs["val"] == logs[2:3]
    with pytest.raises(ValueError, match="both train and test"):
        official_split({"train": "later", "test": "later"}, index, folder, tmp_path / "overlap.yaml")
    with pytest.raises(ValueError, match=r"unknown split 'navfoo'.*\['later', 'mini'\]"):
        read_scene_filter("navfoo", folder)
    with pytest.raises(ValueError, match="keys must be among"):
        official_split({"training": "mini"}, index, folder, log_split)


def test_split_override_composes_from_the_command_line(tiny_cache, tiny_anchors, tmp_path):
    from tests.conftest import ci_overrides, compose_train

    folder, log_split, logs, _ = _write_splits(tmp_path, tiny_cache)
    cfg = compose_train(
        ci_overrides(tiny_cache, tiny_anchors)
        + ["data.split=mini", f"+data.split_dir={folder}", f"+data.log_split={log_split}"]  # fmt: skip
    )
    from hydra.utils import instantiate

    dm = instantiate(cfg.data, prepare_cache=None)
    dm.setup()
    assert dm.split_logs["val"] == logs[2:3]


@pytest.mark.navsim
def test_the_devkit_splits_read_as_navsim_defines_them(navsim_any):
    navtest = read_scene_filter("navtest")
    assert len(navtest.log_names) == 136 and len(navtest.tokens) == 12146
    lists = read_log_split()
    assert navtest.log_names <= lists["test"]
    navmini = read_scene_filter("navmini")
    assert len(navmini.tokens) == 396


def test_test_split_names_the_test_stage(tiny_cache, tmp_path):
    folder, log_split, logs, toks = _write_splits(tmp_path, tiny_cache)
    dm = DrivingDataModule(
        tiny_cache, history_frames=2, split="mini", test_split="later", split_dir=folder, log_split=log_split
    )
    dm.setup()
    assert dm.split_logs["train"] == logs[:2] and dm.split_logs["test"] == logs[4:6]
    with pytest.raises(ValueError, match="test_split"):
        DrivingDataModule(tiny_cache, split=(0.8, 0.1, 0.1), test_split="navtest")
