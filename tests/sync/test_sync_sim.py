"""Bag -> cloud on short simulated programs (issue 3 accuracy): sync, assembly, `ctbench cloud`.

Three noise-free datasets at --time-scale 0.1 (Circle, Multiline, X) are simulated once. RSI delays
are then applied to the recorded joint stamps, which is exactly what the simulator does
(``RSI stamp = true sample time + rsi_delay``, sim/clocks.py); one dataset is simulated with
``--rsi-delay-ms 17.3`` through the CLI to check that equivalence and the command end to end.
"""

import json

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from eval.cli import main
from slam import se3
from slam.assemble import AssembleOptions, assemble
from slam.io.bag import read_recording
from slam.io.ply import read_cloud, read_truth_points
from slam.io.tum import read_tum

from _sync_common import delayed, simulate_short

PROGRAMS = ("circle", "multiline", "x")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    out = {}
    for prog, d in simulate_short(tmp_path_factory.mktemp("sync_sim"), PROGRAMS, seed=3, noise="none").items():
        out[prog] = (
            d,
            read_recording(d),
            read_truth_points(d / "truth" / "points.ply"),
            read_tum(d / "truth" / "trajectory.tum"),
        )
    return out


def _match(survey_or_cloud, truth):
    """Distances (P,) of the cloud's points to the truth point of the same (profile, beam)."""
    xyz_t, prof_t, beam_t = truth
    c = survey_or_cloud.points_world() if hasattr(survey_or_cloud, "points_world") else survey_or_cloud
    kt = prof_t.astype(np.int64) * 100000 + beam_t
    kc = c.profile.astype(np.int64) * 100000 + c.beam
    order = np.argsort(kt)
    pos = np.clip(np.searchsorted(kt[order], kc), 0, len(kt) - 1)
    ok = kt[order][pos] == kc
    assert ok.mean() > 0.999  # every valid beam has its truth point (noise-free: same validity)
    return np.linalg.norm(c.xyz_m[ok] - xyz_t[order][pos[ok]], axis=1)


def _points_at(survey, poses_at):
    """World points of every valid beam with the pose ``poses_at(t)`` (M, 4, 4) at its own time t
    (clamped to the last profile)."""
    from slam.types import PointCloud

    P, tr = survey.profiles, survey.trajectory
    n, b = np.nonzero(np.isfinite(P.ranges_m))
    t = P.stamps_s[n] + b * P.beam_dt_s
    r = P.ranges_m[n, b].astype(float)
    loc = np.stack([r * np.cos(P.angles_rad[b]), r * np.sin(P.angles_rad[b]), np.zeros_like(r)], axis=1)
    T = poses_at(np.minimum(t, tr.stamps_s[-1]))
    return PointCloud(se3.transform_points(T, loc), P.intensities[n, b], P.profile_id[n], b, t)


def _cubic_points(survey):
    """World points with per-beam poses from a C2 spline through the survey's per-profile poses."""
    tr = survey.trajectory
    t0 = tr.stamps_s[0]
    rs = RotationSpline(tr.stamps_s - t0, Rotation.from_matrix(tr.T_world_sensor[:, :3, :3]))
    ps = CubicSpline(tr.stamps_s - t0, tr.positions_m, axis=0)
    return _points_at(survey, lambda t: se3.make_T(rs(t - t0).as_matrix(), ps(t - t0)))


@pytest.mark.parametrize("prog", PROGRAMS)
def test_no_sync_per_beam_matches_truth(datasets, prog):
    d, rec, truth, traj = datasets[prog]
    res = assemble(rec, AssembleOptions(no_sync=True, per_beam_poses=True))
    sv = res.survey
    # trajectory: the sensor pose at every kept /scan stamp, within 0.1 mm / 0.005 deg of the truth
    idx = sv.profiles.profile_id
    np.testing.assert_allclose(traj.stamps_s[idx], sv.trajectory.stamps_s, rtol=0, atol=1e-6)
    dp = np.linalg.norm(traj.positions_m[idx] - sv.trajectory.positions_m, axis=1)
    assert dp.max() < 1e-4
    ang = se3.rotation_angle(
        np.einsum("nji,njk->nik", traj.T_world_sensor[idx, :3, :3], sv.trajectory.T_world_sensor[:, :3, :3])
    )
    assert np.degrees(ang.max()) < 5e-3
    # only the motion between the standstills is kept: the simulator's own count, within a profile
    ds = json.loads((d / "dataset.json").read_text())
    assert abs(len(sv) - ds["counts"]["profiles_moving"]) <= 2
    # the cloud: every beam at its own time (Survey.points_world's C2 spline through the profile
    # poses) is within 0.5 mm of the truth at the 99th percentile, as with an independent C2 spline
    # (scipy's RotationSpline + CubicSpline)
    d = _match(sv, truth)
    assert np.percentile(d, 99) < 5e-4 and np.mean(d) < 2e-4
    d_cubic = _match(_cubic_points(sv), truth)
    assert np.percentile(d_cubic, 99) < 5e-4
    assert abs(np.percentile(d, 99) - np.percentile(d_cubic, 99)) < 1e-4


