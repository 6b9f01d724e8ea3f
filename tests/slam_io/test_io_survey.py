"""Survey folders (trajectory.tum + cloud.ply + survey.json) and the 3DTK uos export."""

import json

import numpy as np
import pytest

from slam import se3
from slam.errors import InputError
from slam.io.survey_io import read_survey, write_survey
from slam.io.uos import C_RH_TO_LH, pose_from_uos, pose_to_uos, read_uos, write_uos
from slam.types import Survey

from _slam_io_data import survey


def _check_same(a: Survey, b: Survey):
    Pa, Pb = a.profiles, b.profiles
    assert np.array_equal(np.isnan(Pa.ranges_m), np.isnan(Pb.ranges_m))
    ok = ~np.isnan(Pa.ranges_m)
    assert np.abs(Pa.ranges_m[ok].astype(float) - Pb.ranges_m[ok]).max() < 1e-6
    assert np.array_equal(Pa.intensities[ok], Pb.intensities[ok])
    assert np.array_equal(Pa.stamps_s, Pb.stamps_s)
    assert np.array_equal(Pa.profile_id, Pb.profile_id)
    assert np.abs(Pa.angles_rad - Pb.angles_rad).max() < 1e-15
    assert Pa.beam_dt_s == Pb.beam_dt_s and a.per_beam_poses == b.per_beam_poses
    assert (Pa.range_min_m, Pa.range_max_m) == (Pb.range_min_m, Pb.range_max_m)


@pytest.mark.parametrize("per_beam", [False, True])
def test_round_trip(tmp_path, per_beam):
    s = survey(25, per_beam=per_beam)
    write_survey(tmp_path / "s", s, extra={"stage": "cloud"})
    back = read_survey(tmp_path / "s")
    _check_same(s, back)
    meta = json.loads((tmp_path / "s" / "survey.json").read_text())
    assert meta["extra"] == {"stage": "cloud"} and meta["profile_id_runs"] == [[0, 25]]
    assert meta["n_beams"] == 541 and "angles_rad" not in meta
    # the rebuilt survey gives the same cloud
    assert np.abs(back.points_world().xyz_m - s.points_world().xyz_m).max() < 1e-5


def test_round_trip_selected_ids_and_empty_profile(tmp_path):
    s = survey(30)
    P = s.profiles
    r = P.ranges_m.copy()
    r[4] = np.nan  # a profile without any valid point keeps its TUM line
    s = Survey(type(P)(P.stamps_s, r, P.intensities, P.angles_rad, P.beam_dt_s, P.profile_id), s.trajectory)
    idx = np.r_[2:9, 15:30]
    sub = Survey(s.profiles.select(idx), s.trajectory.select(idx))
    write_survey(tmp_path / "s", sub)
    back = read_survey(tmp_path / "s")
    _check_same(sub, back)
    assert json.loads((tmp_path / "s" / "survey.json").read_text())["profile_id_runs"] == [[2, 7], [15, 15]]
    assert np.all(np.isnan(back.profiles.ranges_m[2]))


def test_uneven_angles_are_stored(tmp_path):
    s = survey(5, B=20)
    P = s.profiles
    a = P.angles_rad.copy()
    a[3] += 0.01
    s2 = Survey(type(P)(P.stamps_s, P.ranges_m, P.intensities, a, P.beam_dt_s), s.trajectory)
    write_survey(tmp_path / "s", s2)
    assert np.array_equal(read_survey(tmp_path / "s").profiles.angles_rad, a)


def test_third_party_pair_without_survey_json(tmp_path):
    s = survey(12)
    write_survey(tmp_path / "s", s)
    (tmp_path / "s" / "survey.json").unlink()
    back = read_survey(tmp_path / "s")
    _check_same(s, back)  # our survey uses the LMS141 layout, so the defaults reproduce it


