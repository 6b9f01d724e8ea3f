"""The linearisation of ct-SLAM against finite differences and explicit sums."""

from __future__ import annotations

import numpy as np
import pytest

from slam import se3
from slam.ctslam import geometry as geo
from slam.ctslam.semirigid import SystemParts, assemble, data_terms, smoothness_terms


def _rand_T(rng, n, spread=1.0):
    return se3.make_T(se3.R_from_rotvec(rng.normal(0, 0.7, (n, 3))), rng.normal(0, spread, (n, 3)))


def test_point_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    p = rng.normal(0, 2, (5, 3))
    M = geo.point_jacobian(p)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        Gp = geo.motion_matrix(d)
        Gm = geo.motion_matrix(-d)
        fd = ((p @ Gp[:3, :3].T + Gp[:3, 3]) - (p @ Gm[:3, :3].T + Gm[:3, 3])) / (2 * h)
        np.testing.assert_allclose(M[:, :, k], fd, atol=1e-8)


def test_adjoint_matches_finite_differences():
    rng = np.random.default_rng(1)
    T = _rand_T(rng, 3)
    A = geo.adjoint_inv(T)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        # T^-1 G(d) T = exp(A d): compare the first-order log of both sides
        L = np.einsum("nij,jk,nkl->nil", se3.inv_T(T), geo.motion_matrix(d), T)
        np.testing.assert_allclose(geo.log_rel(L) / h, A[:, :, k], atol=1e-6)


