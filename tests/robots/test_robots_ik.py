"""IK: round trips on the paper's Circle, continuity, limits, speeds, unreachable poses."""

import numpy as np
import pytest

from robots import RobotError, load_arm
from robots.ik import check_joint_trajectory, ik_pose, pose_error, solve_path


def _rz(a):
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rx(a):
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def circle_path(M, radius=1.2, height=1.0, heading_deg=(-60, 60), roll_deg=(-240, 240), pitch_deg=0.0):
    """Circle-like path: horizontal arc around the base, roll axis radially outward (pitched
    by pitch_deg, negative = down), the wrist rolling from roll_deg[0] to roll_deg[1] and back
    (a 480 deg roll by default)."""
    u = np.linspace(0.0, 1.0, M)
    tri = 1.0 - np.abs(2.0 * u - 1.0)
    ph = np.radians(heading_deg[0] + (heading_deg[1] - heading_deg[0]) * u)
    rho = np.radians(roll_deg[0] + (roll_deg[1] - roll_deg[0]) * tri)
    T = np.zeros((M, 4, 4))
    T[:, 3, 3] = 1.0
    T[:, :3, :3] = _rz(ph) @ _ry(np.radians(-pitch_deg)) @ _rx(rho)  # x radial, rolled
    T[:, :3, 3] = np.stack([radius * np.cos(ph), radius * np.sin(ph), np.full(M, height)], -1)
    return T


@pytest.fixture(scope="module")
def kr16():
    return load_arm("kr16")


def _check_round_trip(arm, T, q):
    Tq = arm.fk(q)
    e = pose_error(T, Tq)
    assert np.linalg.norm(e[:, :3], axis=1).max() < 1e-4  # 0.1 mm
    assert np.linalg.norm(e[:, 3:], axis=1).max() < 1e-5
    # independent of pose_error: raw matrix entries
    np.testing.assert_allclose(Tq, T, atol=2e-5)


def test_circle_round_trip_continuous(kr16):
    M = 12000  # 48 s at 250 Hz
    stamps = np.arange(M) / 250.0
    T = circle_path(M)
    seed = kr16.home_q_rad.copy()
    seed[0] = np.radians(60.0)  # a1 turns about -z: heading -60 deg
    seed[5] = np.radians(240.0)  # a6 turns about -x: roll -240 deg
    q = solve_path(kr16, T, seed, stamps)
    assert q.shape == (M, 6)
    _check_round_trip(kr16, T, q)
    # continuity: no flip, no wrap; tiny steps everywhere
    step = np.abs(np.diff(q, axis=0)).max(axis=0)
    assert step.max() < np.radians(0.5)
    # wrist roll done by a6 over 480 deg, a5 keeps its sign (wrist not flipped)
    assert np.degrees(q[:, 5].max() - q[:, 5].min()) == pytest.approx(480.0, abs=0.5)
    assert np.all(np.abs(q[:, 5]) <= np.radians(350))
    assert np.all(q[:, 4] < -np.radians(5)) or np.all(q[:, 4] > np.radians(5))
    assert np.degrees(np.ptp(q[:, 3])) < 1.0  # a4 stays put
    # the first sample is the solution nearest the seed
    np.testing.assert_allclose(q[0, 5], seed[5], atol=np.radians(1))


def test_seed_at_home_selects_the_turn_of_a6(kr16):
    # From a6 = 0 the nearest solution for roll -240 deg is a6 = -120 deg, from which +480 deg
    # of roll cannot fit; the whole a6 trajectory is shifted by one turn (same poses).
    # (pitched down like home: from home the wrist stays on the a5 > 0 branch)
    T = circle_path(3000, pitch_deg=-30.0)
    q = solve_path(kr16, T, kr16.home_q_rad)
    assert np.all(q[:, 4] > 0)
    _check_round_trip(kr16, T, q)
    np.testing.assert_allclose(np.degrees([q[:, 5].min(), q[:, 5].max()]), (-240, 240), atol=0.5)


def test_roll_beyond_a6_range_is_reported(kr16):
    T = circle_path(3000, roll_deg=(-400, 400))
    seed = kr16.home_q_rad.copy()
    seed[0], seed[5] = np.radians(60.0), np.radians(400.0)
    with pytest.raises(
        RobotError,
        match=r"program unreachable: joint_a6 reaches -?4\d\d\.\d deg "
        r"at t=\d+\.\d+ s \(sample \d+\), limit ±350 deg",
    ):
        solve_path(kr16, T, seed, np.arange(3000) * 0.004)


