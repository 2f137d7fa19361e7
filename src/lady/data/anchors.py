"""K-means trajectory anchors, DiffusionDrive's procedure: K cluster centres of the (8, 2) xy future
trajectories of the training split (DiffusionDrive ships ``kmeans_navsim_traj_20.npy``, (20, 8, 2)).

    python -m lady.data.anchors --cache DIR --k 20 --out anchors.npy [--png anchors.png] [--seed 0]

The train split is the one ``DrivingDataModule`` makes with the same ``--seed`` and ``--split``.
"""

from __future__ import annotations

import argparse
import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lady.utils.io import atomic_write_bytes
from lady.utils.progress import progress_bar

__all__ = ["compute_anchors", "save_anchors", "plot_anchors"]


def _kmeans_pp_init(x: torch.Tensor, k: int, g: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: each next centre drawn with probability proportional to squared distance."""
    n = x.shape[0]
    centres = [x[torch.randint(0, n, (), generator=g)]]
    d2 = ((x - centres[0]) ** 2).sum(-1)  # (N,)
    for _ in range(1, k):
        if float(d2.sum()) <= 0:  # fewer distinct points than k: pick uniformly among the rest
            idx = torch.randint(0, n, (), generator=g)
        else:
            idx = torch.multinomial(d2 / d2.sum(), 1, generator=g)[0]
        centres.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(-1))
    return torch.stack(centres)  # (K, D)


def compute_anchors(
    trajectories: np.ndarray | torch.Tensor,
    k: int = 20,
    seed: int = 0,
    *,
    iters: int = 300,
    progress: bool = False,
) -> np.ndarray:
    """K-means (k-means++ init, Lloyd iterations to convergence) of future trajectories.

    trajectories: (N, 8, 2) or (N, 8, 3) (heading ignored). Returns (K, 8, 2) float32 centres, sorted by
    final x then final y so the order does not depend on the initialisation draw.
    """
    t = torch.as_tensor(np.asarray(trajectories), dtype=torch.float64)
    if t.ndim != 3 or t.shape[-1] not in (2, 3):
        raise ValueError(f"trajectories must be (N, P, 2|3), got {tuple(t.shape)}")
    n, p = t.shape[:2]
    if n < k:
        raise ValueError(f"K-means with k={k} needs at least k trajectories, got {n}")
    x = t[..., :2].reshape(n, p * 2)  # (N, D)
    g = torch.Generator().manual_seed(seed)
    centres = _kmeans_pp_init(x, k, g)  # (K, D)
    assign = torch.full((n,), -1, dtype=torch.long)
    for _ in progress_bar(range(iters), desc="k-means", unit="it", enabled=progress):
        new = torch.cdist(x, centres).argmin(1)  # (N,)
        if torch.equal(new, assign):
            break
        assign = new
        counts = torch.bincount(assign, minlength=k)  # (K,)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        for j in torch.nonzero(counts == 0).flatten().tolist():
            # an empty cluster takes the point farthest from its centre, so all K centres stay in use
            far = (x - centres[assign]).pow(2).sum(-1).argmax()
            sums[j], counts[j] = x[far], 1
        centres = sums / counts[:, None]
    out = centres.reshape(k, p, 2)
    order = np.lexsort((out[:, -1, 1].numpy(), out[:, -1, 0].numpy()))
    return out[order].numpy().astype(np.float32)


def save_anchors(path: str | os.PathLike, anchors: np.ndarray) -> None:
    """Save (K, 8, 2) anchors as ``.npy`` atomically."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(anchors, dtype=np.float32))
    atomic_write_bytes(path, buf.getvalue())


def plot_anchors(
    path: str | os.PathLike, anchors: np.ndarray, trajectories: np.ndarray | None = None
) -> None:
    """PNG of the anchors in the ego frame (x forward = up, y left = left), over a sample of trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 7))
    if trajectories is not None:
        tr = np.asarray(trajectories)[:2000]
        for t in tr:
            ax.plot(-t[:, 1], t[:, 0], color="0.8", lw=0.5, zorder=1)
    for i, a in enumerate(anchors):
        ax.plot(-a[:, 1], a[:, 0], "-o", ms=2, lw=1.2, zorder=2, color=plt.cm.tab20(i % 20))
    ax.plot(0, 0, "k^", ms=8)
    ax.set_xlabel("-y (m, right)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(f"{len(anchors)} K-means trajectory anchors")
    ax.set_aspect("equal")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main(argv: Sequence[str] | None = None) -> None:
    from lady.data.datamodule import DrivingDataModule

    ap = argparse.ArgumentParser(prog="python -m lady.data.anchors", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", required=True, type=Path)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--out", required=True, type=Path, help="output .npy, (K, 8, 2) float32")
    ap.add_argument("--png", type=Path, help="also draw the anchors here")
    ap.add_argument("--seed", type=int, default=0, help="K-means seed and log-split seed")
    ap.add_argument(
        "--split", type=float, nargs=3, default=(0.8, 0.1, 0.1), help="train val test log fractions"
    )
    args = ap.parse_args(argv)
    dm = DrivingDataModule(args.cache, seed=args.seed, split=args.split, load_metric=False)
    dm.setup()
    traj = dm.train_trajectories().numpy()  # (N, 8, 3)
    anchors = compute_anchors(traj, args.k, args.seed, progress=True)
    save_anchors(args.out, anchors)
    print(f"wrote {args.out}: {anchors.shape} from {len(traj)} train trajectories")
    if args.png:
        plot_anchors(args.png, anchors, traj)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
