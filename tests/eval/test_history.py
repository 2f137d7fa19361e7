import math

import pytest

from lady.eval.history import (
    HistoryLength,
    padded_window,
    parse_history_length,
    parse_history_lengths,
)


def test_parse_accepts_ints_strings_and_hydra_inf():
    lengths = parse_history_lengths([20, "4", 1, "inf", 4.0, math.inf, 12])
    assert [h.label for h in lengths] == ["1", "4", "12", "20", "inf"]
    assert lengths[-1].is_infinite


@pytest.mark.parametrize("bad", [0, -3, 2.5, "ten", True, None, [1]])
def test_parse_rejects_non_lengths(bad):
    with pytest.raises(ValueError, match="eval.frames"):
        parse_history_length(bad)


def test_empty_list_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        parse_history_lengths([])


def test_modes_split_at_the_training_window():
    t_train = 10
    assert HistoryLength(1).mode(t_train) == "padded"
    assert HistoryLength(10).mode(t_train) == "padded"
    assert HistoryLength(11).mode(t_train) == "sliding"
    assert HistoryLength(None).mode(t_train) == "log"


def test_window_start_clips_at_the_log_start():
    assert HistoryLength(4).window_start(10) == 7
    assert HistoryLength(4).window_start(2) == 0
    assert HistoryLength(None).window_start(10) == 0
    # A finite history at least as long as the log reaches the log start everywhere, like inf.
    for t in range(20):
        assert HistoryLength(20).window_start(t) == HistoryLength(None).window_start(t)


def test_padded_window_zero_fills_the_front():
    slots, n_pad = padded_window(t=5, n=4, train_frames=6)
    assert slots == [None, None, 2, 3, 4, 5] and n_pad == 2
    slots, n_pad = padded_window(t=1, n=4, train_frames=6)
    assert slots == [None, None, None, None, 0, 1] and n_pad == 4
    with pytest.raises(ValueError, match="training window"):
        padded_window(t=5, n=8, train_frames=6)
