from lady.lit.results import format_results_table


def test_table_rows_and_columns():
    m = {
        "val/pdms": 0.8,
        "val/nc": 1.0,
        "baseline/val/pdms": 0.7,
        "test/pdms": 0.75,
        "baseline/test/pdms": 0.6,
    }
    lines = format_results_table(m).splitlines()
    assert lines[0] == "| planner | PDMS | NC |"
    assert lines[2] == "| LADY (val) | 0.8000 | 1.0000 |"
    assert lines[3] == "| constant velocity (val) | 0.7000 | - |"
    assert len(lines) == 6


def test_empty_without_metrics():
    assert format_results_table({"train/loss": 1.0}) == ""