def test_too_fast_program_is_reported(kr16):
    M = 2000
    T = circle_path(M)  # 960 deg of roll ...
    seed = kr16.home_q_rad.copy()
    seed[0], seed[5] = np.radians(60.0), np.radians(240.0)
    with pytest.raises(
        RobotError,
        match=r"program too fast: joint_a6 needs \d+\.\d deg/s at "
        r"t=.* \(sample \d+\), limit 615 deg/s",
    ):
        solve_path(kr16, T, seed, np.linspace(0.0, 1.0, M))  # ... in 1 s
    q = solve_path(kr16, T, seed, np.linspace(0.0, 4.0, M))  # 240 deg/s is fine
    assert q.shape == (M, 6)


def test_unreachable_pose_is_reported(kr16):
    T = circle_path(500, radius=3.0)
    with pytest.raises(
        RobotError,
        match=r"pose at sample 0 \(t=0\.000 s\) not reachable by arm "
        r"kr16: residual \d.* m",
    ):
        solve_path(kr16, T, kr16.home_q_rad, np.arange(500) * 0.004)
    # reachable start, then the arc leaves the workspace
    T = np.concatenate([circle_path(200, radius=1.2), circle_path(200, radius=2.5)])
    T[200:] = circle_path(200, radius=1.2)[-1]
    T[200:, 0, 3] = np.linspace(T[199, 0, 3], 2.5, 200)
    with pytest.raises(RobotError, match=r"pose at sample \d+ not reachable"):
        solve_path(kr16, T, np.radians([60, -90, 90, 0, -30, 240]))


def test_check_joint_trajectory_messages(kr16):
    M = 100
    stamps = 10.0 + np.arange(M) * 0.012
    q = np.tile(kr16.home_q_rad, (M, 1))
    assert check_joint_trajectory(kr16, stamps, q) == pytest.approx(np.zeros(6))
    q[40:, 1] = np.radians(36.0)  # a2 upper limit 35 deg; and a 36+90 deg jump -> speed
    with pytest.raises(
        RobotError,
        match=r"joint_a2 reaches 36\.0 deg at t=10\.480 s "
        r"\(sample 40\), limit -155\.\.35 deg",
    ):
        check_joint_trajectory(kr16, stamps, q)
    q = np.tile(kr16.home_q_rad, (M, 1))
    q[70:, 0] = np.radians(2.0)  # 2 deg in 12 ms = 167 deg/s > 156
    with pytest.raises(
        RobotError,
        match=r"joint_a1 needs 166\.7 deg/s at t=10\.840 s "
        r"\(sample 70\), limit 156 deg/s",
    ):
        check_joint_trajectory(kr16, stamps, q)
    assert check_joint_trajectory(kr16, None, q) is None
    with pytest.raises(RobotError, match="not strictly increasing"):
        check_joint_trajectory(kr16, np.zeros(M), q)


def test_ik_pose_round_trip_random(kr16):
    rng = np.random.default_rng(5)
    lo = np.maximum(kr16.lower_rad, -2.5)
    hi = np.minimum(kr16.upper_rad, 2.5)
    tested = 0
    for _ in range(30):
        q_true = rng.uniform(lo, hi)
        if abs(q_true[4]) < 0.3 or abs(q_true[2] + np.arctan2(0.035, 0.67)) < 0.4:
            continue  # near the wrist / elbow singularity another branch is as close
        seed = q_true + rng.uniform(-0.15, 0.15, 6)
        q = ik_pose(kr16, kr16.fk(q_true), seed)
        np.testing.assert_allclose(kr16.fk(q), kr16.fk(q_true), atol=1e-6)
        np.testing.assert_allclose(q, q_true, atol=1e-4)  # same branch as the seed
        tested += 1
    assert tested >= 8
    with pytest.raises(RobotError, match="not reachable"):
        T = np.eye(4)
        T[:3, 3] = (3.0, 0.0, 1.0)
        ik_pose(kr16, T, kr16.home_q_rad)


def test_ur10_path_round_trip():
    arm = load_arm("ur10")
    # a straight line in front of the robot, tool down, rolling 180 deg about the tool axis
    M = 2000
    T0 = arm.fk(arm.home_q_rad)
    u = np.linspace(0, 1, M)
    T = np.repeat(T0[None], M, axis=0)
    T[:, :3, 3] += np.outer(u, (0.0, 0.4, 0.1))
    T[:, :3, :3] = T0[:3, :3] @ _rx(np.pi * u)
    q = solve_path(arm, T, arm.home_q_rad, np.linspace(0, 10, M))
    _check_round_trip(arm, T, q)
    assert np.abs(np.diff(q, axis=0)).max() < 0.01
