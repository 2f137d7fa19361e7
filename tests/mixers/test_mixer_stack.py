"""MixerStack: streaming equivalence with v_first threading, per-row resets, errors."""

import pytest
import torch

from lady.mixers import (
    MIXERS,
    MixerStack,
    StackState,
    build_mixer_stack,
    reset_state_rows,
    state_nbytes,
)
from lady.mixers.state import state_tensors

from .conftest import SMALL, perturb_, rel_err


def small_stack(name, n_layers=3):
    torch.manual_seed(0)
    return perturb_(MixerStack(name, 32, 2, n_layers, **SMALL.get(name, {})))


def test_stack_streaming_equals_one_call(mixer_name):
    stack = small_stack(mixer_name)
    x = torch.randn(2, 70, 32, generator=torch.Generator().manual_seed(5))
    y_full, s_full = stack(x)
    state, ys = None, []
    for lo, hi in [(0, 33), (33, 34), (34, 35), (35, 70)]:
        y, state = stack(x[:, lo:hi], state)
        ys.append(y)
    assert rel_err(torch.cat(ys, 1), y_full) < 1e-5
    assert isinstance(state, StackState) and len(state.layers) == 3
    assert state_nbytes(state) == state_nbytes(s_full)


def test_rwkv7_v_first_reaches_the_upper_layers():
    stack = small_stack("rwkv7")
    x = torch.randn(1, 10, 32)
    y_stack, _ = stack(x)
    # Running the blocks without a shared ctx makes each layer its own v_first: the output changes.
    h = x
    for block in stack.blocks:
        h, _ = block(h)
    assert rel_err(h, y_stack) > 1e-4


def test_stack_reset_rows(mixer_name):
    stack = small_stack(mixer_name, n_layers=2)
    g = torch.Generator().manual_seed(6)
    x, x_next = torch.randn(2, 11, 32, generator=g), torch.randn(2, 7, 32, generator=g)
    _, s = stack(x)
    y, _ = stack(x_next, reset_state_rows(s, torch.tensor([True, False])))
    assert rel_err(y[:1], stack(x_next[:1])[0]) < 1e-5
    assert rel_err(y[1:], stack(x_next, s)[0][1:]) < 1e-6


def test_stack_bad_state():
    stack = small_stack("gla", n_layers=2)
    _, s3 = small_stack("gla", n_layers=3)(torch.randn(1, 4, 32))
    with pytest.raises(ValueError, match="has 3 layers"):
        stack(torch.randn(1, 4, 32), s3)
    with pytest.raises(TypeError, match="StackState"):
        stack(torch.randn(1, 4, 32), s3.layers[0])
    with pytest.raises(KeyError, match="valid names"):
        build_mixer_stack("nope", 32, 2, 2)


@pytest.mark.parametrize("name", sorted(MIXERS))
def test_keep_returns_the_last_outputs_and_the_same_state(name):
    # keep=m: the last m outputs of the full call (a fast path may skip the others' output side) and
    # the same state, with and without gradients.
    torch.manual_seed(0)
    stack = perturb_(MixerStack(name, 32, 2, 2, **SMALL.get(name, {})))
    x = torch.randn(2, 40, 32, generator=torch.Generator().manual_seed(2))
    for mode in (torch.enable_grad, torch.inference_mode):
        with mode():
            full, s_full = stack(x)
            for m in (1, 7, 40):
                y, s = stack(x, keep=m)
                assert y.shape == (2, m, 32)
                assert rel_err(y, full[:, -m:]) < 1e-6
                for a, b in zip(state_tensors(s), state_tensors(s_full)):
                    if a.is_floating_point() and a.numel():
                        assert rel_err(a, b) < 1e-6
                    else:
                        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="keep"):
        stack(x, keep=0)
