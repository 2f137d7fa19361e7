"""FLA Triton kernels (LADY_KERNELS=fla) against the pure-PyTorch path, on CUDA."""

import pytest
import torch

from lady.mixers import build_mixer

from .conftest import rel_err
from .test_mixer_ops import CHUNK, make_inputs

pytestmark = pytest.mark.gpu


@pytest.fixture(autouse=True)
def _needs_cuda_and_fla():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    pytest.importorskip("fla.ops", reason="needs flash-linear-attention")


@pytest.mark.parametrize("family", sorted(CHUNK))
def test_fla_kernel_matches_torch_path(family, monkeypatch):
    inp = {n: t.cuda() for n, t in make_inputs(family, B=2, T=200, H=2, K=32, V=32).items()}
    if family == "rwkv7":
        inp["k"] = inp["k"] * 0.2
    monkeypatch.setenv("LADY_KERNELS", "torch")
    o_t, s_t = CHUNK[family](**inp, output_final_state=True)
    monkeypatch.setenv("LADY_KERNELS", "fla")
    o_f, s_f = CHUNK[family](**inp, output_final_state=True)
    assert o_f.dtype == o_t.dtype and s_f.dtype == torch.float32
    # bf16 kernel inputs (delta rule, RWKV-7): a few 1e-2 relative is the expected bf16 error.
    assert rel_err(o_f, o_t) < 3e-2 and rel_err(s_f, s_t) < 3e-2


@pytest.mark.parametrize("name", ["rwkv7", "gla", "mamba2", "deltanet"])
def test_block_streaming_on_fla_path(name, monkeypatch):
    monkeypatch.setenv("LADY_KERNELS", "fla")
    torch.manual_seed(0)
    block = build_mixer(name, 128, 2).cuda()
    x = torch.randn(2, 300, 128, device="cuda")
    y, _ = block(x)
    y1, s = block(x[:, :157])
    y2, _ = block(x[:, 157:], s)
    assert rel_err(torch.cat([y1, y2], 1), y) < 3e-2
