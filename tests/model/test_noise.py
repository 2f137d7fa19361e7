"""The explicit diffusion-noise input of ``plan`` / ``forward`` (a deterministic step, for export)."""

from __future__ import annotations

import pytest
import torch

from lady.data.schema import NUM_POSES

from .conftest import MICRO, build_micro, make_batch, wake_zero_inits


def _frame(batch):
    return {k: batch[k][:, -1] for k in ("camera", "lidar", "status")}


def test_given_noise_equals_the_drawn_noise():
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro()).eval()
    frame = _frame(make_batch(b=2, t=1))
    shape = (2, MICRO["anchors"], NUM_POSES, 2)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(3))
    traj_g, out_g, _ = model.plan(frame, generator=torch.Generator().manual_seed(3))
    traj_n, out_n, _ = model.plan(frame, noise=noise)
    torch.testing.assert_close(out_n["candidates"], out_g["candidates"], rtol=0, atol=0)
    torch.testing.assert_close(traj_n, traj_g, rtol=0, atol=0)
    # Other noise moves the candidates: the input is read, not ignored.
    _, out_other, _ = model.plan(frame, noise=noise.flip(0))
    assert not torch.allclose(out_other["candidates"], out_n["candidates"])


def test_noise_of_the_wrong_shape_is_refused():
    model = build_micro().eval()
    frame = _frame(make_batch(b=2, t=1))
    with pytest.raises(ValueError, match="noise must have shape"):
        model.plan(frame, noise=torch.zeros(2, MICRO["anchors"] + 1, NUM_POSES, 2))
