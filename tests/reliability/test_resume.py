"""Probe 3: a run SIGKILLed right after an epoch-boundary checkpoint resumes to the same weights, bit
for bit (CPU, one thread), as the run that was never interrupted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra.core.hydra_config import HydraConfig

from lady.train import train
from tests.conftest import ci_overrides, compose_train

ROOT = Path(__file__).resolve().parents[2]


def _base(cache: Path, anchors: Path) -> list[str]:
    return ci_overrides(cache, anchors) + [
        "test=false",
        "trainer.max_epochs=2",
        "trainer.limit_train_batches=3",
        "callbacks.bev_images.num_samples=1",
    ]


def _in_process(overrides: list[str], out: Path) -> dict[str, float]:
    cfg = compose_train(overrides, out)
    HydraConfig().set_config(cfg)
    metrics, _ = train(cfg)
    return metrics


@pytest.mark.slow
def test_sigkill_after_the_epoch_checkpoint_then_resume_is_bit_exact(tiny_cache, tiny_anchors, tmp_path):
    base = _base(tiny_cache, tiny_anchors)
    straight = _in_process(base, tmp_path / "straight")

    killed = tmp_path / "killed"
    ckpt = killed / "checkpoints" / "last.ckpt"
    kill = [
        "+callbacks.kill._target_=tests.reliability.killer.KillAfterEpochCheckpoint",
        f"+callbacks.kill.ckpt={ckpt}",
        f"hydra.run.dir={killed}",
        f"paths.log_dir={tmp_path}",
    ]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(ROOT)]),
           "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}  # fmt: skip
    proc = subprocess.run([sys.executable, "-m", "lady.train", *base, *kill], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=900)  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert torch.load(ckpt, weights_only=True)["epoch"] == 0

    resumed = _in_process(base + [f"ckpt_path={ckpt}"], tmp_path / "resumed")
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.ckpt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "last.ckpt", weights_only=True)
    assert a["global_step"] == b["global_step"] == 6
    differ = [k for k, v in a["state_dict"].items() if not torch.equal(v, b["state_dict"][k])]
    assert not differ, f"{len(differ)} tensors differ, e.g. {differ[:5]}"
    for key in ("train/loss_epoch", "val/pdms", "val/ade"):
        assert resumed[key] == straight[key], key
    for i, (sa, sb) in enumerate(zip(a["optimizer_states"], b["optimizer_states"])):
        for pid, st in sa["state"].items():
            for name, t in st.items():
                assert torch.equal(t, sb["state"][pid][name]), (i, pid, name)
    assert a["lr_schedulers"] == b["lr_schedulers"]


def test_epoch_seeded_order_is_that_of_a_reseeded_shuffling_loader_and_ignores_history():
    from torch.utils.data import DataLoader

    from lady.lit.callbacks import EpochSeededSampler, epoch_seed

    data = list(range(23))
    for epoch in (0, 1, 5):
        g = torch.Generator().manual_seed(epoch_seed(7, epoch))
        shuffled = [int(x) for b in DataLoader(data, batch_size=4, shuffle=True, generator=g) for x in b]
        gen = torch.Generator()
        sampler = EpochSeededSampler(len(data), 7, 0, gen)
        loader = DataLoader(data, batch_size=4, sampler=sampler, generator=gen)
        for _ in range(3):  # iterators made before (another epoch, an estimate) change nothing
            list(loader)
        sampler.set_epoch(epoch)
        assert [int(x) for b in loader for x in b] == shuffled
