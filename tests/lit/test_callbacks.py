import random

import numpy as np
import torch

from lady.lit.callbacks import RNGStateCheckpoint, render_bev


def test_render_bev_draws_an_rgb_image():
    bev = np.zeros((32, 64), dtype=np.int64)
    bev[:, 28:36] = 1  # a road straight ahead
    gt = np.stack([np.arange(1, 9) * 2.0, np.zeros(8), np.zeros(8)], -1)
    cands = np.stack([gt + [0, d, 0] for d in (-2.0, 0.0, 2.0)])
    img = render_bev(bev, 1.0, gt, cands, np.array([0.1, 0.9, 0.5]), selected=1, title="t")
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[0] > 100 and img.shape[1] > 100
    # The selected plan is drawn in pure-ish red somewhere.
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.sum() > 20


def test_rng_states_round_trip_through_a_checkpoint():
    cb = RNGStateCheckpoint()
    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    ckpt: dict = {}
    cb.on_save_checkpoint(None, None, ckpt)
    # Only tensors and builtins, so torch.load(weights_only=True) accepts the checkpoint.
    buf = __import__("io").BytesIO()
    torch.save(ckpt, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    expected = (random.random(), float(np.random.rand()), float(torch.rand(())))
    random.seed(99), np.random.seed(99), torch.manual_seed(99)
    cb.on_load_checkpoint(None, None, loaded)
    assert (random.random(), float(np.random.rand()), float(torch.rand(()))) == expected
