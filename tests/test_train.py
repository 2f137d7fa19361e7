"""End-to-end runs of the train entry point on the tiny synthetic cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

from lady.train import train
from tests.conftest import ci_overrides, compose_train

REPO = Path(__file__).resolve().parents[1]


def _run(cfg):
    HydraConfig().set_config(cfg)
    return train(cfg)


def _scalars(tb_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    return acc


def _plugins(tb_dir: Path) -> set[str]:
    """Names of the TensorBoard plugins whose summaries the event files hold."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    names = set()
    for f in tb_dir.glob("events.out.tfevents.*"):
        for event in EventFileLoader(str(f)).Load():
            for value in event.summary.value:
                names.add(value.metadata.plugin_data.plugin_name)
    return names


def _hparams_metric_tags(tb_dir):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import plugin_data_pb2

    tags = set()
    for f in tb_dir.glob("events.out.tfevents.*"):
        for event in EventFileLoader(str(f)).Load():
            for value in event.summary.value:
                if value.metadata.plugin_data.plugin_name == "hparams":
                    data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
                    tags |= {m.name.tag for m in data.experiment.metric_infos}
    return tags


def test_fast_dev_run(cfg_train):
    with open_dict(cfg_train):
        cfg_train.trainer.fast_dev_run = True
    metrics, objects = _run(cfg_train)
    assert objects["trainer"].global_step == 1
    for key in ("val/pdms", "test/pdms", "test/nc", "test/ep", "train/loss"):
        assert key in metrics and metrics[key] == metrics[key]  # present and not NaN
    assert 0.0 <= metrics["test/pdms"] <= 1.0


def test_fast_dev_run_reports_epdms_with_a_v2_metrics_scorer(cfg_train):
    """model.metrics.scorer.version=v2: validation and test report EPDMS (the teacher stays v1)."""
    with open_dict(cfg_train):
        cfg_train.trainer.fast_dev_run = True
        cfg_train.model.metrics.scorer.version = "v2"
    metrics, _ = _run(cfg_train)
    for key in ("val/epdms", "test/epdms", "test/ddc", "test/tlc", "test/lk", "test/hc", "train/loss"):
        assert key in metrics and metrics[key] == metrics[key]  # present and not NaN
    assert "val/pdms" not in metrics and 0.0 <= metrics["test/epdms"] <= 1.0


def test_a_v2_scorer_distils_epdms_end_to_end(cfg_train, tmp_path):
    """model.scorer.version=v2: the score head predicts EPDMS's eight terms, the teacher and the validation
    metric are v2, and the checkpoint rebuilds the v2 head."""
    with open_dict(cfg_train):
        cfg_train.model.scorer.version = "v2"
    metrics, objects = _run(cfg_train)
    assert objects["trainer"].global_step == 2
    for key in ("val/epdms", "test/epdms", "test/lk", "train/score", "train/loss"):
        assert key in metrics and metrics[key] == metrics[key]  # present and not NaN
    assert "val/pdms" not in metrics
    from lady.lit import load_planner

    assert (tmp_path / "checkpoints" / "best.ckpt").is_file()  # monitored on val/epdms
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["lady_model_config"]["score_version"] == "v2"
    net = load_planner(tmp_path / "checkpoints" / "last.ckpt")
    assert net.score_version == "v2" and net.decoder.layers[-1].scores[-1].out_features == 8


