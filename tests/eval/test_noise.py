"""Per-sample diffusion noise: a frame's score does not depend on what else was evaluated with it."""

import torch

from lady.eval.engine import HistoryEvaluator
from lady.eval.history import parse_history_lengths
from lady.eval.noise import sample_noise
from lady.eval.sequences import iter_sequences

from .conftest import MeanADE


def test_noise_of_a_row_depends_on_its_key_and_the_seed_only():
    a = sample_noise(0, [("log_a", "t1"), ("log_a", "t2")], (5, 8, 2))
    b = sample_noise(0, [("log_b", "t9"), ("log_a", "t2")], (5, 8, 2))
    assert a.shape == (2, 5, 8, 2)
    assert torch.equal(a[1], b[1])
    assert not torch.allclose(a[0], a[1])
    assert not torch.allclose(a, sample_noise(1, [("log_a", "t1"), ("log_a", "t2")], (5, 8, 2)))
    # Candidate k's draw does not depend on how many candidates were asked for.
    assert torch.equal(sample_noise(0, [("log_a", "t1")], (3, 8, 2))[0], a[0, :3])
    assert abs(float(a.mean())) < 0.3 and 0.7 < float(a.std()) < 1.3


def test_model_uses_the_given_noise(tiny_lady, eval_reader):
    reader, index = eval_reader
    seq = next(iter_sequences(reader, index, sorted(index.logs)))
    batch = {k: v[None, :2] for k, v in seq.frames.items()}
    noise = sample_noise(0, [("x", "1"), ("x", "2")], tiny_lady.noise_shape)
    with torch.no_grad():
        a, _ = tiny_lady(batch, tiny_lady.init_state(1), all_frames=True, noise=noise)
        b, _ = tiny_lady(batch, tiny_lady.init_state(1), all_frames=True, noise=noise)
        c, _ = tiny_lady(batch, tiny_lady.init_state(1), all_frames=True, noise=noise.flip(0))
    torch.testing.assert_close(a["candidates"], b["candidates"], rtol=0, atol=0)
    assert not torch.allclose(a["candidates"], c["candidates"])


def _trajectories(model, reader, index, frames, batch_size, stream_chunk, seed=0):
    ev = HistoryEvaluator(
        model,
        parse_history_lengths(frames),
        MeanADE,
        batch_size=batch_size,
        stream_chunk=stream_chunk,
        seed=seed,
        keep_trajectories=True,
    )
    for s in iter_sequences(reader, index, sorted(index.logs)):
        ev.update(s)
    return ev.trajectories


def test_a_history_length_scores_the_same_whatever_else_is_requested(tiny_lady, eval_reader):
    """The issue's symptom: N = 1 scored differently alone, with the default list and with [1,4,10,inf]."""
    reader, index = eval_reader
    alone = _trajectories(tiny_lady, reader, index, [1], batch_size=4, stream_chunk=5)
    together = _trajectories(tiny_lady, reader, index, [1, 4, 6, "inf"], batch_size=3, stream_chunk=2)
    inf_alone = _trajectories(tiny_lady, reader, index, ["inf"], batch_size=4, stream_chunk=5)
    for a, b in zip(alone["1"], together["1"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    for a, b in zip(inf_alone["inf"], together["inf"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    other_seed = _trajectories(tiny_lady, reader, index, [1], batch_size=4, stream_chunk=5, seed=1)
    assert not all(torch.allclose(a, b) for a, b in zip(alone["1"], other_seed["1"], strict=True))
