import csv
import json
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from lady.eval.writers import markdown_table, save_figure, write_csv, write_json  # noqa: E402


def test_csv_has_exactly_the_columns_in_order(tmp_path):
    rows = [{"a": 1, "b": 0.5, "extra": "x"}, {"a": 2, "b": float("nan")}]
    path = write_csv(tmp_path / "t.csv", rows, ["b", "a"])
    with open(path) as f:
        read = list(csv.reader(f))
    assert read[0] == ["b", "a"]
    assert read[1] == ["0.5", "1"] and read[2][0] == "nan"
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed away


def test_json_is_strict_even_with_non_finite_values(tmp_path):
    path = write_json(tmp_path / "m.json", {"x": math.inf, "y": [1.0, 2]})
    assert json.loads(path.read_text()) == {"x": "inf", "y": [1.0, 2]}


def test_markdown_table_rounds_floats():
    text = markdown_table([{"n": "inf", "pdms": 0.123456}], ["n", "pdms"], digits=3)
    assert text.splitlines() == ["| n | pdms |", "|---|---|", "| inf | 0.123 |"]


def test_figure_is_written_as_png(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([1, 2], [3, 4])
    path = save_figure(fig, tmp_path / "p.png")
    plt.close(fig)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
