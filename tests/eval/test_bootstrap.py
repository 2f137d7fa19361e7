"""Bootstrap-over-logs intervals: coverage of the pooled mean, width from the number of logs."""

import numpy as np
import pytest
import torch

from lady.eval.bootstrap import LogBootstrapMetrics, bootstrap_interval, paired_difference


def test_interval_holds_the_mean_and_narrows_with_more_logs():
    rng = np.random.default_rng(0)
    few = rng.normal(0.8, 0.1, size=(5, 1))
    many = rng.normal(0.8, 0.1, size=(200, 1))
    lo5, hi5 = bootstrap_interval(few, np.ones_like(few))
    lo200, hi200 = bootstrap_interval(many, np.ones_like(many))
    assert lo5[0] < few.mean() < hi5[0] and lo200[0] < many.mean() < hi200[0]
    assert (hi200 - lo200)[0] < 0.6 * (hi5 - lo5)[0]
    # The standard error of a mean of 200 draws of sd 0.1 is 0.007: a 95 % interval about 0.028 wide.
    assert 0.018 < (hi200 - lo200)[0] < 0.04


def test_logs_not_frames_are_resampled():
    """One log of 100 identical frames and one of 1: the interval spans both logs' values."""
    sums = np.array([[100.0 * 1.0], [0.0]])
    counts = np.array([[100.0], [1.0]])
    lo, hi = bootstrap_interval(sums, counts)
    assert lo[0] == pytest.approx(0.0) and hi[0] == pytest.approx(1.0)
    lo, hi = bootstrap_interval(np.zeros((3, 1)), np.zeros((3, 1)))
    assert np.isnan(lo[0]) and np.isnan(hi[0])


class _Scorer:
    """A stand-in scorer: every candidate's sub-scores are 1 except PDMS = the x of the last pose / 10."""

    def __call__(self, candidates, metric):
        pdms = (candidates[..., -1, 0] / 10).clamp(0, 1)
        ones = torch.ones_like(pdms)
        return {"pdms": pdms, "nc": ones, "dac": ones, "ttc": ones, "ep": ones, "c": ones}


def test_metric_adds_intervals_overall_and_per_family():
    m = LogBootstrapMetrics(_Scorer(), tags=("a", "b"), ci_keys=("pdms",), resamples=200)
    for log, fam, x in (("l1", "a", 2.0), ("l2", "a", 4.0), ("l3", "b", 8.0)):
        traj = torch.zeros(3, 8, 3)
        traj[..., 0] = x
        m.set_logs([log] * 3)
        m.update(traj, None, traj, {}, [fam] * 3)
    out = m.compute()
    assert out["pdms"] == pytest.approx((0.2 + 0.4 + 0.8) / 3)
    assert 0.2 - 1e-6 <= out["ci_lo/pdms"] < out["pdms"] < out["ci_hi/pdms"] <= 0.8 + 1e-6
    assert out["ci_lo/pdms/a"] == pytest.approx(0.2) and out["ci_hi/pdms/a"] == pytest.approx(0.4)
    assert out["ci_lo/pdms/b"] == out["ci_hi/pdms/b"] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="set_logs"):
        m.update(torch.zeros(2, 8, 3), None, torch.zeros(2, 8, 3), {}, ["a", "a"])


def _scored(shift: float, logs=("l1", "l2", "l3", "l4")) -> LogBootstrapMetrics:
    """Each log's frames at PDMS (log index + 1) / 10 + ``shift`` (per log, not constant within it)."""
    m = LogBootstrapMetrics(_Scorer(), tags=(), ci_keys=("pdms",), resamples=300)
    for i, log in enumerate(logs):
        traj = torch.zeros(2, 8, 3)
        traj[..., 0] = torch.tensor([i + 1.0, i + 2.0])[:, None] + 10 * shift * (i % 2)
        m.set_logs([log] * 2)
        m.update(traj, None, traj, {}, None)
    return m


def test_paired_difference_is_the_difference_with_a_paired_interval():
    """Both means from the same resampled logs: two scorings of the same frames differ by 0 with a
    zero-width interval; a shift on some logs gives its mean, an interval inside the per-log shifts, and
    narrower than the marginal intervals that overlap."""
    a, b = _scored(0.0), _scored(0.0)
    assert paired_difference(a, b, "pdms") == (0.0, 0.0, 0.0)
    c = _scored(0.1)  # logs l2 and l4 score 0.1 higher
    d, lo, hi = paired_difference(c, a, "pdms")
    assert d == pytest.approx(c.compute()["pdms"] - a.compute()["pdms"]) and d == pytest.approx(0.05)
    assert -1e-6 <= lo < d < hi <= 0.1 + 1e-6  # float32 scores
    ca, cc = a.compute(), c.compute()
    assert hi - lo < min(ca["ci_hi/pdms"] - ca["ci_lo/pdms"], cc["ci_hi/pdms"] - cc["ci_lo/pdms"])
    with pytest.raises(ValueError, match="different logs"):
        paired_difference(_scored(0.0, logs=("l1", "l2")), a, "pdms")
