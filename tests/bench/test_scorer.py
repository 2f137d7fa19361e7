from lady.bench.scorer import main, synthetic_batch, synthetic_candidates
from lady.metrics.pdm import PDMScorer


def test_bench_runs_and_reports_rates(capsys):
    rows = main(["--batch", "2", "--candidates", "3", "--repeats", "1"])
    assert [(r["tracker"], r["candidates"]) for r in rows] == [("none", 3), ("bicycle", 3), ("lqr", 3)]
    assert all(r["cand_per_s"] > 0 and r["cand_per_cpu_s"] > 0 for r in rows)
    assert '"tracker": "none"' in capsys.readouterr().out


def test_synthetic_scene_has_thirty_agents_and_mixed_outcomes():
    metric = synthetic_batch(4)
    assert int(metric["objects_valid"].any(-1).sum(-1).min()) == 30
    out = PDMScorer()(synthetic_candidates(4, 16, metric["ego_dynamics"][:, 0]), metric)
    assert 0 < float(out["nc"].mean()) < 1 and 0 < float(out["dac"].mean()) <= 1
