"""Metrics against hand-computed cases, brute force, and evo's own API."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval import metrics as M
from slam import se3
from slam.errors import InputError
from slam.types import Trajectory


def _random_traj(rng, n=200, t0=1496275200.0, dt=0.02):
    """A smooth random trajectory (a curve with a rolling sensor)."""
    s = np.arange(n) * dt
    pos = np.stack([np.cos(s), np.sin(1.3 * s), 0.5 + 0.1 * s], axis=1) + rng.normal(0, 1e-3, (n, 3))
    rv = np.stack([0.3 * np.sin(s), 0.2 * s, 3.0 * s], axis=1)
    return Trajectory(t0 + s, se3.make_T(se3.R_from_rotvec(rv), pos))


def _perturb(rng, traj, pos_sigma=0.02, rot_sigma=0.01):
    n = len(traj)
    dR = se3.R_from_rotvec(rng.normal(0, rot_sigma, (n, 3)))
    T = traj.T_world_sensor.copy()
    T[:, :3, :3] = T[:, :3, :3] @ dR
    T[:, :3, 3] += rng.normal(0, pos_sigma, (n, 3))
    return Trajectory(traj.stamps_s, T)


# ------------------------------------------------------------------------------ statistics


def test_stats_hand_computed():
    st = M.Stats.of(np.array([3.0, 4.0, 0.0, 1.0, np.nan]))
    assert st.n == 4 and st.max == 4.0 and st.min == 0.0
    assert st.mean == pytest.approx(2.0)
    assert st.median == pytest.approx(2.0)
    assert st.rmse == pytest.approx(math.sqrt((9 + 16 + 0 + 1) / 4))
    assert st.std == pytest.approx(np.std([3, 4, 0, 1]))
    assert st.p95 == pytest.approx(np.percentile([0, 1, 3, 4], 95))
    assert math.isnan(M.Stats.of(np.array([])).mean)


def test_histogram_known_counts():
    h = M.Histogram.of(np.array([0.05, 0.15, 0.15, 0.95, 1.0, np.nan]), bins=10, upper=1.0)
    assert h.counts.tolist() == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert np.allclose(h.edges, np.linspace(0, 1, 11))


# ------------------------------------------------------------------------------ trajectory


def test_trajectory_errors_hand_case():
    """A shifted copy rotated about the sensor z axis: known position, angle, viewing angle, yaw."""
    n = 50
    stamps = 10.0 + np.arange(n) * 0.1
    R = se3.R_from_rotvec(np.stack([np.zeros(n), np.zeros(n), np.linspace(0, 2, n)], axis=1))
    ref = Trajectory(stamps, se3.make_T(R, np.zeros((n, 3))))
    a = 0.1  # 0.1 rad about the sensor z axis, shift 0.3 m along base x and 0.4 m along base z
    T_est = ref.T_world_sensor @ se3.make_T(se3.rot_z(a), np.zeros(3))
    T_est[:, :3, 3] += [0.3, 0.0, 0.4]
    est = Trajectory(stamps, T_est)
    e = M.trajectory_errors(est, ref)
    assert np.allclose(e.position_error_m, 0.5)
    assert np.allclose(e.orientation_error_rad, a)
    assert np.allclose(e.viewing_angle_rad, a)  # x axis turns by the whole angle about z
    assert np.allclose(e.rpy_error_rad, [0, 0, a])
    assert np.allclose(e.translation_error_m, [0.3, 0, 0.4])
    assert e.axes["x_m"].max == pytest.approx(0.3) and e.axes["yaw_rad"].mean == pytest.approx(a)
    # a roll about the viewing direction changes the orientation but not the viewing direction
    est2 = Trajectory(stamps, ref.T_world_sensor @ se3.make_T(se3.rot_x(0.2), np.zeros(3)))
    e2 = M.trajectory_errors(est2, ref)
    assert np.allclose(e2.orientation_error_rad, 0.2) and np.allclose(e2.viewing_angle_rad, 0, atol=1e-12)
    assert np.allclose(e2.rpy_error_rad[:, 0], 0.2)
    d = M.metrics_to_dict(trajectory=e)
    assert d["trajectory.position_error_max_m"] == pytest.approx(0.5)
    assert d["trajectory.orientation_error_max_deg"] == pytest.approx(math.degrees(a))
    assert d["trajectory.position_error_mean_m"] == pytest.approx(0.5)


def test_matching_by_stamp_subset_interpolation_and_ids():
    rng = np.random.default_rng(1)
    ref = _random_traj(rng, 100)
    sub = ref.select(np.arange(10, 60, 3))
    e = M.trajectory_errors(sub, ref)
    assert e.matched_by == "stamp" and np.allclose(e.position_error_m, 0, atol=1e-12)
    shifted = Trajectory(sub.stamps_s + 0.01, sub.T_world_sensor)  # between reference stamps
    with pytest.raises(InputError, match="interpolate"):
        M.trajectory_errors(shifted, ref)
    e2 = M.trajectory_errors(shifted, ref, interpolate=True)
    assert e2.matched_by == "interpolated" and e2.position.max > 0
    assert np.allclose(
        e2.position_error_m, np.linalg.norm(sub.positions_m - ref.at(shifted.stamps_s)[:, :3, 3], axis=1)
    )
    # by profile id: stamps may differ, ids are row numbers of the reference
    e3 = M.trajectory_errors(shifted, ref, estimate_ids=np.arange(10, 60, 3))
    assert e3.matched_by == "id" and np.allclose(e3.position_error_m, 0, atol=1e-12)
    with pytest.raises(InputError, match="profile id"):
        M.trajectory_errors(shifted, ref, estimate_ids=np.arange(10, 60, 3) + 1000)


def _evo_traj(traj):
    from evo.core.trajectory import PoseTrajectory3D

    q = se3.quat_xyzw_from_R(traj.T_world_sensor[:, :3, :3])
    return PoseTrajectory3D(
        positions_xyz=traj.positions_m.copy(),
        orientations_quat_wxyz=q[:, [3, 0, 1, 2]],
        timestamps=traj.stamps_s.copy(),
    )


def _write_tum(path, traj):
    q = se3.quat_xyzw_from_R(traj.T_world_sensor[:, :3, :3])
    rows = np.column_stack([traj.stamps_s, traj.positions_m, q])
    np.savetxt(path, rows, fmt="%.9f")


def test_ape_rpe_match_evo(tmp_path):
    from evo.core import metrics as em
    from evo.tools import file_interface

    rng = np.random.default_rng(7)
    ref = _random_traj(rng, 300)
    est = _perturb(rng, ref)
    # go through TUM files, as the issue asks: both sides read the very same numbers
    _write_tum(tmp_path / "ref.tum", ref)
    _write_tum(tmp_path / "est.tum", est)
    ev_ref = file_interface.read_tum_trajectory_file(str(tmp_path / "ref.tum"))
    ev_est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    ref_f = Trajectory(ev_ref.timestamps, ev_ref.poses_se3)
    est_f = Trajectory(ev_est.timestamps, ev_est.poses_se3)

    ours = M.ape(est_f, ref_f)
    m = em.APE(em.PoseRelation.translation_part)
    m.process_data((ev_ref, ev_est))
    st = m.get_all_statistics()
    assert ours.translation.rmse == pytest.approx(st["rmse"], rel=1e-12)
    assert ours.translation.max == pytest.approx(st["max"], rel=1e-12)
    assert ours.translation.median == pytest.approx(st["median"], rel=1e-12)
    assert ours.translation.std == pytest.approx(st["std"], rel=1e-9)
    assert np.allclose(ours.translation_m, m.error, rtol=0, atol=1e-12)
    m = em.APE(em.PoseRelation.rotation_angle_rad)
    m.process_data((ev_ref, ev_est))
    assert np.allclose(ours.rotation_rad, m.error, atol=1e-9)

    # Umeyama SE(3) alignment, as evo_ape --align: move the estimate far away first
    T_off = se3.make_T(se3.R_from_rotvec(np.array([0.1, -0.2, 0.7])), np.array([1.0, -2.0, 0.5]))
    est_off = Trajectory(est_f.stamps_s, T_off[None] @ est_f.T_world_sensor)
    ev_off = _evo_traj(est_off)
    ev_off.align(ev_ref)
    m = em.APE(em.PoseRelation.translation_part)
    m.process_data((ev_ref, ev_off))
    ours_al = M.ape(est_off, ref_f, align=True)
    assert np.allclose(ours_al.translation_m, m.error, atol=1e-9)
    assert ours_al.translation.rmse < M.ape(est_off, ref_f).translation.rmse

    for delta, unit, evo_unit, all_pairs in [
        (1, "profiles", em.Unit.frames, False),
        (10, "profiles", em.Unit.frames, False),
        (7, "profiles", em.Unit.frames, True),
        (0.5, "m", em.Unit.meters, False),
        (0.3, "m", em.Unit.meters, True),
    ]:
        r = M.rpe(est_f, ref_f, delta=delta, delta_unit=unit, all_pairs=all_pairs)
        for rel, ours_err in [
            (em.PoseRelation.translation_part, r.translation_m),
            (em.PoseRelation.rotation_angle_rad, r.rotation_rad),
        ]:
            m = em.RPE(rel, delta=delta, delta_unit=evo_unit, all_pairs=all_pairs)
            m.process_data((ev_ref, ev_est))
            assert len(m.error) == len(ours_err) > 0, (delta, unit, all_pairs)
            assert np.allclose(ours_err, m.error, atol=1e-9), (delta, unit, all_pairs)
        assert [j for _, j in r.pairs.tolist()] == m.delta_ids


def test_umeyama_recovers_known_transform():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3))
    R = Rotation.from_rotvec([0.3, -0.4, 1.1]).as_matrix()
    t = np.array([1.0, 2.0, -3.0])
    Ra, ta, s = M.umeyama_alignment(x, x @ R.T + t)
    assert np.allclose(Ra, R) and np.allclose(ta, t) and s == 1.0
    with pytest.raises(InputError, match="degenerate"):
        M.umeyama_alignment(np.zeros((5, 3)), np.zeros((5, 3)))


# ------------------------------------------------------------------------------ cloud to cloud


def test_c2c_brute_force_and_max_distance():
    rng = np.random.default_rng(11)
    ref = rng.uniform(-1, 1, (400, 3))
    cmp_ = rng.uniform(-1.2, 1.2, (300, 3))
    brute = np.sqrt(((cmp_[:, None, :] - ref[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    r = M.cloud_to_cloud(cmp_, ref)
    assert np.allclose(r.distances_m, brute)
    assert r.stats.max == pytest.approx(brute.max()) and r.stats.p95 == pytest.approx(np.percentile(brute, 95))
    assert r.histogram.counts.sum() == 300 and r.n_beyond == 0
    md = float(np.percentile(brute, 80))
    r2 = M.cloud_to_cloud(cmp_, ref, max_distance_m=md, bins=8)
    assert r2.n_beyond == int((brute > md).sum())
    inside = brute <= md
    assert np.allclose(r2.distances_m[inside], brute[inside]) and np.all(np.isnan(r2.distances_m[~inside]))
    assert r2.histogram.edges[-1] == pytest.approx(md) and r2.histogram.counts.sum() == inside.sum()
    d = M.metrics_to_dict(cloud=r)
    assert d["cloud.c2c_mean_m"] == pytest.approx(brute.mean()) and d["cloud.c2c_max_m"] == pytest.approx(brute.max())
    assert d["cloud.c2c_p95_m"] == pytest.approx(np.percentile(brute, 95))
    assert d["cloud.c2c_subsample_step"] == 1


def _plane_room(rng, n=20_000):
    """Reference: points on the six faces of a 4 x 3 x 2.5 m box (a room's walls)."""
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.0, 2.5])
    pts = rng.uniform(lo, hi, (n, 3))
    face = rng.integers(0, 6, n)
    axis, side = face % 3, face // 3
    pts[np.arange(n), axis] = np.where(side == 0, lo[axis], hi[axis])
    return pts


