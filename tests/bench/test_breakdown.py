"""`python -m lady.benchmark breakdown`: the parts of one streaming frame and the files they go to."""

import csv
import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lady.bench.breakdown import CSV_COLUMNS, PARTS, breakdown_rows, run_breakdown
from lady.utils.config import CONF_DIR

CONF = CONF_DIR


def test_rows_divide_by_the_cnn_median():
    rows = breakdown_rows("tiny", {"cnn": [2.0, 4.0, 3.0], "plan": [9.0, 6.0, 7.0]})
    by = {r["part"]: r for r in rows}
    assert by["cnn"]["ratio_to_cnn"] == 1.0
    assert by["plan"]["latency_ms_median"] == 7.0 and by["plan"]["ratio_to_cnn"] == pytest.approx(7.0 / 3.0)
    assert by["plan"]["latency_ms_p90"] == pytest.approx(8.6)


def test_tiny_breakdown_writes_every_part(tmp_path, capsys):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("breakdown", overrides=["warmup=0", "repeats=2", "history_frames=2"])
    GlobalHydra.instance().clear()
    rows = run_breakdown(cfg, tmp_path)
    with open(tmp_path / "breakdown.csv") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == CSV_COLUMNS
        got = list(reader)
    assert [r["part"] for r in got] == list(PARTS) and len(rows) == len(PARTS)
    med = {r["part"]: float(r["latency_ms_median"]) for r in got}
    assert all(v > 0 for v in med.values())
    meta = json.loads((tmp_path / "breakdown.json").read_text())
    # The plan does all the CNN's arithmetic and more: its FLOP floor is above 1.
    assert meta["gflop"]["plan"] > meta["gflop"]["encoder"] > meta["gflop"]["cnn"] > 0
    assert meta["flop_floor"] == pytest.approx(meta["gflop"]["plan"] / meta["gflop"]["cnn"])
    # The whole step contains the CNN branches and the encoder contains them too.
    assert med["plan"] > med["cnn"] and med["encoder"] > med["cnn"]
    meta = json.loads((tmp_path / "breakdown.json").read_text())
    assert meta["plan_over_cnn"] == pytest.approx(med["plan"] / med["cnn"], rel=1e-6)
    assert meta["size"] == "tiny" and meta["environment"]["torch_threads"] == 1
    assert len(meta["samples_ms"]["plan"]) == 2
    assert "plan / cnn" in (tmp_path / "breakdown.md").read_text()
    assert str(tmp_path / "breakdown.csv") in capsys.readouterr().out


def test_profile_files_every_part_by_kind_of_op(tmp_path, capfd):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("breakdown", overrides=["warmup=0", "repeats=1", "history_frames=2", "profile=true"])
    GlobalHydra.instance().clear()
    run_breakdown(cfg, tmp_path)
    prof = json.loads((tmp_path / "breakdown.json").read_text())["profile_self_ms"]
    assert set(prof) == set(PARTS)
    assert prof["cnn"]["conv"] > 0 and prof["cnn"]["matmul"] == 0  # the bare branches multiply no matrices
    assert prof["decoder"]["conv"] == 0 and prof["decoder"]["matmul"] > 0
    assert "by kind of op" in (tmp_path / "breakdown.md").read_text()
    assert "USDT" not in capfd.readouterr().err  # the profiler's per-call log lines stay quiet


def test_backbone_and_cross_are_chosen_like_in_train():
    """`breakdown cross=softmax backbone=gla` selects the config groups (a plain key named like a group
    could not be overridden from the command line)."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("breakdown", overrides=["cross=softmax", "backbone=gla"])
    GlobalHydra.instance().clear()
    assert (cfg.backbone.name, cfg.cross.name) == ("gla", "softmax")


@pytest.mark.slow
def test_compiled_breakdown_checks_the_plan_and_names_its_rows(tmp_path):
    """compile=true times Inductor graphs of every part (minutes of C++ compile on CPU): the compiled
    plan's trajectory equals the eager one within 1e-5 and the rows say they are compiled."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("breakdown", overrides=["warmup=0", "repeats=2", "history_frames=2", "compile=true"])
    GlobalHydra.instance().clear()
    rows = run_breakdown(cfg, tmp_path)
    assert {r["model"] for r in rows} == {"tiny+compile"}
    meta = json.loads((tmp_path / "breakdown.json").read_text())
    assert meta["compiled"] is True and 0 <= meta["compiled_plan_max_abs_diff"] <= 1e-5


def test_parts_run_a_multi_sweep_model():
    """With lidar_sweeps the bare LiDAR branch is fed that many stacked frames (its stem reads them)."""
    from lady.bench.breakdown import breakdown_parts
    from lady.model import build_lady

    model = build_lady("tiny", lidar_sweeps=2, history_frames=2).eval()
    parts = breakdown_parts(model)
    with torch.inference_mode():  # as time_parts calls them
        cam, lid = parts["cnn"]()
        traj = parts["plan"]()[0]
    assert lid.shape[0] == cam.shape[0] == 1
    assert traj.shape == (1, 8, 3)
