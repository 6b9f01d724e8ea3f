"""slam.assemble on synthetic recordings: pose streams (toy arm), KR16 joint streams, options, errors."""

from dataclasses import replace

import numpy as np
import pytest
from pydantic import ValidationError
from sync_synth import ANGLES, BEAM_DT, EPOCH, B, Motion, make_joints, make_profiles, smooth_u, toy_fk

from robots import load_arm
from slam import se3
from slam.assemble import AssembleOptions, assemble
from slam.errors import InputError, SyncError
from slam.types import JointStream, PoseStream, Profiles, Recording

MOTION = Motion()
T_FS = se3.make_T(se3.rot_x(0.3) @ se3.rot_z(-0.2), [0.09, 0.01, -0.02])  # a mount that is not identity


def _truth_points(motion: Motion, prof: Profiles, T_fs: np.ndarray) -> np.ndarray:
    """(N, B, 3) true world point of every beam: pose at the beam's own time (laser clock = true)."""
    t = (prof.stamps_s - EPOCH)[:, None] + np.arange(B)[None, :] * BEAM_DT
    T = toy_fk(motion.q(t.ravel())) @ T_fs
    p = prof.points_sensor().reshape(-1, 3)
    return se3.transform_points(T, p).reshape(len(prof), B, 3)


@pytest.fixture(scope="module")
def pose_recording():
    prof, _ = make_profiles(MOTION, T_FS)
    js = make_joints(MOTION, delay_s=0.0173)
    rec = Recording(
        profiles=prof, joints=None, poses=PoseStream(js.stamps_s, toy_fk(js.q_rad)), robot="toy", T_flange_sensor=T_FS
    )
    return rec, _truth_points(MOTION, prof, T_FS)


def _errors(survey, truth):
    c = survey.points_world()
    row = np.searchsorted(survey.profiles.profile_id, c.profile)
    ref = truth[survey.profiles.profile_id[row], c.beam]
    return np.linalg.norm(c.xyz_m - ref, axis=1), c


def test_pose_stream_synced_cloud_matches_truth(pose_recording):
    rec, truth = pose_recording
    res = assemble(rec, AssembleOptions(per_beam_poses=True))
    assert abs(res.sync.rsi_delay_s - 0.0173) < 1e-3
    d, c = _errors(res.survey, truth)
    # ids kept from the recording: only the moving interval, a contiguous run of message indices
    ids = res.survey.profiles.profile_id
    assert ids[0] > 0 and ids[-1] < len(rec.profiles) - 1 and np.all(np.diff(ids) == 1)
    t0, t1 = MOTION.moving_interval()
    st = res.survey.profiles.stamps_s - EPOCH
    assert st[0] >= t0 - 0.013 and st[-1] + (B - 1) * BEAM_DT <= t1 + 0.013
    # the toy motion is fast (the spot moves ~4 mm per ms): a sub-ms sync error is a mm in the cloud
    assert np.mean(d) < 3e-3
    d_true, _ = _errors(assemble(rec, AssembleOptions(per_beam_poses=True, offset_s=0.0173)).survey, truth)
    assert np.median(d_true) < 1e-4 and np.mean(d_true) < 3e-4  # exact offset: interpolation error only
    # the trajectory is the sensor pose at every first beam
    T_true = toy_fk(MOTION.q(st)) @ T_FS
    assert np.max(np.linalg.norm(res.survey.trajectory.positions_m - T_true[:, :3, 3], axis=1)) < 2e-4
    assert res.meta["counts"]["profiles_kept"] == len(res.survey)
    assert res.meta["interpolation"].startswith("pose")


def test_per_beam_poses_beat_one_pose_per_profile(pose_recording):
    rec, truth = pose_recording
    opts = dict(offset_s=0.0173, keep_all=True)
    d_beam, _ = _errors(assemble(rec, AssembleOptions(per_beam_poses=True, **opts)).survey, truth)
    d_prof, _ = _errors(assemble(rec, AssembleOptions(per_beam_poses=False, **opts)).survey, truth)
    assert np.mean(d_beam) < 0.2 * np.mean(d_prof)


def test_wrong_offset_degrades_the_cloud(pose_recording):
    rec, truth = pose_recording
    good = np.mean(_errors(assemble(rec, AssembleOptions(per_beam_poses=True, offset_s=0.0173)).survey, truth)[0])
    bad = np.mean(_errors(assemble(rec, AssembleOptions(per_beam_poses=True, no_sync=True)).survey, truth)[0])
    assert bad > 10 * good


def test_keep_all_and_outside_arm_span(pose_recording):
    rec, _ = pose_recording
    # arm stream shorter than the laser stream: the uncovered profiles are dropped with a count
    keep = rec.poses.stamps_s < rec.poses.stamps_s[0] + 3.8
    short = replace(rec, poses=PoseStream(rec.poses.stamps_s[keep], rec.poses.T_base_flange[keep]))
    res = assemble(short, AssembleOptions(keep_all=True, offset_s=0.0173))
    n_out = res.meta["counts"]["profiles_outside_arm_stream"]
    assert n_out > 0 and len(res.survey) + n_out == len(rec.profiles) - int(
        np.sum(rec.profiles.stamps_s < rec.poses.stamps_s[0] - 0.0173)
    )
    assert any("outside the arm stream" in w for w in res.meta["warnings"])


