"""The whole planner: shapes, Contract 1 (parallel == streaming), warm state, route chunks, errors."""

from __future__ import annotations

import pytest
import torch

from lady.data.schema import NUM_AGENTS, NUM_BEV_CLASSES, NUM_POSES
from lady.model import MODEL_CONFIGS, build_lady, default_anchors

from .conftest import BACKBONES, MICRO, build_micro, make_batch, wake_zero_inits

FRAME_KEYS = ("camera", "lidar", "status")
COMPARED = ("trajectory", "candidates", "confidence", "scores", "on_road", "agent_states", "bev_semantic_map")


def frames(batch, i, j):
    return {k: batch[k][:, i:j] for k in FRAME_KEYS}


def assert_close(a, b, rtol=1e-4):
    for k in COMPARED:
        scale = a[k].abs().max().clamp(min=1e-6)
        err = (a[k] - b[k]).abs().max() / scale
        assert err < rtol, f"{k}: relative error {err:.2e}"


@pytest.mark.parametrize("cross", ["lica", "softmax"])
@pytest.mark.parametrize("backbone", BACKBONES)
def test_output_shapes(backbone, cross):
    torch.manual_seed(0)
    model = build_micro(backbone, cross)
    batch = make_batch(b=2, t=2)
    hb, wb = MICRO["bev_hw"]
    m = MICRO["anchors"]
    for train in (True, False):
        model.train(train)
        out, state = model(batch)
        expect = {
            "trajectory": (2, NUM_POSES, 3),
            "candidates": (2, m, NUM_POSES, 3),
            "confidence": (2, m),
            "scores": (2, m, 5),
            "predicted_pdms": (2, m),
            "on_road": (2, m),
            "on_route": (2, m),
            "agent_states": (2, NUM_AGENTS, 5),
            "agent_logits": (2, NUM_AGENTS),
            "bev_semantic_map": (2, NUM_BEV_CLASSES, hb, wb),
        }
        for k, shape in expect.items():
            assert tuple(out[k].shape) == shape, k
            assert torch.isfinite(out[k]).all(), k
        assert len(out["layers"]) == 2
        assert tuple(out["layers"][0]["candidates"].shape) == (2, m, NUM_POSES, 3)
        assert state.frames == 2
        assert ((out["predicted_pdms"] >= 0) & (out["predicted_pdms"] <= 1)).all()


@pytest.mark.parametrize(
    ("backbone", "frame_shift", "sweeps"),
    [
        *((b, False, 1) for b in BACKBONES),
        ("rwkv7", True, 1),
        ("transformer", True, 1),
        ("rwkv7", False, 3),
        ("transformer", False, 2),
    ],
)
def test_parallel_equals_streaming(backbone, frame_shift, sweeps):
    """Contract 1 for the whole model: one call over T = 6 frames == 6 one-frame calls with the state.

    The cross-attention is per frame (no state), so softmax keeps this test about the temporal part.
    With ``frame_shift`` the state also carries the last frame's tokens, with ``lidar_sweeps`` the last
    LiDAR frames.
    """
    torch.manual_seed(0)
    model = build_micro(backbone, "softmax", frame_shift=frame_shift, lidar_sweeps=sweeps)
    model = wake_zero_inits(model).eval()
    batch = make_batch(b=2, t=6, seed=1)
    with torch.no_grad():
        parallel, p_state = model(batch, generator=torch.Generator().manual_seed(3))
        state, sizes = None, []
        for i in range(6):
            streamed, state = model(
                frames(batch, i, i + 1), state, generator=torch.Generator().manual_seed(3)
            )
            sizes.append(state.nbytes)
        # The history matters: the current frame alone plans differently.
        alone, _ = model(frames(batch, 5, 6), generator=torch.Generator().manual_seed(3))
    assert_close(parallel, streamed)
    assert state.frames == p_state.frames == 6
    assert (alone["candidates"] - parallel["candidates"]).abs().max() > 1e-4
    if backbone == "transformer":  # the softmax baseline's KV cache grows by design
        assert all(a < b for a, b in zip(sizes, sizes[1:]))
    else:
        assert len(set(sizes)) == 1