def test_disagreeing_trajectory_and_cloud(tmp_path):
    s = survey(10)
    write_survey(tmp_path / "s", s)
    tum = tmp_path / "s" / "trajectory.tum"
    lines = tum.read_text().splitlines(keepends=True)
    tum.write_text("".join(lines[:-1]))
    with pytest.raises(InputError, match=r"trajectory\.tum has 9 poses but survey\.json says 10 profiles"):
        read_survey(tmp_path / "s")
    mp = tmp_path / "s" / "survey.json"
    m = json.loads(mp.read_text())
    m["n_profiles"], m["profile_id_runs"] = 9, [[0, 9]]
    mp.write_text(json.dumps(m))
    with pytest.raises(
        InputError, match=r"cloud\.ply point \d+ has profile id 9, which is not in trajectory\.tum \(9 profiles\)"
    ):
        read_survey(tmp_path / "s")
    mp.unlink()
    with pytest.raises(
        InputError,
        match=r"trajectory\.tum has 9 poses but cloud\.ply has 10 profile ids \(range 0\.\.9\); cannot match them without survey\.json",
    ):
        read_survey(tmp_path / "s")
    with pytest.raises(InputError, match=r"not a folder"):
        read_survey(tmp_path / "nope")


def test_bad_survey_json(tmp_path):
    write_survey(tmp_path / "s", survey(4))
    mp = tmp_path / "s" / "survey.json"
    m = json.loads(mp.read_text())
    m["beam_dt_s"] = "fast"
    mp.write_text(json.dumps(m))
    with pytest.raises(InputError, match=r"survey\.json: 'beam_dt_s' must be a finite number"):
        read_survey(tmp_path / "s")
    mp.write_text("{}")
    with pytest.raises(InputError, match=r"not a ctbench survey\.json"):
        read_survey(tmp_path / "s")


# ---------------------------------------------------------------------------------------------
# 3DTK


def _euler_to_matrix4_3dtk(t, theta):
    """3DTK's EulerToMatrix4 (slam6d/globals.icc), column-major, transcribed independently."""
    sx, cx = np.sin(theta[0]), np.cos(theta[0])
    sy, cy = np.sin(theta[1]), np.cos(theta[1])
    sz, cz = np.sin(theta[2]), np.cos(theta[2])
    a = np.zeros(16)
    a[0], a[1], a[2] = cy * cz, sx * sy * cz + cx * sz, -cx * sy * cz + sx * sz
    a[4], a[5], a[6] = -cy * sz, -sx * sy * sz + cx * cz, cx * sy * sz + sx * cz
    a[8], a[9], a[10] = sy, -sx * cy, cx * cy
    a[12], a[13], a[14], a[15] = t[0], t[1], t[2], 1.0
    return a.reshape(4, 4).T  # column-major storage -> row-major matrix


@pytest.mark.parametrize("per_beam", [False, True])
def test_uos_export_converts_back(tmp_path, per_beam):
    s = survey(15, per_beam=per_beam)
    n = write_uos(tmp_path / "u", s)
    assert n == 15 and (tmp_path / "u" / "scan000.3d").exists() and (tmp_path / "u" / "scan014.pose").exists()
    scans = read_uos(tmp_path / "u")
    world = np.concatenate([se3.transform_points(T, p) for T, p in scans])
    ref = s.points_world().xyz_m
    assert world.shape == ref.shape and np.abs(world - ref).max() < 1e-6
    assert np.abs(np.stack([T for T, _ in scans]) - s.trajectory.T_world_sensor).max() < 1e-9


def test_uos_matches_3dtk_convention(tmp_path):
    s = survey(6)
    write_uos(tmp_path / "u", s)
    ref = s.points_world()
    for k in range(6):
        v = np.array((tmp_path / "u" / f"scan{k:03d}.pose").read_text().split(), float)
        M = _euler_to_matrix4_3dtk(v[:3], np.radians(v[3:]))
        txt = (tmp_path / "u" / f"scan{k:03d}.3d").read_text().split()
        pl = np.array(txt, float).reshape(-1, 3)
        glob = pl @ M[:3, :3].T + M[:3, 3]  # what 3DTK computes, in its left-handed cm frame
        mine = ref.xyz_m[ref.profile == k]
        # DESIGN: x = -100 y, y = 100 z, z = 100 x
        expect = np.column_stack([-100 * mine[:, 1], 100 * mine[:, 2], 100 * mine[:, 0]])
        assert np.abs(glob - expect).max() < 1e-4  # cm, i.e. 1e-6 m


