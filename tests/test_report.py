import json

import pytest
import yaml

from lady.report import load_runs, main, report, swept_keys


def _job(root, num, frames, pdms):
    job = root / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(
        yaml.safe_dump([f"data.history_frames={frames}", "seed=0"])
    )
    metrics = {"val/pdms": pdms + 0.01, "test/pdms": pdms, "test/nc": 1.0, "time/total_s": 12.5}
    (job / "metrics.json").write_text(
        json.dumps({"metrics": metrics, "seed": 0, "commit": "abcdef0123456789"})
    )
    return job


def test_report_table_and_plot(tmp_path):
    for i, (f, p) in enumerate([(1, 0.5), (4, 0.6), (10, 0.7)]):
        _job(tmp_path, i, f, p)
    (tmp_path / "multirun.yaml").write_text("x: 1\n")  # not a job folder
    runs = load_runs(tmp_path)
    assert [r["job"] for r in runs] == ["0", "1", "2"] and swept_keys(runs) == ["data.history_frames"]
    table, png = report(tmp_path)
    lines = table.splitlines()
    assert (
        lines[0] == "| job | data.history_frames | val/pdms | test/pdms | test/nc | seed | commit | wall_s |"
    )
    assert lines[3] == "| 1 | 4 | 0.6100 | 0.6000 | 1.0000 | 0 | abcdef0123 | 12.5000 |"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| 2 | 10 | 0.7100 | 0.7000 | 1.0000 | 0 |" in (tmp_path / "report.md").read_text()


def test_report_errors_name_the_problem(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no job folder"):
        load_runs(tmp_path)
    _job(tmp_path, 0, 1, 0.5)
    _job(tmp_path, 1, 4, 0.6)
    with pytest.raises(KeyError, match="available"):
        report(tmp_path, metric="val/nope")
    assert main([str(tmp_path / "missing")]) == 2
    assert "not a directory" in capsys.readouterr().err


def _evaluated(job, pdms_inf):
    """A job with a checkpoint and the result files lady.evaluate / lady.simulate write."""
    (job / "checkpoints").mkdir()
    (job / "checkpoints" / "last.ckpt").write_bytes(b"")
    (job / "evaluate").mkdir()
    results = {
        label: {"pdms": p, "ci_lo/pdms": p - 0.02, "ci_hi/pdms": p + 0.03, "bon_pdms": 0.95,
                "pdms/lead_braking": p - 0.1, "ci_lo/pdms/lead_braking": p - 0.2,
                "ci_hi/pdms/lead_braking": p}
        for label, p in (("1", 0.7), ("inf", pdms_inf))
    }  # fmt: skip
    (job / "evaluate" / "metrics.json").write_text(json.dumps({"results": results}))
    (job / "evaluate" / "report_args.json").write_text("[]")  # made without overrides
    (job / "simulate").mkdir()
    (job / "simulate" / "report_args.json").write_text("[]")
    ds = {"driving_score": 41.5, "ci_lo/driving_score": 30.0, "ci_hi/driving_score": 52.25, "abilities": {}}
    sim = {"results": {"lady/frames=inf": ds}}
    (job / "simulate" / "closed_loop.json").write_text(json.dumps(sim))


def test_report_joins_evaluation_and_closed_loop(tmp_path):
    for i, (f, p) in enumerate([(1, 0.5), (4, 0.6)]):
        _evaluated(_job(tmp_path, i, f, p), 0.8 + i / 100)
    table, _ = report(tmp_path, evaluate=True, simulate=True)
    assert "| 1 | 4 | 0.7000 [0.680, 0.730] | 0.8100 [0.790, 0.840] | 0.9500 |" in table
    assert "| 0 | 1 | 0.7000 [0.600, 0.800] |" in table  # lead_braking at N = inf
    assert "| 1 | 4 | 41.5000 [30.00, 52.25] |" in table and "DS lady/frames=inf" in table
    assert "ci_lo" not in table  # the interval keys are not planners


def test_results_made_with_other_overrides_are_recomputed(tmp_path, monkeypatch):
    import lady.report as rep

    _evaluated(_job(tmp_path, 0, 4, 0.6), 0.8)
    calls = []

    def fake_run(module, ckpt, out, extra):
        calls.append((module, list(extra)))
        ds = {"driving_score": 60.0, "ci_lo/driving_score": 50.0, "ci_hi/driving_score": 70.0}
        (out / "closed_loop.json").write_text(json.dumps({"results": {"lady/frames=inf": ds}}))

    monkeypatch.setattr(rep, "_run_entry_point", fake_run)
    x = "data.history_frames"
    table, _ = report(tmp_path, x_key=x, simulate=True)
    assert calls == [] and "41.5000" in table  # same (no) overrides: reused
    table, _ = report(tmp_path, x_key=x, simulate=True, sim_args=["sim.select=confidence"])
    assert calls == [("lady.simulate", ["sim.select=confidence"])] and "60.0000" in table
    report(tmp_path, x_key=x, simulate=True, sim_args=["sim.select=confidence"])
    assert len(calls) == 1  # now made with these overrides: reused


def test_report_evaluate_needs_a_checkpoint(tmp_path):
    _job(tmp_path, 0, 1, 0.5)
    _job(tmp_path, 1, 4, 0.6)
    with pytest.raises(FileNotFoundError, match="last.ckpt"):
        report(tmp_path, evaluate=True)