def test_moments_give_the_explicit_sums():
    rng = np.random.default_rng(2)
    u = rng.normal(0, 3, (40, 3))
    Z = rng.normal(0, 0.05, (40, 3))
    n = rng.normal(0, 1, (40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.5, 2, 40)
    M = geo.point_jacobian(u)
    H, g, zz = geo.moments_to_normal(geo.pair_moments(u, Z, w).sum(0, keepdims=True))
    np.testing.assert_allclose(H[0], np.einsum("p,pki,pkj->ij", w, M, M), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(g[0], np.einsum("p,pki,pk->i", w, M, Z), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(zz[0], np.sum(w * np.sum(Z * Z, 1)))
    J = np.einsum("pki,pk->pi", M, n)
    e = np.sum(n * Z, 1)
    H, g, ee = geo.plane_to_normal(geo.plane_summands(u, Z, n, w).sum(0, keepdims=True))
    np.testing.assert_allclose(H[0], np.einsum("p,pi,pj->ij", w, J, J), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(g[0], np.einsum("p,pi,p->i", w, J, e), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ee[0], np.sum(w * e * e))


def _energy(delta, T, T0, stamps, xs, ps_i, qs_j, pi, pj, w, sm, sr, metric, n_s):
    """The nonlinear semi-rigid energy at poses G(delta_i) T_i (the quantity the system linearises)."""
    Tn = geo.apply_motion(delta, T)
    p = np.einsum("pij,pj->pi", Tn[pi, :3, :3], ps_i) + Tn[pi, :3, 3]
    q = np.einsum("pij,pj->pi", Tn[pj, :3, :3], qs_j) + Tn[pj, :3, 3]
    Z = p - q
    if metric == "point":
        E = w * np.sum(Z * Z)
    else:
        nq = np.einsum("pij,pj->pi", Tn[pj, :3, :3], n_s)
        E = w * np.sum(np.sum(nq * Z, 1) ** 2)
    _, _, _, r = smoothness_terms(Tn, T0, stamps, sm, sr)
    Wd = np.concatenate([np.full(3, 1 / sm**2), np.full(3, 1 / sr**2)])
    E += np.sum(r * r * Wd[None, :] / np.diff(stamps)[:, None])
    return E


def _problem(rng, N=6, P=60, input_offset=0.01, plane=False):
    T = _rand_T(rng, N, 0.5)
    T0 = geo.apply_motion(rng.normal(0, input_offset, (N, 6)), T)  # the input: a little away from T
    stamps = np.cumsum(rng.uniform(0.01, 0.03, N))
    pi = rng.integers(0, N, P)
    pj = (pi + rng.integers(1, N, P)) % N
    ps_i = rng.normal(0, 2, (P, 3))
    p_w = np.einsum("pij,pj->pi", T[pi, :3, :3], ps_i) + T[pi, :3, 3]
    n_w = rng.normal(0, 1, (P, 3))
    n_w /= np.linalg.norm(n_w, axis=1, keepdims=True)
    # plane: the pair offset along the target normal (then the normal's own turn has no
    # first-order effect; in general that term is of second order near the solution)
    q_w = p_w + (n_w * rng.normal(0, 0.02, (P, 1)) if plane else rng.normal(0, 0.02, (P, 3)))
    qs_j = np.einsum("pji,pj->pi", T[pj, :3, :3], q_w - T[pj, :3, 3])
    n_s = np.einsum("pji,pj->pi", T[pj, :3, :3], n_w)
    return T, T0, stamps, pi, pj, ps_i, qs_j, p_w, q_w, n_s, n_w


def _fd_grad(f, N, h=1e-7):
    g = np.zeros((N, 6))
    for i in range(N):
        for k in range(6):
            d = np.zeros((N, 6))
            d[i, k] = h
            g[i, k] = (f(d) - f(-d)) / (2 * h)
    return g


@pytest.mark.parametrize("metric", ["point", "plane"])
def test_data_rhs_is_the_negative_half_gradient(metric):
    rng = np.random.default_rng(3)
    N = 6
    T, T0, stamps, pi, pj, ps_i, qs_j, p_w, q_w, n_s, n_w = _problem(rng, N, plane=metric == "plane")
    w = 50.0
    _, rd, _, _ = data_terms(p_w, q_w, pi, pj, w, N, metric, n_w if metric == "plane" else None)
    huge = 1e9  # switch the smoothness term off in the energy
    f = lambda d: _energy(d, T, T0, stamps, None, ps_i, qs_j, pi, pj, w, huge, huge, metric, n_s)
    np.testing.assert_allclose(rd, -0.5 * _fd_grad(f, N), rtol=1e-5, atol=1e-6 * np.abs(rd).max())


def test_smoothness_rhs_is_the_negative_half_gradient():
    rng = np.random.default_rng(4)
    N = 7
    T, T0, stamps, *_ = _problem(rng, N, input_offset=1e-4)
    sm, sr = 0.05, 0.02
    _, _, rs, _ = smoothness_terms(T, T0, stamps, sm, sr)
    f = lambda d: _energy(
        d,
        T,
        T0,
        stamps,
        None,
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros(0, int),
        np.zeros(0, int),
        0.0,
        sm,
        sr,
        "point",
        None,
    )
    # first order in the residual (log(E exp(x)) ~ r + x): relative error of the order of |r|
    np.testing.assert_allclose(rs, -0.5 * _fd_grad(f, N), rtol=2e-3, atol=2e-3 * np.abs(rs).max())


@pytest.mark.parametrize("metric", ["point", "plane"])
def test_system_is_spd_and_gauss_newton_descends(metric):
    rng = np.random.default_rng(5)
    N = 6
    T, T0, stamps, pi, pj, ps_i, qs_j, p_w, q_w, n_s, n_w = _problem(rng, N, plane=metric == "plane")
    w, sm, sr = 50.0, 0.05, 0.02
    dd, rd, oij, oH = data_terms(p_w, q_w, pi, pj, w, N, metric, n_w if metric == "plane" else None)
    ds, sub, rs, _ = smoothness_terms(T, T0, stamps, sm, sr)
    A, b = assemble(SystemParts(dd + ds, sub, oij, oH, rd + rs))
    Ad = A.toarray()
    np.testing.assert_allclose(Ad, Ad.T, atol=1e-9 * np.abs(Ad).max())
    assert np.linalg.eigvalsh(Ad).min() > 0
    x = np.linalg.solve(Ad, b)
    delta = np.zeros((N, 6))
    delta[1:] = x.reshape(N - 1, 6)
    args = (T, T0, stamps, None, ps_i, qs_j, pi, pj, w, sm, sr, metric, n_s)
    e0, e1 = _energy(np.zeros((N, 6)), *args), _energy(delta, *args)
    # the linear model predicts the decrease b.x; the nonlinear energy follows it closely
    assert e1 < e0
    assert (e0 - e1) == pytest.approx(float(b @ x), rel=0.05)