@pytest.mark.parametrize(("frame_shift", "sweeps"), [(False, 1), (True, 1), (False, 2)])
def test_warm_state_equals_zero_filled_window(frame_shift, sweeps):
    """init_state + one frame == the parallel call on a window whose history is zero-filled."""
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro("rwkv7", frame_shift=frame_shift, lidar_sweeps=sweeps)).eval()
    h = model.history_frames
    batch = make_batch(b=2, t=1, seed=2)
    window = {
        k: torch.cat([torch.zeros_like(batch[k]).repeat_interleave(h - 1, 1), batch[k]], 1)
        for k in FRAME_KEYS
    }
    with torch.no_grad():
        parallel, _ = model(window, generator=torch.Generator().manual_seed(0))
    traj, planned, state = model.plan(
        {k: batch[k][:, 0] for k in FRAME_KEYS}, generator=torch.Generator().manual_seed(0), aux=True
    )
    assert_close(parallel, planned)
    assert torch.equal(traj, planned["trajectory"])
    assert state.frames == h


def test_frame_shift_starts_as_the_plain_model_and_reads_the_previous_frame():
    """frame_shift adds one zero-initialised projection per stage: at initialisation the model plans as
    the one without it (same weights otherwise); the projection adds each token's same-position token of
    the previous frame, and its state holds the last frame's tokens."""
    torch.manual_seed(0)
    plain = wake_zero_inits(build_micro("rwkv7", "softmax")).eval()
    torch.manual_seed(0)
    shifted = build_micro("rwkv7", "softmax", frame_shift=True).eval()
    missing, unexpected = shifted.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(".frame_shift." in k for k in missing)
    batch = make_batch(b=2, t=3, seed=4)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    with torch.no_grad():
        a, _ = plain(batch, generator=gen())
        b, state = shifted(batch, generator=gen())
        assert_close(a, b, rtol=1e-6)
        assert tuple(state.fusion[0].tokens.shape[1:]) == (
            shifted.encoder.fusions[0].tokens_per_frame,
            MICRO["d_model"],
        )
        fusion = shifted.encoder.fusions[0]
        fusion.frame_shift.weight.normal_(0, 0.1)
        x = torch.randn(2, 3, fusion.tokens_per_frame, MICRO["d_model"])
        out, st = fusion._shift(x, None)
        # Each frame reads its own position one frame back; the first frame reads zeros (= no state).
        assert torch.equal(out[:, 0], x[:, 0])
        assert torch.allclose(out[:, 1:], x[:, 1:] + fusion.frame_shift(x[:, :-1]), atol=1e-6)
        assert torch.equal(st.tokens, x[:, -1]) and st.mixer is None
        b1, _ = shifted(batch, generator=gen())
    assert (b1["candidates"] - a["candidates"]).abs().max() > 1e-4


def test_lidar_sweeps_stack_the_previous_frames_newest_first():
    """lidar_sweeps=3: each frame's LiDAR input is [frame, frame - 1, frame - 2] (zeros before the
    first), the state keeps the last two frames, and a state of the wrong shape is refused."""
    torch.manual_seed(0)
    model = build_micro("rwkv7", "softmax", lidar_sweeps=3).eval()
    enc = model.encoder
    assert enc.lidar_branch.stem[0].in_channels == 3
    lidar = torch.randn(2, 4, 1, 5, 6)
    stacked, past = enc._stack_sweeps(lidar, None)
    assert stacked.shape == (2, 4, 3, 5, 6)
    assert torch.equal(stacked[:, :, 0], lidar[:, :, 0])
    assert torch.equal(stacked[:, 1:, 1], lidar[:, :-1, 0]) and not stacked[:, 0, 1].any()
    assert torch.equal(stacked[:, 2:, 2], lidar[:, :-2, 0]) and not stacked[:, :2, 2].any()
    assert torch.equal(past, lidar[:, -2:])
    again, _ = enc._stack_sweeps(lidar[:, :1], past)  # the next frame continues from the state
    assert torch.equal(again[:, 0, 1:], past.flip(1)[:, :, 0])
    with pytest.raises(ValueError, match="lidar_sweeps=3: expected a sweep state"):
        enc._stack_sweeps(lidar, past[:, :1])
    # The previous frame changes the plan of the current one, through the LiDAR input alone.
    batch = make_batch(b=2, t=2, seed=6)
    other = dict(batch, lidar=batch["lidar"].clone())
    other["lidar"][:, 0] = torch.rand_like(other["lidar"][:, 0])
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    with torch.no_grad():
        a, state = model(batch, generator=gen())
        b, _ = model(other, generator=gen())
    assert len(state.fusion) == 5 and torch.equal(state.fusion[4][:, 1], batch["lidar"][:, 1])
    assert (a["candidates"] - b["candidates"]).abs().max() > 1e-5


