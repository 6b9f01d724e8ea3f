"""The paper's programs: profile counts, standstills, geometry, time scale."""

import numpy as np
import pytest

from sim.programs import (
    PROFILE_RATE_HZ,
    ProgramError,
    expected_moving_profiles,
    plan,
    program_from_name,
    smooth_progress,
)
from slam import se3

PAPER_COUNTS = {"circle": 15194, "multiline": 12321, "x": 8400}


@pytest.mark.parametrize("name", sorted(PAPER_COUNTS))
def test_default_durations_give_the_papers_profile_counts(name):
    prog = program_from_name(name)
    n = expected_moving_profiles(prog)
    assert abs(n - PAPER_COUNTS[name]) <= 0.01 * PAPER_COUNTS[name]
    path = plan(prog)
    t0, t1 = path.moving_interval_s
    assert abs((t1 - t0) * PROFILE_RATE_HZ - n) <= 1
    assert t0 == pytest.approx(7.0) and path.duration_s == pytest.approx(t1 + 7.0, abs=0.011)


@pytest.mark.parametrize("name", sorted(PAPER_COUNTS))
def test_standstills_do_not_move_and_the_motion_does(name):
    path = plan(program_from_name(name), time_scale=0.1)
    t0, t1 = path.moving_interval_s
    T = path.T_base_flange
    still = (path.stamps_s <= t0) | (path.stamps_s >= t1)
    start = path.stamps_s <= t0
    end = path.stamps_s >= t1
    assert np.allclose(T[start], T[start][0], atol=1e-12)
    assert np.allclose(T[end], T[end][-1], atol=1e-12)
    mid = ~still
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) + se3.rotation_angle(
        np.einsum("kji,kjl->kil", T[:-1, :3, :3], T[1:, :3, :3])
    )
    # inside the motion, something moves at every sample except at instantaneous reversals
    assert np.mean(step[mid[1:]] > 1e-9) > 0.99


def test_time_scale_shortens_everything_proportionally():
    full = plan(program_from_name("multiline"))
    short = plan(program_from_name("multiline"), time_scale=0.1)
    assert short.duration_s == pytest.approx(full.duration_s * 0.1, abs=0.02)
    # same geometry: the path visits the same extreme positions
    assert np.allclose(full.T_base_flange[:, :3, 3].min(0), short.T_base_flange[:, :3, 3].min(0), atol=1e-3)
    assert np.allclose(full.T_base_flange[:, :3, 3].max(0), short.T_base_flange[:, :3, 3].max(0), atol=1e-3)


def test_circle_geometry_rolls_four_times_480_deg_on_a_horizontal_arc():
    prog = program_from_name("circle")
    path = plan(prog, time_scale=0.2)
    p = path.T_base_flange[:, :3, 3]
    assert np.allclose(np.hypot(p[:, 0], p[:, 1]), prog.radius_m, atol=1e-9)
    assert np.allclose(p[:, 2], prog.height_m, atol=1e-12)
    # roll about the flange x axis, unwrapped over time, relative to the un-rolled frame
    R = path.T_base_flange[:, :3, :3]
    x = R[:, :, 0]
    heading = np.arctan2(x[:, 1], x[:, 0])
    from sim.programs import flange_rotation

    R0 = flange_rotation(heading, np.radians(prog.tool_pitch_deg), np.zeros(len(R)))
    rel = np.einsum("kji,kjl->kil", R0, R)
    roll = np.unwrap(np.arctan2(rel[:, 2, 1], rel[:, 1, 1]))
    assert np.degrees(roll.max() - roll.min()) == pytest.approx(480.0, abs=0.5)
    reversals = np.sum(np.diff(np.sign(np.diff(roll[np.abs(np.diff(roll, append=roll[-1])) > 1e-9]))) != 0)
    assert reversals == 3  # four rotations, direction inverted each time


def test_multiline_raises_20_cm_per_line_and_x_turns_90_deg():
    ml = plan(program_from_name("multiline"), time_scale=0.1)
    z = ml.T_base_flange[:, 2, 3]
    assert np.round(np.unique(np.round(z, 6))[[0, -1]], 6).tolist() == [0.85, 1.45]
    xp = plan(program_from_name("x"), time_scale=0.1)
    z = xp.T_base_flange[:, 2, 3]
    assert np.ptp(z) < 1e-12  # no height change
    from sim.programs import flange_rotation

    prog = program_from_name("x")
    R0 = flange_rotation(np.zeros(len(z)), np.radians(prog.tool_pitch_deg), np.zeros(len(z)))
    rel = np.einsum("kji,kjl->kil", R0, xp.T_base_flange[:, :3, :3])
    roll = np.degrees(np.arctan2(rel[:, 2, 1], rel[:, 1, 1]))
    # segments alternate between 90 + 45 and 90 - 45 deg: a 90 deg turn before each next one
    assert roll[0] == pytest.approx(135.0) and roll[-1] == pytest.approx(45.0)
    assert set(np.round(roll).astype(int)) >= {45, 135}


def test_smooth_progress_is_monotone_and_hits_the_ends():
    t = np.linspace(-1, 11, 5001)
    u = smooth_progress(t, 10.0, 1.0)
    assert u[0] == 0 and u[-1] == 1
    assert np.all(np.diff(u) >= -1e-15)
    v = np.gradient(u, t)
    assert np.max(v) == pytest.approx(1 / 9.0, rel=1e-3)


def test_bad_programs_are_rejected_with_a_clear_message():
    with pytest.raises(ProgramError, match="unknown program 'spiral'"):
        program_from_name("spiral")
    with pytest.raises(ProgramError, match="time-scale"):
        plan(program_from_name("x"), time_scale=0)
    with pytest.raises(Exception, match="radius_mm"):
        program_from_name("circle", {"radius_mm": 3})


@pytest.mark.parametrize("name", sorted(PAPER_COUNTS))
def test_the_kr16_can_execute_every_default_program_without_wrist_flips(name):
    from robots import ik, load_arm

    arm = load_arm("kr16")
    path = plan(program_from_name(name))
    q = ik.solve_path(arm, path.T_base_flange, arm.home_q_rad, path.stamps_s)
    assert np.all(q >= arm.lower_rad - 1e-9) and np.all(q <= arm.upper_rad + 1e-9)
    assert np.max(np.abs(np.diff(q, axis=0))) < np.radians(2.0)  # continuous at 100 Hz
    assert np.min(np.abs(q[:, 4])) > np.radians(5.0)  # a5 stays away from the wrist singularity
    assert np.max(np.linalg.norm(arm.fk(q)[:, :3, 3] - path.T_base_flange[:, :3, 3], axis=1)) < 1e-4


def test_an_unreachable_program_is_a_clear_error():
    from robots import ik, load_arm
    from robots.errors import RobotError

    arm = load_arm("kr16")
    path = plan(program_from_name("circle", {"radius_m": 2.5}), time_scale=0.05)
    with pytest.raises(RobotError, match="not reachable|unreachable"):
        ik.solve_path(arm, path.T_base_flange, arm.home_q_rad, path.stamps_s)
