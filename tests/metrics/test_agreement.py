"""lady.metrics.agreement without the devkit: candidates, statistics and option errors."""

from __future__ import annotations

import numpy as np
import pytest

from lady.metrics.agreement import _parse, agreement_stats, candidates, default_anchors


def test_candidates_cover_the_perturbations():
    t = 0.5 * np.arange(1, 9)
    expert = np.stack([8.0 * t, np.zeros(8), np.zeros(8)], -1)
    c, names = candidates(expert, 8.0, default_anchors())
    assert c.shape == (len(names), 8, 3) and len(names) >= 20
    assert names[0] == "expert" and np.array_equal(c[0], expert)
    lat = c[names.index("lateral+1.0")]
    assert lat[-1, 1] == pytest.approx(1.0) and lat[0, 1] == pytest.approx(0.25)  # ramped in over 2 s
    brake = c[names.index("brake6")]
    assert brake[-1, 0] == pytest.approx(8.0**2 / 12) and np.all(np.diff(brake[:, 0]) >= -1e-9)
    assert np.allclose(c[names.index("speed_x0.0")], 0.0)


def test_agreement_stats_counts_and_worst():
    ours = {k: np.array([1.0, 0.0, 1.0, 0.5]) for k in ("nc", "dac", "ttc", "ep", "c", "pdms")}
    official = {k: np.array([1.0, 1.0, 1.0, 0.53]) for k in ours}
    meta = [{"token": f"t{i}", "family": "f", "candidate": "c"} for i in range(4)]
    s = agreement_stats(ours, official, meta)
    assert s["nc"]["exact_rate"] == 0.5  # 0.5 vs 0.53 is not equal for a discrete score
    assert s["ep"]["exact_rate"] == 0.75  # but within 0.05 for EP
    assert s["nc"]["confusion"] == {
        "ours=0,official=1": 1,
        "ours=0.5,official=0.53": 1,
        "ours=1,official=1": 2,
    }
    assert s["pdms"]["worst"][0]["token"] == "t1"
    assert s["nc"]["mae"] == pytest.approx((1 + 0.03) / 4)


def test_options_are_checked():
    with pytest.raises(SystemExit, match="out=DIR"):
        _parse(["tokens=4"])
    with pytest.raises(SystemExit, match="unknown option 'token'"):
        _parse(["out=x", "token=4"])
    with pytest.raises(SystemExit, match="version"):
        _parse(["out=x", "version=v3"])
    with pytest.raises(SystemExit, match="EPDMS"):
        _parse(["out=x", "version=v2"])
    assert _parse(["out=x", "tokens=7"])["tokens"] == 7
