"""slam.sync on synthetic streams built here (analytic room, toy arm): known offsets, rates, errors."""

import json

import numpy as np
import pytest
from sync_synth import EPOCH, Motion, make_joints, make_profiles, toy_fk

from slam.errors import SyncError
from slam.sync import SyncOptions, detect_arm_activity, detect_laser_activity, laser_change, synchronise

MOTION = Motion()


@pytest.fixture(scope="module")
def clean_profiles():
    return make_profiles(MOTION)[0]


@pytest.mark.parametrize("delay_ms", [0.0, 12.0, 17.3, 36.0, 100.0])
def test_offset_within_1ms(clean_profiles, delay_ms):
    js = make_joints(MOTION, delay_s=delay_ms / 1e3)
    r = synchronise(clean_profiles, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad)
    assert r.method == "fit"
    assert abs(r.rsi_delay_s - delay_ms / 1e3) < 1e-3
    assert 0 < r.uncertainty_s < 2e-3


@pytest.mark.parametrize(
    "kw",
    [dict(period_s=0.004), dict(period_s=0.02), dict(quantum_rad=1.7e-5, jitter_s=5e-4), dict(noise_rad=2e-6)],
    ids=["4ms", "50Hz", "quantised+jitter", "joint-noise"],
)
def test_offset_any_rate_and_quantisation(clean_profiles, kw):
    js = make_joints(MOTION, delay_s=0.0173, **kw)
    r = synchronise(clean_profiles, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad)
    assert abs(r.rsi_delay_s - 0.0173) < 1e-3


def test_offset_from_poses_equals_joints(clean_profiles):
    js = make_joints(MOTION, delay_s=0.0362)
    T = toy_fk(js.q_rad)
    a = synchronise(clean_profiles, js.stamps_s, T, q_rad=js.q_rad)
    b = synchronise(clean_profiles, js.stamps_s, T)  # standstills found on the poses
    assert abs(b.rsi_delay_s - 0.0362) < 1e-3
    assert abs(a.rsi_delay_s - b.rsi_delay_s) < 2e-4


def test_laser_clock_offset_is_absorbed():
    # a laser stamped 7 ms late looks like an arm 7 ms less delayed: rsi - laser stamps per instant
    prof, _ = make_profiles(MOTION, laser_offset_s=0.007)
    js = make_joints(MOTION, delay_s=0.020)
    r = synchronise(prof, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad)
    assert abs(r.rsi_delay_s - 0.013) < 1e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_offset_with_range_noise_and_dropouts(seed):
    prof, _ = make_profiles(MOTION, noise_m=0.012, dropout=0.02, seed=seed + 10, phase_s=0.001 + 0.0023 * seed)
    js = make_joints(MOTION, delay_s=0.0173)
    r = synchronise(prof, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad)
    err = abs(r.rsi_delay_s - 0.0173)
    # 12 mm noise on a fast onset: a few ms, and the reported uncertainty covers it
    assert err < 5e-3
    assert err < 3 * r.uncertainty_s + 5e-4


def test_standstill_intervals_and_moving_interval(clean_profiles):
    delay = 0.0173
    js = make_joints(MOTION, delay_s=delay)
    r = synchronise(clean_profiles, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad)
    t0, t1 = MOTION.moving_interval()
    # arm stream: the standstills end / start within one 12 ms sample of the true motion (arm clock)
    assert abs(r.arm.standstill_start_s[1] - (EPOCH + t0 + delay)) <= 0.0121
    assert abs(r.arm.standstill_end_s[0] - (EPOCH + t1 + delay)) <= 0.0121
    assert r.arm.standstill_start_s[0] == pytest.approx(js.stamps_s[0])
    # laser stream: its standstills contain no motion
    assert r.laser.standstill_start_s[1] <= EPOCH + t0 + 0.021
    assert r.laser.standstill_end_s[0] >= EPOCH + t1 - 0.021 - 0.015
    # moving interval on the laser clock
    assert r.moving_interval_s[0] == pytest.approx(EPOCH + t0, abs=0.013)
    assert r.moving_interval_s[1] == pytest.approx(EPOCH + t1, abs=0.013)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["rsi_delay_ms"] == pytest.approx(r.rsi_delay_s * 1e3)
    assert len(d["standstills_arm_s"]) == 2 and len(d["standstills_laser_s"]) == 2
    assert {"fit_start_s", "fit_end_s", "coarse_s"} <= set(d["estimates"])


def test_onset_method_is_sub_sample_but_coarser(clean_profiles):
    js = make_joints(MOTION, delay_s=0.0173)
    r = synchronise(clean_profiles, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad, options=SyncOptions(method="onset"))
    assert r.method == "onset"
    assert abs(r.rsi_delay_s - 0.0173) < 0.03
    assert abs(r.rsi_delay_s - 0.0173) < 3 * r.uncertainty_s


def test_no_standstill_is_a_clear_error(clean_profiles):
    # the arm moves at constant speed for the whole recording
    t = np.arange(0.0, MOTION.total_s, 0.012)
    q = np.asarray(MOTION.q0)[None, :] + (t / t[-1])[:, None] * np.asarray(MOTION.dq)[None, :]
    with pytest.raises(SyncError, match="no standstill") as e:
        synchronise(clean_profiles, EPOCH + t, toy_fk(q), q_rad=q)
    assert "--offset-ms" in str(e.value) and "--no-sync" in str(e.value)


def test_one_standstill_only_is_a_clear_error():
    m = Motion(standstill_s=1.0, duration_s=3.5)  # the recording ends while still moving
    t = np.arange(0.0, 3.0, 0.012)
    q = m.q(t)
    with pytest.raises(SyncError, match="only one standstill"):
        detect_arm_activity(EPOCH + t, q_rad=q)


def test_laser_without_standstill_is_a_clear_error():
    # a laser whose scene changes all the time (every profile different), an arm with standstills
    prof, _ = make_profiles(MOTION)
    rng = np.random.default_rng(3)
    wobble = prof.ranges_m + rng.uniform(0.0, 0.5, prof.ranges_m.shape).astype(np.float32)
    from dataclasses import replace

    noisy = replace(prof, ranges_m=wobble)
    js = make_joints(MOTION)
    with pytest.raises(SyncError):
        synchronise(noisy, js.stamps_s, toy_fk(js.q_rad), q_rad=js.q_rad)


def test_laser_change_skips_invalid_beams(clean_profiles):
    from dataclasses import replace

    r = clean_profiles.ranges_m.copy()
    r[:, ::3] = np.nan  # a third of the beams never return
    r[5, :] = np.nan  # one profile without any return
    p = replace(clean_profiles, ranges_m=r)
    m = laser_change(p, 1)
    assert np.isnan(m[4]) and np.isnan(m[5])  # pairs touching profile 5
    finite = np.isfinite(m)
    assert finite.sum() == len(m) - 2
    act = detect_laser_activity(p, lag=3)
    assert act.standstill_start_s[1] < EPOCH + MOTION.standstill_s + 0.05
