"""Variance components of the semi-rigid system: Hutchinson redundancies against exact traces."""

from __future__ import annotations

import numpy as np
import pytest

from slam import se3
from slam.ctslam import geometry as geo
from slam.ctslam.semirigid import SystemParts, accel_terms, assemble, data_terms, smoothness_terms
from slam.ctslam.vce import PriorJacobians, estimate_components

SIG = {"pair": 0.01, "vel_m": 0.003, "vel_rad": 0.0005, "acc_m": 0.01, "acc_rad": 0.001}


def _problem(N=90, P=2500, seed=0):
    rng = np.random.default_rng(seed)
    t = 0.02 * np.arange(N)
    T0 = se3.make_T(
        se3.R_from_rotvec(np.stack([2 * t, 0 * t, 0.3 * t], axis=1)), np.stack([np.cos(t), np.sin(t), 0.1 * t], axis=1)
    )
    T = geo.apply_motion(rng.normal(0, [1e-3] * 3 + [1e-4] * 3, (N, 6)), T0)
    pi, pj = rng.integers(0, N, P), rng.integers(0, N, P)
    keep = np.abs(pi - pj) > 5
    pi, pj = pi[keep], pj[keep]
    Xq = rng.normal(0, 2, (len(pi), 3))
    Xt = Xq + rng.normal(0, 0.01, (len(pi), 3))
    nq = rng.normal(size=(len(pi), 3))
    nq /= np.linalg.norm(nq, axis=1, keepdims=True)
    return t, T0, T, pi, pj, Xq, Xt, nq


def _or(s, big):
    return big if s is None else np.where(np.isnan(np.asarray(s, dtype=float)), big, s)


def _normal_matrix(t, T0, T, pi, pj, Xq, Xt, nq, sig):
    """The dense normal matrix and rhs; a sigma of None leaves its group out."""
    N = len(T)
    w = 0.0 if sig["pair"] is None else 1 / sig["pair"] ** 2
    dd, rd, oij, oH = data_terms(Xq, Xt, pi, pj, w, N, "plane", nq)
    big = 1e12
    ds, sub, rs, _ = smoothness_terms(T, T0, t, _or(sig["vel_m"], big), _or(sig["vel_rad"], big))
    da, sa, s2, ra, _ = accel_terms(T, T0, t, _or(sig["acc_m"], big), _or(sig["acc_rad"], big))
    A, b = assemble(SystemParts(dd + ds + da, sub + sa, oij, oH, rd + rs + ra, s2))
    return A.toarray(), b


def _pad(N):
    """(6 (N-1)[, K]) free unknowns -> (N, 6[, K]) with profile 0's zeros."""

    def pad(v):
        r = v.reshape((N - 1, 6) + v.shape[1:])
        return np.concatenate([np.zeros((1,) + r.shape[1:]), r])

    return pad


def test_hutchinson_redundancies_match_the_exact_traces():
    prob = _problem()
    t, T0, T, pi, pj, Xq, Xt, nq = prob
    N = len(T)
    A, b = _normal_matrix(*prob, SIG)
    Ainv = np.linalg.inv(A)
    K = 256
    Z = np.random.default_rng(1).choice([-1.0, 1.0], (len(b), K))
    Y = Ainv @ Z
    x = Ainv @ b
    pad = _pad(N)
    u = 0.5 * (Xq + Xt)
    pJ = np.concatenate([nq, geo.cross(u, nq)], axis=1)
    e = np.einsum("pi,pi->p", nq, Xq - Xt)
    est = estimate_components(pJ, e, pi, pj, pad(x), pad(Z), pad(Y), PriorJacobians.at(T, T0, t, None), SIG, True)
    # exact: tr(A^-1 N_g), N_g the group's share alone
    nothing = {g: None for g in SIG}
    A0, _ = _normal_matrix(*prob, nothing)
    total = 0.0
    for g in SIG:
        Ag, _ = _normal_matrix(*prob, {**nothing, g: SIG[g]})
        tr = float(np.trace(Ainv @ (Ag - A0)))
        total += tr
        n_all = est[g].n * (1 if g == "pair" else 3)
        exact_r = n_all - tr
        assert float(np.sum(est[g].redundancy)) == pytest.approx(exact_r, abs=0.05 * n_all), g
    # the shares of all groups add up to the number of unknowns
    assert total == pytest.approx(6 * (N - 1), rel=1e-6)
    # and one world axis of one prior group on its own
    for g, axis in (("vel_m", 2), ("acc_rad", 0)):
        alone = np.full(3, np.nan)
        alone[axis] = SIG[g]
        Ag, _ = _normal_matrix(*prob, {**nothing, g: alone})
        exact_r = est[g].n - float(np.trace(Ainv @ (Ag - A0)))
        assert est[g].redundancy[axis] == pytest.approx(exact_r, abs=0.05 * est[g].n), (g, axis)


def test_each_component_is_its_square_sum_over_its_redundancy():
    prob = _problem(N=40, P=800, seed=3)
    t, T0, T, pi, pj, Xq, Xt, nq = prob
    N = len(T)
    A, b = _normal_matrix(*prob, SIG)
    Z = np.random.default_rng(2).choice([-1.0, 1.0], (len(b), 16))
    Y = np.linalg.solve(A, Z)
    x = np.linalg.solve(A, b)
    pad = _pad(N)
    u = 0.5 * (Xq + Xt)
    pJ = np.concatenate([nq, geo.cross(u, nq)], axis=1)
    e = np.einsum("pi,pi->p", nq, Xq - Xt)
    est = estimate_components(pJ, e, pi, pj, pad(x), pad(Z), pad(Y), PriorJacobians.at(T, T0, t, None), SIG, True)
    for g, ge in est.items():
        np.testing.assert_allclose(ge.sigma_used, SIG[g])
        ok = ge.redundancy > 1e-3 * ge.n
        np.testing.assert_allclose(ge.sigma_new[ok], np.sqrt(ge.omega[ok] / ge.redundancy[ok]))
        np.testing.assert_allclose(ge.sigma_new[~ok], np.broadcast_to(SIG[g], np.shape(ge.sigma_new))[~ok])
    assert est["vel_m"].sigma_new.shape == (3,) and np.ndim(est["pair"].sigma_new) == 0