def test_status_kinematics_off_reads_only_the_driving_command():
    """status_kinematics=False: the plan does not change with the status's velocity and acceleration
    (entries 4-7) and still changes with the driving command (0-3)."""
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro("rwkv7", "softmax", status_kinematics=False)).eval()
    batch = make_batch(b=2, t=2, seed=5)
    moved = dict(batch, status=batch["status"].clone())
    moved["status"][..., 4:] += 5.0
    turned = dict(batch, status=batch["status"].clone())
    turned["status"][..., :4] = torch.tensor([1.0, 0.0, 0.0, 0.0]) - turned["status"][..., :4]
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    with torch.no_grad():
        a, _ = model(batch, generator=gen())
        b, _ = model(moved, generator=gen())
        c, _ = model(turned, generator=gen())
    assert torch.equal(a["candidates"], b["candidates"])
    assert (a["candidates"] - c["candidates"]).abs().max() > 1e-5


def test_plan_skips_the_auxiliary_heads_unless_asked():
    """plan() runs no agent / prediction / BEV-semantic head (nor the FPN) by default; the planning
    outputs equal those of a call that runs them, and aux=True gives them."""
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro("rwkv7")).eval()
    frame = {k: v[:, 0] for k, v in make_batch(b=2, t=1, seed=4).items() if k in FRAME_KEYS}
    noise = torch.randn(2, MICRO["anchors"], NUM_POSES, 2, generator=torch.Generator().manual_seed(5))
    calls = []
    hooks = [
        m.register_forward_hook(lambda *_, name=name: calls.append(name))
        for name, m in (("fpn", model.encoder.fpn), ("bev", model.bev_head), ("agent", model.agent_head))
    ]
    traj, out, state = model.plan(frame, noise=noise)
    assert calls == [] and not {"agent_states", "agent_future", "bev_semantic_map"} & set(out)
    traj_aux, out_aux, state_aux = model.plan(frame, noise=noise, aux=True)
    assert sorted(calls) == ["agent", "bev", "fpn"]
    assert out_aux["bev_semantic_map"].shape[-2:] == MICRO["bev_hw"]
    assert torch.equal(traj, traj_aux) and torch.equal(out["scores"], out_aux["scores"])
    for h in hooks:
        h.remove()


def test_init_state_cache_follows_weights():
    torch.manual_seed(0)
    model = build_micro("gla")
    a = model.init_state(3)
    b = model.init_state(3)
    assert a.frames == model.history_frames - 1
    assert all(torch.equal(x, y) for x, y in zip(_leaves(a), _leaves(b), strict=True))
    assert model.training  # computing it restores the mode
    with torch.no_grad():
        for p in model.encoder.fusions[0].parameters():
            p.add_(0.1)
    c = model.init_state(3)
    assert any(not torch.equal(x, y) for x, y in zip(_leaves(a), _leaves(c), strict=True))


@pytest.mark.parametrize(("backbone", "frame_shift"), [("deltanet", False), ("rwkv7", True)])
def test_reset_state_rows_restores_warm_rows(backbone, frame_shift):
    torch.manual_seed(0)
    model = build_micro(backbone, frame_shift=frame_shift).eval()
    batch = make_batch(b=3, t=2)
    with torch.no_grad():
        _, state = model(frames(batch, 0, 2), model.init_state(3))
    reset = model.reset_state_rows(state, torch.tensor([True, False, True]))
    warm = model.init_state(3)
    for r, s, w in zip(_leaves(reset), _leaves(state), _leaves(warm), strict=True):
        assert torch.equal(r[0], w[0]) and torch.equal(r[2], w[2]) and torch.equal(r[1], s[1])


