"""``ctbench table``: Table 1 rows run and printed beside the paper's figures."""

import csv

import pytest

from eval.table import TABLE1, run_table, select_rows
from slam.errors import InputError


def test_table_rows_follow_the_papers_table_1():
    assert len(TABLE1) == 9
    by = {r.row_id: r for r in TABLE1}
    assert (by["circle-linear"].paper_k, by["circle-linear"].paper_l, by["circle-linear"].paper_iterations) == (
        100,
        200,
        200,
    )
    assert (by["x-linear-b"].paper_k, by["x-linear-b"].paper_l) == (250, 500)
    assert by["multiline-sine40"].distortion == "sine:x:0.2:40"
    assert by["multiline-linear"].paper_traj_max_m == 0.045
    with pytest.raises(InputError, match="unknown row"):
        select_rows("circle-linear,spiral")


@pytest.mark.slow
def test_quick_table_writes_the_default_and_the_preset_beside_the_papers(tmp_path):
    res = run_table(tmp_path / "t", quick=True, rows=select_rows("x-linear-a"))
    md = res.markdown.read_text()
    assert "| x-linear-a |" in md and "4200 / 4200 / 50, 1" in md and "almost no improvement" in md
    assert "x-a: " in md  # the tuned preset's column
    with open(res.csv, newline="") as f:
        row = next(csv.DictReader(f))
    # the distortion of 0.5 m is what the input shows, the corrected errors are real numbers
    assert float(row["traj_max_in_m"]) == pytest.approx(0.5, abs=0.02)
    assert 0.0 <= float(row["default_traj_max_m"]) < 5.0
    assert 0.0 <= float(row["preset_traj_max_m"]) < 5.0
    assert row["paper_minutes"] == "1" and row["preset"] == "x-a"
    # the preset ran on the same data: one dataset, two corrections
    run = tmp_path / "t" / "rows" / "x-linear-a"
    assert (run / "corrected").is_dir() and (run / "corrected-x-a").is_dir() and (run / "eval-x-a").is_dir()
    assert not (run / "dataset-x-a").exists()
