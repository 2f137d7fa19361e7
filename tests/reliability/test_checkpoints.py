"""Probes 1-2 and 8 of the checkpoint door: nothing a checkpoint or a run dir holds runs code, through
every command that takes ``ckpt_path``, and bad files get one clear error naming them."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from lady.lit.checkpoint import CheckpointError, check_checkpoint, load_checkpoint, load_planner
from lady.lit.checkpoint_io import SafeCheckpointIO
from lady.utils.allowlist import UnsafeConfigError

from .payloads import (
    compose_entry,
    config_payload_checkpoint,
    genuine_checkpoint,
    raw_pickle_payload,
    zip_payload,
)

PAYLOADS = {"raw_pickle": raw_pickle_payload, "torch_save_zip": zip_payload}


@pytest.fixture(params=sorted(PAYLOADS))
def payload(request, tmp_path) -> tuple[Path, Path]:
    """(malicious checkpoint, marker it would create)."""
    marker = tmp_path / "MARKER"
    return PAYLOADS[request.param](tmp_path / "evil.ckpt", marker), marker


@pytest.fixture
def config_payload(tmp_path, tiny_net_state) -> tuple[Path, Path]:
    marker = tmp_path / "MARKER"
    return config_payload_checkpoint(tmp_path / "cfg_evil.ckpt", marker, tiny_net_state), marker


def test_the_payloads_do_run_code_when_loaded_carelessly(tmp_path, tiny_net_state):
    # Without this the refusal tests below could pass on payloads that do nothing.
    for make in PAYLOADS.values():
        marker = tmp_path / f"m_{make.__name__}"
        # The raw pickle runs while torch reads it as the legacy format's magic number, then fails.
        with contextlib.suppress(RuntimeError):
            torch.load(make(tmp_path / f"{make.__name__}.ckpt", marker), weights_only=False)
        assert marker.exists()
        marker.unlink()
    ckpt = config_payload_checkpoint(tmp_path / "c.ckpt", marker, tiny_net_state)
    import hydra

    with contextlib.suppress(Exception):  # torch.load of the side pickle runs it, then fails on its format
        hydra.utils.instantiate(torch.load(ckpt, weights_only=True)["lady_model_config"])
    assert marker.exists()


def test_load_checkpoint_refuses_a_pickle_that_runs_code(payload):
    path, marker = payload
    with pytest.raises(CheckpointError, match=r"global (io|builtins)\.open|raw pickle") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_lightning_loads_go_through_the_same_loader(payload):
    path, marker = payload
    with pytest.raises(CheckpointError):
        SafeCheckpointIO().load_checkpoint(path, weights_only=True)
    with pytest.raises(CheckpointError, match="weights_only=False"):
        SafeCheckpointIO().load_checkpoint(path, weights_only=False)
    assert not marker.exists()


def test_load_planner_refuses_a_stored_config_that_names_another_target(config_payload):
    path, marker = config_payload
    with pytest.raises(UnsafeConfigError, match=r"_target_ = 'torch.load'") as info:
        load_planner(path)
    assert str(path) in str(info.value) and info.value.target == "torch.load"
    with pytest.raises(UnsafeConfigError):
        check_checkpoint(path, planner=True)
    assert not marker.exists()


def test_nested_targets_are_checked_too(tmp_path, tiny_net_state):
    marker = tmp_path / "MARKER"
    side = raw_pickle_payload(tmp_path / "side.pkl", marker)
    conf = {"_target_": "lady.model.build_lady", "size": "tiny",
            "history_frames": {"_target_": "torch.load", "f": str(side), "weights_only": False}}  # fmt: skip
    path = tmp_path / "nested.ckpt"
    torch.save({"lady_model_config": conf, "state_dict": tiny_net_state}, path)
    with pytest.raises(UnsafeConfigError, match=r"history_frames\._target_"):
        load_planner(path)
    assert not marker.exists()


def test_a_genuine_checkpoint_loads(tmp_path):
    net = load_planner(genuine_checkpoint(tmp_path / "ok.ckpt"))
    assert not net.training and net.history_frames >= 1


# ----------------------------------------------------------------------------- every command


def _evaluate(ckpt: Path, out: Path, extra: tuple[str, ...] = ()) -> None:
    from lady.evaluate import evaluate

    overrides = [f"ckpt_path={ckpt}", f"paths.data_dir={out / 'data'}", *extra]
    evaluate(compose_entry("eval", overrides), out, overrides)


def _simulate(ckpt: Path, out: Path) -> None:
    from lady.simulate import simulate

    simulate(compose_entry("simulate", [f"ckpt_path={ckpt}", "sim.routes=1", "sim.gif=false"]), out)


def _train_resume(ckpt: Path, out: Path) -> None:
    from lady.train import train
    from tests.conftest import compose_train

    train(compose_train([f"ckpt_path={ckpt}", f"paths.data_dir={out / 'data'}"], out))


COMMANDS = {"evaluate": _evaluate, "simulate": _simulate, "train_resume": _train_resume}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_refuses_a_checkpoint_that_runs_code_before_building(command, payload, tmp_path):
    path, marker = payload
    out = tmp_path / "out"
    with pytest.raises(CheckpointError) as info:
        COMMANDS[command](path, out)
    assert str(path) in str(info.value)
    assert not marker.exists()
    assert not (out / "data").exists()  # refused before the default cache was written


@pytest.mark.parametrize("command", ["evaluate", "simulate"])
def test_commands_refuse_a_checkpoint_config_that_runs_code(command, config_payload, tmp_path):
    path, marker = config_payload
    with pytest.raises(UnsafeConfigError, match="torch.load"):
        COMMANDS[command](path, tmp_path / "out")
    assert not marker.exists()


def test_evaluate_refuses_a_run_dir_config_that_runs_code(tmp_path):
    marker = tmp_path / "MARKER"
    side = raw_pickle_payload(tmp_path / "side.pkl", marker)
    run = tmp_path / "run"
    ckpt = genuine_checkpoint(run / "checkpoints" / "last.ckpt")
    (run / ".hydra").mkdir()
    data = {"_target_": "torch.load", "f": str(side), "weights_only": False}
    OmegaConf.save(OmegaConf.create({"data": data}), run / ".hydra" / "config.yaml")
    with pytest.raises(UnsafeConfigError, match="torch.load") as info:
        _evaluate(ckpt, tmp_path / "out")
    assert "config.yaml" in str(info.value) and info.value.key == ""
    assert not marker.exists()
    # The same refusal for a target hidden in a nested key or behind an interpolation.
    data = {"_target_": "lady.data.DrivingDataModule", "cache_dir": "x",
            "prepare_cache": {"_target_": "${evil}"}}  # fmt: skip
    OmegaConf.save(OmegaConf.create({"evil": "torch.load", "data": data}), run / ".hydra" / "config.yaml")
    with pytest.raises(UnsafeConfigError, match=r"prepare_cache\._target_"):
        _evaluate(ckpt, tmp_path / "out")


def test_train_resume_reads_through_the_safe_loader_after_the_early_check(
    payload, tiny_cache, tiny_anchors, tmp_path, monkeypatch
):
    # With the early check disabled, Lightning's own resume load is what refuses.
    from hydra.core.hydra_config import HydraConfig

    import lady.train
    from tests.conftest import ci_overrides, compose_train

    path, marker = payload
    monkeypatch.setattr(lady.train, "check_checkpoint", lambda *a, **k: None)
    cfg = compose_train(ci_overrides(tiny_cache, tiny_anchors) + [f"ckpt_path={path}"], tmp_path / "run")
    HydraConfig().set_config(cfg)
    with pytest.raises(CheckpointError, match=str(path)):
        lady.train.train(cfg)
    assert not marker.exists()


# ----------------------------------------------------------------------------- clear errors (probe 8)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p, "does not exist"),
        (lambda p: (p.mkdir(), p)[1], "is a directory"),
        (lambda p: (p.write_bytes(b""), p)[1], "empty file"),
        (lambda p: (p.write_bytes(b"\x00" * 64), p)[1], "not a torch.save zip"),
    ],
    ids=["missing", "directory", "empty", "garbage"],
)
def test_bad_checkpoint_paths_get_a_clear_error(make, message, tmp_path):
    path = make(tmp_path / "x.ckpt")
    with pytest.raises(CheckpointError, match=message) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_a_truncated_checkpoint_gets_a_clear_error(tmp_path):
    good = genuine_checkpoint(tmp_path / "ok.ckpt")
    bad = tmp_path / "cut.ckpt"
    data = good.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"not a torch.save zip|unreadable") as info:
        load_checkpoint(bad)
    assert str(bad) in str(info.value)


def _cli(module: str, args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    root = Path(__file__).resolve().parents[2]
    pythonpath = os.pathsep.join([str(root / "src"), str(root), os.environ.get("PYTHONPATH", "")])
    full_env = {**os.environ, "PYTHONPATH": pythonpath, "PYTHONWARNINGS": "ignore", **env}
    full_env.pop("HYDRA_FULL_ERROR", None) if "HYDRA_FULL_ERROR" not in env else None
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=full_env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip


def test_cli_error_is_one_line_in_process(tmp_path, monkeypatch, capsys):
    from lady.evaluate import main

    marker = tmp_path / "MARKER"
    evil = zip_payload(tmp_path / "evil.ckpt", marker)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.delenv("LADY_DEBUG", raising=False)
    argv = ["lady.evaluate", f"ckpt_path={evil}", f"hydra.run.dir={tmp_path / 'run'}",
            f"paths.data_dir={tmp_path / 'data'}"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: [checkpoint ") and str(evil) in err[0], err
    assert not marker.exists() and not (tmp_path / "data").exists()
    monkeypatch.setenv("LADY_DEBUG", "1")  # Hydra reports the exception with its traceback
    with pytest.raises(SystemExit):
        main()
    assert "CheckpointError" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_prints_one_line_and_the_traceback_on_request(tmp_path):
    marker = tmp_path / "MARKER"
    evil = zip_payload(tmp_path / "evil.ckpt", marker)
    args = [f"ckpt_path={evil}", f"hydra.run.dir={tmp_path / 'run'}", f"paths.data_dir={tmp_path / 'data'}"]
    proc = _cli("lady.evaluate", args, tmp_path)
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: [checkpoint ") and str(evil) in lines[-1], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert not marker.exists() and not (tmp_path / "data").exists()
    proc = _cli("lady.evaluate", args, tmp_path, HYDRA_FULL_ERROR="1")
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "CheckpointError" in proc.stderr
    assert not marker.exists()


def test_stored_config_with_the_old_synth_package_name_still_builds(tmp_path):
    """Checkpoints written before the synthetic world left ``lady.data`` name
    ``lady.data.synth.generate``; the allow-list admits and renames it."""
    from lady.utils.allowlist import instantiate_allowed

    cfg = {"_target_": "lady.data.synth.generate", "_partial_": True, "logs": 1}
    fn = instantiate_allowed(cfg, source="old.ckpt")
    from lady.synth.generate import generate

    assert fn.func is generate and fn.keywords == {"logs": 1}
