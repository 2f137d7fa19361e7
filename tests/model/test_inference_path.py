"""The streaming step's fast path equals the reference computation: the precomputed DDIM schedule
against diffusers' scheduler, and ``plan`` against the decoder loop as it ran with diffusers."""

from __future__ import annotations

import pytest
import torch

from lady.data.schema import NUM_POSES
from lady.model.diffusion import DDIMSchedule, denormalize_xy, normalize_xy

from .conftest import MICRO, build_micro, make_batch, wake_zero_inits


def _diffusers_ddim():
    diffusers = pytest.importorskip("diffusers")
    s = diffusers.DDIMScheduler(
        num_train_timesteps=1000, beta_schedule="scaled_linear", prediction_type="sample"
    )
    s.set_timesteps(1000)
    return s


def test_schedule_equals_diffusers():
    ref, ours = _diffusers_ddim(), DDIMSchedule()
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.rand(4, 6, 8, 2, generator=g) * 2 - 1, torch.randn(4, 6, 8, 2, generator=g)
    t = torch.tensor([0, 8, 10, 49])
    torch.testing.assert_close(ours.add_noise(x0, noise, t), ref.add_noise(x0, noise, t), rtol=0, atol=1e-6)
    sample = ours.add_noise(x0, noise, t)
    for k in (10, 8, 1, 0):
        pred = x0 * 1.3  # beyond [-1, 1] in places: the clip matters
        want = ref.step(model_output=pred, timestep=k, sample=sample).prev_sample
        torch.testing.assert_close(ours.step(pred, k, sample), want, rtol=0, atol=1e-6)


def _reference_plan(model, frame, state, noise):
    """Today's decoder loop: every layer judged, diffusers' DDIM step after every pass."""
    sched = _diffusers_ddim()
    batch = {k: v[:, None] for k, v in frame.items()}
    lidar_map, _, _ = model.encoder(batch["camera"], batch["lidar"], state.fusion, keep="last")
    context = model.context(lidar_map, batch["status"][:, -1])
    ego, agents = model.queries(context)
    tokens = torch.cat([context, agents, ego], dim=1)
    dec, n = model.decoder, noise.shape[0]
    x = sched.add_noise(normalize_xy(dec.anchors).expand_as(noise), noise, torch.full((n,), dec.infer_t))
    for k in dec.infer_steps:
        x = x.clamp(-1, 1)
        layers = dec.decode(denormalize_xy(x), torch.full((n,), k), tokens, ego)
        x = sched.step(model_output=normalize_xy(layers[-1]["candidates"][..., :2]), timestep=k, sample=x)
        x = x.prev_sample
    return layers[-1]


@pytest.mark.parametrize("backbone", ["rwkv7", "mamba2"])
def test_plan_equals_the_reference_loop(backbone):
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro(backbone)).eval()
    batch = make_batch(b=2, t=3)
    state = model.init_state(2)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for i in range(3):  # a few streamed frames: the carried state is part of the step
            frame = {k: batch[k][:, i] for k in ("camera", "lidar", "status")}
            noise = torch.randn(2, MICRO["anchors"], NUM_POSES, 2, generator=g)
            want = _reference_plan(model, frame, state, noise)
            traj, out, state = model.plan(frame, state, noise=noise)
            for key in ("candidates", "confidence", "scores", "on_road", "on_route"):
                torch.testing.assert_close(out[key], want[key], rtol=0, atol=1e-5)
            # Below the last layer no candidate head runs at inference.
            assert set(out["layers"][0]) == {"candidates"}
            assert traj.shape == (2, NUM_POSES, 3)


@pytest.mark.parametrize(
    "backbone,cross",
    [("rwkv7", "lica"), ("rwkv7", "softmax"), ("gla", "lica"), ("mamba2", "lica")]
    + [("deltanet", "lica"), ("transformer", "lica")],
)
def test_plan_fast_paths_equal_the_plain_forms(backbone, cross):
    # plan takes the mixers' inference fast paths (fused weights, one-chunk cores); plain_forms() runs
    # the training-path forms instead. Streamed frames with a carried state: trajectories, candidates
    # and scores agree within 1e-5, and so does the state.
    from lady.mixers.layers import plain_forms
    from lady.model.state import state_tensors

    torch.manual_seed(0)
    model = wake_zero_inits(build_micro(backbone, cross=cross)).eval()
    batch = make_batch(b=2, t=3)
    g = torch.Generator().manual_seed(1)
    fast = plain = model.init_state(2)
    for i in range(3):
        frame = {k: batch[k][:, i] for k in ("camera", "lidar", "status")}
        noise = torch.randn(2, MICRO["anchors"], NUM_POSES, 2, generator=g)
        traj, out, fast = model.plan(frame, fast, noise=noise)
        with plain_forms():
            want_traj, want, plain = model.plan(frame, plain, noise=noise)
        torch.testing.assert_close(traj, want_traj, rtol=0, atol=1e-5)
        torch.testing.assert_close(out["candidates"], want["candidates"], rtol=0, atol=1e-5, msg="candidates")
        for key in ("scores", "confidence"):  # logits: float32 rounding of O(1) values, 1e-5 relative
            torch.testing.assert_close(out[key], want[key], rtol=1e-5, atol=1e-5, msg=key)
        for a, b in zip(state_tensors(fast.fusion), state_tensors(plain.fusion), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_cached_step_constants_follow_the_schedule_and_the_weights():
    # The decoder's per-step time modulation is cached: a new schedule or an optimiser step rebuilds it.
    from lady.mixers.layers import plain_forms

    torch.manual_seed(0)
    model = wake_zero_inits(build_micro()).eval()
    batch = make_batch(b=1, t=1)
    frame = {k: batch[k][:, 0] for k in ("camera", "lidar", "status")}
    noise = torch.randn(1, MICRO["anchors"], NUM_POSES, 2, generator=torch.Generator().manual_seed(1))
    model.plan(frame, noise=noise)
    for change in ("schedule", "weights"):
        if change == "schedule":
            model.decoder.infer_steps = (10, 5, 0)
        else:
            with torch.no_grad():
                model.decoder.time_mlp[0].weight.mul_(2.0)
        traj, _, _ = model.plan(frame, noise=noise)
        with plain_forms():
            want, _, _ = model.plan(frame, noise=noise)
        torch.testing.assert_close(traj, want, rtol=0, atol=1e-5)
