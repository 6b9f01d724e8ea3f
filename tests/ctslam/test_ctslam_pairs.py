"""Pair search with a time threshold (against brute force), point subsets, world points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from slam import se3
from slam.ctslam.pairs import (
    PointSet,
    TimeForest,
    block_voxel_subset,
    nearest_with_time,
    per_profile_subset,
    profile_tangents,
    query_past_by_orientation,
    reduce_points,
    sensor_origins,
    world_points,
)
from slam.types import Profiles, Survey, Trajectory


def _brute_past(x, t, q, qt, td, d_max):
    D = np.linalg.norm(q[:, None] - x[None], axis=2)
    D[t[None, :] > qt[:, None] - td] = np.inf
    D[D > d_max] = np.inf
    i = np.argmin(D, axis=1)
    d = D[np.arange(len(q)), i]
    return d, np.where(np.isfinite(d), i, -1)


@pytest.mark.parametrize("k_first", [0, 1, 8])
@pytest.mark.parametrize("base, block", [(2, 0.37), (8, 0.5), (16, 2.0)])
def test_time_forest_matches_brute_force(base, block, k_first):
    rng = np.random.default_rng(base)
    x = rng.uniform(0, 2, (6000, 3))
    t = rng.uniform(0, 60, 6000)  # unsorted on purpose
    q = rng.uniform(0, 2, (800, 3))
    qt = rng.uniform(-5, 70, 800)
    f = TimeForest(x, t, block, base=base)
    # the first pass (k_first nearest of all targets) and the trees give the same exact answer
    d, i = f.query_past(q, qt, 4.0, 0.3, k_partial=64, k_first=k_first)
    bd, bi = _brute_past(x, t, q, qt, 4.0, 0.3)
    np.testing.assert_array_equal(i, bi)
    ok = bi >= 0
    np.testing.assert_allclose(d[ok], bd[ok])
    # never a pair closer in time than td, whatever k_partial
    d, i = f.query_past(q, qt, 4.0, 0.3, k_partial=1, k_first=k_first)
    assert np.all(t[i[i >= 0]] <= qt[i >= 0] - 4.0)


def test_nearest_with_time_symmetric_threshold():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (500, 3))
    t = rng.uniform(0, 10, 500)
    q = rng.uniform(0, 1, (100, 3))
    qt = rng.uniform(0, 10, 100)
    d, i = nearest_with_time(cKDTree(x), t, q, qt, 2.0, 0.5, workers=1, k=500)
    D = np.linalg.norm(q[:, None] - x[None], axis=2)
    D[np.abs(t[None, :] - qt[:, None]) < 2.0] = np.inf
    D[D > 0.5] = np.inf
    bi = np.argmin(D, axis=1)
    bi[~np.isfinite(D[np.arange(100), bi])] = -1
    np.testing.assert_array_equal(i, bi)


def _survey(per_beam: bool, smooth: bool = False):
    rng = np.random.default_rng(2)
    N, B = 30, 61
    ang = np.linspace(-2.3, 2.3, B)
    r = rng.uniform(1, 5, (N, B)).astype(np.float32)
    r[rng.random((N, B)) < 0.1] = np.nan
    prof = Profiles(10.0 + 0.02 * np.arange(N), r, np.ones((N, B), np.float32), ang, 2e-4)
    if smooth:  # a rolling scanner: small rotations between profiles (the fast path)
        w = np.cumsum(rng.normal(0, 0.003, (N, 3)), axis=0) + [0.0, 0.0, 0.3]
    else:  # large jumps (the exact path)
        w = rng.normal(0, 0.3, (N, 3))
    T = se3.make_T(se3.R_from_rotvec(w), rng.normal(0, 0.1, (N, 3)))
    return Survey(prof, Trajectory(prof.stamps_s, T), per_beam_poses=per_beam)


@pytest.mark.parametrize("per_beam, smooth", [(False, False), (True, False), (True, True)])
def test_world_points_match_survey(per_beam, smooth):
    """ct-SLAM's own point model: every beam at the pose interpolated linearly (SLERP + linear,
    :func:`slam.se3.interpolate_poses`) between its profile and the next, which is what makes a
    point depend on two neighbouring unknowns only. Survey.points_world uses a C2 spline instead
    (a closer fit to a real motion, but every pose would depend on all of them)."""
    s = _survey(per_beam, smooth)
    ps = reduce_points(s.profiles, 1e-6, per_beam)  # no reduction: every valid beam
    cloud = s.points_world()
    assert len(ps) == len(cloud)
    P = s.profiles
    n, b = np.nonzero(np.isfinite(P.ranges_m))
    t = P.stamps_s[n] + (b * P.beam_dt_s if per_beam else 0.0)
    loc = np.stack([np.cos(P.angles_rad[b]), np.sin(P.angles_rad[b]), np.zeros(len(b))], 1) * P.ranges_m[n, b, None]
    T_beam = se3.interpolate_poses(
        s.trajectory.stamps_s, s.trajectory.T_world_sensor, np.minimum(t, s.trajectory.stamps_s[-1])
    )
    X = world_points(s.trajectory.T_world_sensor, ps)
    np.testing.assert_allclose(X, se3.transform_points(T_beam, loc), atol=1e-7)  # second-order rotation: |w|^3 |v| / 6
    np.testing.assert_allclose(ps.t_s + s.profiles.stamps_s[0], cloud.stamp_s, atol=1e-9)
    if not per_beam:  # one pose per profile: the same points as the survey's
        np.testing.assert_allclose(X, cloud.xyz_m, atol=1e-7)


@pytest.mark.parametrize("per_beam", [False, True])
def test_sensor_origins_are_the_interpolated_sensor_positions(per_beam):
    """Each ray starts where the sensor was when its beam was measured: the beam's pose
    (slam.se3.interpolate_poses, independent of ct-SLAM's point model) applied to the origin."""
    s = _survey(per_beam, smooth=True)
    ps = reduce_points(s.profiles, 1e-6, per_beam)
    T = s.trajectory.T_world_sensor
    # per-beam poses: the beam's own time; one pose per profile: the profile's
    t = ps.t_s + s.profiles.stamps_s[0] if per_beam else s.profiles.stamps_s[ps.profile]
    T_beam = se3.interpolate_poses(s.trajectory.stamps_s, T, np.minimum(t, s.trajectory.stamps_s[-1]))
    o = sensor_origins(T, ps.profile, ps.alpha)
    np.testing.assert_allclose(o, T_beam[:, :3, 3], atol=1e-12)
    # the rays from them reach the points: |point - origin| is the measured range
    rng_m = np.linalg.norm(world_points(T, ps) - o, axis=1)
    np.testing.assert_allclose(rng_m, np.linalg.norm(ps.xyz_sensor_m, axis=1), atol=1e-7)


def test_reduction_and_subsets():
    s = _survey(False)
    ps = reduce_points(s.profiles, 0.5, False)
    assert len(ps) < np.isfinite(s.profiles.ranges_m).sum()
    # one point per 0.5 m cell of the scan plane per profile
    g = np.floor(ps.xyz_sensor_m[:, :2] / 0.5).astype(int)
    keys = set(zip(ps.profile.tolist(), g[:, 0].tolist(), g[:, 1].tolist()))
    assert len(keys) == len(ps)
    q = per_profile_subset(ps, 5)
    counts = np.bincount(ps.profile[q], minlength=len(s))
    full = np.bincount(ps.profile, minlength=len(s))
    np.testing.assert_array_equal(counts, np.minimum(full, 5))
    X = world_points(s.trajectory.T_world_sensor, ps)
    sub = block_voxel_subset(ps, X, 1.0, 0.1)
    assert np.all(np.diff(sub) > 0) and len(sub) <= len(ps)


def _floor_and_wall():
    """Targets at t = 0: a floor (z = 0, x >= 0.05) and a wall (x = 0), 2-cm grids, their normals;
    the queries are appended at t = 10 s."""
    g = np.arange(-0.5, 0.5, 0.02)
    fx, fy = np.meshgrid(np.arange(0.05, 1.0, 0.02), g)
    floor = np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], axis=1)
    wz, wy = np.meshgrid(np.arange(0.0, 1.0, 0.02), g)
    wall = np.stack([np.zeros(wz.size), wy.ravel(), wz.ravel()], axis=1)
    n = np.concatenate([np.tile([0.0, 0, 1], (len(floor), 1)), np.tile([1.0, 0, 0], (len(wall), 1))])
    return np.concatenate([floor, wall]), n


