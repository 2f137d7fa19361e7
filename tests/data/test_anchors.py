"""K-means anchors: recovers planted clusters, seeded, CLI writes (K, 8, 2) float32 .npy and a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lady.data.anchors import compute_anchors, main


def _planted(n_per: int = 50, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.5, 4.0, 8)
    centres = np.stack([np.stack([v * t, c * t**2], -1) for v, c in [(2, 0), (8, 0.5), (8, -0.5), (14, 0)]])
    x = np.concatenate([c + 0.05 * rng.standard_normal((n_per, 8, 2)) for c in centres])
    heading = np.zeros((len(x), 8, 1))
    return np.concatenate([x, heading], -1), centres


def test_recovers_planted_clusters_and_is_seeded() -> None:
    traj, centres = _planted()
    a = compute_anchors(traj, k=4, seed=0)
    assert a.shape == (4, 8, 2) and a.dtype == np.float32
    # each planted centre has an anchor within 5 cm on average
    d = np.linalg.norm(a[:, None] - centres[None], axis=-1).mean(-1)  # (K, 4)
    assert d.min(0).max() < 0.05
    np.testing.assert_array_equal(a, compute_anchors(traj, k=4, seed=0))
    with pytest.raises(ValueError, match="at least k"):
        compute_anchors(traj[:3], k=4)


def test_cli_on_a_cache(fake_cache_ro, tmp_path: Path) -> None:
    cache, _ = fake_cache_ro
    out, png = tmp_path / "anchors.npy", tmp_path / "anchors.png"
    main(["--cache", str(cache), "--k", "5", "--out", str(out), "--png", str(png)])
    a = np.load(out)
    assert a.shape == (5, 8, 2) and a.dtype == np.float32
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
