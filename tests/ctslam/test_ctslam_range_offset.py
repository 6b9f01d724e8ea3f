"""The range offset (scanner bias) as an unknown of the semi-rigid step, the mixed-pixel filter
and the neighbourhood means of the pairs."""

from __future__ import annotations

import numpy as np
import pytest

from slam.ctslam.normals import estimate_normals
from slam.ctslam.pairs import depth_edges
from slam.ctslam.semirigid import data_terms, range_offset_terms, solve_system
from tests.ctslam.test_ctslam_solver import _system


def _pairs(rng, N=5, P=60):
    pi = rng.integers(1, N, P)
    pj = rng.integers(0, N, P)
    p = rng.normal(0, 2, (P, 3))
    q = p + rng.normal(0, 0.02, (P, 3))
    dp = rng.normal(0, 1, (P, 3))
    dq = rng.normal(0, 1, (P, 3))
    dp /= np.linalg.norm(dp, axis=1, keepdims=True)
    dq /= np.linalg.norm(dq, axis=1, keepdims=True)
    n = rng.normal(0, 1, (P, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.5, 2.0, P) * 1e4
    return N, pi, pj, p, q, dp, dq, n, w


@pytest.mark.parametrize("metric", ["point", "plane"])
def test_range_offset_terms_match_finite_differences(metric):
    """An offset beta moves every point by -beta along its ray: the energy's derivatives in beta
    (h = half its curvature, e = half its slope) and the coupling C (minus the change of the
    pose rows' right-hand side per unit beta) against central differences."""
    rng = np.random.default_rng(7)
    N, pi, pj, p, q, dp, dq, n, w = _pairs(rng)
    nq = n if metric == "plane" else None
    C, h, e = range_offset_terms(p, q, dp, dq, pi, pj, w, N, metric, nq)

    def energy(beta):
        Z = (p - beta * dp) - (q - beta * dq)
        r2 = np.einsum("pi,pi->p", n, Z) ** 2 if metric == "plane" else np.einsum("pi,pi->p", Z, Z)
        return float(np.sum(w * r2))

    hh = 1e-4
    assert 0.5 * (energy(hh) - energy(-hh)) / (2 * hh) == pytest.approx(e, rel=1e-6)
    assert 0.5 * (energy(hh) - 2 * energy(0.0) + energy(-hh)) / hh**2 == pytest.approx(h, rel=1e-4)

    # C is the Gauss-Newton cross term J_delta^T J_beta; the derivative of the pose rows also holds
    # residual x (change of J_delta), which vanishes for pairs that coincide: check C there
    C0, _, _ = range_offset_terms(p, p, dp, dq, pi, pj, w, N, metric, nq)

    def rhs(beta):
        return data_terms(p - beta * dp, p - beta * dq, pi, pj, w, N, metric, nq)[1]

    np.testing.assert_allclose(-(rhs(hh) - rhs(-hh)) / (2 * hh), C0, rtol=1e-5, atol=1e-6 * np.abs(C0).max())
    # and C changes with the pairs' midpoints only (the translation rows not at all)
    np.testing.assert_allclose(C[:, :3], C0[:, :3], rtol=1e-12, atol=1e-9 * np.abs(C0).max())


def test_several_right_hand_sides_solve_like_one_each():
    A, b, parts = _system()
    rng = np.random.default_rng(2)
    B = np.stack([b, rng.normal(0, 1, len(b))], axis=1)
    for method in ("cg", "splu"):
        X, info = solve_system(A, B, parts, method, 1e-10, 2000, 0)
        for c in range(2):
            x, _ = solve_system(A, B[:, c], parts, method, 1e-10, 2000, 0)
            np.testing.assert_allclose(X[:, c], x, rtol=1e-7, atol=1e-9 * np.abs(x).max())
        assert X.shape == B.shape and info["relative_residual"] < 1e-8


def test_depth_edges_flag_the_floating_beam_only():
    r = np.array(
        [
            [2.0, 2.0, 2.0, 2.0, 2.6, 3.2, 3.2, 3.2, 3.2],  # a mixed pixel between 2.0 and 3.2 m (beam 4)
            [2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 2.6, 2.7, 2.8],  # a slanted plane: steps of 0.1 m everywhere
            [2.0, 2.0, 2.0, 2.0, 3.2, 3.2, 3.2, 3.2, 3.2],  # a clean step edge: both sides are real surfaces
            [2.0, 2.0, np.nan, 2.0, 2.6, 3.2, 3.2, 3.2, 3.2],  # as row 0 with a missing return two beams away
            [2.0, 2.0, 2.0, np.nan, 2.6, 3.2, 3.2, 3.2, 3.2],  # a missing neighbour: not judged
            [2.0, 2.0, 2.0, 2.0, 2.03, 2.06, 2.06, 2.06, 2.06],  # a step below the threshold
        ]
    )
    got = depth_edges(r, 0.05)
    expect = np.zeros_like(got)
    expect[0, 4] = True
    np.testing.assert_array_equal(got[[0, 1, 2, 4, 5]], expect[[0, 1, 2, 4, 5]])
    # the outward gap of beam 3 is NaN there: not judged either
    assert not got[3].any()
    assert not depth_edges(r, 0.0).any()


def test_neighbourhood_means_lie_closer_to_the_surface_than_the_points():
    rng = np.random.default_rng(4)
    P = 4000
    xyz = np.column_stack([rng.uniform(0, 2, P), rng.uniform(0, 2, P), rng.normal(0, 0.006, P)])  # plane z = 0
    t = np.sort(rng.uniform(0, 1, P))
    n, ok, cen = estimate_normals(xyz, t, xyz, t, 0.2, k=24, window_s=2.0, return_centroids=True)
    assert ok.mean() > 0.9
    assert np.abs(n[ok, 2]).min() > 0.99
    # the mean of ~24 neighbours: noise down by about sqrt(24)
    assert np.std(cen[ok, 2]) < 0.4 * np.std(xyz[ok, 2])
