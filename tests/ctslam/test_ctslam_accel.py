"""The second-order smoothness term (``semirigid.accel_terms``) against finite differences, and
its place in the sparse system and the banded preconditioner."""

from __future__ import annotations

import numpy as np
import pytest

from slam import se3
from slam.ctslam import geometry as geo
from slam.ctslam.params import SlamParams
from slam.ctslam.semirigid import BandPreconditioner, accel_terms, smoothness_terms, solve_system
from tests.ctslam.test_ctslam_solver import _banded_dense, _system


def _traj(rng, N):
    t = np.cumsum(rng.uniform(0.02, 0.06, N))
    pos = np.stack([np.cos(t), np.sin(2 * t), 0.3 * t], axis=1)
    T = se3.make_T(se3.R_from_rotvec(np.stack([t, -0.5 * t, 0.2 * t], axis=1)), pos)
    T0 = geo.apply_motion(rng.normal(0, 1e-4, (N, 6)), T)
    return T, T0, t


def _s_of(delta, T, T0, stamps):
    """The second-order residuals at poses G(delta) T, from the first-order ones (independent path)."""
    _, _, _, r = smoothness_terms(geo.apply_motion(delta, T), T0, stamps, 1.0, 1.0)
    dt = np.diff(stamps)
    return r[1:] / dt[1:, None] - r[:-1] / dt[:-1, None]


def _weights(stamps, sm, sr):
    dt = np.diff(stamps)
    tau = 0.5 * (dt[:-1] + dt[1:])
    return np.concatenate([np.full(3, 1 / sm**2), np.full(3, 1 / sr**2)])[None, :] / tau[:, None]


def test_residual_is_the_change_of_the_correction_velocity():
    rng = np.random.default_rng(0)
    N = 9
    T, T0, stamps = _traj(rng, N)
    s = accel_terms(T, T0, stamps, 0.1, 0.01)[4]
    np.testing.assert_allclose(s, _s_of(np.zeros((N, 6)), T, T0, stamps), atol=1e-12)
    # a constant drift of the input (translation growing linearly in time) costs nothing ...
    drift = stamps[:, None] * np.array([0.01, -0.02, 0.005])
    Td = T.copy()
    Td[:, :3, 3] += drift
    assert np.abs(accel_terms(Td, T, stamps, 0.1, 0.01)[4][:, :3]).max() < 1e-12
    # ... while the first-order term charges it
    assert np.abs(smoothness_terms(Td, T, stamps, 0.1, 0.01)[3][:, :3]).max() > 1e-4


def test_blocks_are_gauss_newton_of_the_residual():
    rng = np.random.default_rng(1)
    N = 7
    T, T0, stamps = _traj(rng, N)
    sm, sr = 0.05, 0.02
    diag, sub, sub2, rhs, s = accel_terms(T, T0, stamps, sm, sr)
    # Jacobian of s (N-2, 6) w.r.t. all deltas (N, 6) by central differences
    h = 1e-7
    J = np.zeros(((N - 2) * 6, N * 6))
    for i in range(N):
        for k in range(6):
            d = np.zeros((N, 6))
            d[i, k] = h
            J[:, 6 * i + k] = ((_s_of(d, T, T0, stamps) - _s_of(-d, T, T0, stamps)) / (2 * h)).ravel()
    W = _weights(stamps, sm, sr).ravel()
    H = J.T @ (W[:, None] * J)
    g = -J.T @ (W * s.ravel())
    dense = _banded_dense(diag, sub, sub2)
    # first order in the residual (log(E exp(x)) ~ r + x): relative error of the order of |r|
    np.testing.assert_allclose(dense, H, rtol=0, atol=2e-3 * np.abs(H).max())
    np.testing.assert_allclose(rhs.ravel(), g, rtol=0, atol=2e-3 * np.abs(g).max())


def test_system_with_second_order_term_is_spd_and_solvers_agree():
    traj = _traj(np.random.default_rng(2), 90)
    A, b, parts = _system(P=2000, seed=2, accel=(0.01, 0.003), traj=traj)
    Ad = A.toarray()
    np.testing.assert_allclose(Ad, Ad.T, atol=1e-10 * np.abs(Ad).max())
    assert np.linalg.eigvalsh(Ad).min() > 0
    # the second sub-diagonal is in the matrix
    i = 10
    np.testing.assert_allclose(
        Ad[6 * (i + 1) : 6 * (i + 2), 6 * (i - 1) : 6 * i],
        parts.sub2[i] + _off(parts.off_ij, parts.off_H, i + 2, i),
        atol=1e-9 * np.abs(Ad).max(),
    )
    x_dense = np.linalg.solve(Ad, b)
    for method, coarse in (("splu", 0), ("cg", 0), ("cg", 10)):
        x, info = solve_system(A, b, parts, method, 1e-10, 3000, coarse)
        np.testing.assert_allclose(x, x_dense, atol=1e-6 * np.abs(x_dense).max(), err_msg=f"{method} {coarse}")
    # the banded preconditioner is the exact inverse of the pentadiagonal part
    band = BandPreconditioner(parts.diag[1:], parts.sub[1:], parts.sub2[1:])
    B = _banded_dense(parts.diag[1:], parts.sub[1:], parts.sub2[1:])
    r = np.random.default_rng(3).normal(size=len(B))
    np.testing.assert_allclose(band.solve(r), np.linalg.solve(B, r), rtol=1e-8, atol=1e-12)


def _off(oij, oH, i, j):
    """The data block of profile pair (i, j) (zero if none)."""
    for (a, b), H in zip(oij, oH):
        if a == i and b == j:
            return -H
    return np.zeros((6, 6))


def test_accel_sigmas_switch_on_together():
    with pytest.raises(ValueError, match="acc_sigma_m and acc_sigma_rad"):
        SlamParams(prior={"acc_sigma_m": 0.001, "acc_sigma_rad": 0.0})
    SlamParams(prior={"acc_sigma_m": 0.001, "acc_sigma_rad": 0.0001})
    SlamParams(prior={"acc_sigma_m": 0.0, "acc_sigma_rad": 0.0})
