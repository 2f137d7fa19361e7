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
    metrics = {"val/pdms": pdms + 0.01, "test/pdms": pdms, "test/nc": 1.0}
    (job / "metrics.json").write_text(json.dumps({"metrics": metrics}))


def test_report_table_and_plot(tmp_path):
    for i, (f, p) in enumerate([(1, 0.5), (4, 0.6), (10, 0.7)]):
        _job(tmp_path, i, f, p)
    (tmp_path / "multirun.yaml").write_text("x: 1\n")  # not a job folder
    runs = load_runs(tmp_path)
    assert [r["job"] for r in runs] == ["0", "1", "2"] and swept_keys(runs) == ["data.history_frames"]
    table, png = report(tmp_path)
    lines = table.splitlines()
    assert lines[0] == "| job | data.history_frames | val/pdms | test/pdms | test/nc |"
    assert lines[3] == "| 1 | 4 | 0.6100 | 0.6000 | 1.0000 |"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| 2 | 10 | 0.7100 | 0.7000 | 1.0000 |" in (tmp_path / "report.md").read_text()


def test_report_errors_name_the_problem(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no job folder"):
        load_runs(tmp_path)
    _job(tmp_path, 0, 1, 0.5)
    _job(tmp_path, 1, 4, 0.6)
    with pytest.raises(KeyError, match="available"):
        report(tmp_path, metric="val/nope")
    assert main([str(tmp_path / "missing")]) == 2
    assert "not a directory" in capsys.readouterr().err
