"""python -m lady.metrics.agreement on a few synthetic tokens against the official v1.1 scorer."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.navsim


def test_agreement_report(navsim_v1, tmp_path):
    from lady.metrics.agreement import main

    main([f"out={tmp_path}", "tokens=3", "tracker=lqr,none", "frames=4"])
    report = json.loads((tmp_path / "agreement.json").read_text())
    assert report["tokens"] == 3 and report["candidates"] == 3 * report["candidates_per_token"] >= 60
    for key in ("nc", "dac", "ttc", "ep", "c", "pdms"):
        s = report["scores"][key]
        assert 0.0 <= s["exact_rate"] <= 1.0 and s["mae"] >= 0.0
    # with the official tracker, comfort and drivable area agree on these tokens
    assert report["scores"]["c"]["exact_rate"] == 1.0 and report["scores"]["dac"]["exact_rate"] == 1.0
    assert set(report["other_trackers"]) == {"none"}
    assert report["rates"]["ours_candidates_per_s"] > 0 and report["rates"]["official_candidates_per_s"] > 0
    assert (tmp_path / "agreement.png").stat().st_size > 0
    assert "| pdms (±0.05) |" in (tmp_path / "agreement.md").read_text()
    # the expert (candidate 0 of every token) is a clean drive for the official scorer
    import numpy as np

    scores = np.load(tmp_path / "scores.npz")
    expert = scores["candidate"] == "expert"
    assert np.all(scores["official_pdms"][expert] > 0.9)
    # re-scoring from the saved inputs reproduces the report
    again = tmp_path / "again"
    main([f"out={again}", "tokens=3", "tracker=lqr", "frames=4", f"inputs={tmp_path / 'inputs.pt'}"])
    assert json.loads((again / "agreement.json").read_text())["scores"] == report["scores"]


@pytest.mark.slow  # ~2 minutes on 2 shared cores: three devkit runs, two of them in spawned workers
def test_agreement_with_workers_and_a_models_candidates(navsim_v1, tmp_path):
    """workers=2 gives the same official scores as one process; ckpt_path= adds the model's candidates."""
    import numpy as np

    from lady.metrics.agreement import main

    from ..metrics.test_agreement import _tiny_checkpoint

    net = _tiny_checkpoint(tmp_path / "last.ckpt")
    k = net.decoder.anchors.shape[0]
    one, two = tmp_path / "one", tmp_path / "two"
    args = ["tokens=2", "tracker=lqr", "frames=2", f"ckpt_path={tmp_path / 'last.ckpt'}"]
    main([f"out={one}", *args])
    main([f"out={two}", *args, "workers=2"])
    a, b = np.load(one / "scores.npz"), np.load(two / "scores.npz")
    assert list(a["token"]) == list(b["token"]) and len(set(a["token"])) == 2
    for key in ("official_pdms", "official_ttc", "ours_pdms"):
        np.testing.assert_array_equal(a[key], b[key])
    report = json.loads((one / "agreement.json").read_text())
    assert report["candidates_per_token"] == 24 + k
    names = list(a["candidate"][: 24 + k])
    assert names[24:] == [f"model{i}" for i in range(k)]