def test_outputs_checkpoints_and_tensorboard(cfg_train, tmp_path, monkeypatch):
    with open_dict(cfg_train):
        cfg_train.baseline = True
    # The checkout moves on during the run: metrics.json keeps the commit the run started from.
    commits = iter(["a" * 40, "b" * 40])
    monkeypatch.setattr("lady.train.source_commit", lambda: next(commits))
    metrics, _ = _run(cfg_train)
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert (tmp_path / "checkpoints" / "best.ckpt").is_file()
    payload = json.loads((tmp_path / "metrics.json").read_text())
    assert payload["metrics"]["val/pdms"] == pytest.approx(metrics["val/pdms"])
    assert payload["backbone"] == "rwkv7" and payload["history_frames"] == 2
    assert payload["commit"] == "a" * 40 and payload["commit_at_end"] == "b" * 40
    # The constant-velocity baseline is scored on the same val / test logs.
    assert 0.0 <= metrics["baseline/val/pdms"] <= 1.0 and "baseline/test/pdms" in metrics
    acc = _scalars(tmp_path / "tensorboard")
    tags = acc.Tags()
    scalars = set(tags["scalars"])
    for tag in ("train/loss_step", "train/trajectory_l1_step", "train/bev_semantic_step", "train/score_step",
                "lr-AdamW/main", "lr-AdamW/encoder.camera_branch", "val/pdms", "val/nc", "val/dac",
                "val/ttc", "val/ep", "val/c", "val/ade", "val/bon_pdms", "test/pdms"):  # fmt: skip
        assert tag in scalars, tag
    assert "val/bev/0" in tags["images"]
    image = acc.Images("val/bev/0")[-1]
    assert image.width > 100 and image.height > 100
    # hparams with the final metrics (TensorBoard's HPARAMS tab), read from the run's own scalar tags:
    # no second copy of them as hparams/*.
    assert "hparams" in _plugins(tmp_path / "tensorboard")
    hp_metrics = _hparams_metric_tags(tmp_path / "tensorboard")
    assert {"val/pdms", "test/pdms"} <= hp_metrics <= scalars
    assert not [t for t in scalars if t.startswith("hparams/")]
    # checkpoints load with torch's safe loader.
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["lady_model_config"]["backbone"] == "rwkv7" and "rng_states" in ckpt
    assert ckpt["lady_model_config"]["score_version"] == "v1"
    # ... and rebuild the planner from the file alone.
    from lady.lit import load_planner

    net = load_planner(tmp_path / "checkpoints" / "last.ckpt")
    assert not net.training and net.history_frames == 2
    torch.testing.assert_close(net.decoder.anchors, ckpt["state_dict"]["net.decoder.anchors"])


@pytest.mark.slow
@pytest.mark.parametrize("backbone", ["rwkv7", "gla", "mamba2", "deltanet", "transformer"])
@pytest.mark.parametrize("cross", ["lica", "softmax"])
def test_fast_dev_run_every_backbone_and_cross(backbone, cross, tiny_cache, tiny_anchors, tmp_path):
    cfg = compose_train(
        ci_overrides(tiny_cache, tiny_anchors)
        + [f"backbone={backbone}", f"cross={cross}", "+trainer.fast_dev_run=true"],
        tmp_path,
    )
    metrics, _ = _run(cfg)
    assert 0.0 <= metrics["test/pdms"] <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["demo", "navsim_paper", "navsim_diffusiondrive", "b2d_paper"])
def test_fast_dev_run_every_experiment(experiment, tiny_cache, tiny_routes, tiny_anchors, tmp_path):
    cache = tiny_routes if experiment == "b2d_paper" else tiny_cache
    overrides = [f"experiment={experiment}"] + ci_overrides(cache, tiny_anchors) + [
        # The paper experiments on the tiny world: the tiny network and one CPU process.
        "data.expected_profile=tiny", "model.net.size=tiny", "trainer.devices=1", "data.split=[0.8,0.1,0.1]",
        "++data.test_split=null",
        "+trainer.fast_dev_run=true",
        "data.num_workers=0", "data.pin_memory=false",
    ]  # fmt: skip
    cfg = compose_train(overrides, tmp_path)
    metrics, _ = _run(cfg)
    assert 0.0 <= metrics["test/pdms"] <= 1.0