def test_empty_interval_is_an_error(pose_recording):
    rec, _ = pose_recording
    with pytest.raises(InputError, match="empty interval"):
        assemble(rec, AssembleOptions(offset_s=100.0))


def test_options_are_validated():
    with pytest.raises(ValidationError):
        AssembleOptions(offset_s=0.01, no_sync=True)
    with pytest.raises(ValidationError):
        AssembleOptions(unknown=1)
    with pytest.raises(ValidationError):
        AssembleOptions(offset_s=float("nan"))


def test_sync_error_without_standstill_but_no_sync_keeps_all():
    # an arm that never stops: the sync fails clearly, --no-sync still builds the survey (all profiles)
    prof, _ = make_profiles(MOTION)
    t = np.arange(0.0, MOTION.total_s, 0.012)
    q = np.asarray(MOTION.q0)[None, :] + (t / t[-1])[:, None] * np.asarray(MOTION.dq)[None, :]
    rec = Recording(
        profiles=prof, joints=None, poses=PoseStream(EPOCH + t, toy_fk(q)), robot="toy", T_flange_sensor=np.eye(4)
    )
    with pytest.raises(SyncError, match="--no-sync"):
        assemble(rec)
    res = assemble(rec, AssembleOptions(no_sync=True))
    assert res.sync.method == "none" and len(res.survey) == len(prof)
    assert any("keeping every profile" in w for w in res.meta["warnings"])


# --- KR16 joint streams: direct kinematics of every sample, interpolation, joint names ---------


def _kr16_recording(names=None, period=0.012, delay=0.0):
    arm = load_arm("kr16")
    dq = np.radians([20.0, -10.0, 15.0, 60.0, 20.0, 200.0])

    def q_of(t):
        u = smooth_u(np.asarray(t, float), 1.0, 2.0, 0.4)
        return arm.home_q_rad[None, :] + u[:, None] * dq[None, :]

    t = np.arange(0.0, 4.0, period)
    js = JointStream(EPOCH + t + delay, q_of(t), names or arm.joint_names)
    n = 180
    ts = EPOCH + 0.0043 + np.arange(n) * 0.02
    prof = Profiles(
        stamps_s=ts,
        ranges_m=np.full((n, B), 2.0, np.float32),
        intensities=np.zeros((n, B), np.float32),
        angles_rad=ANGLES,
        beam_dt_s=BEAM_DT,
    )
    from robots.mount import default_T_flange_sensor

    T_fs = default_T_flange_sensor()
    return arm, q_of, Recording(profiles=prof, joints=js, poses=None, robot="kr16", T_flange_sensor=T_fs)


def test_kr16_joint_stream_poses_are_fk_of_interpolated_joints():
    arm, q_of, rec = _kr16_recording(delay=0.036)
    res = assemble(rec, AssembleOptions(offset_s=0.036, keep_all=True))
    ts = res.survey.trajectory.stamps_s
    T_true = arm.fk(q_of(ts - EPOCH)) @ rec.T_flange_sensor
    T = res.survey.trajectory.T_world_sensor
    assert np.max(np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1)) < 2e-6  # cubic spline in joint space
    ang = se3.rotation_angle(np.einsum("nji,njk->nik", T[:, :3, :3], T_true[:, :3, :3]))
    assert np.max(ang) < 1e-5
    res_p = assemble(rec, AssembleOptions(offset_s=0.036, keep_all=True, interpolation="pose"))
    dp = np.linalg.norm(res_p.survey.trajectory.positions_m - T_true[:, :3, 3], axis=1)
    assert 1e-7 < np.max(dp) < 1e-3  # SLERP of 12 ms poses: close, but not exact like the joints


def test_kr16_joint_names_are_mapped_or_rejected():
    arm, q_of, rec = _kr16_recording()
    perm = [2, 0, 1, 5, 3, 4]
    js = rec.joints
    shuffled = JointStream(js.stamps_s, js.q_rad[:, perm], tuple(arm.joint_names[i] for i in perm))
    a = assemble(rec, AssembleOptions(no_sync=True, keep_all=True)).survey.trajectory.T_world_sensor
    b = assemble(
        replace(rec, joints=shuffled), AssembleOptions(no_sync=True, keep_all=True)
    ).survey.trajectory.T_world_sensor
    np.testing.assert_allclose(a, b, atol=1e-12)
    wrong = JointStream(js.stamps_s, js.q_rad, tuple(f"elbow_{i}" for i in range(6)))
    with pytest.raises(InputError, match="do not match arm"):
        assemble(replace(rec, joints=wrong), AssembleOptions(no_sync=True))


def test_duplicate_arm_stamps_are_dropped_with_a_warning():
    arm, q_of, rec = _kr16_recording()
    js = rec.joints
    st = js.stamps_s.copy()
    st[50] = st[49]  # a repeated stamp
    res = assemble(
        replace(rec, joints=JointStream(st, js.q_rad, js.names)), AssembleOptions(no_sync=True, keep_all=True)
    )
    assert any("does not increase" in w for w in res.meta["warnings"])
