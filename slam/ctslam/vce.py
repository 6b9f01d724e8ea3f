"""Variance components of the semi-rigid system, estimated from the solve (Helmert / Foerstner).

The semi-rigid step is a weighted least-squares problem with groups of observations: the point
pairs (one residual each, variance sigma_pair^2) and the motion priors of the correction, the
first-order one (a random walk: white noise on the correction's velocity, sigma_1 per sqrt(s),
translation and rotation apart) and the second-order one (white noise on its acceleration,
sigma_2 per s^1.5). Their variances decide what the correction follows; they are estimated here
instead of being set (Koch, "Parameter Estimation and Hypothesis Testing", ch. 3.6; Foerstner
1979). For each group g with residuals v_g after the solve, unit-variance weights Pbar_g and
normal-matrix share N_g,

    r_g = n_g - tr(N^-1 N_g),        sigma_g^2 <- v_g^T Pbar_g v_g / r_g,

and the weights 1 / sigma_g^2 are used in the next solve. The traces come from Hutchinson's
estimator, tr(N^-1 N_g) = E[z^T N_g N^-1 z] over random +-1 vectors z: each N^-1 z is one more
right-hand side of the solve that the iteration does anyway (:func:`~slam.ctslam.semirigid.block_pcg`),
and z^T N_g y = (A_g z)^T P_g (A_g y) needs only the group's Jacobian products, never N_g.

In the Gaussian-process view (Barfoot, State Estimation for Robotics, continuous-time estimation)
sigma_1^2 and sigma_2^2 are the power spectral densities of a white-noise-on-velocity and a
white-noise-on-acceleration motion model of the correction; their sum covers drifts, waves and
kinks. A constant drift costs the second-order prior nothing, a wave both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.ctslam.semirigid import JUMP_WEIGHT, _links

GROUPS = ("pair", "vel_m", "vel_rad", "acc_m", "acc_rad")
"""The variance groups: point pairs, first-order prior (translation, rotation), second-order prior."""


@dataclass(frozen=True)
class PriorJacobians:
    """The linearised prior residuals at the current trajectory (N profiles).

    r1 (N-1, 6), Jn (N-1, 6, 6), Jp (N-1, 6, 6): first-order residual of link i and its Jacobians
    by delta_{i+1} and delta_i; dt (N-1,) s. s2 (N-2, 6), Ja, Jb, Jc (N-2, 6, 6): second-order
    residual of profile i+1 and its Jacobians by delta_i, delta_{i+1}, delta_{i+2}; tau (N-2,) s.
    cut (N-1,) bool: links across a jump of the input.
    """

    r1: np.ndarray
    Jn: np.ndarray
    Jp: np.ndarray
    dt: np.ndarray
    s2: np.ndarray
    Ja: np.ndarray
    Jb: np.ndarray
    Jc: np.ndarray
    tau: np.ndarray
    cut: np.ndarray

    @classmethod
    def at(cls, T: np.ndarray, T0: np.ndarray, stamps_s: np.ndarray, cut: np.ndarray | None) -> PriorJacobians:
        r, Jn, Jp, dt = _links(T, T0, stamps_s)
        a, b = 1.0 / dt[:-1], 1.0 / dt[1:]
        s2 = r[1:] * b[:, None] - r[:-1] * a[:, None]
        Ja = -Jp[:-1] * a[:, None, None]
        Jb = Jp[1:] * b[:, None, None] - Jn[:-1] * a[:, None, None]
        Jc = Jn[1:] * b[:, None, None]
        tau = 0.5 * (dt[:-1] + dt[1:])
        cut = np.zeros(len(dt), dtype=bool) if cut is None else np.asarray(cut, dtype=bool)
        return cls(r, Jn, Jp, dt, s2, Ja, Jb, Jc, tau, cut)

    def first(self, x: np.ndarray, with_residual: bool) -> np.ndarray:
        """(N-1, 6[, K]) first-order residuals after the step x (N, 6[, K]) (or J x alone)."""
        out = _bmv(self.Jn, x[1:]) + _bmv(self.Jp, x[:-1])
        return out + (self.r1 if x.ndim == 2 else self.r1[..., None]) if with_residual else out

    def second(self, x: np.ndarray, with_residual: bool) -> np.ndarray:
        """(N-2, 6[, K]) second-order residuals after the step x (or J x alone)."""
        out = _bmv(self.Ja, x[:-2]) + _bmv(self.Jb, x[1:-1]) + _bmv(self.Jc, x[2:])
        return out + (self.s2 if x.ndim == 2 else self.s2[..., None]) if with_residual else out

    def unit_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-residual weights at unit variance: 1 / dt (N-1,) and 1 / tau (N-2,), cut links scaled down."""
        w1 = np.where(self.cut, JUMP_WEIGHT, 1.0) / self.dt
        c2 = self.cut[:-1] | self.cut[1:]
        w2 = np.where(c2, JUMP_WEIGHT, 1.0) / self.tau
        return w1, w2

    def counts(self) -> tuple[int, int]:
        """Observations of one component group (translation or rotation): 3 per uncut link / triple."""
        return 3 * int(np.count_nonzero(~self.cut)), 3 * int(np.count_nonzero(~(self.cut[:-1] | self.cut[1:])))