@pytest.mark.slow
def test_resume_equals_uninterrupted_training(tiny_cache, tiny_anchors, tmp_path):
    # The schedule length is fixed: inferred from max_epochs it would differ between the 1-epoch
    # first leg and the 2-epoch runs (a resumed run keeps the schedule stored in its checkpoint).
    base = ci_overrides(tiny_cache, tiny_anchors) + [
        "~callbacks.bev_images",
        "test=false",
        "+model.scheduler.total=4",
    ]
    straight, _ = _run(compose_train(base + ["trainer.max_epochs=2"], tmp_path / "straight"))
    _run(compose_train(base + ["trainer.max_epochs=1"], tmp_path / "first"))
    ckpt = tmp_path / "first" / "checkpoints" / "last.ckpt"
    resumed, objects = _run(
        compose_train(base + ["trainer.max_epochs=2", f"ckpt_path={ckpt}"], tmp_path / "resumed")
    )
    assert objects["trainer"].global_step == 4 and objects["trainer"].current_epoch == 2
    for key in ("val/pdms", "val/ade", "train/loss_epoch", "train/trajectory_l1_epoch"):
        assert resumed[key] == pytest.approx(straight[key], rel=1e-5, abs=1e-6), key
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.ckpt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "last.ckpt", weights_only=True)
    for name, tensor in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][name], tensor, msg=name)
    assert a["lr_schedulers"][0]["last_epoch"] == b["lr_schedulers"][0]["last_epoch"]


def _cli(args: list[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.run([sys.executable, "-m", "lady.train", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return proc


@pytest.mark.slow
def test_ddp_two_cpu_processes_write_one_run_dir(tiny_cache, tiny_anchors, tmp_path):
    run_dir = tmp_path / "run"
    overrides = ci_overrides(tiny_cache, tiny_anchors) + [
        "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.precision=32-true",
        "trainer.sync_batchnorm=false", f"hydra.run.dir={run_dir}", f"paths.log_dir={tmp_path}",
    ]  # fmt: skip
    _cli(overrides, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no second run dir from rank 1
    assert (run_dir / "metrics.json").is_file() and (run_dir / "checkpoints" / "last.ckpt").is_file()
    assert (run_dir / ".hydra" / "config.yaml").is_file()
    metrics = json.loads((run_dir / "metrics.json").read_text())["metrics"]
    assert 0.0 <= metrics["test/pdms"] <= 1.0


@pytest.mark.slow
def test_sweep_with_two_values_makes_two_runs_that_report_reads(tiny_cache, tiny_anchors, tmp_path):
    from lady.report import report

    sweep_dir = tmp_path / "sweep"
    overrides = ["--multirun"] + ci_overrides(tiny_cache, tiny_anchors) + [
        "data.history_frames=1,2", f"hydra.sweep.dir={sweep_dir}", f"paths.log_dir={tmp_path}",
        "~callbacks.bev_images",
    ]  # fmt: skip
    _cli(overrides, tmp_path)
    jobs = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir())
    assert jobs == ["0", "1"]
    for job in jobs:
        assert (sweep_dir / job / "metrics.json").is_file()
    table, png = report(sweep_dir, metric="val/pdms")
    lines = table.splitlines()
    assert lines[0].startswith("| job | data.history_frames | val/pdms")
    assert [line.split("|")[2].strip() for line in lines[2:]] == ["1", "2"] and png.is_file()


@pytest.mark.slow
def test_default_run_beats_constant_velocity(tmp_path):
    """The demo itself (`python -m lady.train`, no overrides but where files go): generates its cache,
    trains, tests, and its held-out PDMS beats the constant-velocity baseline's on the same logs.
    Takes the demo's full time (~6 minutes on 2 cores)."""
    run_dir = tmp_path / "run"
    _cli([f"paths.data_dir={tmp_path / 'data'}", f"hydra.run.dir={run_dir}"], tmp_path, timeout=1500)
    metrics = json.loads((run_dir / "metrics.json").read_text())["metrics"]
    for split in ("val", "test"):
        lady, floor = metrics[f"{split}/pdms"], metrics[f"baseline/{split}/pdms"]
        assert lady > floor, (split, lady, floor)


def test_optuna_search_without_its_extra_names_the_install_command(monkeypatch, capsys):
    import importlib.util

    from lady.train import require_plugins

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name.startswith("hydra_plugins") else real(name, *a),
    )
    require_plugins(["data.history_frames=4"])  # nothing asked for: no check
    with pytest.raises(SystemExit) as exit_info:
        require_plugins(["hparams_search=optuna", "trainer.max_epochs=1"])
    assert exit_info.value.code == 1
    assert 'pip install -e ".[optuna]"' in capsys.readouterr().err