def test_orientation_search_finds_the_floor_behind_a_nearer_wall():
    tgt, n_t = _floor_and_wall()
    # one query 0.25 m above the floor, 0.15 m from the wall: A with the floor's normal, B with a
    # wrong normal (agrees with neither surface) but a scan line lying in the floor plane
    q = np.array([[0.15, 0.0, 0.25], [0.15, 0.0, 0.25]])
    n_b = np.array([0.5, 0.5, np.sqrt(0.5)])
    xyz = np.concatenate([tgt, q])
    t = np.concatenate([np.zeros(len(tgt)), [10.0, 10.0]])
    normals = np.concatenate([n_t, [[0.0, 0, 1], n_b]])
    tangents = np.full((len(xyz), 3), np.nan)
    tangents[-1] = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)  # perpendicular to n_b, horizontal
    tgt_idx, q_idx = np.arange(len(tgt)), np.arange(len(tgt), len(xyz))
    cos30 = np.cos(np.deg2rad(30))
    # a plain nearest-neighbour search finds the wall for both
    d_plain, j_plain = cKDTree(tgt).query(q)
    assert np.allclose(d_plain, 0.15, atol=2e-3) and np.all(tgt[j_plain, 0] == 0.0)
    d, j, agree = query_past_by_orientation(xyz, t, normals, tgt_idx, q_idx, 0.5, 1.0, 0.3, cos30, 1)
    np.testing.assert_allclose(d[0], 0.25, atol=1e-9)
    assert xyz[j[0], 2] == 0.0 and agree[0] == 2  # A: the floor straight below, normals agree
    assert agree[1] == 0 and xyz[j[1], 0] == 0.0  # B without scan lines: nothing agrees, the nearest (wall)
    d, j, agree = query_past_by_orientation(
        xyz, t, normals, tgt_idx, q_idx, 0.5, 1.0, 0.3, cos30, 1, tangents, np.sin(np.deg2rad(10))
    )
    assert agree[1] == 1 and xyz[j[1], 2] == 0.0 and np.isclose(d[1], 0.25)  # B: the floor, by its scan line
    # the time threshold still holds: with td beyond the queries' age nothing is found
    d, j, agree = query_past_by_orientation(xyz, t, normals, tgt_idx, q_idx, 0.5, 11.0, 0.3, cos30, 1)
    assert np.all(j == -1) and np.all(np.isinf(d)) and np.all(agree == 0)