def _bmv(J: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Blockwise J_i @ x_i for J (n, 6, 6) and x (n, 6) or (n, 6, K)."""
    if x.ndim == 2:
        return np.einsum("nij,nj->ni", J, x)
    return np.einsum("nij,njk->nik", J, x)


def pair_rows(pJ: np.ndarray, pi: np.ndarray, pj: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(P[, K]) change of every pair's residual by the step x (N, 6[, K]): J_k . (x_pi - x_pj)."""
    d = x[pi] - x[pj]
    if x.ndim == 2:
        return np.einsum("pi,pi->p", pJ, d)
    return np.einsum("pi,pik->pk", pJ, d)


@dataclass(frozen=True)
class GroupEstimate:
    """One group's figures at one iteration, per world axis for the prior groups ((3,) arrays) and
    scalars for the pairs: residual square sum at unit variance, redundancy, observations, the
    sigma used and the one estimated."""

    omega: np.ndarray
    redundancy: np.ndarray
    n: int
    sigma_used: np.ndarray
    sigma_new: np.ndarray

    def as_dict(self) -> dict:
        return {
            "omega": np.atleast_1d(self.omega).tolist(),
            "redundancy": np.atleast_1d(self.redundancy).tolist(),
            "n": self.n,
            "sigma_used": np.atleast_1d(self.sigma_used).tolist(),
            "sigma_new": np.atleast_1d(self.sigma_new).tolist(),
        }


def estimate_components(
    pJ: np.ndarray,
    e: np.ndarray,
    pi: np.ndarray,
    pj: np.ndarray,
    x: np.ndarray,
    Z: np.ndarray,
    Y: np.ndarray,
    prior: PriorJacobians,
    sigmas: dict,
    use_accel: bool,
) -> dict[str, GroupEstimate]:
    """New variance components from one solve.

    Parameters
    ----------
    pJ : (P, 6) pair Jacobian rows (n, u x n); e : (P,) pair residuals before the step, m.
    pi, pj : (P,) profiles of the pair's query and target.
    x : (N, 6) the step (profile 0: zeros).
    Z, Y : (N, 6, K) the probe vectors and N^-1 applied to them (profile 0: zeros).
    prior : the prior's Jacobians at the linearisation point.
    sigmas : the standard deviations used in this solve, keys :data:`GROUPS`; the pairs' a scalar,
        the priors' one per world axis ((3,), or a scalar for all three).
    use_accel : whether the second-order prior is part of the system.

    Returns
    -------
    {group: GroupEstimate}: the pairs as one component, each prior group per world axis (its
    translation or rotation residual's x, y, z component).
    """
    K = Z.shape[2]
    out: dict[str, GroupEstimate] = {}
    v = e + pair_rows(pJ, pi, pj, x)
    dz, dy = pair_rows(pJ, pi, pj, Z), pair_rows(pJ, pi, pj, Y)
    s = float(sigmas["pair"])
    t = float(np.einsum("pk,pk->", dz, dy)) / (K * s * s)
    out["pair"] = _group(np.float64(v @ v), np.float64(len(v) - t), len(v), np.float64(s))
    w1, w2 = prior.unit_weights()
    n1, n2 = prior.counts()
    v1 = prior.first(x, True)
    z1, y1 = prior.first(Z, False), prior.first(Y, False)
    groups = [("vel_m", slice(0, 3), v1, z1, y1, w1, n1), ("vel_rad", slice(3, 6), v1, z1, y1, w1, n1)]
    if use_accel:
        v2 = prior.second(x, True)
        z2, y2 = prior.second(Z, False), prior.second(Y, False)
        groups += [("acc_m", slice(0, 3), v2, z2, y2, w2, n2), ("acc_rad", slice(3, 6), v2, z2, y2, w2, n2)]
    for name, sl, vv, zz, yy, w, n in groups:
        s = np.broadcast_to(np.asarray(sigmas[name], dtype=float), (3,))
        omega = np.einsum("n,ni,ni->i", w, vv[:, sl], vv[:, sl])
        t = np.einsum("n,nik,nik->i", w, zz[:, sl], yy[:, sl]) / (K * s * s)
        out[name] = _group(omega, (n // 3) - t, n // 3, s)
    return out


def _group(omega, redundancy, n: int, sigma_used) -> GroupEstimate:
    # a redundancy near zero (the component's residuals are all explained by the unknowns) carries
    # no information about its variance: keep the one used
    omega, redundancy, sigma_used = (np.asarray(a, dtype=float) for a in (omega, redundancy, sigma_used))
    ok = redundancy > 1e-3 * max(n, 1)
    new = np.where(ok, np.sqrt(np.maximum(omega, 0.0) / np.where(ok, redundancy, 1.0)), sigma_used)
    return GroupEstimate(omega, redundancy, n, sigma_used, new)
