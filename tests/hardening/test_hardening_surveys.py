"""Broken survey and truth files through `ctbench evaluate` (issue 7): truncated PLY / TUM, wrong
columns, a trajectory and a cloud that disagree on the profiles. One line naming the file (and
the line for TUM), exit 2, no output folder."""

import numpy as np
import pytest

from slam.io.ply import write_truth_points
from slam.io.tum import write_tum

from _hardening_common import (
    SURVEY_BREAKS,
    assert_nothing_written,
    break_survey,
    cli,
    one_line_error,
    slug,
    synthetic_survey,
    write_good_survey,
)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return write_good_survey(tmp_path_factory.mktemp("hs") / "good")


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    """A dataset folder as `ctbench simulate` writes its truth part, for the synthetic survey."""
    s = synthetic_survey()
    d = tmp_path_factory.mktemp("ht") / "ds"
    (d / "truth").mkdir(parents=True)
    write_tum(d / "truth" / "trajectory.tum", s.trajectory)
    c = s.points_world()
    write_truth_points(d / "truth" / "points.ply", c.xyz_m, c.profile, c.beam)
    (d / "dataset.json").write_text('{"robot": "kr16", "program": "synthetic", "seed": 0, "scene": "none"}\n')
    return d


@pytest.mark.parametrize("role", ["--estimate", "--reference"])
@pytest.mark.parametrize("how", SURVEY_BREAKS)
def test_evaluate_names_the_broken_survey_file(good, tmp_path, how, role):
    bad = tmp_path / slug(how)
    msg = break_survey(good, bad, how)
    est, ref = (bad, good) if role == "--estimate" else (good, bad)
    out = tmp_path / "ev"
    one_line_error(cli("evaluate", "--estimate", est, "--reference", ref, "--out", out, "--no-figures"), msg)
    assert_nothing_written(out)


def test_evaluate_names_a_missing_cloud(good, tmp_path):
    import shutil

    bad = tmp_path / "nocloud"
    shutil.copytree(good, bad)
    (bad / "cloud.ply").unlink()
    out = tmp_path / "ev"
    one_line_error(
        cli("evaluate", "--estimate", bad, "--reference", good, "--out", out), f"{bad}/cloud.ply: file not found"
    )
    assert_nothing_written(out)


def test_the_good_files_do_evaluate(good, truth, tmp_path):
    # the oracle for the tests around: unbroken, the same folders give metrics
    out = tmp_path / "ev"
    r = cli("evaluate", "--estimate", good, "--truth", truth, "--out", out, "--no-figures")
    assert r.rc == 0, r.err
    assert (out / "metrics.json").exists()


@pytest.mark.parametrize(
    "how", ["truncated points", "points without beam", "truth tum with 9 columns", "missing dataset.json"]
)
def test_evaluate_names_the_broken_truth_file(good, truth, tmp_path, how):
    import shutil

    from slam.io.ply import read_ply, write_ply

    bad = tmp_path / "ds"
    shutil.copytree(truth, bad)
    pts, tum = bad / "truth" / "points.ply", bad / "truth" / "trajectory.tum"
    if how == "truncated points":
        data = pts.read_bytes()
        pts.write_bytes(data[: len(data) // 2])
        msg = f"{pts}: truncated PLY:"
    elif how == "points without beam":
        cols = read_ply(pts)
        write_ply(pts, {k: v for k, v in cols.items() if k != "beam"})
        msg = f"{pts}: PLY vertex element has no property 'beam'"
    elif how == "truth tum with 9 columns":
        lines = tum.read_text().splitlines()
        lines[3] += " 1.0"
        tum.write_text("\n".join(lines) + "\n")
        msg = f"{tum}:4: expected 8 columns 't tx ty tz qx qy qz qw', found 9"
    else:
        (bad / "dataset.json").unlink()
        msg = f"--truth {bad}: dataset.json is missing (is this a folder written by `ctbench simulate`?)"
    out = tmp_path / "ev"
    one_line_error(cli("evaluate", "--estimate", good, "--truth", bad, "--out", out, "--no-figures"), msg)
    assert_nothing_written(out)


def test_a_cloud_point_of_a_profile_the_trajectory_does_not_have(good, tmp_path):
    import shutil

    from slam.io.ply import read_ply, write_ply

    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    cols = read_ply(bad / "cloud.ply")
    cols["profile"] = cols["profile"].copy()
    k = int(np.nonzero(cols["profile"] == 7)[0][0])
    cols["profile"][k] = 999
    write_ply(bad / "cloud.ply", cols)
    out = tmp_path / "ev"
    one_line_error(
        cli("evaluate", "--estimate", bad, "--reference", good, "--out", out),
        f"{bad}: cloud.ply point {k} has profile id 999, which is not in trajectory.tum (60 profiles)",
    )
    assert_nothing_written(out)
