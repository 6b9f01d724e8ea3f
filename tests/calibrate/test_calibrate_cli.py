"""``ctbench calibrate`` end to end, the round trip through ``ctbench cloud --calibration``,
``ctbench run --calibrate``, and bad inputs."""

import json

import numpy as np

from eval.cli import main
from slam.io.calib import read_calibration_file
from slam.io.ply import read_cloud, read_truth_points

from _calib_data import truth


def _point_errors(cloud_dir, ds):
    """Distances (P,) of a cloud's points to the truth point of the same (profile, beam)."""
    c = read_cloud(cloud_dir / "cloud.ply")
    xyz_t, prof_t, beam_t = read_truth_points(ds / "truth" / "points.ply")
    kt = prof_t.astype(np.int64) * 100000 + beam_t
    kc = c.profile.astype(np.int64) * 100000 + c.beam
    order = np.argsort(kt)
    pos = np.clip(np.searchsorted(kt[order], kc), 0, len(kt) - 1)
    ok = kt[order][pos] == kc
    return np.linalg.norm(c.xyz_m[ok] - xyz_t[order][pos[ok]], axis=1)


def test_outputs_and_the_calibration_file(circle, calibrated):
    ds, out = circle[0], calibrated
    for f in ("calibration.yaml", "calibration.json", "report.md", "residuals.png", "config.json"):
        assert (out / f).is_file(), f
    cal = read_calibration_file(out / "calibration.yaml")
    t = truth(ds)
    assert cal.robot == "kr16"
    assert abs(cal.time_offset_s - t["time_s"]) < 1e-3 and abs(cal.range_offset_m - t["range_m"]) < 2e-3
    assert (
        set(cal.sigma)
        == set(cal.determined)
        == {"x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "time_offset_s", "range_offset_m"}
    )
    assert all(cal.determined.values()) and all(v > 0 for v in cal.sigma.values())
    whole = json.loads((out / "calibration.json").read_text())
    assert (
        whole["converged"]
        and whole["map_quality_after"]["mean_map_entropy"] < whole["map_quality_before"]["mean_map_entropy"]
    )
    report = (out / "report.md").read_text()
    assert "mean map entropy" in report and "![residuals](residuals.png)" in report and "| roll | deg |" in report


def test_cloud_with_the_calibration_applies_mount_time_and_range(circle, calibrated, tmp_path):
    ds, out, base = circle[0], calibrated, tmp_path
    cal = read_calibration_file(out / "calibration.yaml")
    assert main(["cloud", str(ds), "--out", str(base / "plain"), "--no-sync"]) == 0
    assert main(["cloud", str(ds), "--out", str(base / "cloud"), "--calibration", str(out / "calibration.yaml")]) == 0
    sync = json.loads((base / "cloud" / "sync.json").read_text())
    assert sync["method"] == "forced" and sync["rsi_delay_s"] == cal.time_offset_s
    cfg = json.loads((base / "cloud" / "config.json").read_text())
    assert cfg["assemble"]["range_offset_m"] == cal.range_offset_m and cfg["assemble"]["per_beam_poses"] is True
    assert np.allclose(cfg["T_flange_sensor"], cal.T_flange_sensor, rtol=0, atol=1e-15)
    before, after = _point_errors(base / "plain", ds), _point_errors(base / "cloud", ds)
    # what is left is the range noise (12 mm: median |N(0, 12 mm)| = 8.1 mm; the mean is dominated by
    # mixed pixels, metres off): the mount, 23 ms and the range bias are gone
    assert np.median(after) < 9.5e-3 and np.median(before) > 5 * np.median(after)


def test_bad_inputs_are_one_line_errors(circle, calibrated, tmp_path, capsys):
    ds, out = circle[0], calibrated
    cases = [
        (["calibrate", str(ds), "--out", str(out)], "exists; pass --force"),
        (
            ["calibrate", str(ds), "--out", str(tmp_path / "a"), "--estimate", "mount,clock"],
            "--estimate: estimate: unknown word 'clock'",
        ),
        (
            ["calibrate", str(ds), "--out", str(tmp_path / "b"), "--param", "neighbours=3"],
            "--param neighbours: unknown calibration parameter",
        ),
        (
            ["calibrate", str(ds), "--out", str(tmp_path / "c"), "--param", "plane_neighbours=2"],
            "--param plane_neighbours",
        ),
        (["calibrate", str(tmp_path / "none"), "--out", str(tmp_path / "d")], "none"),
        (
            ["calibrate", str(ds), "--out", str(tmp_path / "e"), "--calibration", str(tmp_path / "nope.yaml")],
            "calibration file not found",
        ),
    ]
    for argv, msg in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, (argv, err)
    for k in "abcde":
        assert not (tmp_path / k).exists()  # nothing half written


def test_run_with_calibrate_builds_the_cloud_again(tmp_path):
    from eval.run import run_pipeline
    from eval.runspec import RunSpec

    spec = RunSpec(
        program="multiline",
        time_scale=0.1,
        seed=5,
        sync="none",
        rsi_delay_ms=31.0,
        calib_dyaw_deg=2.0,
        params={"standstill_s": 0.3},
        calibrate=True,
        correct=False,
        rrd=False,
        evaluation="metrics",
    )
    res = run_pipeline(spec, tmp_path / "run")
    assert res.stages_run == ("dataset", "cloud", "calibration", "calibrated", "eval")
    cal = read_calibration_file(tmp_path / "run" / "calibration" / "calibration.yaml")
    assert abs(cal.time_offset_s - 0.031) < 1e-3
    # the calibrated cloud is the one evaluated: its error is the range noise's
    assert res.metrics_input["cloud.c2c_mean_m"] < 0.013
    again = run_pipeline(spec, tmp_path / "run")
    assert again.stages_run == ()
