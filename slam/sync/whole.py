"""Stage 4: the offset refined over the whole motion (consistency of the points measured at different times).

The end and stop fits see a few hundred profiles each, so with range noise they are good to a few
ms at best. Over the whole motion, with the right offset, the points measured at different times
lie on the same surfaces; with a wrong one every point moves by its own velocity times the error.
The points of a query subset (profiles chosen where the sensor moves fastest) are matched to local
planes (PCA of voxel means) of reference points from other times (blocks of the motion two blocks
away), and the offset is refined by robust (Cauchy) Gauss-Newton over the point-to-plane residuals,
ICP-like (re-matched at each offset, secant-accelerated). Its uncertainty is a jackknife over the
time blocks plus a systematic floor. Noise averages down over the whole recording.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from slam import se3
from slam.parallel import thread_map
from slam.sync.options import WholeMotionOptions
from slam.sync.result import Estimate, Record
from slam.sync.standstills import Standstills
from slam.sync.streams import Streams
from slam.types import Profiles

log = logging.getLogger(__name__)

#: the time blocks: the span is cut into this many (each 0.1 .. 2 s); queries of block class c + 2
#: (block index mod 4) are matched against references of class c
N_BLOCKS = 100
#: neighbours of a local plane
K_PLANE = 20
#: step of the forward difference of the points by the offset, seconds
EPS_S = 1e-3


@dataclass(frozen=True)
class WholeFit:
    """Result of :func:`fit_whole_motion` (seconds)."""

    delta_s: float
    sigma_s: float
    converged: bool
    n_iterations: int
    n_residuals: int
    n_blocks: int
    scale_m: float
    scale_start_m: float
    range_bias_m: float
    steps_s: tuple[float, ...]


def refine_whole_motion(
    streams: Streams, ss: Standstills, est: Estimate, options: WholeMotionOptions, record: Record
) -> Estimate:
    """Stage 4 from the estimate of the stages before: the refined estimate, or ``est`` unchanged.

    The span is the motion (on the laser clock through ``est``) plus up to a second of each
    standstill. A far move (beyond ``max_shift_s``) is kept only when the points clearly agree
    better there (the stages before can be off by a hundred ms on a slowly starting program, the
    whole motion is not).
    """
    arm, arm_t, delay = ss.arm, streams.arm_t, est.delay_s
    pad = min(1.0, 0.5 * ss.shortest_s)
    span = (arm.moving_s[0] - pad - delay, arm.moving_s[1] + pad - delay)
    span = (max(span[0], arm_t[0] - delay + 0.1), min(span[1], arm_t[-1] - delay - 0.1))
    wf = fit_whole_motion(streams.profiles, arm_t, streams.T_bs, delay, span, options, max_iter=options.max_iterations)
    if wf is None:
        return est
    record.estimates.update(
        {
            "whole_s": wf.delta_s,
            "whole_sigma_s": wf.sigma_s,
            "whole_steps_s": list(wf.steps_s),
            "whole_scale_m": wf.scale_m,
            "whole_scale_start_m": wf.scale_start_m,
            "whole_range_bias_m": wf.range_bias_m,
        }
    )
    record.counts.update(
        {"whole_residuals": wf.n_residuals, "whole_blocks": wf.n_blocks, "whole_iterations": wf.n_iterations}
    )
    near = abs(wf.delta_s - delay) <= options.max_shift_s or wf.scale_m < 0.9 * wf.scale_start_m
    if wf.converged and np.isfinite(wf.sigma_s) and near:
        # the floor covers what the jackknife does not see (a bias of the matching with range noise,
        # ~0.5 ms on the full X); noise-free, the points agree to microseconds
        floor = options.floor_s if ss.noisy else 0.1 * options.floor_s
        return Estimate(wf.delta_s, float(np.hypot(wf.sigma_s, floor)), "fit")
    log.warning("sync: the whole-motion refinement did not converge near %.3f ms; kept", delay * 1e3)
    return est


def fit_whole_motion(
    profiles: Profiles,
    arm_t: np.ndarray,
    T_bs: np.ndarray,
    delta0: float,
    span_s: tuple[float, float],
    options: WholeMotionOptions | None = None,
    max_iter: int = 8,
) -> WholeFit | None:
    """Offset (arm stamp - laser stamp) from the consistency of the points over the whole motion.

    Parameters
    ----------
    profiles : the laser stream.
    arm_t : (M,) arm stamps, seconds; T_bs : (M, 4, 4) sensor poses in the base frame at them.
    delta0 : starting offset, seconds.
    span_s : laser-clock interval of the profiles used (the motion plus a little standstill).
    options : :class:`WholeMotionOptions`; max_iter : Gauss-Newton steps at most.

    Returns
    -------
    :class:`WholeFit`, or None when too few points match local planes.

    The points are built at their own beam time (C2 spline through the arm poses) with the trial
    offset. The span is cut into 100 blocks (0.1 .. 2 s); reference points (every 2nd beam of
    ``ref_profiles`` evenly spread profiles) of the blocks of class c (block index mod 4) are
    voxel-averaged, and each query point of class c + 2 (every ``query_beam_stride``-th beam of
    ``query_profiles`` profiles, denser where the spot speed is high) is matched to its nearest
    voxel, i.e. against points measured at least one block earlier or later. The voxel's plane is
    the PCA of its reference neighbourhood (``radius_m``; corners and lines are skipped). The
    residual is the query's distance to that plane; its derivatives are the normal components of
    the difference of the velocities (point by offset) and of the beam directions (point by a
    constant range bias, a nuisance parameter: a range bias moves points seen from different
    viewpoints differently and would otherwise bias the offset). Cauchy-weighted Gauss-Newton on
    the fixed matching, then re-matched at the new offset; where the matching partly follows the
    points, the step undershoots, and the secant slope of the step against the offset rescales it
    (only from moves far above the noise). Converged when the step is a quarter of the standard
    error (or the last three landings agree within two). The standard error is a delete-one-block
    jackknife (neighbouring residuals share their planes).
    """
    o = options or WholeMotionOptions()
    ip = se3.SplinePoseInterpolator(arm_t, T_bs)
    lt = profiles.stamps_s
    sweep = (profiles.n_beams - 1) * profiles.beam_dt_s
    sel = np.nonzero((lt >= span_s[0]) & (lt + sweep <= span_s[1]))[0]
    if len(sel) < 20:
        return None
    t0 = lt[sel[0]]
    block_s = float(np.clip((lt[sel[-1]] - t0) / N_BLOCKS, 0.1, 2.0))
    ref_n = sel[:: max(1, len(sel) // o.ref_profiles)]
    q_n = _query_profiles(ip, lt[sel] + 0.5 * sweep + delta0, sel, o.query_profiles)
    ref = _Beams.of(profiles, ref_n, 2, 0, t0, block_s)
    query = _Beams.of(profiles, q_n, o.query_beam_stride, 1, t0, block_s)
    return _gauss_newton(_Consistency(ip, ref, query, o), delta0, max_iter)


def _query_profiles(ip: se3.SplinePoseInterpolator, tm: np.ndarray, sel: np.ndarray, n: int) -> np.ndarray:
    """``n`` of the profiles ``sel`` (mid-sweep arm times ``tm``), denser where the sensor moves
    fastest (spot speed at 2 m): the offset moves the points most there."""
    if len(sel) <= n:
        return sel
    Ta, Tc = ip.poses(tm - 0.01), ip.poses(tm + 0.01)
    spd = np.linalg.norm(Tc[:, :3, 3] - Ta[:, :3, 3], axis=1) + 2.0 * se3.rotation_angle(
        np.einsum("nji,njk->nik", Ta[:, :3, :3], Tc[:, :3, :3])
    )
    cw = np.cumsum(spd + 0.2 * np.median(spd) + 1e-12)
    cw /= cw[-1]
    q = (np.arange(n) + 0.5) / n
    return sel[np.unique(np.minimum(np.searchsorted(cw, q), len(sel) - 1))]


@dataclass(frozen=True)
class _Beams:
    """The valid beams of some profiles: points L (P, 3) and unit directions U (P, 3) in the sensor
    frame, laser-clock times t (P,), time-block index block (P,)."""

    L: np.ndarray
    U: np.ndarray
    t: np.ndarray
    block: np.ndarray

    @classmethod
    def of(cls, profiles: Profiles, nidx: np.ndarray, stride: int, first: int, t0: float, block_s: float) -> _Beams:
        """Every ``stride``-th beam from ``first`` of the profiles ``nidx``."""
        P = profiles
        b = np.arange(first, P.n_beams, stride)
        r = P.ranges_m[np.ix_(nidx, b)].astype(float)
        nn, bb = np.nonzero(np.isfinite(r) & (r > 0.05))  # (a zero range has no direction)
        rr, n_, b_ = r[nn, bb], nidx[nn], b[bb]
        L = np.stack([rr * np.cos(P.angles_rad)[b_], rr * np.sin(P.angles_rad)[b_], np.zeros_like(rr)], 1)
        lt = P.stamps_s
        return cls(
            L,
            L / np.linalg.norm(L, axis=1, keepdims=True),
            lt[n_] + b_ * P.beam_dt_s,
            np.floor((lt[n_] - t0) / block_s).astype(np.int64),
        )


def _voxel_means(p: np.ndarray, F: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Means of the points p (P, 3) and of their features F (P, m) per voxel of ``voxel_m``."""
    key = np.floor(p / voxel_m).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    _, inv, cnt = np.unique(
        (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2], return_inverse=True, return_counts=True
    )
    inv = inv.ravel()
    P = np.stack([np.bincount(inv, p[:, i]) for i in range(3)], 1) / cnt[:, None]
    V = np.stack([np.bincount(inv, F[:, i]) for i in range(F.shape[1])], 1) / cnt[:, None]
    return P, V


