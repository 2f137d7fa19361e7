"""index.json from OpenScene-style log pickles: ordering, unplaced tokens, timing."""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import pytest

from lady.data.cache import write_index
from lady.data.index import read_index
from lady.data.index.build import build_index
from lady.data.index.cli import main


def _fake_navsim_tree(root: Path, n_logs: int, frames: int, cached_every: int = 1) -> None:
    """Empty builder files (the builder only checks that they exist) and a log pickle per log."""
    for li in range(n_logs):
        log = f"2021.06.{li:02d}_veh-{li:02d}"
        recs = []
        for i in range(frames):
            token = f"{li:06x}{i:010x}"
            recs.append({"token": token, "timestamp": 1_600_000_000_000_000 + i * 500_000, "log_name": log})
            if i % cached_every == 0:
                d = root / "cache" / log / token
                d.mkdir(parents=True)
                (d / "transfuser_feature.gz").touch()
                (d / "transfuser_target.gz").touch()
        logs_dir = root / "navsim_logs" / "trainval"
        logs_dir.mkdir(parents=True, exist_ok=True)
        with open(logs_dir / f"{log}.pkl", "wb") as f:
            pickle.dump(recs[::-1], f)


def test_build_index_orders_by_time_and_reports_unplaced(tmp_path: Path) -> None:
    _fake_navsim_tree(tmp_path, n_logs=3, frames=9, cached_every=2)
    stray = tmp_path / "cache" / "2021.06.00_veh-00" / "deadbeefdeadbeef"
    stray.mkdir()
    (stray / "transfuser_feature.gz").touch()
    (stray / "transfuser_target.gz").touch()
    half = tmp_path / "cache" / "2021.06.01_veh-01" / "000001ffffffffff"
    half.mkdir()
    (half / "transfuser_feature.gz").touch()  # lacks the target: not a cached token (NAVSIM's rule)
    logs, report = build_index(tmp_path / "cache", [tmp_path / "navsim_logs" / "trainval"], progress=False)
    assert report.placed == 15 and report.unplaced == [("2021.06.00_veh-00", "deadbeefdeadbeef")]
    for entry in logs.values():
        assert entry["timestamps_us"] == sorted(entry["timestamps_us"])
        assert [int(t[-10:], 16) for t in entry["tokens"]] == [0, 2, 4, 6, 8]
    write_index(tmp_path / "cache", logs)
    index = read_index(tmp_path / "cache")
    # cached every other frame: a 1 s step each time, so every token starts a new history
    assert all(not any(e.follows_previous(0.5)) for e in index.logs.values())


def test_cli_refuses_to_overwrite_and_reports(tmp_path: Path, capsys) -> None:
    _fake_navsim_tree(tmp_path, n_logs=2, frames=4)
    args = ["--cache", str(tmp_path / "cache"), "--logs", str(tmp_path / "navsim_logs" / "trainval")]
    assert main(args + ["--report", str(tmp_path / "unplaced.txt")]) == 0
    assert "placed 8 tokens" in capsys.readouterr().out
    assert (tmp_path / "cache" / "meta.json").is_file() and (tmp_path / "unplaced.txt").read_text() == ""
    with pytest.raises(SystemExit):
        main(args)
    assert main(args + ["--force"]) == 0


@pytest.mark.slow
def test_index_build_time_per_10k_tokens(tmp_path: Path) -> None:
    _fake_navsim_tree(tmp_path, n_logs=50, frames=200)
    t0 = time.perf_counter()
    logs, report = build_index(tmp_path / "cache", [tmp_path / "navsim_logs" / "trainval"], progress=False)
    write_index(tmp_path / "cache", logs)
    dt = time.perf_counter() - t0
    print(
        f"index build: {report.placed} tokens in {dt:.2f} s = {dt * 1e4 / report.placed:.2f} s per 10k tokens"
    )
    assert report.placed == 10_000