def test_route_chunks_carry_state(scorer):
    """Route training: all_frames over (B, L) chunks; two chunks with a carried state == one call."""
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro("mamba2")).eval()
    route = make_batch(b=2, t=4, route_len=4, seed=3)
    with torch.no_grad():
        whole, _ = model(route, all_frames=True, generator=torch.Generator().manual_seed(0))
        first, state = model(frames(route, 0, 2), all_frames=True, generator=torch.Generator().manual_seed(0))
        second, _ = model(frames(route, 2, 4), state.detach(), all_frames=True)
    assert whole["trajectory"].shape == (8, NUM_POSES, 3)
    rows = torch.arange(8).view(2, 4)  # flattened as (B, L)
    assert torch.allclose(
        whole["agent_states"][rows[:, 2:].flatten()], second["agent_states"], rtol=1e-4, atol=1e-5
    )
    assert torch.allclose(
        whole["bev_semantic_map"][rows[:, :2].flatten()], first["bev_semantic_map"], atol=1e-5
    )
    model.train()
    out, _ = model(route, all_frames=True)
    route["metric"] = {"drivable_area": torch.zeros(2, 4, 3)}
    losses = model.loss(out, route, scorer)
    assert torch.isfinite(losses["loss"]) and "score" in losses


def test_user_errors():
    model = build_micro("gla")
    with pytest.raises(ValueError, match="batch\\['camera'\\] must have shape"):
        model(make_batch("tiny", b=1, t=1))
    with pytest.raises(ValueError, match="unknown model size"):
        build_lady("huge")
    with pytest.raises(ValueError, match="unknown cross-attention"):
        build_micro(cross="sparse")
    with pytest.raises(FileNotFoundError, match="anchor file"):
        build_micro(anchors="/nonexistent/anchors.npy")
    with pytest.raises(ValueError, match="select"):
        build_micro(select="best")
    out, _ = model(make_batch(b=2, t=2))
    with pytest.raises(ValueError, match="rows"):
        model.loss(out, make_batch(b=2, t=2, route_len=3))


def test_tiny_builds_and_plans():
    """The ``tiny`` registry entry itself (the other tests use ``micro``): one frame, eval mode."""
    torch.manual_seed(0)
    model = build_lady("tiny", backbone="rwkv7", cross="lica").eval()
    assert model.decoder.num_modes == MODEL_CONFIGS["tiny"]["anchors"]
    batch = make_batch("tiny", b=1, t=1)
    traj, out, state = model.plan({k: batch[k][:, 0] for k in FRAME_KEYS}, aux=True)
    assert traj.shape == (1, NUM_POSES, 3) and torch.isfinite(out["candidates"]).all()
    assert out["bev_semantic_map"].shape[-2:] == MODEL_CONFIGS["tiny"]["bev_hw"]
    assert state.frames == model.history_frames


def test_paper_parameter_count():
    # Built on the meta device: the count is exact and no 63M parameters are allocated. The anchors
    # are made outside (building them needs real tensors); the config's own count is checked below.
    anchors = default_anchors(MODEL_CONFIGS["paper"]["anchors"])
    with torch.device("meta"):
        model = build_lady("paper", backbone="rwkv7", cross="lica", anchors=anchors)
    n = sum(p.numel() for p in model.parameters())
    # DiffusionDrive is 60M; LADY swaps the GPT fusion for mixer stacks at d_model=256.
    assert 55e6 < n < 70e6, n
    assert model.decoder.anchors.shape == (100, NUM_POSES, 2)
    assert "decoder.anchors" in model.state_dict() and "decoder.anchors" not in dict(model.named_parameters())


def _leaves(state):
    from lady.model.state import state_tensors

    return state_tensors(state.fusion)


