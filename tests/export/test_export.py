"""The exported streaming step: eager wrapper == plan, ONNX (onnxruntime, state fed back) == plan over
20 frames for the four linear backbones, the torch.export program == plan, and the refusals."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir

from lady.export import (
    INPUTS,
    OUTPUTS,
    StreamingStep,
    check_arguments,
    example_inputs,
    export_onnx,
    export_program,
    init_state_path,
    state_names,
)
from lady.model import build_lady
from lady.utils.config import CONF_DIR

ATOL = 1e-4


def frames(model, n: int, seed: int = 1) -> list[tuple[torch.Tensor, ...]]:
    """n frames of (camera, lidar, status, noise) at the model's shapes."""
    return [example_inputs(model, seed=seed + i) for i in range(n)]


def plan_stream(model, inputs) -> list[dict[str, torch.Tensor]]:
    """plan() over the frames from the warm state, the state carried: trajectory, candidates, scores."""
    out, state = [], None
    for camera, lidar, status, noise in inputs:
        frame = {"camera": camera, "lidar": lidar, "status": status}
        traj, outputs, state = model.plan(frame, state, noise=noise)
        out.append({"trajectory": traj, "candidates": outputs["candidates"], "scores": outputs["scores"]})
    return out


def tiny(backbone: str, cross: str = "lica", **overrides):
    """The tiny planner with every weight perturbed: several mixer projections are zero at init
    (RWKV-7's output and channel-mix value), which would make the carried state invisible."""
    torch.manual_seed(0)
    model = build_lady("tiny", backbone=backbone, cross=cross, **overrides).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def assert_stream_close(got, want) -> None:
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        for key in OUTPUTS:
            err = (torch.as_tensor(g[key]) - w[key]).abs().max().item()
            assert err <= ATOL, f"frame {i}: {key} differs by {err:.2e}"


def test_state_names_are_stable():
    assert state_names(3) == ["state.0", "state.1", "state.2"]
    assert state_names(2, "next_state") == ["next_state.0", "next_state.1"]
    assert init_state_path("out/step.onnx", "onnx").name == "step.init_state.onnx"
    assert init_state_path("out/step.pt2", "torch_export").name == "step.init_state.pt"


@pytest.mark.parametrize(("frame_shift", "sweeps"), [(False, 1), (True, 1), (False, 2)])
def test_streaming_step_equals_plan_eager(frame_shift, sweeps):
    """The flat-tensor wrapper that is exported is plan(): 4 frames, state fed back by position (with
    frame_shift the previous frame's tokens are state tensors too, with lidar_sweeps the last LiDAR
    frames)."""
    model = tiny("rwkv7", frame_shift=frame_shift, lidar_sweeps=sweeps)
    step = StreamingStep(model)
    inputs = frames(model, 4)
    state, got = step.warm_state(), []
    with torch.no_grad():
        for args in inputs:
            outs = step(*args, *state)
            got.append(dict(zip(OUTPUTS, outs[: len(OUTPUTS)])))
            state = list(outs[len(OUTPUTS) :])
    assert len(state) == step.num_state > 0
    want = plan_stream(model, inputs)
    for g, w in zip(got, want):
        for key in OUTPUTS:
            torch.testing.assert_close(g[key], w[key], rtol=0, atol=0)
    # The frames differ, so the carried state matters: a stream restarted every frame differs.
    fresh = plan_stream(model, inputs[-1:])[0]["trajectory"]
    assert (fresh - want[-1]["trajectory"]).abs().max() > 1e-4


def test_transformer_is_refused():
    with pytest.raises(ValueError, match="KV cache"):
        StreamingStep(tiny("transformer", "softmax"))


def _cfg(overrides: list[str]):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="export", overrides=overrides)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["format=tflite"], "format='tflite' is unknown"),
        (["out=step.pt2"], r"should end in \.onnx"),
        (["backbone=transformer"], "KV cache grows"),
        (["ckpt_path=missing.ckpt"], "does not exist"),
    ],
)
def test_bad_arguments_fail_fast(overrides, match, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=match):
        check_arguments(_cfg(overrides), overrides)


def test_ckpt_path_with_model_overrides_is_refused(tmp_path):
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"x")
    overrides = [f"ckpt_path={ckpt}", "backbone=gla"]
    with pytest.raises(ValueError, match="cannot be combined with ckpt_path"):
        check_arguments(_cfg(overrides), overrides)


