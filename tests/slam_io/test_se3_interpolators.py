"""slam.se3 pose interpolators: the C2 spline used for per-beam poses, against exact motions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam import se3
from slam.types import Survey

_W = np.array([2.0, -0.5, 0.3])  # the twist of _screw: angular, rad/s, and linear, m/s
_V = np.array([0.4, 0.1, -0.2])


def _screw(t, w=_W, v=_V):
    """Exact poses of a constant-twist motion through 540 degrees (crosses the q / -q border)."""
    R = Rotation.from_rotvec(np.outer(t, w)).as_matrix()
    p = np.outer(t, v) + 0.3 * np.sin(np.outer(t, [1.0, 2.0, 3.0]))
    return se3.make_T(R, p)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_spline_is_exact_at_the_knots_and_orthonormal(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 40))
    t = np.cumsum(rng.uniform(0.005, 0.05, n))
    T = se3.make_T(Rotation.random(n, random_state=seed).as_matrix(), rng.normal(size=(n, 3)))
    s = se3.SplinePoseInterpolator(t, T)
    np.testing.assert_allclose(s.poses(t), T, atol=1e-12)
    Tq = s.poses(rng.uniform(t[0] - 1, t[-1] + 1, 200))
    R = Tq[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # clamped outside the span
    np.testing.assert_allclose(s.poses(np.array([t[0] - 5.0, t[-1] + 5.0])), T[[0, -1]], atol=1e-12)


def test_spline_follows_a_fast_smooth_motion_far_better_than_slerp():
    knots = np.arange(0.0, 4.7, 0.02)  # 50 Hz over 540 degrees of roll
    T = _screw(knots)
    mid = knots[:-1] + 0.0137
    exact = _screw(mid)
    spline = se3.SplinePoseInterpolator(knots, T).poses(mid)
    slerp = se3.interpolate_poses(knots, T, mid)

    def errors(A):
        dp = np.linalg.norm(A[:, :3, 3] - exact[:, :3, 3], axis=1)
        da = se3.rotation_angle(np.einsum("nji,njk->nik", A[:, :3, :3], exact[:, :3, :3]))
        return dp[5:-5].max(), da[5:-5].max()  # away from the ends (spline end conditions)

    p_sp, a_sp = errors(spline)
    p_sl, a_sl = errors(slerp)
    assert p_sp < 1e-6 and a_sp < 1e-6  # O(h^4): ~1e-7 at h = 20 ms on this motion
    assert p_sl > 1e-5 and p_sp < p_sl / 50  # linear position interpolation: O(h^2)
    # the points of a beam 2 m out: the rotation error matters as much as the position
    assert (p_sp + 2.0 * a_sp) < 5e-6


def test_rays_equal_poses_applied_to_the_directions():
    knots = np.linspace(0, 2, 60)
    s = se3.SplinePoseInterpolator(knots, _screw(knots))
    t = np.linspace(0, 2, 333)
    d = np.random.default_rng(1).normal(size=(333, 3))
    o, w = s.rays(t, d)
    T = s.poses(t)
    np.testing.assert_allclose(o, T[:, :3, 3], atol=1e-14)
    np.testing.assert_allclose(w, np.einsum("nij,nj->ni", T[:, :3, :3], d), atol=1e-13)


def test_positions_are_the_translations_of_the_poses_bit_for_bit():
    knots = np.linspace(0, 2, 60)
    s = se3.SplinePoseInterpolator(knots, _screw(knots))
    t = np.concatenate([[-1.0, 3.0], np.random.default_rng(2).uniform(0, 2, 500)])  # clamped ends too
    assert np.array_equal(s.positions(t), s.poses(t)[:, :3, 3])
    one = se3.SplinePoseInterpolator(knots[:1], _screw(knots[:1]))
    assert np.array_equal(one.positions(t), one.poses(t)[:, :3, 3])


def test_single_pose_and_two_poses():
    T = _screw(np.array([0.3, 0.5]))
    one = se3.SplinePoseInterpolator(np.array([0.3]), T[:1])
    np.testing.assert_allclose(one.poses(np.array([0.0, 0.3, 9.0])), np.repeat(T[:1], 3, 0), atol=1e-15)
    two = se3.SplinePoseInterpolator(np.array([0.3, 0.5]), T)
    np.testing.assert_allclose(two.poses(np.array([0.4]))[0, :3, 3], T[:, :3, 3].mean(0), atol=1e-12)
    with pytest.raises(ValueError):
        se3.SplinePoseInterpolator(np.array([0.0, 1.0]), T[:1])


def test_points_world_with_per_beam_poses_uses_the_spline():
    """Survey.points_world puts each beam where the spline pose at its own time puts it."""
    from slam.types import Profiles, Trajectory

    n, B = 40, 9
    stamps = 0.02 * np.arange(n)
    T = _screw(stamps)
    rng = np.random.default_rng(4)
    ranges = rng.uniform(1, 5, (n, B)).astype(np.float32)
    ranges[3, 4] = np.nan
    angles = np.linspace(-2.35, 2.35, B)
    prof = Profiles(
        stamps_s=stamps,
        ranges_m=ranges,
        intensities=np.ones((n, B), np.float32),
        angles_rad=angles,
        beam_dt_s=1 / 36000,
        profile_id=np.arange(n),
        range_min_m=0.5,
        range_max_m=40.0,
    )
    pc = Survey(prof, Trajectory(stamps, T), per_beam_poses=True).points_world()
    assert len(pc) == n * B - 1
    k, b = pc.profile, pc.beam
    Tb = se3.SplinePoseInterpolator(stamps, T).poses(stamps[k] + b / 36000)
    loc = np.stack([np.cos(angles[b]), np.sin(angles[b]), np.zeros(len(b))], 1) * ranges[k, b, None]
    np.testing.assert_allclose(pc.xyz_m, se3.transform_points(Tb, loc), atol=1e-12)


def test_step_angles_between_consecutive_rotations():
    # about a tilted axis by 0, 0.1, 0.3, 0.25 rad, then about another axis: steps hand-computed
    ax = np.array([1.0, 2.0, 2.0]) / 3.0
    R = Rotation.from_rotvec(np.outer([0.0, 0.1, 0.3, 0.25], ax)).as_matrix()
    R = np.concatenate([R, (Rotation.from_rotvec([0.0, 0.0, 0.4]) * Rotation.from_matrix(R[-1])).as_matrix()[None]])
    np.testing.assert_allclose(se3.step_angles(R), [0.1, 0.2, 0.05, 0.4], atol=1e-12)
    assert se3.step_angles(R[:1]).shape == (0,)
