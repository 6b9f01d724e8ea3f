"""LUM on metascans: a known small motion between two metascans is recovered to 1e-6."""

from __future__ import annotations

import numpy as np
import pytest

from slam import se3
from slam.ctslam import geometry as geo
from slam.ctslam.lum import EdgeSet, _move, edge_statistics, lum_iteration, register_metascans, solve_graph
from slam.ctslam.metascans import Metascan, metascan_windows, spread_corrections
from slam.ctslam.params import SlamParams


def _box_points(rng, n=4000):
    """Points on the inside of a 6 x 5 x 3 m box with two inner boxes (planes in all directions)."""
    pts, nrm = [], []
    for axis in range(3):
        for _side, val in ((0, 0.0), (1, [6.0, 5.0, 3.0][axis])):
            p = rng.uniform([0, 0, 0], [6, 5, 3], (n // 6, 3))
            p[:, axis] = val
            nn = np.zeros((len(p), 3))
            nn[:, axis] = 1.0
            pts.append(p)
            nrm.append(nn)
    p = np.concatenate(pts) - [3.0, 2.5, 1.5]
    return p, np.concatenate(nrm)


def _moved_pair(seed: int, t_b: float):
    """Two metascans of the same box (points, normals), the second at time t_b after a small
    rigid motion; also returns the box's points."""
    P, n = _box_points(np.random.default_rng(seed))
    a = Metascan(np.arange(len(P)), P.copy(), np.zeros(len(P)), 0.0, n.copy(), None)
    b = Metascan(np.arange(len(P)), P.copy(), np.full(len(P), t_b), t_b, n.copy(), None)
    _move(b, geo.motion_matrix(np.array([0.004, -0.003, 0.002, 0.001, -0.0015, 0.002])))
    return [a, b], P


@pytest.mark.parametrize("metric", ["point", "plane"])
def test_two_metascans_known_motion(metric):
    scans, P = _moved_pair(0, 100.0)  # metascan b = the same surfaces seen after a small rigid motion
    for _ in range(8):
        edges, _ = lum_iteration(scans, td=4.0, d_max=0.25, n_query=len(P), min_pairs=10, workers=1, metric=metric)
        assert len(edges.ab) == 1
        d = solve_graph(2, edges)
        np.testing.assert_array_equal(d[0], 0.0)  # the first metascan is fixed
        _move(scans[1], geo.motion_matrix(d[1]))
    # exact correspondences (identical samples): b is brought back onto a
    np.testing.assert_allclose(scans[1].xyz, P, atol=1e-6)


def _register_pair(params):
    """Two metascans 1 s apart seeing the same box, the second after a small motion; returns the
    second's correction from LUM (no sequential pass)."""
    scans, _ = _moved_pair(3, 1.0)
    T_rep = np.repeat(np.eye(4)[None], 2, axis=0)
    reg = register_metascans(scans, T_rep, np.array([0.0, 1.0]), params, (1.0,), sequential=False)
    return reg.E[1]


def test_lum_uses_its_own_smoothness_sigma():
    base = {"pairs.td_s": 0.5, "metascans.iterations": 4, "metascans.queries": 2000, "workers": 1}
    stiff = {"metascans.smooth_sigma_m": 1e-6, "metascans.smooth_sigma_rad": 1e-7}
    soft = {"prior.vel_sigma_m": 1.0, "prior.vel_sigma_rad": 1.0}
    unset = {"metascans.smooth_sigma_m": None, "metascans.smooth_sigma_rad": None}  # LUM takes the prior's
    free = _register_pair(SlamParams().with_overrides({**base, **soft, **unset}))
    held = _register_pair(SlamParams().with_overrides({**base, **soft, **stiff}))
    fallback = _register_pair(
        SlamParams().with_overrides({**base, **unset, "prior.vel_sigma_m": 1e-6, "prior.vel_sigma_rad": 1e-7})
    )
    # weak smoothness: LUM follows the data and undoes the motion (about 5 mm, 2 mrad)
    assert np.linalg.norm(free[:3, 3]) > 3e-3
    # a stiff LUM sigma holds the metascans together whatever the semi-rigid sigma is ...
    assert np.linalg.norm(held[:3, 3]) < 0.1 * np.linalg.norm(free[:3, 3])
    # ... and without its own sigma LUM takes the semi-rigid one
    np.testing.assert_allclose(fallback, held, atol=1e-12)


def test_edge_statistics_formula():
    rng = np.random.default_rng(1)
    u = rng.normal(0, 2, (50, 3))
    Z = rng.normal(0, 0.01, (50, 3))
    H, g, zz = geo.moments_to_normal(geo.pair_moments(u, Z).sum(0, keepdims=True))
    Dbar, s2 = edge_statistics(H, g, zz, np.array([50.0]))
    M = geo.point_jacobian(u)
    np.testing.assert_allclose(Dbar[0], np.linalg.solve(H[0], g[0]), rtol=1e-9)
    resid = Z - np.einsum("pij,j->pi", M, Dbar[0])
    np.testing.assert_allclose(s2[0], np.sum(resid**2) / (2 * 50 - 3), rtol=1e-9)


def test_pose_graph_chain_and_unlinked_metascan():
    # three metascans: 0-2 linked by data asking for delta_0 - delta_2 = -Dbar; 1 unlinked rides along
    H = np.eye(6)[None] * 100.0
    D = np.array([0.01, 0, 0, 0, 0, 0.002])
    edges = EdgeSet(np.array([[0, 2]]), H, (H[0] @ D)[None], np.array([1e-4]), np.array([100.0]))
    d = solve_graph(3, edges)
    np.testing.assert_allclose(d[2], D, atol=1e-6)
    np.testing.assert_allclose(d[1], D / 2, atol=1e-6)  # the weak chain: halfway


def test_windows_cover_every_profile():
    for N, k, l in [(12321, 400, 400), (15194, 100, 200), (8400, 4200, 4200), (8400, 250, 500), (7, 3, 3), (10, 1, 1)]:
        w = metascan_windows(N, k, l)
        cover = np.zeros(N, int)
        for s, e in zip(w.start, w.stop):
            cover[s:e] += 1
        assert cover.min() >= 1, (N, k, l)
        assert np.all((w.rep >= w.start) & (w.rep < w.stop))
        assert np.all(np.diff(w.rep) > 0)


def test_spread_corrections_interpolates_and_holds():
    E = se3.make_T(np.repeat(np.eye(3)[None], 2, 0), np.array([[0.0, 0, 0], [1.0, 0, 0]]))
    out = spread_corrections(E, np.array([1.0, 3.0]), np.array([0.0, 1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_allclose(out[:, 0, 3], [0.0, 0.0, 0.5, 1.0, 1.0])