def test_scan_line_test_for_every_target_class():
    """With ``tangent_all_targets`` a wall is accepted by the query's scan line as the floor is; without it the
    scan line speaks for horizontal targets only."""
    tgt, n_t = _floor_and_wall()
    # 0.25 m above the floor, 0.15 m from the wall, a normal that agrees with neither; C's scan line
    # is vertical (in the wall's plane, across the floor's), D's along y (in both planes)
    q = np.array([[0.15, 0.0, 0.25], [0.15, 0.0, 0.25]])
    xyz = np.concatenate([tgt, q])
    t = np.concatenate([np.zeros(len(tgt)), [10.0, 10.0]])
    normals = np.concatenate([n_t, np.tile([0.5, 0.5, np.sqrt(0.5)], (2, 1))])
    tangents = np.full((len(xyz), 3), np.nan)
    tangents[-2:] = [[0.0, 0, 1], [0.0, 1, 0]]
    tgt_idx, q_idx = np.arange(len(tgt)), np.arange(len(tgt), len(xyz))
    args = (xyz, t, normals, tgt_idx, q_idx, 0.5, 1.0, 0.3, np.cos(np.deg2rad(30)), 1, tangents, np.sin(np.deg2rad(10)))
    d, j, agree = query_past_by_orientation(*args)
    assert agree[0] == 0 and xyz[j[0], 0] == 0.0  # C: nothing agrees, the nearest (the wall) unaccepted
    assert agree[1] == 1 and xyz[j[1], 2] == 0.0  # D: the floor, by its scan line, although the wall is nearer
    d, j, agree = query_past_by_orientation(*args, tangent_all_targets=True)
    assert agree[0] == 1 and xyz[j[0], 0] == 0.0 and np.isclose(d[0], 0.15, atol=2e-3)  # C: the wall, by its scan line
    assert agree[1] == 1 and xyz[j[1], 0] == 0.0  # D: both by the line, the nearer one