def test_c2c_far_points_exact_or_within_the_stated_tolerance():
    rng = np.random.default_rng(12)
    ref = _plane_room(rng)
    # compared points: near the walls, 5-50 cm off and 0.5-3 m off (a badly distorted cloud)
    near = ref[rng.choice(len(ref), 300)] + rng.normal(0, 0.01, (300, 3))
    mid = rng.uniform([0.6, 0.6, 0.6], [3.4, 2.4, 1.9], (300, 3))
    far = ref[rng.choice(len(ref), 400)] + rng.normal(0, 1.0, (400, 3)) * [1, 1, 1] + [0, 0, 3.0]
    cmp_ = np.vstack([near, mid, far])
    brute = np.sqrt(((cmp_[:, None, :] - ref[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    exact = M.cloud_to_cloud(cmp_, ref, far_tolerance=None)
    assert np.allclose(exact.distances_m, brute, rtol=0, atol=1e-12) and exact.n_approximate == 0
    # default: few far points (and none beyond 2 m), all exact
    dflt = M.cloud_to_cloud(cmp_, ref, far_exact_m=0.5)
    assert np.allclose(dflt.distances_m, brute, rtol=0, atol=1e-12) and dflt.n_approximate == 0
    very_far = brute > 0.5
    assert dflt.n_far == int((brute >= 0.05).sum()) and very_far.sum() > 100
    # many far points (threshold lowered): those beyond far_exact_m are measured on thinned
    # references, never too small and at most 5 % too large; the others stay exact
    tol = 0.05
    approx = M.cloud_to_cloud(cmp_, ref, far_exact_m=0.5, far_exact_max_points=10, far_tolerance=tol)
    d = approx.distances_m
    assert approx.n_approximate == int(very_far.sum())
    assert np.allclose(d[~very_far], brute[~very_far], rtol=0, atol=1e-12)
    assert np.all(d[very_far] >= brute[very_far] - 1e-12) and np.all(d[very_far] <= brute[very_far] * (1 + tol))
    m = M.metrics_to_dict(cloud=approx)
    assert m["cloud.c2c_approximate_points"] == approx.n_approximate and m["cloud.c2c_approximate_tolerance"] == tol
    assert (
        m["cloud.c2c_exact_within_m"] == 0.5
        and M.metrics_to_dict(cloud=dflt)["cloud.c2c_approximate_tolerance"] is None
    )
    # any query order gives the same distances
    perm = rng.permutation(len(cmp_))
    assert np.array_equal(M.cloud_to_cloud(cmp_, ref, far_exact_m=0.5, order=perm).distances_m, dflt.distances_m)
    with pytest.raises(InputError, match="order"):
        M.cloud_to_cloud(cmp_, ref, order=perm[:5])


def test_c2c_systematic_subsample():
    """Points on a line at x = 0..9 against a reference point at the origin: with max_points=4 the
    step is ceil(10/4) = 3, the points 0, 3, 6, 9 are measured, distances exactly 0, 3, 6, 9."""
    cmp_ = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    r = M.cloud_to_cloud(cmp_, np.zeros((1, 3)), max_points=4)
    assert r.step == 3
    np.testing.assert_array_equal(r.distances_m, [0.0, 3.0, 6.0, 9.0])
    assert r.stats.mean == pytest.approx(4.5) and r.stats.n == 4
    assert M.metrics_to_dict(cloud=r)["cloud.c2c_subsample_step"] == 3
    assert M.cloud_to_cloud(cmp_, np.zeros((1, 3)), max_points=10).step == 1
    with pytest.raises(InputError, match="max_points must be >= 1"):
        M.cloud_to_cloud(cmp_, np.zeros((1, 3)), max_points=0)


def test_c2c_shifted_plane_local_model():
    """Compared = reference plane shifted 5 cm along its normal: plane model gives exactly 5 cm."""
    rng = np.random.default_rng(5)
    uv = rng.uniform(0, 2, (5000, 2))
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    e1 = np.array([2.0, -1.0, 0.0]) / math.sqrt(5)
    e2 = np.cross(n, e1)
    ref = uv[:, :1] * e1 + uv[:, 1:] * e2 + [0.5, -0.2, 1.0]
    cmp_ = (rng.uniform(0.2, 1.8, (1000, 2)) @ np.stack([e1, e2])) + [0.5, -0.2, 1.0] + 0.05 * n
    nn = M.cloud_to_cloud(cmp_, ref)
    pl = M.cloud_to_cloud(cmp_, ref, local_model="plane", k=6)
    assert np.allclose(pl.distances_m, 0.05, atol=1e-9)
    assert np.all(nn.distances_m >= 0.05 - 1e-12) and nn.stats.mean > 0.05
    # a rotated copy of a cloud has c2c 0 to itself rotated back, and > 0 otherwise
    R = se3.rot_z(0.3)
    assert M.cloud_to_cloud((ref @ R.T) @ R, ref).stats.max < 1e-12


# ------------------------------------------------------------------------------ truth


def test_truth_point_errors_matching():
    rng = np.random.default_rng(2)
    P, B = 40, 20
    prof, beam = np.meshgrid(np.arange(P), np.arange(B), indexing="ij")
    prof, beam = prof.ravel(), beam.ravel()
    txyz = rng.normal(size=(P * B, 3))
    keep = rng.random(P * B) < 0.7  # measured points: a subset, in another order
    idx = rng.permutation(np.nonzero(keep)[0])
    off = rng.normal(size=(len(idx), 3)) * 0.01
    xyz = txyz[idx] + off
    # add a measured point the truth does not know
    xyz = np.vstack([xyz, [0, 0, 0]])
    mp = np.append(prof[idx], 999)
    mb = np.append(beam[idx], 0)
    r = M.truth_point_errors(xyz, mp, mb, txyz, prof, beam)
    assert r.n_unmatched == 1 and np.isnan(r.errors_m[-1])
    assert np.allclose(r.errors_m[:-1], np.linalg.norm(off, axis=1))
    assert np.array_equal(r.truth_index[:-1], idx)
    assert M.metrics_to_dict(truth_points=r)["truth.point_error_mean_m"] == pytest.approx(
        np.linalg.norm(off, axis=1).mean()
    )
    with pytest.raises(InputError, match="twice"):
        M.truth_point_errors(
            xyz, mp, mb, np.vstack([txyz, txyz[:1]]), np.append(prof, prof[0]), np.append(beam, beam[0])
        )


def test_truth_point_errors_leave_the_flagged_beams_out_of_the_headline():
    # 6 matched points: errors 0.01 .. 0.04 m on four, 3 m and 5 m on the two flagged mixed pixels
    prof = np.array([0, 0, 1, 1, 2, 2])
    beam = np.array([0, 1, 0, 1, 0, 1])
    txyz = np.zeros((6, 3))
    err = np.array([0.01, 0.02, 3.0, 0.03, 5.0, 0.04])
    xyz = txyz + err[:, None] * [1.0, 0.0, 0.0]
    flags = np.array([False, False, True, False, True, False])
    # measured in another order, plus one point the truth does not have
    order = np.array([5, 3, 1, 0, 2, 4])
    xyz_m, p_m, b_m = np.vstack([xyz[order], [[9, 9, 9]]]), np.append(prof[order], 7), np.append(beam[order], 0)
    lookup = M.TruthLookup(prof, beam)
    r = M.truth_point_errors(xyz_m, p_m, b_m, txyz, prof, beam, truth_flags=flags, lookup=lookup)
    assert np.array_equal(r.flagged, np.append(flags[order], False)) and r.n_flagged == 2
    assert r.stats.n == 4 and r.stats.mean == pytest.approx(0.025) and r.stats.max == pytest.approx(0.04)
    assert r.stats.median == pytest.approx(0.025) and r.stats.p95 == pytest.approx(0.0385)
    assert r.stats_all.n == 6 and r.stats_all.mean == pytest.approx(8.1 / 6)
    d = M.metrics_to_dict(truth_points=r)
    assert d["truth.point_error_mean_m"] == pytest.approx(0.025) and d["truth.point_error_all_mean_m"] == pytest.approx(
        1.35
    )
    assert d["truth.mixed_pixel_points"] == 2 and d["truth.mixed_pixel_share"] == pytest.approx(2 / 6)
    assert d["truth.point_error_unmatched_points"] == 1 and d["truth.point_error_excludes"] == "mixed pixels"
    # without flags every matched point counts, and the dict says so
    r0 = M.truth_point_errors(xyz_m, p_m, b_m, txyz, prof, beam)
    d0 = M.metrics_to_dict(truth_points=r0)
    assert d0["truth.point_error_mean_m"] == pytest.approx(1.35) and d0["truth.mixed_pixel_share"] is None
    # the sorted-key lookup (ids far apart) matches the same rows as the dense table
    big = M.TruthLookup(prof * 10_000_000, beam)
    assert big._table is None
    assert np.array_equal(big.rows(p_m * 10_000_000, b_m), lookup.rows(p_m, b_m))
    with pytest.raises(InputError, match="flags"):
        M.truth_point_errors(xyz_m, p_m, b_m, txyz, prof, beam, truth_flags=flags[:3])


def test_surface_distances_box_exact():
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 3.0, 4.0))  # 12 big triangles; centred at 0
    rng = np.random.default_rng(4)
    p = rng.uniform(-3, 3, (3000, 3))
    # exact distance to a box surface: outside = distance to the box, inside = to the nearest face
    h = np.array([1.0, 1.5, 2.0])
    q = np.abs(p) - h
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = -np.max(q, axis=1)
    exact = np.where(np.any(q > 0, axis=1), outside, inside)
    r = M.surface_distances(p, box, max_edge_m=0.5)
    assert np.allclose(r.distances_m, exact, atol=1e-9)
    assert not r.subsampled
    r2 = M.surface_distances(p, box, max_points=1000)
    assert r2.subsampled and len(r2.index) <= 1000 and np.allclose(r2.distances_m, exact[r2.index], atol=1e-9)


# ------------------------------------------------------------------------------ map quality


def test_map_quality_plane_and_noise():
    rng = np.random.default_rng(8)
    n = 20000
    plane = np.column_stack([rng.uniform(0, 3, n), rng.uniform(0, 3, n), np.zeros(n)])
    sigma = 0.01
    noisy = plane + np.column_stack([np.zeros((n, 2)), rng.normal(0, sigma, n)])
    q_noisy = M.map_quality(noisy, radius_m=0.3, max_query_points=2000)
    # MPV of a noisy plane ~ the noise variance (radius sphere cuts little of a 1 cm spread)
    assert q_noisy.mean_plane_variance_m2 == pytest.approx(sigma**2, rel=0.15)
    # MME: a disc of radius r has in-plane variances r^2/4 each -> h = 0.5 ln((2 pi e)^3 r^4/16 sigma^2)
    r = 0.3
    expect = 0.5 * math.log((2 * math.pi * math.e) ** 3 * (r * r / 4) ** 2 * sigma**2)
    assert q_noisy.mean_map_entropy == pytest.approx(expect, abs=0.15)  # border points differ a little
    # a blurrier map (distorted copy) has higher entropy and plane variance
    blurred = noisy + np.column_stack([np.zeros((n, 2)), rng.normal(0, 0.03, n)])
    q_blur = M.map_quality(blurred, radius_m=0.3, max_query_points=2000)
    assert q_blur.mean_map_entropy > q_noisy.mean_map_entropy + 0.5
    assert q_blur.mean_plane_variance_m2 > 5 * q_noisy.mean_plane_variance_m2
    # solitary points are counted and left out
    lonely = np.vstack([noisy, [[100, 100, 100]]])
    q_l = M.map_quality(lonely, max_query_points=None)
    assert q_l.n_solitary >= 1 and q_l.n_used + q_l.n_solitary == q_l.n_evaluated
    # sampling the neighbour cloud keeps the scores (covariances do not depend on the density)
    q_sub = M.map_quality(noisy, radius_m=0.3, max_query_points=2000, cloud_step=4)
    assert q_sub.cloud_step == 4
    assert q_sub.mean_map_entropy == pytest.approx(q_noisy.mean_map_entropy, abs=0.05)
    assert q_sub.mean_plane_variance_m2 == pytest.approx(q_noisy.mean_plane_variance_m2, rel=0.05)
    d = M.metrics_to_dict(quality=q_noisy)
    assert d["map.mean_map_entropy"] == pytest.approx(q_noisy.mean_map_entropy)


def test_map_quality_matches_brute_force():
    rng = np.random.default_rng(9)
    xyz = rng.normal(size=(600, 3)) * [1.0, 0.5, 0.1]
    r = 0.5
    q = M.map_quality(xyz, radius_m=r, min_neighbors=5, max_query_points=None, max_cloud_points=None)
    ents, pvs = [], []
    for p in xyz:
        nb = xyz[np.linalg.norm(xyz - p, axis=1) <= r]
        if len(nb) <= 5:
            continue
        c = np.cov(nb.T, bias=True)
        ents.append(0.5 * math.log(np.linalg.det(2 * math.pi * math.e * c)))
        pvs.append(np.linalg.eigvalsh(c)[0])
    assert q.n_used == len(ents)
    assert q.mean_map_entropy == pytest.approx(np.mean(ents), rel=1e-9)
    assert q.mean_plane_variance_m2 == pytest.approx(np.mean(pvs), rel=1e-9)


def test_map_quality_on_samples_decides_solitary_points_on_the_whole_cloud():
    """A dense patch sampled every k-th point, a cluster of 20 points (not solitary: more than 15
    neighbours in the cloud, though only a few in the sample) and one of 8 (solitary)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(21)
    dense = np.column_stack([rng.uniform(0, 1, 40_000), rng.uniform(0, 1, 40_000), rng.normal(0, 0.005, 40_000)])
    c20 = np.array([5.0, 5.0, 0.0]) + rng.normal(0, 0.05, (20, 3))
    c8 = np.array([-5.0, 5.0, 0.0]) + rng.normal(0, 0.05, (8, 3))
    xyz = np.vstack([dense, c20, c8])
    r = 0.3
    q = M.map_quality(xyz, radius_m=r, max_query_points=None, target_neighbors=64)
    assert q.cloud_step > 4  # the covariances come from a sample
    full_counts = cKDTree(xyz).query_ball_point(xyz, r, return_length=True)
    assert q.n_solitary == int((full_counts <= 15).sum()) == 8
    # the sampled scores stay close to the scores from every point (covariances do not depend on density)
    q_all = M.map_quality(xyz, radius_m=r, max_query_points=2000, target_neighbors=None)
    q_s = M.map_quality(xyz, radius_m=r, max_query_points=2000, target_neighbors=64)
    assert q_all.cloud_step == 1 and q_s.cloud_step > 1
    assert q_s.mean_map_entropy == pytest.approx(q_all.mean_map_entropy, abs=0.05)
    assert q_s.mean_plane_variance_m2 == pytest.approx(q_all.mean_plane_variance_m2, rel=0.1)