def test_uos_pose_conversion_examples():
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert np.allclose(pose_to_uos(T)[0], [-200, 300, 100, 0, 0, 0])
    # a yaw (about right-handed +z = up) is a rotation about 3DTK's y (up) axis
    T[:3, :3] = se3.rot_z(np.radians(30))
    v = pose_to_uos(T)[0]
    R_L = C_RH_TO_LH @ T[:3, :3] @ C_RH_TO_LH.T
    assert np.allclose(R_L, se3.rot_y(np.radians(-30)))
    assert np.allclose(v[3:], [0, -30, 0])
    assert np.allclose(pose_from_uos(v)[0], T)


def test_uos_reflectance_and_errors(tmp_path):
    s = survey(3)
    write_uos(tmp_path / "u", s, reflectance=True)
    cols = (tmp_path / "u" / "scan001.3d").read_text().splitlines()[0].split()
    assert len(cols) == 4
    (tmp_path / "u" / "scan002.pose").write_text("1 2 3\n")
    with pytest.raises(InputError, match=r"scan002\.pose: expected 6 numbers"):
        read_uos(tmp_path / "u")
    with pytest.raises(InputError, match=r"no scanNNN\.3d files"):
        read_uos(tmp_path)


def test_point_twice_and_unsorted_cloud(tmp_path):
    from slam.io.ply import read_cloud, write_cloud
    from slam.types import PointCloud

    s = survey(6)
    write_survey(tmp_path / "s", s)
    c = read_cloud(tmp_path / "s" / "cloud.ply")
    perm = np.random.default_rng(0).permutation(len(c))
    shuffled = PointCloud(c.xyz_m[perm], c.intensity[perm], c.profile[perm], c.beam[perm], c.stamp_s[perm])
    write_cloud(tmp_path / "s" / "cloud.ply", shuffled)
    _check_same(s, read_survey(tmp_path / "s"))  # point order does not matter
    k = np.r_[np.arange(len(c)), 7]
    write_cloud(
        tmp_path / "s" / "cloud.ply", PointCloud(c.xyz_m[k], c.intensity[k], c.profile[k], c.beam[k], c.stamp_s[k])
    )
    with pytest.raises(InputError, match=rf"cloud\.ply holds profile {c.profile[7]} beam {c.beam[7]} more than once"):
        read_survey(tmp_path / "s")


def test_frozen_fields_are_shared_only_when_nobody_can_write(tmp_path):
    from dataclasses import replace

    from slam.io.ply import read_cloud, write_cloud
    from slam.types import PointCloud

    s = survey(5, per_beam=True)
    pc = s.points_world()
    # writable inputs are copied: the caller's later edits do not reach the cloud
    xyz = pc.xyz_m.copy()
    own = PointCloud(xyz, pc.intensity.copy(), pc.profile.copy(), pc.beam.copy(), pc.stamp_s.copy())
    xyz[0] = 99.0
    assert own.xyz_m[0, 0] != 99.0 and not own.xyz_m.flags.writeable
    # a frozen field passes to a new object as it is (replace does not copy millions of points)
    moved = replace(own, stamp_s=own.stamp_s + 1.0)
    assert moved.xyz_m is own.xyz_m and moved.stamp_s is not own.stamp_s
    # a read-only view of a writable array is copied
    base = pc.xyz_m.copy()
    view = base[:]
    view.setflags(write=False)
    viewed = replace(own, xyz_m=view)
    base[0] = -5.0
    assert viewed.xyz_m[0, 0] != -5.0
    # the cloud read from a file is read-only and equal to what was written
    write_cloud(tmp_path / "c.ply", own)
    back = read_cloud(tmp_path / "c.ply")
    for a, b in zip(
        (back.xyz_m, back.intensity, back.profile, back.beam, back.stamp_s),
        (own.xyz_m, own.intensity, own.profile, own.beam, own.stamp_s),
    ):
        assert not a.flags.writeable and a.dtype == b.dtype and np.array_equal(a, b)