def test_ego_motion_head_is_built_only_when_trained_and_reads_the_fused_tokens():
    """loss_weights.ego_motion > 0 adds EgoMotionHead: its scaled squared error to the current frame's
    status entries 4-7 joins the loss (the speed's L1 is logged) and its gradient reaches the temporal
    fusion; the status token is not its input, so the status does not change its output. Weight 0 (the
    default) builds no head."""
    torch.manual_seed(0)
    plain = build_micro("rwkv7", "softmax")
    assert plain.ego_motion_head is None
    batch = make_batch(b=2, t=2, seed=7)
    out, _ = plain(batch, generator=torch.Generator().manual_seed(0))
    assert "ego_motion" not in out and "ego_motion" not in plain.loss(out, batch)
    model = build_micro("rwkv7", "softmax", loss_weights={"ego_motion": 2.0}, fused_dropout=0.0)
    out, _ = model(batch, generator=torch.Generator().manual_seed(0))
    assert out["ego_motion"].shape == (2, 4)
    losses = model.loss(out, batch)
    scale = torch.tensor([5.0, 5.0, 1.0, 1.0])
    want = (((out["ego_motion"] - batch["status"][:, -1, 4:]) / scale) ** 2).mean()
    assert torch.allclose(losses["ego_motion"], want)
    speed_l1 = (out["ego_motion"][:, 0] - batch["status"][:, -1, 4]).abs().mean()
    assert torch.allclose(losses["ego_speed_l1"], speed_l1)
    without = {**model.loss_weights, "ego_motion": 0.0}
    model.loss_weights, weights = without, model.loss_weights
    rest = model.loss(out, batch)["loss"]
    model.loss_weights = weights
    assert torch.allclose(losses["loss"], rest + 2.0 * want)
    losses["ego_motion"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.fusions[0].parameters())
    moved = dict(batch, status=batch["status"].clone())
    moved["status"][..., 4:] += 3.0
    model.eval()
    with torch.no_grad():
        a, _ = model(batch, generator=torch.Generator().manual_seed(0))
        b, _ = model(moved, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a["ego_motion"], b["ego_motion"])


def test_candidate_rankings_pick_by_their_own_rule():
    from lady.model.lady import candidate_ranking

    confidence = torch.tensor([[3.0, 0.0, -1.0]])  # the classification head prefers 0
    pdms = torch.tensor([[0.01, 0.9, 0.95]])  # the score head prefers 2 and predicts 0 to fail
    rules = ("score", "confidence", "hybrid")
    picks = {s: int(candidate_ranking(s, confidence, pdms).argmax()) for s in rules}
    assert picks == {"score": 2, "confidence": 0, "hybrid": 1}
    # hybrid is the top mode whenever the score head does not tell the candidates apart
    assert int(candidate_ranking("hybrid", confidence, torch.full_like(pdms, 0.5)).argmax()) == 0
    # a soft_ce head's logits rank by their softmax: the log-probabilities differ by a constant per row
    soft = candidate_ranking("hybrid", confidence, pdms, softmax=True)
    assert torch.allclose(soft - soft[:, :1], (confidence + pdms.log()) - (confidence + pdms.log())[:, :1])
    with pytest.raises(ValueError, match="select must be one of"):
        candidate_ranking("best", confidence, pdms)


def test_camera_context_adds_the_camera_tokens_and_streams_like_the_parallel_call():
    torch.manual_seed(0)
    model = wake_zero_inits(build_micro("rwkv7", camera_context=True)).eval()
    plain = wake_zero_inits(build_micro("rwkv7")).eval()
    batch = make_batch(b=2, t=3, seed=1)
    rows, cols = MICRO["camera_tokens"]
    n_bev = MICRO["bev_tokens"][0] * MICRO["bev_tokens"][1]
    with torch.no_grad():
        lidar_map, _, _, camera_map = model.encoder(batch["camera"], batch["lidar"], with_camera=True)
        context = model.context(lidar_map, batch["status"][:, -1], camera_map)
        assert context.shape[1] == n_bev + rows * cols + 1  # BEV, camera, status
        assert plain.context(lidar_map, batch["status"][:, -1]).shape[1] == n_bev + 1
        parallel, _ = model(batch, generator=torch.Generator().manual_seed(3))
        state = None
        for i in range(3):
            streamed, state = model(
                frames(batch, i, i + 1), state, generator=torch.Generator().manual_seed(3)
            )
        # with the fusions' add-back at zero the image reaches the plan only through this path
        for net in (model, plain):
            for fusion in net.encoder.fusions:
                for out in (fusion.camera_out, fusion.lidar_out):
                    if out is not None:
                        out.weight.zero_()
                        out.bias.zero_()
        other = {**batch, "camera": torch.rand_like(batch["camera"])}
        a, _ = model(batch, generator=torch.Generator().manual_seed(3))
        b, _ = model(other, generator=torch.Generator().manual_seed(3))
        p, _ = plain(batch, generator=torch.Generator().manual_seed(3))
        q, _ = plain(other, generator=torch.Generator().manual_seed(3))
    assert_close(parallel, streamed)
    assert (a["candidates"] - b["candidates"]).abs().max() > 1e-4
    assert torch.equal(p["candidates"], q["candidates"])
    with pytest.raises(ValueError, match="pass the camera map"):
        model.context(lidar_map, batch["status"][:, -1])