def test_profile_tangents_follow_straight_lines_only():
    # profile 0: a straight line along (3, 4)/5 then a 90-deg corner; profile 1: two points only
    a = np.arange(6) * 0.05
    line = np.stack([3 * a / 5, 4 * a / 5, np.zeros(6)], axis=1)
    corner = line[-1] + np.stack([-4 * a[1:4] / 5, 3 * a[1:4] / 5, np.zeros(3)], axis=1)
    xyz0 = np.concatenate([line, corner])
    xyz = np.concatenate([xyz0, [[1.0, 0, 0], [1.05, 0, 0]]])
    profile = np.array([0] * len(xyz0) + [1, 1])
    beam = np.concatenate([np.arange(len(xyz0)), [0, 1]])
    perm = np.random.default_rng(0).permutation(len(xyz))  # the order of the points must not matter
    ps = PointSet(xyz[perm], profile[perm], np.zeros(len(xyz)), np.zeros(len(xyz)), beam[perm])
    tan = np.empty_like(xyz)
    tan[perm] = profile_tangents(ps, max_step_m=0.1, max_bend_deg=20)
    np.testing.assert_allclose(np.abs(tan[1:5] @ [0.6, 0.8, 0]), 1.0)  # inside the straight part
    assert np.all(np.isnan(tan[[0, 5, 8, 9, 10]]))  # line ends, the corner, a profile of two points
    np.testing.assert_allclose(np.abs(tan[6:8] @ [-0.8, 0.6, 0]), 1.0)  # along the second leg


def test_closed_form_3x3_eigen_matches_lapack():
    from slam.ctslam.normals import symmetric3_smallest

    rng = np.random.default_rng(4)
    pts = rng.normal(size=(500, 20, 3)) * np.array([1.0, 0.3, 0.01])
    R = np.linalg.qr(rng.normal(size=(500, 3, 3)))[0]
    pts = np.einsum("pij,pkj->pki", R, pts)
    d = pts - pts.mean(axis=1, keepdims=True)
    C = np.einsum("pki,pkj->pij", d, d) / 20
    lam, vec = np.linalg.eigh(C)
    l, v = symmetric3_smallest(C[:, 0, 0], C[:, 1, 1], C[:, 2, 2], C[:, 0, 1], C[:, 0, 2], C[:, 1, 2])
    np.testing.assert_allclose(l, lam, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.einsum("pi,pi->p", v, vec[:, :, 0])), 1.0, atol=1e-9)
    # a multiple of the identity has no preferred direction: a unit vector all the same
    l, v = symmetric3_smallest(*(np.array([2.0]),) * 3, *(np.array([0.0]),) * 3)
    np.testing.assert_allclose(l, [[2.0, 2.0, 2.0]])
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)
