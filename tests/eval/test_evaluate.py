"""`python -m lady.evaluate` end to end on a tiny trained checkpoint and a small random cache."""

import csv
import functools
import json
import logging
from pathlib import Path

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from lady.evaluate import data_config, data_overridden, evaluate
from lady.utils.config import CONF_DIR

from .conftest import TRAIN_FRAMES

CONF = CONF_DIR
FRAMES = "[1,4,6,12,inf]"
LABELS = ["1", "4", "6", "12", "inf"]
SPLITS = {"train_logs": ["log_001"], "val_logs": ["log_002"], "test_logs": ["log_000"]}


def _data_overrides(cache: Path) -> list[str]:
    return [
        f"data.cache_dir={cache}",
        "data.prepare_cache=null",
        *(f"+data.{k}=[{','.join(v)}]" for k, v in SPLITS.items()),
    ]


@pytest.fixture(scope="module")
def trained_checkpoint(eval_cache, tmp_path_factory) -> Path:
    """Two optimiser steps of a tiny LADY through Lightning, saved as <run>/checkpoints/last.ckpt."""
    from lady.data import DrivingDataModule
    from lady.lit import LadyModule
    from lady.model import build_lady

    run = tmp_path_factory.mktemp("train_run")
    torch.manual_seed(0)
    config = {"_target_": "lady.model.build_lady", "size": "tiny", "history_frames": TRAIN_FRAMES}
    module = LadyModule(
        net=build_lady("tiny", history_frames=TRAIN_FRAMES),
        optimizer=functools.partial(torch.optim.AdamW, lr=1e-3),
    )
    module.model_config = config
    # The val split must not overlap train, so this datamodule uses a disjoint (empty) val split.
    dm = DrivingDataModule(eval_cache, history_frames=TRAIN_FRAMES, batch_size=2, train_logs=["log_001"])
    trainer = L.Trainer(
        max_steps=2, limit_val_batches=0, logger=False, enable_checkpointing=False, accelerator="cpu",
        enable_progress_bar=False, enable_model_summary=False,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    path = run / "checkpoints" / "last.ckpt"
    trainer.save_checkpoint(path)
    return path


def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("eval", overrides=overrides)
    GlobalHydra.instance().clear()
    return cfg


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_lady_checkpoint_writes_every_file_with_a_row_per_history(trained_checkpoint, eval_cache, tmp_path):
    overrides = [f"ckpt_path={trained_checkpoint}", f"eval.frames={FRAMES}", *_data_overrides(eval_cache)]
    cfg = _compose(overrides)
    result = evaluate(cfg, tmp_path, overrides)
    for name in ("metrics.json", "metrics.csv", "metrics.md", "pdms_vs_history.png"):
        assert (tmp_path / name).is_file(), name
    rows = _read_csv(tmp_path / "metrics.csv")
    assert [r["frames"] for r in rows] == LABELS
    assert [r["mode"] for r in rows] == ["padded", "padded", "sliding", "sliding", "log"]
    by = {r["frames"]: r for r in rows}
    # The single test log has 12 frames: the 12-frame sliding window reaches its start everywhere.
    assert result["info"]["frames_scored"] == 12
    numeric = [c for c in by["inf"] if c not in ("frames", "mode")]
    assert {"pdms", "nc", "dac", "ttc", "ep", "c", "bon_pdms", "ade", "fde"} <= set(numeric)
    assert all(by["12"][c] == by["inf"][c] for c in numeric)
    for r in rows:
        assert 0.0 <= float(r["pdms"]) <= float(r["bon_pdms"]) <= 1.0
    meta = json.loads((tmp_path / "metrics.json").read_text())
    assert meta["frames"] == LABELS and meta["train_frames"] == TRAIN_FRAMES
    assert meta["results"]["inf"]["pdms"] == pytest.approx(float(by["inf"]["pdms"]))
    assert (tmp_path / "pdms_vs_history.png").read_bytes()[:4] == b"\x89PNG"
    assert "| inf | log |" in (tmp_path / "metrics.md").read_text()
    # Each length against the first, on the same frames: the difference and its paired interval.
    first = float(rows[0]["pdms"])
    assert (
        float(rows[0]["diff/pdms"]) == float(rows[0]["diff_lo/pdms"]) == float(rows[0]["diff_hi/pdms"]) == 0
    )
    for r in rows[1:]:
        assert float(r["diff/pdms"]) == pytest.approx(float(r["pdms"]) - first, abs=1e-9)
        assert float(r["diff_lo/pdms"]) - 1e-12 <= float(r["diff/pdms"]) <= float(r["diff_hi/pdms"]) + 1e-12
    assert f"minus N = {LABELS[0]} (paired" in (tmp_path / "metrics.md").read_text()


def test_select_changes_the_plan_not_the_candidates(trained_checkpoint, eval_cache, tmp_path):
    results = {}
    for select in ("score", "confidence", "hybrid"):
        overrides = [f"ckpt_path={trained_checkpoint}", "eval.frames=[1]", f"eval.select={select}",
                     *_data_overrides(eval_cache)]  # fmt: skip
        out = tmp_path / select
        evaluate(_compose(overrides), out, overrides)
        meta = json.loads((out / "metrics.json").read_text())
        assert meta["select"] == select
        results[select] = meta["results"]["1"]
    # Best-of-N reads every candidate, whichever is the plan
    assert results["score"]["bon_pdms"] == pytest.approx(results["confidence"]["bon_pdms"])
    assert results["score"]["bon_pdms"] == pytest.approx(results["hybrid"]["bon_pdms"])
    bad = [f"ckpt_path={trained_checkpoint}", "eval.select=best", *_data_overrides(eval_cache)]
    with pytest.raises(ValueError, match="eval.select='best'"):
        evaluate(_compose(bad), tmp_path / "bad", bad)


@pytest.mark.parametrize("planner", ["constant_velocity", "ego_mlp"])
def test_baselines_use_the_same_command(planner, eval_cache, tmp_path, caplog):
    overrides = [
        f"planner={planner}",
        f"eval.frames={FRAMES}",
        "planner.fit.epochs=2",
        *_data_overrides(eval_cache),
    ]
    if planner == "constant_velocity":
        overrides.remove("planner.fit.epochs=2")
    with caplog.at_level(logging.INFO, logger="lady.evaluate"):
        result = evaluate(_compose(overrides), tmp_path, overrides)
    assert f"evaluating {planner} (no history)" in caplog.text and "trained on" not in caplog.text
    assert "wrote metrics.json" in caplog.text and str(tmp_path.resolve()) in caplog.text
    rows = _read_csv(tmp_path / "metrics.csv")
    assert [r["frames"] for r in rows] == LABELS
    assert len({r["pdms"] for r in rows}) == 1  # no history: the same plan at every length
    assert {r["mode"] for r in rows} == {"none"}
    assert result["info"]["planner"] == planner


def test_data_comes_from_the_checkpoint_run_unless_overridden(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    OmegaConf.save(OmegaConf.create({"seed": 7, "data": {"cache_dir": "/caches/c", "seed": "${seed}"}}),
                   run / ".hydra" / "config.yaml")  # fmt: skip
    ckpt = run / "checkpoints" / "last.ckpt"
    cfg = _compose([f"ckpt_path={ckpt}"])
    data, source = data_config(cfg, [f"ckpt_path={ckpt}"])
    assert data == {"cache_dir": "/caches/c", "seed": 7} and source.endswith("config.yaml")
    data, source = data_config(cfg, [f"ckpt_path={ckpt}", "data=navsim"])
    assert source == "eval config"
    assert data_overridden(["data.cache_dir=/x"]) and data_overridden(["+data.test_logs=[a]"])
    assert not data_overridden(["database=1", "eval.frames=[1]"])


def test_a_cache_without_metric_records_reports_displacement_only(tmp_path):
    from lady.data.random_cache import write_random_cache

    cache = tmp_path / "cache"
    write_random_cache(cache, "tiny", n_logs=3, frames_per_log=4, metric=False, seed=5)
    overrides = ["planner=constant_velocity", "eval.frames=[1,inf]", *_data_overrides(cache)]
    evaluate(_compose(overrides), tmp_path / "out", overrides)
    rows = _read_csv(tmp_path / "out" / "metrics.csv")
    assert [r["frames"] for r in rows] == ["1", "inf"]
    assert "ade" in rows[0] and "pdms" not in rows[0]
    assert float(rows[0]["ade"]) > 0


def test_lady_without_a_checkpoint_is_a_clear_error(tmp_path, eval_cache):
    with pytest.raises(ValueError, match="ckpt_path"):
        evaluate(_compose(_data_overrides(eval_cache)), tmp_path, [])


def test_metric_epdms_reports_navsim_v2s_score(eval_cache, tmp_path):
    overrides = ["planner=constant_velocity", "eval.frames=[1]", "metric=epdms", *_data_overrides(eval_cache)]
    evaluate(_compose(overrides), tmp_path, overrides)
    rows = _read_csv(tmp_path / "metrics.csv")
    assert {"epdms", "ddc", "tlc", "lk", "hc", "bon_epdms"} <= set(rows[0]) and "pdms" not in rows[0]
    assert 0.0 <= float(rows[0]["epdms"]) <= 1.0
    assert "## EPDMS per scenario family" in (tmp_path / "metrics.md").read_text()
    with pytest.raises(ValueError, match="metric='pdmsv2'"):
        bad = ["planner=constant_velocity", "metric=pdmsv2", *_data_overrides(eval_cache)]
        evaluate(_compose(bad), tmp_path, bad)
