import functools
from dataclasses import dataclass

import pytest
import torch
from torch import nn

from lady.lit.module import LadyModule, flatten_route_rows
from lady.lit.schedules import WarmupCosineLR


@dataclass
class CountState:
    frames: torch.Tensor  # (B, 1): frames absorbed per row


class FakeNet(nn.Module):
    """A planner whose state counts frames; records the states it was given."""

    WARM = 100.0

    def __init__(self):
        super().__init__()
        self.encoder = nn.ModuleDict({"camera_branch": nn.Linear(2, 2)})
        self.head = nn.Linear(8, 8 * 3)
        self.seen: list = []

    def init_state(self, batch_size: int, device=None) -> CountState:
        return CountState(frames=torch.full((batch_size, 1), self.WARM))

    def forward(self, batch, state=None, all_frames=False):
        self.seen.append(None if state is None else state.frames.clone())
        status = batch["status"]  # (B, L, 8)
        b, l = status.shape[:2]
        x = status.flatten(0, 1) if all_frames else status[:, -1]
        traj = self.head(x).view(-1, 8, 3)
        prev = state.frames if state is not None else torch.zeros(b, 1)
        # The new state depends on the parameters, so a missing detach would keep the graph alive.
        new = CountState(frames=prev + l + 0 * self.head.weight.sum())
        return {"trajectory": traj, "candidates": traj[:, None]}, new

    def loss(self, outputs, batch, scorer=None):
        diff = outputs["trajectory"] - batch["trajectory"].float()
        return {"loss": diff.abs().mean(), "l1": diff.abs().mean().detach()}


def _module(net=None, **kw):
    return LadyModule(
        net or FakeNet(),
        optimizer=functools.partial(torch.optim.AdamW, lr=1e-3),
        scheduler=None,
        image_encoder_key="encoder.camera_branch",
        **kw,
    )


def _route_batch(first, valid=None, l=3):
    b = len(first)
    return {
        "status": torch.randn(b, l, 8),
        "trajectory": torch.randn(b, l, 8, 3),
        "valid": torch.ones(b, l, dtype=torch.bool) if valid is None else valid,
        "first_chunk": torch.tensor(first),
        "log": [f"r{i}" for i in range(b)],
        "token": [[f"t{i}{j}" for j in range(l)] for i in range(b)],
    }


def test_routes_carry_detached_state_and_reset_at_first_chunk():
    net = FakeNet()
    mod = _module(net)
    mod.training_step(_route_batch([True, True]), 0)
    assert net.seen[-1][:, 0].tolist() == [100.0, 100.0]  # warm state for new routes
    mod.training_step(_route_batch([False, True]), 1)
    # Row 0 continues its route (100 + 3 frames); row 1 starts a new route.
    assert net.seen[-1][:, 0].tolist() == [103.0, 100.0]
    assert not net.seen[-1].requires_grad
    assert mod._states["train"].frames.grad_fn is None  # carried state holds no graph
    mod.on_train_epoch_start()
    mod.training_step(_route_batch([False, False]), 0)
    assert net.seen[-1][:, 0].tolist() == [100.0, 100.0]  # a new epoch restarts every route


def test_windows_use_no_state():
    net = FakeNet()
    mod = _module(net)
    batch = {"status": torch.randn(2, 4, 8), "trajectory": torch.randn(2, 8, 3)}
    loss = mod.training_step(batch, 0)
    assert net.seen[-1] is None and loss.requires_grad


def test_flatten_route_rows_drops_padding():
    valid = torch.tensor([[True, True, True], [True, False, False]])
    batch = _route_batch([True, False], valid)
    outputs = {
        "trajectory": torch.arange(6.0)[:, None, None].expand(6, 8, 3),
        "layers": [{"x": torch.arange(6)}],
    }
    out, tgt = flatten_route_rows(outputs, batch)
    assert out["trajectory"][:, 0, 0].tolist() == [0, 1, 2, 3]
    assert out["layers"][0]["x"].tolist() == [0, 1, 2, 3]
    assert tgt["trajectory"].shape == (4, 8, 3) and tgt["token"] == ["t00", "t01", "t02", "t10"]
    assert tgt["log"] == ["r0", "r0", "r0", "r1"]


def test_image_encoder_gets_lower_lr_and_schedule_length():
    mod = _module(image_encoder_lr_mult=0.5)
    groups = mod.configure_optimizers()["optimizer"].param_groups
    assert [g["name"] for g in groups] == ["main", "encoder.camera_branch"]
    assert groups[1]["lr"] == pytest.approx(0.5 * groups[0]["lr"])
    assert len(groups[1]["params"]) == 2  # weight + bias of the camera branch


def test_warmup_cosine_total_from_trainer():
    mod = LadyModule(
        FakeNet(),
        optimizer=functools.partial(torch.optim.AdamW, lr=1e-3),
        scheduler=functools.partial(WarmupCosineLR, warmup=2),
        scheduler_interval="epoch",
    )

    class _T:
        max_epochs = 7

    mod._trainer = _T()  # only max_epochs is read for per-epoch schedules
    conf = mod.configure_optimizers()
    assert conf["lr_scheduler"]["interval"] == "epoch" and conf["lr_scheduler"]["scheduler"].total == 7


def test_plateau_scheduler_follows_the_monitored_metric():
    plateau = functools.partial(
        torch.optim.lr_scheduler.ReduceLROnPlateau, mode="max", factor=0.5, patience=10
    )
    mod = LadyModule(
        FakeNet(),
        optimizer=functools.partial(torch.optim.Adam, lr=1e-4),
        scheduler=plateau,
        scheduler_interval="epoch",
        scheduler_monitor="val/pdms",
    )
    conf = mod.configure_optimizers()["lr_scheduler"]
    assert conf["monitor"] == "val/pdms" and conf["interval"] == "epoch"
    sched = conf["scheduler"]
    for pdms in [0.5] + [0.4] * 11:  # no improvement for 11 epochs: the lr halves once
        sched.step(pdms)
    assert sched.optimizer.param_groups[0]["lr"] == pytest.approx(5e-5)
    no_monitor = LadyModule(
        FakeNet(), optimizer=functools.partial(torch.optim.Adam, lr=1e-4), scheduler=plateau
    )
    with pytest.raises(ValueError, match="scheduler_monitor"):
        no_monitor.configure_optimizers()


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(scheduler_interval="batch"), "scheduler_interval"),
        (dict(image_encoder_lr_mult=-1.0), "image_encoder_lr_mult"),
    ],
)
def test_bad_arguments(kw, msg):
    with pytest.raises(ValueError, match=msg):
        _module(**kw)
