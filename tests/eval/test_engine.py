"""The history-length evaluator on a tiny LADY: modes, equalities the rule promises, scoring."""

import pytest
import torch

from lady.eval.engine import HistoryEvaluator
from lady.eval.history import parse_history_lengths
from lady.eval.planners import OutputsPlanner
from lady.eval.sequences import iter_sequences

from .conftest import LOG_LENGTHS, TRAIN_FRAMES, MeanADE

FRAMES = [1, 4, 6, 12, "inf"]


@pytest.fixture(scope="module")
def evaluation(tiny_lady, eval_reader):
    reader, index = eval_reader
    seqs = list(iter_sequences(reader, index, sorted(index.logs)))
    ev = HistoryEvaluator(
        tiny_lady,
        parse_history_lengths(FRAMES),
        MeanADE,
        batch_size=4,
        stream_chunk=5,
        keep_trajectories=True,
    )
    for s in seqs:
        ev.update(s)
    return ev, seqs


def test_logs_are_cut_at_gaps(evaluation):
    _, seqs = evaluation
    assert [(s.log, len(s)) for s in seqs] == [
        ("log_000", 12),
        ("log_001", 5),
        ("log_002", 3),
        ("log_002", 4),
    ]


def test_inf_equals_the_longest_finite_history_on_a_log_of_that_length(evaluation):
    ev, seqs = evaluation
    assert len(seqs[0]) == LOG_LENGTHS[0] == 12
    torch.testing.assert_close(ev.trajectories["12"][0], ev.trajectories["inf"][0], rtol=0, atol=0)
    # ... and history does matter: a short window plans differently.
    assert not torch.allclose(ev.trajectories["1"][0], ev.trajectories["inf"][0])


class _Recurrent(torch.nn.Module):
    """A planner that satisfies Contract 1 exactly: h <- h / 2 + (mean of the frame's camera + 1).

    Zero frames still move the state (the + 1), so the warm state differs from the empty one and
    every rule of the history length shows in the output.
    """

    history_frames = TRAIN_FRAMES

    def init_state(self, batch_size=1, device=None):
        _, h = self({"camera": torch.zeros(batch_size, TRAIN_FRAMES - 1, 1, 1, 1)}, None)
        return h

    def forward(self, batch, state=None, *, all_frames=False, generator=None):
        x = batch["camera"].flatten(2).mean(-1) + 1.0  # (B, T)
        h = torch.zeros(x.shape[0]) if state is None else state
        hs = []
        for t in range(x.shape[1]):
            h = h / 2 + x[:, t]
            hs.append(h)
        out = torch.stack(hs, 1).flatten() if all_frames else h  # (B*T,) or (B,)
        return {"trajectory": out[:, None, None].expand(-1, 8, 3)}, h


def _reference(frames, h):
    for f in frames:
        h = h / 2 + f.mean() + 1.0
    return h


def test_each_history_mode_feeds_the_frames_the_rule_says(eval_reader):
    reader, index = eval_reader
    seq = next(iter_sequences(reader, index, ["log_000"]))
    cam = seq.frames["camera"]
    zero, warm = (
        torch.zeros_like(cam[0]),
        _reference([torch.zeros(1)] * (TRAIN_FRAMES - 1), torch.tensor(0.0)),
    )
    ev = HistoryEvaluator(_Recurrent(), parse_history_lengths([2, 4, 6, "inf"]), MeanADE, batch_size=3,
                          stream_chunk=5, keep_trajectories=True)  # fmt: skip
    ev.update(seq)
    got = {k: v[0][:, 0, 0] for k, v in ev.trajectories.items()}  # label -> (L,)
    for t in range(len(seq)):
        # padded: the last N frames (fewer at the start), zero-filled at the front to T_train, empty state
        for n in (2, 4):
            real = list(cam[max(0, t - n + 1) : t + 1])
            expected = _reference([zero] * (TRAIN_FRAMES - len(real)) + real, torch.tensor(0.0))
            torch.testing.assert_close(got[str(n)][t], expected, msg=f"padded N={n} t={t}")
        # sliding: the last 6 frames (fewer at the start) from the warm state, no padding
        torch.testing.assert_close(got["6"][t], _reference(cam[max(0, t - 5) : t + 1], warm))
        # inf: everything from the start of the log, from the warm state
        torch.testing.assert_close(got["inf"][t], _reference(cam[: t + 1], warm))


def test_every_frame_is_scored_once_per_length(evaluation):
    ev, _ = evaluation
    total = sum(LOG_LENGTHS)
    for label in ["1", "4", "6", "12", "inf"]:
        result = ev.metrics[label].compute()
        assert result["frames"] == total
        assert set(result["scenario"]) == {"car_following", "merging"}


class _CV:
    """A history-free baseline: straight ahead at 1 m per pose."""

    def __init__(self):
        self.calls = 0

    def __call__(self, status):
        self.calls += 1
        n = status.shape[0]
        x = torch.arange(1, 9, dtype=torch.float32)
        return torch.stack([x, torch.zeros(8), torch.zeros(8)], -1).expand(n, 8, 3).clone()


def test_history_free_baseline_gives_identical_rows(eval_reader):
    reader, index = eval_reader
    cv = _CV()
    ev = HistoryEvaluator(OutputsPlanner(cv), parse_history_lengths(FRAMES), MeanADE, batch_size=8)
    result = ev.run(iter_sequences(reader, index, sorted(index.logs)))
    values = {label: m["ade"] for label, m in result.metrics.items()}
    assert len(set(values.values())) == 1 and values["inf"] > 0
    assert result.metrics["inf"]["frames"] == sum(LOG_LENGTHS)
    assert cv.calls == 2 + 1 + 1 + 1  # per sequence ceil(frames / batch_size) calls, not per length