def _local_planes(
    tree: cKDTree, V: np.ndarray, VF: np.ndarray, centres: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Planes of the voxel means V around the voxels ``centres`` that are planes (at least 6
    neighbours, not a corner or a line): which (C,) bool, and for those the mean point (G, 3), the
    mean features (G, 6) and the normal (G, 3)."""
    dist, ii = tree.query(V[centres], k=K_PLANE, distance_upper_bound=radius_m, workers=-1)
    ok = np.isfinite(dist)
    nok = ok.sum(axis=1)
    ii = np.where(ok, ii, 0)
    wk = ok.astype(float)[..., None]
    den = np.maximum(nok, 1)[:, None]
    X = V[ii]
    m = np.sum(X * wk, axis=1) / den
    D = (X - m[:, None]) * wk
    ev, evec = np.linalg.eigh((D.transpose(0, 2, 1) @ D) / den[..., None])
    good = (nok >= 6) & (ev[:, 0] < 0.3 * ev[:, 1])
    mF = np.sum(VF[ii[good]] * wk[good], axis=1) / den[good]
    return good, m[good], mF, evec[good, :, 0]


class _Consistency:
    """Point-to-plane residuals of the query beams against the reference beams of other time blocks,
    at a trial offset and range bias, with their derivatives by both."""

    def __init__(self, ip: se3.SplinePoseInterpolator, ref: _Beams, query: _Beams, options: WholeMotionOptions):
        self.ip, self.ref, self.query, self.options = ip, ref, query, options

    def _world(self, b: _Beams, d: float, beta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (P, 3) with ranges + beta, their derivative by the offset (P, 3), world beam directions."""
        o_, v_ = self.ip.rays(b.t + d, b.L + beta * b.U)
        o1, v1 = self.ip.rays(b.t + d + EPS_S, b.L + beta * b.U)  # forward difference: plenty for a derivative
        p = o_ + v_
        return p, (o1 + v1 - p) / EPS_S, v_ / np.linalg.norm(v_, axis=1, keepdims=True)

    def residuals(self, d: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (Q,) (NaN: no plane) and their derivatives (Q, 2) by offset and range bias."""
        ref = self._world(self.ref, d, beta)
        query = self._world(self.query, d, beta)
        res = np.full(len(query[0]), np.nan)
        jac = np.zeros((len(query[0]), 2))
        for found in thread_map(lambda c: self._class(c, ref, query), range(4)):
            if found is not None:
                qg, r, j = found
                res[qg], jac[qg] = r, j
        return res, jac

    def _class(self, c: int, ref: tuple, query: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The queries of block class c + 2 against the reference of class c: their indices (G,),
        residuals (G,) and derivatives (G, 2); None when there is nothing to match."""
        (Pr, Jr, Ur_w), (Pq, Jq, Uq_w), o = ref, query, self.options
        mr = (self.ref.block % 4) == c
        qi = np.nonzero((self.query.block % 4) == (c + 2) % 4)[0]
        if mr.sum() < 50 or not qi.size:
            return None
        V, VF = _voxel_means(Pr[mr], np.concatenate([Jr[mr], Ur_w[mr]], axis=1), o.voxel_m)
        tree = cKDTree(V)
        dq, iq = tree.query(Pq[qi], k=1, distance_upper_bound=0.5 * o.radius_m, workers=-1)
        hit = np.isfinite(dq)
        qi, iq = qi[hit], iq[hit]
        if not qi.size:
            return None
        # local planes of the reference itself, around each voxel hit (not around the query: the
        # neighbours nearest to a noisy query lie on its side of the surface and would pull the
        # plane after it)
        uv, iu = np.unique(iq, return_inverse=True)
        good_v, m, mF, normal = _local_planes(tree, V, VF, uv, o.radius_m)
        row = np.cumsum(good_v) - 1  # voxel hit -> its row among the planes
        good = good_v[iu]
        iu, qg = row[iu[good]], qi[good]
        n_q = normal[iu]
        jac = np.stack(
            [np.einsum("qi,qi->q", n_q, Jq[qg] - mF[iu, :3]), np.einsum("qi,qi->q", n_q, Uq_w[qg] - mF[iu, 3:])], axis=1
        )
        return qg, np.einsum("qi,qi->q", n_q, Pq[qg] - m[iu]), jac


def _irls(r: np.ndarray, J: np.ndarray, c: float) -> np.ndarray | None:
    """(2,) Cauchy-weighted Gauss-Newton step (offset, range bias) on a fixed matching (None: singular)."""
    x = np.zeros(2)
    for _ in range(5):
        e = r + J @ x
        wts = 1.0 / (1.0 + (e / c) ** 2)
        A = np.einsum("q,qi,qj->ij", wts, J, J) + 1e-12 * np.eye(2)
        if A[0, 0] <= 0:
            return None
        x -= np.linalg.solve(A, J.T @ (wts * e))
    return x


def _jackknife(r: np.ndarray, J: np.ndarray, x: np.ndarray, c: float, blk: np.ndarray) -> tuple[float, int] | None:
    """Delete-one-block jackknife standard error of the offset step, and the number of blocks
    (None: fewer than 3; neighbouring residuals share their reference planes)."""
    e = r + J @ x
    wts = 1.0 / (1.0 + (e / c) ** 2)
    ub, bi = np.unique(blk, return_inverse=True)
    nb = len(ub)
    if nb < 3:
        return None
    Ab = np.stack(
        [np.bincount(bi, wts * J[:, i] * J[:, j], minlength=nb) for i in range(2) for j in range(2)], 1
    ).reshape(nb, 2, 2)
    gb = np.stack([np.bincount(bi, wts * J[:, i] * e, minlength=nb) for i in range(2)], 1)
    Aj = Ab.sum(axis=0)[None] - Ab + 1e-12 * np.eye(2)[None]
    dj = -np.linalg.solve(Aj, (gb.sum(axis=0)[None] - gb)[..., None])[:, 0, 0]
    return float(np.sqrt((nb - 1) / nb * np.sum((dj - dj.mean()) ** 2))), nb


def _gauss_newton(cons: _Consistency, delta0: float, max_iter: int) -> WholeFit | None:
    """Iterate match / step from ``delta0``. The state is the offset and a range bias (a constant
    range error moves the points along their beams, differently from different viewpoints; left
    out, it would bias the offset)."""
    d, beta = float(delta0), 0.0
    hist: list[tuple[float, float]] = []
    kap, converged, se = 1.0, False, float("inf")
    ends: list[float] = []  # where each step lands
    for _ in range(max_iter):
        r, J = cons.residuals(d, beta)
        ok = np.isfinite(r)
        if ok.sum() < 200:
            return None
        r, J, blk = r[ok], J[ok], cons.query.block[ok]
        scale = 1.4826 * float(np.median(np.abs(r)))
        if not hist:
            scale0 = scale
        c = 3.0 * max(scale, 1e-5)
        x = _irls(r, J, c)
        if x is None:
            return None
        dd = float(x[0])
        hist.append((d, dd))
        jk = _jackknife(r, J, x, c, blk)
        if jk is None:
            return None
        se_step, nb = jk
        # secant slope of the step against the offset, only from moves far above the noise
        if len(hist) >= 2 and abs(hist[-1][0] - hist[-2][0]) > 4 * se_step:
            kap = float(np.clip(-(hist[-1][1] - hist[-2][1]) / (hist[-1][0] - hist[-2][0]), 0.3, 1.5))
        se = se_step / kap
        ends.append(d + dd / kap)
        if abs(dd / kap) < max(2e-5, 0.25 * se):  # converged: the step is well inside the noise
            converged = True
            break
        d += dd / kap
        beta += float(x[1])
    est = ends[-1]
    if not converged and len(ends) >= 3 and np.ptp(ends[-3:]) <= 2 * se:
        # the re-matching makes the last steps wander within the noise: their mean
        est, converged = float(np.mean(ends[-3:])), True
    return WholeFit(
        delta_s=float(est),
        sigma_s=se,
        converged=converged,
        n_iterations=len(hist),
        n_residuals=int(len(r)),
        n_blocks=int(nb),
        scale_m=scale,
        scale_start_m=scale0,
        range_bias_m=float(beta + x[1]),
        steps_s=tuple(float(h[1]) for h in hist),
    )
