"""The semi-rigid step: one sparse SPD system over all profile poses.

Unknowns: the global motion delta_i (6,) of every profile i = 1..N-1 (``geometry``); profile 0
fixes the frame. The energy is

    sum_pairs w |Z + M(u) (delta_i - delta_j)|^2  +  sum_i |r_i + J+_i delta_{i+1} + J-_i delta_i|^2_{W_i}

(the smoothness residual r_i and its Jacobians J+-, below and in :func:`smoothness_terms`), minimised
by one Gauss-Newton step per iteration with fresh pairs, with a Levenberg-Marquardt damping of the
step (``damping_m``, ``damping_rad``).

Data. Point pairs (p of profile i, q of profile j) at least td apart in time and at most d_max in
space (:class:`~slam.ctslam.pairs.TimeForest`), Z = p - q, u = (p + q) / 2, weight
w = 1 / pair_sigma^2; point-to-point (|Z|^2, the paper's Eq. 2) or point-to-plane ((n.Z)^2 with
the target's normal n, the default). The blocks are closed-form sums of
the pairs' moments: grouped by profile for the diagonal, by profile pair for the off-diagonal.

Smoothness: what it means. It pulls each consecutive relative motion towards the INPUT's: the
change of the world-frame velocity, (t_{i+1} - t_i) - (t0_{i+1} - t0_i) (metres), and of the
world-frame angular velocity, log(R_{i+1} R_i^T (R0_{i+1} R0_i^T)^T) (radians), between profiles i
and i+1. Weighted as a random walk of the correction, W_i = diag(1 / (smooth_sigma_m^2 dt_i) I3,
1 / (smooth_sigma_rad^2 dt_i) I3) with dt_i the time between the profiles (TIME, not index), it is
a Wiener-process prior on the correction: its cost for a correction c(t) is
int |c'(t)|^2 / sigma^2 dt, independent of the profile rate, nothing for a constant offset and
little for a slow drift (a linear 1 m over 4 min costs ~0.004 / sigma^2), while jitter from
profile to profile is expensive. It remembers the input: over iterations the trajectory cannot
wander away from the input's local shape unless the data ask for it, and where the data are
silent the input's relative motions are kept, the correction bridging linearly between the
constrained neighbours. (The alternative, penalising only the difference of neighbouring
*updates* in each iteration, forgets the input and lets unconstrained stretches drift a little
further every iteration.)

Why world-frame differences: a drift of the position in the world frame changes the world
velocity by the drift's rate only; a rotation offset about the sensor's own axes (the benchmark's
roll / pitch / yaw distortions) changes the world angular velocity by the offset's rate only. In
the sensor frame (T_i^-1 T_{i+1}) instead, a heading offset theta conjugates the fast wrist roll
and changes every relative rotation by about theta times the roll step, so a smoothness term
there fights the very correction it should allow. The price: the world angular velocity is not
invariant under a rotation of a whole stretch in the WORLD frame (it conjugates the roll the
other way round), so such a rotation is resisted in proportion to the roll rate; translations of
stretches are free. A step of the input (a stretch moved as a whole: a glitch) is found by
:func:`input_jumps` and not held.

Strength. The balance is set by ``smooth_sigma_m`` / ``smooth_sigma_rad`` against
``pair_sigma_m`` and the number of pairs per second: at a correction frequency omega the
smoothness costs omega^2 / sigma^2 per second, the data about (pairs per second) / pair_sigma^2.
The defaults (1 mm/sqrt(s), 0.1 mrad/sqrt(s)) keep noise out of the trajectory and let drifts
through; a wave of 0.1-0.2 m/s (the paper's sinusoids) needs about ten times softer values
(the ``*-sine`` presets).

Second order (optional, ``accel_terms``). The first-order term charges a drift: where the data
are weak (the first and last seconds, a standstill, a stretch that sees little) it holds the
correction CONSTANT, so the drift accumulated there is left in and the map ends up offset
against profile 0 by the drift of those seconds. The second-order term penalises the change of
the correction's velocity instead (white noise on its acceleration): an offset and a constant
drift are free, and weakly observed stretches continue the drift of their neighbours. With it
the first-order term can be weak. It adds a second sub-diagonal block (i+2, i) to the system
(``SystemParts.sub2``); the banded preconditioner then has bandwidth 17.

Solve. The system is block-tridiagonal (smoothness, data of each profile with itself) plus
long-range blocks (pairs between profiles far apart in time). Those long-range blocks connect
almost every part of the trajectory with every other (a rotating scanner sees the whole room all
the time), so a sparse Cholesky or LU fills in heavily; the default solver is therefore conjugate
gradients preconditioned with the exact Cholesky factor of the block-tridiagonal part (LAPACK
banded, O(N)). ``solver="splu"`` uses SuperLU with a minimum-degree ordering for comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from slam import se3
from slam.ctslam import geometry as geo
from slam.errors import SlamError


@dataclass
class SystemParts:
    """The semi-rigid normal equations over all N profiles (profile 0 still included).

    diag : (N, 6, 6) diagonal blocks; sub : (N-1, 6, 6) block (i+1, i) of the smoothness term;
    off_ij : (G, 2) profile pairs (i > j) with data blocks off_H (G, 6, 6) (the matrix holds -off_H
    at (i, j) and (j, i)); rhs : (N, 6); sub2 : (N-2, 6, 6) block (i+2, i) of the second-order
    smoothness term, or None.
    """

    diag: np.ndarray
    sub: np.ndarray
    off_ij: np.ndarray
    off_H: np.ndarray
    rhs: np.ndarray
    sub2: np.ndarray | None = None


def data_terms(
    xp: np.ndarray,
    xq: np.ndarray,
    pi: np.ndarray,
    pj: np.ndarray,
    w: float | np.ndarray,
    N: int,
    metric: str = "point",
    nq: np.ndarray | None = None,
):
    """Blocks of the point pairs (p of profile pi, q of profile pj), vectorised over pairs.

    ``metric`` "point": residual Z = p - q (3 components); "plane": nq.Z along the normal nq of the
    target q. ``w``: the pairs' weight (1/m^2), one for all or (P,) per pair.
    Returns diag (N, 6, 6), rhs (N, 6), off_ij (G, 2), off_H (G, 6, 6).
    """
    Z = xp - xq
    u = 0.5 * (xp + xq)
    w = np.asarray(w, dtype=float)
    mom = geo.summands(metric, u, Z, nq) * (w[:, None] if w.ndim == 1 else w)
    Si = geo.group_sums(pi, mom, N)
    Sj = geo.group_sums(pj, mom, N)
    Hi, gi, _ = geo.to_normal(metric, Si)
    Hj, gj, _ = geo.to_normal(metric, Sj)
    diag = Hi + Hj
    rhs = -gi + gj
    lo = np.minimum(pi, pj).astype(np.int64)
    hi = np.maximum(pi, pj).astype(np.int64)
    key = hi * N + lo
    uk, inv = np.unique(key, return_inverse=True)
    Sg = geo.group_sums(inv, mom, len(uk))
    Hg, _, _ = geo.to_normal(metric, Sg)
    off_ij = np.stack([uk // N, uk % N], axis=1)
    return diag, rhs, off_ij, Hg


def range_offset_terms(
    xp: np.ndarray,
    xq: np.ndarray,
    dp: np.ndarray,
    dq: np.ndarray,
    pi: np.ndarray,
    pj: np.ndarray,
    w: float | np.ndarray,
    N: int,
    metric: str = "point",
    nq: np.ndarray | None = None,
) -> tuple[np.ndarray, float, float]:
    """How one more unknown, a constant offset beta of every measured range (m), enters the pairs.

    A range offset moves every point along its own ray: p(beta) = p - beta d_p with d_p the unit
    ray direction in the world frame (sensor origin to point). The residual of a pair becomes
    Z + M(u) (delta_i - delta_j) + g beta with g = -(d_p - d_q) ("point") or g = -n.(d_p - d_q)
    ("plane"). Points seen from different places and angles move differently, so the offset is
    observable whenever the trajectory views the surfaces from varied ranges and incidences.

    Parameters
    ----------
    xp, xq : (P, 3) the pair's points (world, m); dp, dq : (P, 3) their unit ray directions.
    pi, pj : (P,) profiles of p and q; w : pair weight (1/m^2), scalar or (P,); N : profiles.
    metric, nq : as in :func:`data_terms`.

    Returns
    -------
    C : (N, 6) the coupling column of beta with every profile's delta (the normal-equation block),
    h : float, sum of w g^2 (1/m^2 per m^2 of offset), e : float, sum of w g.Z (the gradient part).
    """
    Z = xp - xq
    u = 0.5 * (xp + xq)
    w = np.broadcast_to(np.asarray(w, dtype=float), (len(Z),))
    if metric == "plane":
        g = -np.einsum("pi,pi->p", nq, dp - dq)
        Jg = np.concatenate([nq, geo.cross(u, nq)], axis=1) * (w * g)[:, None]
        h = float(np.dot(w * g, g))
        e = float(np.dot(w * g, np.einsum("pi,pi->p", nq, Z)))
    else:
        g = -(dp - dq)
        Jg = np.concatenate([g, geo.cross(u, g)], axis=1) * w[:, None]
        h = float(np.einsum("p,pi,pi->", w, g, g))
        e = float(np.einsum("p,pi,pi->", w, g, Z))
    C = np.empty((N, 6))
    for c in range(6):  # a loop over the 6 components, not over pairs
        C[:, c] = np.bincount(pi, weights=Jg[:, c], minlength=N) - np.bincount(pj, weights=Jg[:, c], minlength=N)
    return C, h, e


JUMP_WINDOW = 5
"""Links on each side whose median motion a link is compared with to find a jump of the input."""
JUMP_WEIGHT = 1e-6
"""Factor on the smoothness weight of a link across a jump (kept > 0 so that the system stays SPD)."""


def input_jumps(T0: np.ndarray, jump_m: float, jump_rad: float) -> np.ndarray:
    """(N-1,) bool: links i -> i+1 where the input's motion jumps.

    A link jumps when its world-frame translation or rotation differs from the median of the
    ``JUMP_WINDOW`` links on either side by more than ``jump_m`` / ``jump_rad``: a smooth
    trajectory (and a smooth distortion of it) changes its velocity gradually, a glitch or a
    stretch that was moved as a whole does not. The smoothness term must not hold on to such a
    step: its weight across the link is cut (``JUMP_WEIGHT``) and the data decide.
    """
    N = len(T0)
    if N < 3 or (jump_m <= 0 and jump_rad <= 0):
        return np.zeros(max(N - 1, 0), dtype=bool)
    v = np.diff(T0[:, :3, 3], axis=0)
    w = se3.rotvec_from_R(np.einsum("nij,nkj->nik", T0[1:, :3, :3], T0[:-1, :3, :3]))
    m = np.concatenate([v, w], axis=1)
    pad = np.pad(m, ((JUMP_WINDOW, JUMP_WINDOW), (0, 0)), mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * JUMP_WINDOW + 1, axis=0)  # (N-1, 6, 2W+1)
    med = np.median(win, axis=2)
    dv = np.linalg.norm(m[:, :3] - med[:, :3], axis=1)
    dw = np.linalg.norm(m[:, 3:] - med[:, 3:], axis=1)
    return ((dv > jump_m) if jump_m > 0 else False) | ((dw > jump_rad) if jump_rad > 0 else False)


def axis_weights(sigma_m, sigma_rad) -> np.ndarray:
    """(6,) inverse variances of a prior's translation and rotation residual components (world x,
    y, z), from one sigma each or one per axis ((3,) arrays)."""
    return np.concatenate(
        [
            np.broadcast_to(1.0 / np.asarray(sigma_m, dtype=float) ** 2, (3,)),
            np.broadcast_to(1.0 / np.asarray(sigma_rad, dtype=float) ** 2, (3,)),
        ]
    )


def _links(T: np.ndarray, T0: np.ndarray, stamps_s: np.ndarray):
    """Per link i -> i+1: the deviation r (N-1, 6) of the world-frame motion from the input's and
    its Jacobians Jn (w.r.t. delta_{i+1}) and Jp (w.r.t. delta_i), (N-1, 6, 6) each; dt (N-1,)."""
    N = len(T)
    dt = np.diff(stamps_s)
    if np.any(dt <= 0):
        raise SlamError("profile stamps must increase strictly for the smoothness term")
    t, t0 = T[:, :3, 3], T0[:, :3, 3]
    R, R0 = T[:, :3, :3], T0[:, :3, :3]
    A = np.einsum("nij,nkj->nik", R[1:], R[:-1])  # R_{i+1} R_i^T
    A0 = np.einsum("nij,nkj->nik", R0[1:], R0[:-1])
    r = np.concatenate(
        [np.diff(t, axis=0) - np.diff(t0, axis=0), se3.rotvec_from_R(np.einsum("nij,nkj->nik", A, A0))], axis=1
    )
    Jn = np.zeros((N - 1, 6, 6))
    Jn[:, :3, :3] = np.eye(3)
    Jn[:, :3, 3:] = -geo.skew(t[1:])
    Jn[:, 3:, 3:] = np.eye(3)
    Jp = np.zeros((N - 1, 6, 6))
    Jp[:, :3, :3] = -np.eye(3)
    Jp[:, :3, 3:] = geo.skew(t[:-1])
    Jp[:, 3:, 3:] = -A
    return r, Jn, Jp, dt


def smoothness_terms(
    T: np.ndarray, T0: np.ndarray, stamps_s: np.ndarray, sigma_m: float, sigma_rad: float, cut: np.ndarray | None = None
):
    """Blocks of the smoothness term (see the module doc).

    r_i = ((t_{i+1} - t_i) - (t0_{i+1} - t0_i),  log(R_{i+1} R_i^T (R0_{i+1} R0_i^T)^T)): the change of
    the world-frame velocity and angular velocity between profiles i and i+1 against the input.
    After the updates delta (``geometry``), to first order
    r_i + J+ delta_{i+1} + J- delta_i with J+ = [[I, -[t_{i+1}]x], [0, I]] and
    J- = -[[I, -[t_i]x], [0, R_{i+1} R_i^T]].

    ``cut`` (N-1,) bool: links whose weight is cut (jumps of the input, :func:`input_jumps`).

    Returns diag (N, 6, 6), sub (N-1, 6, 6) (block (i+1, i)), rhs (N, 6) and the residuals r (N-1, 6).
    """
    N = len(T)
    r, Jn, Jp, dt = _links(T, T0, stamps_s)
    Wd = axis_weights(sigma_m, sigma_rad)
    W = Wd[None, :] / dt[:, None]  # (N-1, 6)
    if cut is not None and np.any(cut):
        W = W * np.where(cut, JUMP_WEIGHT, 1.0)[:, None]
    JnW = np.swapaxes(Jn, 1, 2) * W[:, None, :]
    JpW = np.swapaxes(Jp, 1, 2) * W[:, None, :]
    diag = np.zeros((N, 6, 6))
    diag[:-1] += JpW @ Jp
    diag[1:] += JnW @ Jn
    sub = JnW @ Jp  # block (i+1, i)
    rhs = np.zeros((N, 6))
    rhs[:-1] -= np.einsum("nij,nj->ni", JpW, r)
    rhs[1:] -= np.einsum("nij,nj->ni", JnW, r)
    return diag, sub, rhs, r


def accel_terms(
    T: np.ndarray, T0: np.ndarray, stamps_s: np.ndarray, sigma_m: float, sigma_rad: float, cut: np.ndarray | None = None
):
    """Blocks of the second-order smoothness term: the correction's change of VELOCITY.

    With r_i the deviation of link i from the input (:func:`smoothness_terms`), the correction's
    mean velocity over link i is r_i / dt_i; the residual of profile i+1 (between links i and i+1) is

        s_i = r_{i+1} / dt_{i+1} - r_i / dt_i,        i = 0 .. N-3,

    weighted as white noise on the correction's acceleration, W_i = diag(1 / (sigma_m^2 tau_i) I3,
    1 / (sigma_rad^2 tau_i) I3), tau_i = (dt_i + dt_{i+1}) / 2: its cost for a correction c(t) is
    int |c''(t)|^2 / sigma^2 dt. A constant offset AND a constant drift cost nothing, so where the
    data are weak (the first and last seconds, the paper's "incremental error over time") the
    correction is extrapolated linearly from its constrained neighbours instead of being held
    constant as the first-order term does. sigma_m in m / s^1.5, sigma_rad in rad / s^1.5.

    ``cut`` (N-1,) bool: links across a jump of the input; the residuals that contain them are cut.

    Returns diag (N, 6, 6), sub (N-1, 6, 6) (block (i+1, i)), sub2 (N-2, 6, 6) (block (i+2, i)),
    rhs (N, 6) and the residuals s (N-2, 6).
    """
    N = len(T)
    diag = np.zeros((N, 6, 6))
    sub = np.zeros((N - 1, 6, 6))
    sub2 = np.zeros((max(N - 2, 0), 6, 6))
    rhs = np.zeros((N, 6))
    if N < 3:
        return diag, sub, sub2, rhs, np.zeros((0, 6))
    r, Jn, Jp, dt = _links(T, T0, stamps_s)
    a, b = 1.0 / dt[:-1], 1.0 / dt[1:]  # links i and i+1
    s = r[1:] * b[:, None] - r[:-1] * a[:, None]
    Ja = -Jp[:-1] * a[:, None, None]  # d s_i / d delta_i
    Jb = Jp[1:] * b[:, None, None] - Jn[:-1] * a[:, None, None]  # ... / d delta_{i+1}
    Jc = Jn[1:] * b[:, None, None]  # ... / d delta_{i+2}
    tau = 0.5 * (dt[:-1] + dt[1:])
    Wd = axis_weights(sigma_m, sigma_rad)
    W = Wd[None, :] / tau[:, None]
    if cut is not None and np.any(cut):
        W = W * np.where(cut[:-1] | cut[1:], JUMP_WEIGHT, 1.0)[:, None]
    JaW, JbW, JcW = (np.swapaxes(J, 1, 2) * W[:, None, :] for J in (Ja, Jb, Jc))
    diag[:-2] += JaW @ Ja
    diag[1:-1] += JbW @ Jb
    diag[2:] += JcW @ Jc
    sub[:-1] += JbW @ Ja  # block (i+1, i)
    sub[1:] += JcW @ Jb  # block (i+2, i+1)
    sub2[:] = JcW @ Ja  # block (i+2, i)
    rhs[:-2] -= np.einsum("nij,nj->ni", JaW, s)
    rhs[1:-1] -= np.einsum("nij,nj->ni", JbW, s)
    rhs[2:] -= np.einsum("nij,nj->ni", JcW, s)
    return diag, sub, sub2, rhs, s


def matrix_blocks(parts: SystemParts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every block of the symmetric profile matrix of ``parts``: block rows (B,), block columns
    (B,) and the (B, 6, 6) blocks, profile 0 included; the diagonal, then the lower blocks
    (band, second band, pairs), then their transposes at the upper positions."""
    N = len(parts.diag)
    idx = np.arange(N)
    lo_i, lo_j, lo_v = [idx[1:]], [idx[:-1]], [parts.sub]
    if parts.sub2 is not None and len(parts.sub2):
        lo_i.append(idx[2:])
        lo_j.append(idx[:-2])
        lo_v.append(parts.sub2)
    if len(parts.off_ij):
        lo_i.append(parts.off_ij[:, 0])
        lo_j.append(parts.off_ij[:, 1])
        lo_v.append(-parts.off_H)
    li, lj, lower = np.concatenate(lo_i), np.concatenate(lo_j), np.concatenate(lo_v)
    return (
        np.concatenate([idx, li, lj]),
        np.concatenate([idx, lj, li]),
        np.concatenate([parts.diag, lower, np.swapaxes(lower, 1, 2)]),
    )


def _bsr(keys: np.ndarray, data: np.ndarray, n: int) -> sp.bsr_matrix:
    """The (6n, 6n) BSR matrix of the (B, 6, 6) blocks ``data`` at the sorted distinct keys
    row * n + column (B,)."""
    rows, cols = keys // n, keys % n
    indptr = np.searchsorted(rows, np.arange(n + 1))
    return sp.bsr_matrix((data, cols.astype(np.int32), indptr.astype(np.int32)), shape=(6 * n, 6 * n))


def assemble(parts: SystemParts) -> tuple[sp.bsr_matrix, np.ndarray]:
    """The free system (profiles 1..N-1) as a (6(N-1), 6(N-1)) BSR matrix and its rhs."""
    bi, bj, vals = matrix_blocks(parts)
    keep = (bi > 0) & (bj > 0)
    bi, bj, vals = bi[keep] - 1, bj[keep] - 1, vals[keep]
    n = len(parts.diag) - 1
    key = bi * n + bj
    uk, inv = np.unique(key, return_inverse=True)
    if len(uk) == len(key):
        data = np.empty_like(vals)
        data[inv] = vals
    else:
        flat = vals.reshape(len(vals), 36)
        data = np.empty((len(uk), 36))
        for c in range(36):  # a loop over the 36 block entries, not over blocks
            data[:, c] = np.bincount(inv, weights=flat[:, c], minlength=len(uk))
        data = data.reshape(-1, 6, 6)
    return _bsr(uk, data, n), parts.rhs[1:].ravel()


class BandPreconditioner:
    """Exact solves with the banded part (diagonal blocks + the smoothness sub-diagonal, and the
    second sub-diagonal of the second-order smoothness if given) of the free system, by a banded
    Cholesky factorisation (bandwidth 11, or 17 with ``sub2``)."""

    def __init__(self, diag: np.ndarray, sub: np.ndarray, sub2: np.ndarray | None = None) -> None:
        # diag: (n, 6, 6) free diagonal blocks; sub: (n-1, 6, 6) blocks (f+1, f); sub2: (n-2, 6, 6) (f+2, f)
        n = len(diag)
        subs = [sub] if sub2 is None else [sub, sub2]  # block sub-diagonal k = 1, 2
        ab = np.zeros((6 + 6 * len(subs), 6 * n))
        f6 = 6 * np.arange(n)
        for r in range(6):
            for c in range(r + 1):
                ab[r - c, f6 + c] = diag[:, r, c]
        for k, blocks in enumerate(subs, start=1):
            if n > k:
                for r in range(6):
                    for c in range(6):
                        ab[6 * k + r - c, f6[:-k] + c] = blocks[:, r, c]
        try:
            self.cb = sla.cholesky_banded(ab, lower=True)
        except np.linalg.LinAlgError as e:
            raise SlamError(f"semi-rigid system is not positive definite ({e})") from None
        self.shape = (6 * n, 6 * n)

    def solve(self, b: np.ndarray) -> np.ndarray:
        return sla.cho_solve_banded((self.cb, True), b)


class TwoLevelPreconditioner:
    """Additive two-level preconditioner: the banded block-tridiagonal solve plus a coarse
    correction on piecewise-linear (hat) functions with a knot every ``spacing`` profiles.

    The band captures each profile with its neighbours; the slow modes of CG are smooth
    deformations of long stretches (both ends of a long-range pair moving together), which the
    band cannot see and the coarse space represents exactly. The coarse matrix P^T A P is
    assembled from A's blocks (4 weighted contributions per block) and factored densely.
    """

    def __init__(
        self, A: sp.bsr_matrix, diag: np.ndarray, sub: np.ndarray, spacing: int, sub2: np.ndarray | None = None
    ) -> None:
        self.band = BandPreconditioner(diag, sub, sub2)
        n = len(diag)
        self.n = n
        K = max(2, int(np.ceil((n - 1) / max(spacing, 1))) + 1)
        f = np.arange(n) / max(spacing, 1)
        k0 = np.minimum(np.floor(f).astype(np.int64), K - 2)
        a = f - k0
        self.K, self.k0, self.a = K, k0, a
        rows = np.repeat(np.arange(n), np.diff(A.indptr))
        cols = A.indices.astype(np.int64)
        dataT = np.ascontiguousarray(A.data.reshape(-1, 36).T)  # (36, blocks), rows contiguous
        Ac = np.zeros((36, K * K))
        for sr, wr in ((k0[rows], 1 - a[rows]), (k0[rows] + 1, a[rows])):
            for sc, wc in ((k0[cols], 1 - a[cols]), (k0[cols] + 1, a[cols])):
                keys = sr * K + sc
                wd = dataT * (wr * wc)[None, :]
                for e in range(36):  # a loop over the 36 block entries
                    Ac[e] += np.bincount(keys, weights=wd[e], minlength=K * K)
        Ac = Ac.T
        Ac = Ac.reshape(K, K, 6, 6).transpose(0, 2, 1, 3).reshape(6 * K, 6 * K)
        try:
            self.cf = sla.cho_factor(Ac, lower=True, check_finite=False)
        except np.linalg.LinAlgError as e:
            raise SlamError(f"semi-rigid coarse system is not positive definite ({e})") from None
        self.shape = A.shape

    def restrict(self, r: np.ndarray) -> np.ndarray:
        """P^T r for r (6n,) or (6n, m)."""
        m = r.shape[1] if r.ndim == 2 else 1
        r6 = r.reshape(self.n, 6 * m)
        out = np.zeros((self.K, 6 * m))
        for c in range(6 * m):  # a loop over the 6 (times m) components, not over profiles
            out[:, c] = np.bincount(self.k0, weights=(1 - self.a) * r6[:, c], minlength=self.K) + np.bincount(
                self.k0 + 1, weights=self.a * r6[:, c], minlength=self.K
            )
        return out.reshape((6 * self.K, m) if r.ndim == 2 else (6 * self.K,))

    def prolong(self, y: np.ndarray) -> np.ndarray:
        """P y for y (6K,) or (6K, m)."""
        m = y.shape[1] if y.ndim == 2 else 1
        y6 = y.reshape(self.K, 6 * m)
        out = y6[self.k0] * (1 - self.a)[:, None] + y6[self.k0 + 1] * self.a[:, None]
        return out.reshape((6 * self.n, m) if y.ndim == 2 else (6 * self.n,))

    def solve(self, r: np.ndarray) -> np.ndarray:
        return self.band.solve(r) + self.prolong(sla.cho_solve(self.cf, self.restrict(r), check_finite=False))


def block_pcg(A, B: np.ndarray, precond, tol: np.ndarray, maxiter: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Preconditioned conjugate gradients for several right-hand sides at once.

    Each column of B (n, m) runs its own CG recursion (its own step lengths), but the products
    with A and the preconditioner are done for all active columns together: one sparse
    matrix-times-block and one banded solve per iteration instead of m of each.

    Parameters
    ----------
    A : (n, n) SPD matrix (anything with ``@`` on (n, m) blocks).
    B : (n, m) right-hand sides.
    precond : function (n, k) -> (n, k), an SPD approximation of A^-1.
    tol : (m,) relative residual at which each column stops.
    maxiter : iterations at most.

    Returns
    -------
    X (n, m), iterations per column (m,), converged flags (m,).
    """
    n, m = B.shape
    X = np.zeros((n, m))
    R = B.astype(float, copy=True)
    bnorm = np.linalg.norm(B, axis=0)
    target = tol * np.where(bnorm > 0, bnorm, 1.0)
    active = bnorm > 0
    its = np.zeros(m, dtype=np.int64)
    conv = ~active
    Pd = np.zeros((n, m))
    rz = np.zeros(m)
    for _ in range(maxiter):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        Z = precond(R[:, idx]).reshape(n, len(idx))
        rz_new = np.einsum("ij,ij->j", R[:, idx], Z)
        first = its[idx] == 0
        beta = np.where(first, 0.0, rz_new / np.where(rz[idx] != 0, rz[idx], 1.0))
        Pd[:, idx] = Z + Pd[:, idx] * beta[None, :]
        rz[idx] = rz_new
        Q = A @ Pd[:, idx]
        pq = np.einsum("ij,ij->j", Pd[:, idx], Q)
        alpha = rz_new / np.where(pq > 0, pq, 1.0)
        X[:, idx] += Pd[:, idx] * alpha[None, :]
        R[:, idx] -= Q * alpha[None, :]
        its[idx] += 1
        done = np.linalg.norm(R[:, idx], axis=0) <= target[idx]
        conv[idx[done]] = True
        active[idx[done]] = False
        active[idx[pq <= 0]] = False  # breakdown: A not SPD along that direction (or an exact solve)
    return X, its, conv


def solve_system(
    A: sp.bsr_matrix,
    b: np.ndarray,
    parts: SystemParts,
    method: str,
    tol: float,
    maxiter: int,
    coarse_spacing: int = 0,
    rhs_tol: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Solve A x = b (b (n,) or (n, m): several right-hand sides, one factorisation); returns x
    (shaped like b) and solver information (method, iterations, residual, times).

    ``cg`` uses the band preconditioner, plus the coarse space of :class:`TwoLevelPreconditioner`
    when ``coarse_spacing`` > 0 (a knot every that many profiles); the columns of b are solved
    together (:func:`block_pcg`), each to ``tol`` or to its own entry of ``rhs_tol`` (m,).
    """
    info: dict = {"method": method}
    t0 = time.perf_counter()
    if method == "splu":
        lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        info["factor_s"] = time.perf_counter() - t0
        x = lu.solve(b)
        info["fill_nnz"] = int(lu.L.nnz + lu.U.nnz)
        info["iterations"] = 1
    elif method == "cg":
        sub2 = parts.sub2[1:] if parts.sub2 is not None else None  # blocks (f+2, f) of the free system
        if coarse_spacing > 0 and len(parts.diag) - 1 > 2 * coarse_spacing:
            P = TwoLevelPreconditioner(A, parts.diag[1:], parts.sub[1:], coarse_spacing, sub2)
            info["coarse_knots"] = P.K
        else:
            P = BandPreconditioner(parts.diag[1:], parts.sub[1:], sub2)
        info["factor_s"] = time.perf_counter() - t0
        cols = b[:, None] if b.ndim == 1 else b
        tols = np.full(cols.shape[1], tol) if rhs_tol is None else np.asarray(rhs_tol, dtype=float)
        X, its, conv = block_pcg(A, cols, P.solve, tols, maxiter)
        x = X[:, 0] if b.ndim == 1 else X
        info["iterations"] = int(its[0])
        if len(its) > 1:
            info["iterations_per_rhs"] = [int(i) for i in its]
        info["converged"] = bool(np.all(conv))
    else:
        raise SlamError(f"unknown semi-rigid solver {method!r}; use 'cg' or 'splu'")
    res = np.linalg.norm(A @ x - b) / max(np.linalg.norm(b), 1e-300)  # (Frobenius over columns)
    info["relative_residual"] = float(res)
    info["solve_s"] = time.perf_counter() - t0
    info["nnz"] = int(A.nnz)
    return x, info


@dataclass(frozen=True)
class KnotMap:
    """Profile steps from knot steps: the correction of every profile interpolated linearly in time
    between knots ``knot_s`` apart (knot 0 at the first profile, fixed like it).

    P : (6 (N-1), 6 (K-1)) sparse map from the free knots' steps to the free profiles' steps.
    K : number of knots. per_knot : mean profiles per knot interval.
    k0 : (N,) the knot before each profile; c : (N, 2) the weights of knots k0 and k0 + 1.
    """

    P: sp.csr_matrix
    K: int
    per_knot: float
    k0: np.ndarray
    c: np.ndarray

    @classmethod
    def build(cls, stamps_s: np.ndarray, knot_s: float) -> KnotMap:
        t = np.asarray(stamps_s, dtype=float) - float(stamps_s[0])
        N = len(t)
        K = max(2, int(np.ceil(t[-1] / knot_s - 1e-9)) + 1)
        f = t / knot_s
        k0 = np.minimum(np.floor(f).astype(np.int64), K - 2)
        a = f - k0
        i = np.arange(1, N)  # free profiles
        rows, cols, vals = [], [], []
        for c in range(6):  # a loop over the 6 components, not over profiles
            left = k0[i] >= 1  # knot 0 is fixed: no column
            rows += [6 * (i[left] - 1) + c, 6 * (i - 1) + c]
            cols += [6 * (k0[i][left] - 1) + c, 6 * k0[i] + c]
            vals += [1.0 - a[i][left], a[i]]
        P = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(6 * (N - 1), 6 * (K - 1))
        )
        c = np.stack([1.0 - a, a], axis=1)
        return cls(P, K, (N - 1) / max(K - 1, 1), k0, c)

    def reduce(self, parts: SystemParts) -> tuple[sp.bsr_matrix, np.ndarray, SystemParts]:
        """The knot system P^T A P and P^T b of the profile system ``parts`` (:func:`assemble`'s
        A and b), and its band blocks for the preconditioner (a SystemParts whose entry 0 stands
        for the fixed knot).

        Built from the blocks: a profile block B at (i, j) adds c_i c_j B at (k_i, k_j) for each
        of the two knots k_i, k_j of profiles i and j with their interpolation weights c, without
        the profile matrix (a sparse product of it with P costs several times more).
        """
        n = self.K - 1
        bi, bj, vals = matrix_blocks(parts)
        blocks = vals.reshape(-1, 36)
        src = np.arange(len(blocks))
        rows, cols, wts, srcs = [], [], [], []
        for s in (0, 1):  # the two knots of the row's profile ...
            for r in (0, 1):  # ... and of the column's
                ki, kj = self.k0[bi] + s, self.k0[bj] + r
                w = self.c[bi, s] * self.c[bj, r]
                keep = (ki > 0) & (kj > 0) & (w != 0.0)  # knot 0 is fixed
                rows.append(ki[keep] - 1)
                cols.append(kj[keep] - 1)
                wts.append(w[keep])
                srcs.append(src[keep])
        key = np.concatenate(rows) * n + np.concatenate(cols)
        uk, inv = np.unique(key, return_inverse=True)
        M = sp.csr_matrix((np.concatenate(wts), (inv, np.concatenate(srcs))), shape=(len(uk), len(blocks)))
        data = np.asarray(M @ blocks).reshape(-1, 6, 6)
        Ak = _bsr(uk, data, n)
        kr, kc = uk // n, uk % n
        diag = np.zeros((self.K, 6, 6))
        sub = np.zeros((self.K - 1, 6, 6))
        sub2 = np.zeros((max(self.K - 2, 0), 6, 6))
        for off, out in ((0, diag), (1, sub), (2, sub2)):
            sel = np.nonzero(kr - kc == off)[0]
            # free knot f is entry f + 1; block (f, f - off) goes to out[f - off + 1] (sub: (i+1, i) at i)
            out[kc[sel] + 1] = data[sel]
        kparts = SystemParts(
            diag, sub, np.zeros((0, 2), dtype=np.int64), np.zeros((0, 6, 6)), np.zeros((self.K, 6)), sub2
        )
        return Ak, self.project(parts.rhs[1:].ravel()), kparts

    def project(self, b: np.ndarray) -> np.ndarray:
        """P^T b: a right-hand side (6 (N-1),) or (6 (N-1), m) of the profiles on the knots."""
        return self.P.T @ b

    def expand(self, x: np.ndarray) -> np.ndarray:
        """Profile steps (6 (N-1),) or (6 (N-1), m) from knot steps."""
        return self.P @ x
