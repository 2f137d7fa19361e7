"""Can the planner's encoder learn the ego's speed from one frame, through its fusions? A gradient-path check.

``tools/motion_in_data.py`` shows that the bare LiDAR branch reads most of the ego's speed from a single
frame. This trains the planner's whole ``tiny`` encoder (camera + LiDAR branches, the four fusions) from
scratch on nothing but that target — the ego's speed, from the mean of the encoder's last LiDAR map
through a linear read-out, of the current frame (with ``--history T`` the encoder gets the window's T
frames, as a T-frame planner is trained, and still reads out the current one) — and scores it on the test
windows (R²), in three forms:

- ``fusion``: the encoder as built with ``fusion_zero_init=false`` (PyTorch's default init of the fusions'
  add-back projections, as every run before that switch);
- ``zero_init``: the encoder as built by default (the add-back starts at zero);
- ``bare``: the same branches with the fusions skipped, current frame only (the ceiling for this path).

If ``fusion`` scores far below ``bare``, the fusion's add-back hides from the planner what its own CNN
sees. One thread; each form takes a few minutes.

    python tools/speed_through_encoder.py --cache data/synthetic_tiny_200x30_seed0_w5_rec0.3_gzip \
        [--forms fusion zero_init bare --history 1 --steps 400 --batch 16 --out speed.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from lady.data import DrivingDataModule, decode_batch
from lady.data.cache import atomic_write_json
from lady.model import build_lady

FORMS = ("fusion", "zero_init", "bare")


class SpeedReader(nn.Module):
    """The planner's encoder (current frame) and a linear read-out of its last LiDAR map's mean."""

    def __init__(self, form: str):
        super().__init__()
        self.encoder = build_lady("tiny", fusion_zero_init=form != "fusion").encoder
        self.fused = form != "bare"
        self.head = nn.Linear(self.encoder.lidar_channels, 1)

    def forward(self, camera: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        enc = self.encoder
        if self.fused:
            lid, _, _ = enc(camera, lidar, bev=False)
        else:
            lid = enc.lidar_branch.stem(lidar[:, -1])
            for stage in enc.lidar_branch.stages:
                lid = stage(lid)
        return self.head(lid.mean(dim=(2, 3))).squeeze(1)


def batches(loader):
    """(camera, LiDAR, ego speed) of each batch, floats."""
    for batch in map(decode_batch, loader):  # a packed cache's 8-bit codes as floats
        yield batch["camera"].float(), batch["lidar"].float(), batch["status"][:, -1, 4].float()


def fit_r2(form: str, dm: DrivingDataModule, steps: int, test_windows: int, seed: int) -> float:
    torch.manual_seed(seed)
    model = SpeedReader(form)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    train = itertools.islice(itertools.cycle(batches(dm.train_dataloader())), steps)
    mu, sd = 0.0, 1.0
    model.train()
    for i, (cam, lid, y) in enumerate(tqdm(train, total=steps, desc=form, leave=False)):
        if i == 0:  # standardise the target by the first batch's statistics
            mu, sd = float(y.mean()), float(y.std().clamp_min(1e-3))
        loss = ((model(cam, lid) - (y - mu) / sd) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    pred, true = [], []
    with torch.no_grad():
        for cam, lid, y in batches(dm.test_dataloader()):
            pred.append(model(cam, lid) * sd + mu)
            true.append(y)
            if sum(len(t) for t in true) >= test_windows:
                break
    p, t = torch.cat(pred)[:test_windows], torch.cat(true)[:test_windows]
    return float(1 - ((p - t) ** 2).mean() / t.var())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--split", type=float, nargs=3, default=[0.7, 0.1, 0.2])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--forms", nargs="+", choices=FORMS, default=list(FORMS))
    ap.add_argument("--history", type=int, default=1, help="frames per window (the planner's T)")
    ap.add_argument("--steps", type=int, default=400, help="training steps per form")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--test", type=int, default=1200, help="test windows")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.history < 1:
        ap.error("--history must be at least 1")
    torch.set_num_threads(1)
    dm = DrivingDataModule(
        args.cache,
        history_frames=args.history,
        batch_size=args.batch,
        split=tuple(args.split),
        seed=args.seed,
    )
    dm.setup("fit")
    dm.setup("test")
    result = {
        "cache": args.cache,
        "history": args.history,
        "steps": args.steps,
        "batch": args.batch,
        "r2_ego_speed": {},
    }
    for form in args.forms:
        r2 = fit_r2(form, dm, args.steps, args.test, args.seed)
        result["r2_ego_speed"][form] = r2
        print(f"{form}: ego speed R² on the test windows {r2:.3f}")
    print(json.dumps(result, indent=1))
    if args.out:
        atomic_write_json(Path(args.out), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