def test_linear_interpolation_would_miss_the_half_millimetre_on_x(datasets):
    """Why the spline: SLERP + linear between profile poses 20 ms apart misses the wrist's
    acceleration ramps of the fast (time scale 0.1) X program by millimetres."""
    d, rec, truth, _ = datasets["x"]
    sv = assemble(rec, AssembleOptions(no_sync=True, per_beam_poses=True)).survey
    lin = _points_at(sv, lambda t: sv.trajectory.at(t, clamp=True))
    assert np.percentile(_match(lin, truth), 99) > 1e-3
    assert np.percentile(_match(sv, truth), 99) < 5e-4


@pytest.mark.parametrize("delay_ms", [0.0, 12.0, 17.3, 36.0, 100.0])
@pytest.mark.parametrize("prog", PROGRAMS)
def test_sync_estimates_the_rsi_delay(datasets, prog, delay_ms):
    _, rec, truth, _ = datasets[prog]
    res = assemble(delayed(rec, delay_ms / 1e3), AssembleOptions(per_beam_poses=True))
    assert res.sync.method == "fit"
    assert abs(res.sync.rsi_delay_s - delay_ms / 1e3) < 1e-3
    if delay_ms == 36.0:  # after sync the cloud is as good as with the true stamps
        assert np.mean(_match(res.survey, truth)) < 2e-3


def test_cli_cloud_end_to_end(tmp_path, capsys):
    ds = tmp_path / "ds"
    assert (
        main(
            [
                "simulate",
                "--program",
                "multiline",
                "--time-scale",
                "0.1",
                "--seed",
                "3",
                "--noise",
                "none",
                "--rsi-delay-ms",
                "17.3",
                "--out",
                str(ds),
            ]
        )
        == 0
    )
    truth_delay = json.loads((ds / "dataset.json").read_text())["truth"]["arm_behind_laser_s"]
    assert truth_delay == pytest.approx(0.0173)
    out = tmp_path / "cloud"
    assert main(["cloud", str(ds), "--out", str(out), "--per-beam-poses"]) == 0
    printed = capsys.readouterr().out
    assert "profiles kept" in printed and "ms" in printed
    sync = json.loads((out / "sync.json").read_text())
    assert abs(sync["rsi_delay_s"] - truth_delay) < 1e-3
    assert sync["method"] == "fit" and sync["uncertainty_s"] > 0
    assert len(sync["standstills_arm_s"]) == 2 and len(sync["standstills_laser_s"]) == 2
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["assemble"]["per_beam_poses"] is True and cfg["format"] == "ply"
    cloud = read_cloud(out / "cloud.ply")
    truth = read_truth_points(ds / "truth" / "points.ply")
    assert np.mean(_match(cloud, truth)) < 2e-3
    traj = read_tum(out / "trajectory.tum")
    assert len(traj) == len(np.unique(cloud.profile))
    # the output exists: no overwrite without --force (one-line error, exit code 2)
    assert main(["cloud", str(ds), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["cloud", str(ds), "--out", str(tmp_path / "x"), "--no-sync", "--offset-ms", "3"]) == 2
    assert not (tmp_path / "x").exists()
    # 3DTK export: converts back to the same points
    uos = tmp_path / "uos"
    assert main(["cloud", str(ds), "--out", str(uos), "--per-beam-poses", "--format", "uos"]) == 0
    from slam.io.uos import read_uos

    scans = read_uos(uos)
    assert len(scans) == len(traj)
    back = np.concatenate([se3.transform_points(T, p) for T, p in scans if len(p)])
    assert back.shape == cloud.xyz_m.shape
    assert np.max(np.linalg.norm(back - cloud.xyz_m, axis=1)) < 1e-6
    # a forced offset is used as given
    forced = tmp_path / "forced"
    assert main(["cloud", str(ds), "--out", str(forced), "--offset-ms", "17.3"]) == 0
    s2 = json.loads((forced / "sync.json").read_text())
    assert s2["method"] == "forced" and s2["rsi_delay_s"] == pytest.approx(0.0173)
