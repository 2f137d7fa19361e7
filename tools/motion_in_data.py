"""Is the ego's motion in the data at all? The ceiling a planner's history could reach, without a planner.

A small CNN is trained from scratch to read the ego's speed (status entry 4 of the current frame) from
the current frame alone and from the current and previous frames stacked as channels, once for the
LiDAR histograms and once for the camera images (grey), on the training windows; its R² is scored on the
test windows. If two frames read the speed much better than one, the motion is in the sensor data and a
planner that learns none of it from its history misses something learnable; if not, the history holds
little for it to find.

    python tools/motion_in_data.py --cache data/synthetic_tiny_200x30_seed0_w5_rec0.3_gzip \
        --split 0.7 0.1 0.2 [--train 3000 --epochs 8 --out motion.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch import nn

from lady.data import DrivingDataModule, decode_batch
from lady.data.cache import atomic_write_json


def windows(loader, n: int) -> dict[str, torch.Tensor]:
    """The first ``n`` two-frame windows of ``loader``: LiDAR (n, 2, H, W), grey camera (n, 2, H, W) and
    the current speed (n,)."""
    lidar, camera, speed = [], [], []
    for batch in map(decode_batch, loader):  # a packed cache's 8-bit codes as floats
        lidar.append(batch["lidar"][:, :, 0].float())
        camera.append(batch["camera"].float().mean(2))
        speed.append(batch["status"][:, -1, 4].float())
        if sum(len(s) for s in speed) >= n:
            break
    if not speed:
        raise SystemExit("motion_in_data: the split holds no windows")
    return {"lidar": torch.cat(lidar)[:n], "camera": torch.cat(camera)[:n], "speed": torch.cat(speed)[:n]}


def small_cnn(in_channels: int) -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(in_channels, 16, 5, 2, 2),
        nn.ReLU(),
        nn.Conv2d(16, 32, 3, 2, 1),
        nn.ReLU(),
        nn.Conv2d(32, 32, 3, 2, 1),
        nn.ReLU(),
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),
        nn.Linear(32, 1),
    )


def fit_r2(
    x: torch.Tensor, y: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, epochs: int, seed: int
) -> float:
    """Held-out R² of a small CNN trained on (x, y) with Adam, batch 64."""
    torch.manual_seed(seed)
    model = small_cnn(x.shape[1])
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    mu, sd = y.mean(), y.std().clamp_min(1e-6)
    for _ in range(epochs):
        for idx in torch.randperm(len(x)).split(64):
            loss = ((model(x[idx]).squeeze(1) - (y[idx] - mu) / sd) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = model(xt).squeeze(1) * sd + mu
    return float(1 - ((pred - yt) ** 2).mean() / yt.var())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--split", type=float, nargs=3, default=[0.7, 0.1, 0.2])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train", type=int, default=3000, help="training windows")
    ap.add_argument("--test", type=int, default=1200, help="test windows")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    dm = DrivingDataModule(
        args.cache, history_frames=2, batch_size=64, split=tuple(args.split), seed=args.seed
    )
    dm.setup("fit")
    dm.setup("test")
    train, test = windows(dm.train_dataloader(), args.train), windows(dm.test_dataloader(), args.test)
    result = {
        "cache": args.cache,
        "train_windows": len(train["speed"]),
        "test_windows": len(test["speed"]),
        "speed_mean": float(train["speed"].mean()),
        "speed_std": float(train["speed"].std()),
        "lidar_occupied_fraction": float((train["lidar"] > 0).float().mean()),
    }
    for sensor in ("lidar", "camera"):
        x, xt = train[sensor], test[sensor]
        one = fit_r2(x[:, 1:], train["speed"], xt[:, 1:], test["speed"], args.epochs, args.seed)
        two = fit_r2(x, train["speed"], xt, test["speed"], args.epochs, args.seed)
        result[f"{sensor}_speed_r2"] = {"current_frame": one, "current_and_previous": two}
        print(
            f"{sensor}: ego speed R² from the current frame {one:.3f}, with the previous one {two:.3f}",
            flush=True,
        )
    print(json.dumps(result, indent=1))
    if args.out:
        atomic_write_json(Path(args.out), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