def test_unit_lower_inverse_equals_the_solve():
    from lady.mixers.ops._chunking import solve_unit_lower, unit_lower_inverse

    g = torch.Generator().manual_seed(0)
    for C in (1, 2, 7, 32):
        L = torch.eye(C) + 0.3 * torch.randn(3, 2, C, C, generator=g).tril(-1)
        R = torch.randn(3, 2, C, 5, generator=g)
        torch.testing.assert_close(unit_lower_inverse(L) @ R, solve_unit_lower(L, R), rtol=1e-5, atol=1e-5)


def test_exported_solve_is_as_accurate_as_lapack(monkeypatch):
    """The delta rule's L = I + strict_tril(β K Kᵀ) with correlated unit keys: the matmul-only inverse
    alone is off by ~1e-2 there; with its refinement step the exported solve matches LAPACK's."""
    import torch.nn.functional as F

    from lady.mixers.ops._chunking import solve_unit_lower

    g = torch.Generator().manual_seed(0)
    C, K = 32, 32
    k = F.normalize(torch.randn(64, C, K, generator=g) + 1.5 * torch.randn(64, 1, K, generator=g), dim=-1)
    beta = torch.sigmoid(torch.randn(64, C, 1, generator=g) + 1)
    L = torch.eye(C) + ((k * beta) @ k.mT).tril(-1)
    R = torch.randn(64, C, 40, generator=g)
    exact = solve_unit_lower(L.double(), R.double())
    lapack_err = (solve_unit_lower(L, R).double() - exact).abs().max()
    monkeypatch.setattr(torch.compiler, "is_exporting", lambda: True)
    export_err = (solve_unit_lower(L, R).double() - exact).abs().max()
    assert export_err < max(2 * lapack_err, 1e-6), (export_err, lapack_err)


def onnx_stream(path, inputs):
    from lady.export import OnnxStreamer

    streamer = OnnxStreamer(path, threads=1)
    return [streamer(*(t.numpy() for t in args)) for args in inputs]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("backbone", "frame_shift", "sweeps"),
    [
        ("rwkv7", False, 1),
        ("gla", False, 1),
        ("mamba2", False, 1),
        ("deltanet", False, 1),
        ("rwkv7", True, 1),
        ("rwkv7", False, 2),
    ],
)
def test_onnx_streaming_equals_plan(backbone, frame_shift, sweeps, tmp_path):
    """20 frames through onnxruntime, next_state.i fed back as state.i == plan() streaming (1e-4)."""
    pytest.importorskip("onnx", reason="the 'export' extra (onnx) is not installed")
    pytest.importorskip("onnxscript", reason="the 'export' extra (onnxscript) is not installed")
    pytest.importorskip("onnxruntime", reason="the 'export' extra (onnxruntime) is not installed")
    import onnx

    model = tiny(backbone, frame_shift=frame_shift, lidar_sweeps=sweeps)
    paths = export_onnx(model, tmp_path / "step.onnx", optimize=False)
    graph = onnx.load(str(paths["model"])).graph
    n = StreamingStep(model).num_state
    assert [i.name for i in graph.input] == [*INPUTS, *state_names(n)]
    assert [o.name for o in graph.output] == [*OUTPUTS, *state_names(n, "next_state")]
    inputs = frames(model, 20)
    assert_stream_close(onnx_stream(paths["model"], inputs), plan_stream(model, inputs))


@pytest.mark.slow
def test_onnx_softmax_cross_equals_plan(tmp_path):
    pytest.importorskip("onnxscript", reason="the 'export' extra (onnxscript) is not installed")
    pytest.importorskip("onnxruntime", reason="the 'export' extra (onnxruntime) is not installed")
    model = tiny("rwkv7", "softmax")
    paths = export_onnx(model, tmp_path / "step.onnx", optimize=False)
    inputs = frames(model, 5)
    assert_stream_close(onnx_stream(paths["model"], inputs), plan_stream(model, inputs))


@pytest.mark.slow
def test_torch_export_program_equals_plan(tmp_path):
    model = tiny("mamba2")
    paths = export_program(model, tmp_path / "step.pt2")
    program = torch.export.load(str(paths["model"])).module()
    state = torch.load(paths["init_state"], weights_only=True)
    inputs, got = frames(model, 5), []
    with torch.no_grad():  # the program holds the weights as parameters: run it without autograd
        for args in inputs:
            outs = program(*args, *state)
            got.append(dict(zip(OUTPUTS, outs[: len(OUTPUTS)])))
            state = list(outs[len(OUTPUTS) :])
    assert_stream_close(got, plan_stream(model, inputs))
