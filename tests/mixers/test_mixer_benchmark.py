"""The mixer benchmark runs end to end on tiny sizes and writes its files."""

import csv
import json

from lady.benchmark import main


def test_quick_benchmark_writes_results(tmp_path, capsys):
    main(["mixers", "--quick", "--mixers", "gla", "transformer", "--out", str(tmp_path)])
    report = json.loads((tmp_path / "mixers.json").read_text())
    rows = list(csv.DictReader((tmp_path / "mixers.csv").open()))
    forms = {(r["mixer"], r["level"], r["form"], r["mode"]) for r in rows}
    assert ("gla", "op", "chunked", "fwd_bwd") in forms and (
        "transformer",
        "block",
        "step_loop",
        "fwd",
    ) in forms
    assert ("gla", "block", "linears_only", "fwd") in forms
    assert all(float(r["tokens_per_s"]) > 0 for r in rows)
    bound = {(r["mixer"], r["level"], r["mode"]): r["linears_only_x_vs_step"] for r in report["summary"]}
    assert bound[("gla", "block", "fwd")] > 0 and bound[("gla", "op", "fwd")] is None
    lat = {(r["mixer"], r["tokens_absorbed"]): r for r in report["latency"]}
    # GLA's state is flat in history; the KV cache grows.
    assert lat[("gla", 10)]["state_bytes"] == lat[("gla", 300)]["state_bytes"]
    assert lat[("transformer", 300)]["state_bytes"] > lat[("transformer", 10)]["state_bytes"]
    assert "chunked tok/s" in capsys.readouterr().out
