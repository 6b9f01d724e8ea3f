"""``ctbench evaluate`` end to end on synthetic folders written with the project's writers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval import evaluation as E
from eval.cli import main
from slam.errors import InputError
from slam.io.outdir import write_json
from slam.io.ply import write_truth_points
from slam.io.survey_io import write_survey
from slam.io.tum import write_tum

import _eval_synth as S


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    truth = S.truth_survey(n_profiles=80, n_beams=61)
    ds = root / "dataset"
    (ds / "truth").mkdir(parents=True)
    write_tum(ds / "truth" / "trajectory.tum", truth.trajectory)
    pc = truth.points_world()
    write_truth_points(ds / "truth" / "points.ply", pc.xyz_m, pc.profile, pc.beam)
    S.room_mesh().export(ds / "room.stl")
    write_json(
        ds / "dataset.json",
        {"robot": "kr16", "program": "synthetic", "seed": 0, "config": {"scene": "room.stl", "seed": 0}, "truth": {}},
    )
    write_survey(root / "corrected", S.partly_corrected(truth, 0.05))
    write_survey(root / "distorted", S.distorted(truth, 0.5))
    write_survey(root / "reference", truth)
    return root


def test_evaluate_command_with_truth_and_rrd(folders, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(
        [
            "evaluate",
            "--estimate",
            str(folders / "corrected"),
            "--truth",
            str(folders / "dataset"),
            "--input",
            str(folders / "distorted"),
            "--reference",
            str(folders / "reference"),
            "--out",
            str(out),
            "--rrd",
            str(out / "recording.rrd"),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "trajectory: max 0.0500 m" in printed and "recording.rrd" in printed
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["trajectory.position_error_max_m"] == pytest.approx(0.05, abs=1e-6)
    assert doc["trajectory.position_error_mean_m"] == pytest.approx(0.025, abs=1e-6)
    assert doc["trajectory.orientation_error_max_deg"] == pytest.approx(0.0, abs=1e-6)
    assert doc["input.trajectory.position_error_max_m"] == pytest.approx(0.5, abs=1e-6)
    # a y-drift moves every point by at most its shift; the truth point error is exactly the shift
    assert 0 < doc["cloud.c2c_max_m"] <= 0.05 + 1e-6 and doc["cloud.c2c_p95_m"] <= doc["cloud.c2c_max_m"]
    assert doc["cloud.c2c_mean_m"] > 0
    assert doc["truth.point_error_max_m"] == pytest.approx(0.05, abs=1e-5)
    assert doc["truth.point_error_mean_m"] == pytest.approx(0.025, abs=2e-3)
    assert doc["truth.surface_distance_max_m"] <= 0.05 + 1e-5
    assert doc["reference.trajectory.position_error_max_m"] == pytest.approx(0.05, abs=1e-6)
    assert doc["evaluation.primary"] == "truth" and "map.mean_map_entropy" in doc
    assert set(doc["wall_time_s"]) >= {"read", "trajectory", "c2c", "figures", "rrd"}
    for f in (
        "report.md",
        "cloud_input.png",
        "cloud_corrected.png",
        "cloud_error.png",
        "trajectory_error.png",
        "recording.rrd",
    ):
        assert (out / f).is_file(), f
    assert not list(tmp_path.glob(".tmp-*"))
    # the deterministic part of metrics.json does not change between runs
    out2 = tmp_path / "eval2"
    assert (
        main(
            [
                "evaluate",
                "--estimate",
                str(folders / "corrected"),
                "--truth",
                str(folders / "dataset"),
                "--input",
                str(folders / "distorted"),
                "--reference",
                str(folders / "reference"),
                "--out",
                str(out2),
                "--no-figures",
            ]
        )
        == 0
    )
    doc2 = json.loads((out2 / "metrics.json").read_text())
    strip = lambda d: {k: v for k, v in d.items() if k not in ("wall_time_s", "evaluation.options")}
    assert strip(doc2) == strip(doc)
    assert not (out2 / "report.md").exists()


def test_evaluate_reference_only_and_errors(folders, tmp_path, capsys):
    out = tmp_path / "e"
    assert (
        main(
            [
                "evaluate",
                "--estimate",
                str(folders / "distorted"),
                "--reference",
                str(folders / "reference"),
                "--out",
                str(out),
                "--c2c-model",
                "plane",
            ]
        )
        == 0
    )
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["evaluation.primary"] == "reference" and "truth.point_error_mean_m" not in doc
    assert doc["trajectory.position_error_max_m"] == pytest.approx(0.5, abs=1e-6)
    assert doc["cloud.c2c_local_model"] == "plane"
    capsys.readouterr()
    # neither reference nor truth: one clear line, exit 2
    assert main(["evaluate", "--estimate", str(folders / "distorted"), "--out", str(tmp_path / "x")]) == 2
    assert "--reference" in capsys.readouterr().err
    # existing output without --force
    assert (
        main(
            [
                "evaluate",
                "--estimate",
                str(folders / "distorted"),
                "--reference",
                str(folders / "reference"),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "--force" in capsys.readouterr().err
    with pytest.raises(InputError, match="--truth"):
        E.load_truth(tmp_path)


def test_flagged_mixed_pixels_stay_out_of_the_headline_point_error_and_the_shares_are_reported(tmp_path):
    from slam.io.ply import write_ply

    truth_s = S.truth_survey(n_profiles=40, n_beams=31)
    pc = truth_s.points_world()
    ds = tmp_path / "ds"
    (ds / "truth").mkdir(parents=True)
    write_tum(ds / "truth" / "trajectory.tum", truth_s.trajectory)
    mixed = np.zeros(len(pc), bool)
    mixed[::10] = True
    write_ply(
        ds / "truth" / "points.ply",
        {
            "x": pc.xyz_m[:, 0],
            "y": pc.xyz_m[:, 1],
            "z": pc.xyz_m[:, 2],
            "profile": pc.profile,
            "beam": pc.beam,
            "mixed": mixed.astype(np.uint8),
        },
    )
    write_json(
        ds / "dataset.json",
        {
            "robot": "kr16",
            "seed": 0,
            "config": {"scene": "none.stl"},
            "truth": {},
            "counts": {"beams_hit": 1000, "beams_dropped": 25},
        },
    )
    truth, notes = E.load_truth(ds, with_scene=False)
    assert np.array_equal(truth.mixed, mixed) and truth.dropout_share == pytest.approx(0.025)
    # the estimate: every point 1 cm off its truth point, the flagged ones 2 m off
    off = np.where(mixed, 2.0, 0.01)
    est_pc = type(pc)(pc.xyz_m + off[:, None] * [0.0, 0.0, 1.0], pc.intensity, pc.profile, pc.beam, pc.stamp_s)
    est = E.SurveyCloud(truth_s.trajectory, truth_s.profiles.profile_id, est_pc)
    ev = E.evaluate(est, truth=truth, options=E.EvaluateOptions(map_quality=False, truth_surface=False))
    m = ev.metrics
    assert m["truth.point_error_mean_m"] == pytest.approx(0.01) and m["truth.point_error_max_m"] == pytest.approx(0.01)
    assert m["truth.point_error_all_max_m"] == pytest.approx(2.0)
    assert m["truth.mixed_pixel_share"] == pytest.approx(mixed.mean()) and m["truth.dropout_share"] == pytest.approx(
        0.025
    )
