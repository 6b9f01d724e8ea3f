"""The sparse semi-rigid system: SPD, and every solver gives the dense solution."""

from __future__ import annotations

import numpy as np
import pytest

from slam import se3
from slam.ctslam import geometry as geo
from slam.ctslam.semirigid import (
    BandPreconditioner,
    SystemParts,
    TwoLevelPreconditioner,
    accel_terms,
    assemble,
    data_terms,
    smoothness_terms,
    solve_system,
)


def _banded_dense(diag, sub, sub2=None):
    """The dense symmetric matrix of diagonal blocks (n, 6, 6), sub-diagonal blocks (n-1, 6, 6)
    (block (i+1, i)) and, if given, second sub-diagonal blocks (n-2, 6, 6) (block (i+2, i))."""
    n = len(diag)
    D = np.zeros((6 * n, 6 * n))
    for i in range(n):
        D[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] = diag[i]
    for k, blocks in enumerate([sub] if sub2 is None else [sub, sub2], start=1):
        for i in range(n - k):
            D[6 * (i + k) : 6 * (i + k + 1), 6 * i : 6 * i + 6] = blocks[i]
            D[6 * i : 6 * i + 6, 6 * (i + k) : 6 * (i + k + 1)] = blocks[i].T
    return D


def _system(N=120, P=3000, seed=0, accel=None, traj=None):
    """A semi-rigid system with long-range pairs only; ``accel`` = (sigma_m, sigma_rad) adds the
    second-order smoothness term; ``traj`` = (T, T0, stamps) replaces the built-in trajectory."""
    rng = np.random.default_rng(seed)
    if traj is None:
        t = np.linspace(0, 1, N)
        pos = np.stack([np.cos(3 * t), np.sin(3 * t), 0.2 * t], axis=1)
        T = se3.make_T(se3.R_from_rotvec(np.stack([t, 0.5 * t, -t], axis=1)), pos)
        T0 = geo.apply_motion(rng.normal(0, 1e-3, (N, 6)), T)
        stamps = 0.02 * np.arange(N)
    else:
        T, T0, stamps = traj
        N = len(T)
    pi = rng.integers(N // 2, N, P)
    pj = rng.integers(0, N // 3, P)  # long-range pairs only (far apart in time)
    p = rng.normal(0, 2, (P, 3))
    q = p + rng.normal(0, 0.01, (P, 3))
    n = rng.normal(0, 1, (P, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dd, rd, oij, oH = data_terms(p, q, pi, pj, 1e4, N, "plane", n)
    ds, sub, rs, _ = smoothness_terms(T, T0, stamps, 0.003, 0.001)
    sub2 = None
    if accel is not None:
        da, suba, sub2, ra, _ = accel_terms(T, T0, stamps, *accel)
        ds, sub, rs = ds + da, sub + suba, rs + ra
    parts = SystemParts(dd + ds, sub, oij, oH, rd + rs, sub2)
    A, b = assemble(parts)
    return A, b, parts


def test_assembled_matrix_matches_the_blocks():
    A, b, parts = _system(N=8, P=40)
    Ad = A.toarray()
    dense = _banded_dense(parts.diag, parts.sub)
    for (i, j), H in zip(parts.off_ij, parts.off_H):
        dense[6 * i : 6 * i + 6, 6 * j : 6 * j + 6] -= H
        dense[6 * j : 6 * j + 6, 6 * i : 6 * i + 6] -= H.T
    np.testing.assert_allclose(Ad, dense[6:, 6:], atol=1e-12 * np.abs(dense).max())
    np.testing.assert_allclose(b, parts.rhs[1:].ravel())


def test_spd_and_solvers_agree_with_dense():
    A, b, parts = _system()
    Ad = A.toarray()
    np.testing.assert_allclose(Ad, Ad.T, atol=1e-10 * np.abs(Ad).max())
    assert np.linalg.eigvalsh(Ad).min() > 0
    x_dense = np.linalg.solve(Ad, b)
    scale = np.abs(x_dense).max()
    for method, coarse in (("splu", 0), ("cg", 0), ("cg", 10)):
        x, info = solve_system(A, b, parts, method, 1e-10, 2000, coarse)
        np.testing.assert_allclose(x, x_dense, atol=1e-6 * scale, err_msg=f"{method} coarse={coarse}")
        assert info["relative_residual"] < 1e-8


def test_band_solve_is_exact_and_two_level_helps():
    A, b, parts = _system()
    band = BandPreconditioner(parts.diag[1:], parts.sub[1:])
    two = TwoLevelPreconditioner(A, parts.diag[1:], parts.sub[1:], 10)
    n = A.shape[0]
    _, i1 = solve_system(A, b, parts, "cg", 1e-8, 2000, 0)
    _, i2 = solve_system(A, b, parts, "cg", 1e-8, 2000, 10)
    assert i2["iterations"] < i1["iterations"]
    # the band solve is exact for the block-tridiagonal part
    B = _banded_dense(parts.diag[1:], parts.sub[1:])
    r = np.random.default_rng(1).normal(size=n)
    np.testing.assert_allclose(band.solve(r), np.linalg.solve(B, r), rtol=1e-8, atol=1e-12)
    assert two.K >= 2


def test_block_cg_solves_every_column_like_one_solve_each():
    from slam.ctslam.semirigid import block_pcg

    A, b, parts = _system(N=60, P=800, accel=(0.01, 0.003))
    rng = np.random.default_rng(2)
    B = np.column_stack([b, rng.normal(size=len(b)), np.zeros(len(b))])  # a zero column stays zero
    band = BandPreconditioner(parts.diag[1:], parts.sub[1:], parts.sub2[1:])
    X, its, conv = block_pcg(A, B, band.solve, np.array([1e-10, 1e-10, 1e-10]), 2000)
    Ad = A.toarray()
    exact = np.linalg.solve(Ad, B)
    # each column to its own tolerance on the residual (the error is the residual times the condition)
    res = np.linalg.norm(Ad @ X - B, axis=0)
    assert np.all(res[:2] <= 1e-10 * np.linalg.norm(B[:, :2], axis=0)), res
    np.testing.assert_allclose(X, exact, atol=1e-4 * np.abs(exact).max())
    assert conv.all() and its[2] == 0
    # a looser tolerance for one column stops it earlier, the others go on
    _, its2, _ = block_pcg(A, B[:, :2], band.solve, np.array([1e-10, 1e-2]), 2000)
    assert its2[1] < its2[0]


@pytest.mark.parametrize("accel", [(0.01, 0.003), None])
def test_knot_system_is_the_projection_of_the_profile_system(accel):
    from slam.ctslam.semirigid import KnotMap

    N = 57
    A, b, parts = _system(N=N, P=600, accel=accel)
    stamps = 0.02 * np.arange(N)
    km = KnotMap.build(stamps, 0.1)
    assert km.K == 13 and km.P.shape == (6 * (N - 1), 6 * (km.K - 1))
    Ak, bk, kparts = km.reduce(parts)
    P = km.P.toarray()
    np.testing.assert_allclose(Ak.toarray(), P.T @ A.toarray() @ P, atol=1e-9 * np.abs(A.toarray()).max())
    np.testing.assert_allclose(bk, P.T @ b, atol=1e-12 * np.abs(b).max())
    # the band of the knot system, as the preconditioner takes it (entry 0 = the fixed knot)
    D = _banded_dense(kparts.diag[1:], kparts.sub[1:], kparts.sub2[1:] if accel else None)
    band = np.abs(np.subtract.outer(np.arange(6 * (km.K - 1)) // 6, np.arange(6 * (km.K - 1)) // 6)) <= (
        2 if accel else 1
    )
    np.testing.assert_allclose(D, np.where(band, Ak.toarray(), 0.0), atol=1e-9 * np.abs(D).max())
    # every profile's step is the linear interpolation in time of its two knots' steps
    xk = np.random.default_rng(0).normal(size=6 * (km.K - 1))
    xp = km.expand(xk).reshape(N - 1, 6)
    knots = np.vstack([np.zeros(6), xk.reshape(-1, 6)])  # knot 0 (the first profile's time) is fixed
    for i in (1, 5, 23, N - 1):
        f = stamps[i] / 0.1
        k = min(int(np.floor(f)), km.K - 2)
        np.testing.assert_allclose(xp[i - 1], (1 - (f - k)) * knots[k] + (f - k) * knots[k + 1], atol=1e-12)
    # solved on the knots, the step is the least-squares step restricted to piecewise-linear corrections
    xk_s, _ = solve_system(Ak, bk, kparts, "cg", 1e-12, 2000, 0)
    np.testing.assert_allclose(xk_s, np.linalg.solve(P.T @ A.toarray() @ P, P.T @ b), rtol=1e-6, atol=1e-12)
