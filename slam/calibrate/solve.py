"""The estimation: world points and their derivatives, pairs, robust Gauss-Newton, jackknife.

Model. A sample (a group of beams, :mod:`slam.calibrate.motion`) measured at laser-clock time
``t`` with the sensor-frame mean point ``y`` and mean beam direction ``u`` lies in the base frame
at ``P = T_base_flange(t + time) @ T0 @ D @ (y - range * u)``, ``T0`` the initial mount and
``D = make_T(R_D, t_D)`` the mount correction in the sensor frame. The derivatives: by ``t_D``
``R_A`` (``R_A`` the rotation of ``T_base_flange @ T0``), by a right rotation ``R_D exp(w)``
``-R_A R_D [y - range u]x``, by the time offset the point's velocity ``v + omega x (P - p)``
(flange velocity and angular velocity from the splines), by the range offset ``-R_A R_D u``.

Pairs. The motion is cut into time blocks; block k belongs to class k mod 4. The queries of
class c + 2 are matched to the reference samples of class c (so a query never pairs with its
own neighbourhood in time: the nearest reference is at least one block away, and the wrist has
turned in between): nearest reference sample, then the local plane of that sample's
``plane_neighbours`` nearest references (PCA; a plane only where the smallest eigenvalue is
well below the middle one). The plane is taken around the reference sample, not around the
query: the neighbours nearest a noisy query lie on its side of the surface. The query's own
surface (its neighbours in its own class) must be a plane too, agree with the reference plane
in orientation, and the reference is searched from the query moved back along its beam onto
that surface, so that which pair a query gets does not depend on its noise (:func:`find_pairs`).
Residual: the measured query's distance to the plane; its derivative: the normal times the
difference between the query's derivative and the mean derivative of the plane's samples (both
sides move with the parameters).

Solve. Cauchy-weighted Gauss-Newton on the fixed pairs (a few reweighting passes on the 8x8
normal matrix), with the prior of the initial guess while the determined components are not yet
known; then new pairs at the new parameters. The standard deviation is a delete-one-block
jackknife over the time blocks at the final pairs, a block taking with it the pairs of its
queries and of its references (residuals of one block share their planes and their systematic
errors; the formal covariance of independent residuals is 1.3 to 3.5 times too small,
docs/calibrate.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from slam import se3
from slam.calibrate.motion import FlangeMotion, Samples


@dataclass
class State:
    """Current parameters: mount correction (R_D, t_D) in the sensor frame, time and range offsets."""

    R_D: np.ndarray
    t_D: np.ndarray
    time_s: float
    range_m: float

    def copy(self) -> State:
        return State(self.R_D.copy(), self.t_D.copy(), float(self.time_s), float(self.range_m))

    def vector(self) -> np.ndarray:
        """(8,) x, y, z (m), rotation vector of R_D (rad), time (s), range (m)."""
        return np.concatenate([self.t_D, se3.rotvec_from_R(self.R_D), [self.time_s, self.range_m]])

    def apply(self, x: np.ndarray) -> None:
        """Add a step (8,): translation and offsets added, rotation right-multiplied."""
        self.t_D = self.t_D + x[:3]
        self.R_D = self.R_D @ se3.R_from_rotvec(x[3:6])
        self.time_s += float(x[6])
        self.range_m += float(x[7])


def world_points(
    samples: Samples, motion: FlangeMotion, T0: np.ndarray, st: State, jacobian: bool = True, chunk: int = 200_000
) -> tuple[np.ndarray, np.ndarray | None]:
    """Base-frame points (S, 3) of the samples at the state, and their derivatives (S, 3, 8)."""
    S = len(samples)
    P = np.empty((S, 3))
    J = np.empty((S, 3, 8)) if jacobian else None
    R0, t0 = T0[:3, :3], T0[:3, 3]
    for a in range(0, S, chunk):
        sl = slice(a, min(S, a + chunk))
        p, R, v, w = motion.at(samples.t_s[sl] + st.time_s)
        y = samples.y_m[sl] - st.range_m * samples.u[sl]
        RA = R @ R0
        s = y @ st.R_D.T + st.t_D
        pa = p + R @ t0
        Pc = np.einsum("mij,mj->mi", RA, s) + pa
        P[sl] = Pc
        if jacobian:
            RAD = RA @ st.R_D
            J[sl, :, 0:3] = RA
            J[sl, :, 3:6] = -RAD @ se3.skew(y)
            J[sl, :, 6] = v + np.cross(w, Pc - p)
            J[sl, :, 7] = -np.einsum("mij,mj->mi", RAD, samples.u[sl])
    return P, J


@dataclass(frozen=True)
class Pairs:
    """Point-to-plane residuals at one state.

    e_m : (M,) signed distance of each query to its plane, m.
    J : (M, 8) derivative of e by the parameters.
    block : (M,) time block of the query; ref_block : (M,) of the reference sample hit.
    query : (M,) sample index of the query; normal : (M, 3) the plane's unit normal.
    n_queries : queries tried.
    """

    e_m: np.ndarray
    J: np.ndarray
    block: np.ndarray
    ref_block: np.ndarray
    query: np.ndarray
    n_queries: int
    normal: np.ndarray | None = None


def _neighbours(tree: cKDTree, centres: np.ndarray, neighbours: int, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``neighbours`` nearest points of ``tree`` within ``radius_m`` of each centre: indices
    (U, K) and found mask (U, K) (found ones first: the query returns them sorted by distance)."""
    dist, nb = tree.query(centres, k=neighbours, distance_upper_bound=radius_m, workers=-1)
    ok = np.isfinite(dist)
    return np.where(ok, nb, 0), ok


def _planes(pts: np.ndarray, nb: np.ndarray, ok: np.ndarray, plane_ratio: float):
    """Local planes (PCA) of the neighbourhoods ``nb`` (U, K; mask ``ok``) of ``pts``: mean m
    (U, 3), unit normal n (U, 3), planar (U,) flag, and the sparse averaging matrix A
    (U, len(pts)) over each neighbourhood (A @ f: the mean of f over it).

    The moments come from sparse sums over the neighbourhoods (no (U, K, 3) gathers), in
    coordinates relative to the points' mean (the covariances of centimetre patches are
    differences of squared metres otherwise)."""
    cnt = ok.sum(axis=1)
    indptr = np.concatenate([[0], np.cumsum(cnt)])
    A = sparse.csr_matrix(((1.0 / np.maximum(cnt, 1)).repeat(cnt), nb[ok], indptr), shape=(len(nb), len(pts)))
    o = pts.mean(axis=0)
    x = pts - o
    mom = A @ np.column_stack(
        [
            x,
            x[:, 0] * x[:, 0],
            x[:, 0] * x[:, 1],
            x[:, 0] * x[:, 2],
            x[:, 1] * x[:, 1],
            x[:, 1] * x[:, 2],
            x[:, 2] * x[:, 2],
        ]
    )
    m = mom[:, :3]
    C = np.empty((len(nb), 3, 3))
    for k, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        C[:, i, j] = C[:, j, i] = mom[:, 3 + k] - m[:, i] * m[:, j]
    ev, evec = np.linalg.eigh(C)
    planar = (cnt >= 6) & (ev[:, 0] <= plane_ratio * ev[:, 1])
    return m + o, evec[:, :, 0], planar, A


def find_pairs(
    P: np.ndarray,
    J: np.ndarray | None,
    samples: Samples,
    query_mask: np.ndarray,
    *,
    hit_radius_m: float,
    plane_radius_m: float,
    neighbours: int,
    plane_ratio: float,
    normal_max_angle_deg: float = 30.0,
    cache: dict | None = None,
) -> Pairs:
    """Residuals of the queries (``query_mask``) against the planes of the references two
    classes away (see the module docstring).

    normal_max_angle_deg : a pair also needs the query's own surface (the plane of its
        neighbours in its own class, i.e. from nearby times) to be planar and to agree with the
        reference plane within this angle.
    cache : a dict kept between calls on the same samples: the neighbourhoods of every sample in
        its own class are found on the first call and reused (their planes are fitted again at
        every call). Only for calls whose parameters differ by far less than the plane radius
        (the fine stage); None finds them every time.

    The reference is searched from the query moved back along its beam onto its own surface
    (with the derivatives ``J`` known; else from the mean of its own neighbours). Range noise
    moves a point along its beam, mostly along the surface at grazing incidence, and with it
    the reference sample found and that sample's view; pairs searched from the noisy point
    itself correlate the query's noise with the derivative by the range offset (measured on a
    full Multiline with the truth: +0.37 mm of range offset at the true parameters, +0.07 mm
    searched from the projected point). The residual is still the measured query's.
    """
    cls = samples.block % 4
    hoods = _ClassNeighbourhoods(P, cls, neighbours, plane_radius_m, cache)
    rule = _PairRule(
        hit_radius_m=hit_radius_m,
        neighbours=neighbours,
        # the own surface only checks the query and moves it along its beam
        own_neighbours=max(6, neighbours // 2),
        plane_ratio=plane_ratio,
        cos_max=float(np.cos(np.radians(normal_max_angle_deg))),
    )
    parts = []
    nq = 0
    for c in range(4):
        cq = (c + 2) % 4
        qry = np.nonzero(query_mask & (cls == cq))[0]
        nq += len(qry)
        if hoods.trees[c] is None or hoods.trees[cq] is None or not len(qry):
            continue
        part = _class_pairs(P, J, samples, hoods, c, qry, rule)
        if part is not None:
            parts.append(part)
    return _joined_pairs(parts, nq, J is not None)


@dataclass(frozen=True)
class _PairRule:
    """What makes a pair (see :func:`find_pairs`): the reference sample within ``hit_radius_m``,
    planes from ``neighbours`` references and ``own_neighbours`` of the query's own class, planar
    by ``plane_ratio``, normals agreeing to ``cos_max``."""

    hit_radius_m: float
    neighbours: int
    own_neighbours: int
    plane_ratio: float
    cos_max: float


class _ClassNeighbourhoods:
    """The samples of each of the four classes, the kd-tree of each (None for a class of fewer than
    ``neighbours`` samples) and neighbourhoods within ``radius_m`` in a sample's own class
    (with ``cache``, found once for every sample and kept there: see :func:`find_pairs`)."""

    def __init__(self, P: np.ndarray, cls: np.ndarray, neighbours: int, radius_m: float, cache: dict | None):
        self.P = P
        self.members = [np.nonzero(cls == c)[0] for c in range(4)]
        self.trees = [
            cKDTree(P[m], balanced_tree=False, compact_nodes=False) if len(m) >= neighbours else None
            for m in self.members
        ]
        self.neighbours = neighbours
        self.radius_m = radius_m
        self.cache = cache

    def hood(self, c: int, rows: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Neighbourhoods (in class c, local indices) of the class-c samples at local ``rows``."""
        cache = self.cache
        if cache is None:
            return _neighbours(self.trees[c], self.P[self.members[c]][rows], k, self.radius_m)
        if c not in cache:
            cache[c] = _neighbours(self.trees[c], self.P[self.members[c]], self.neighbours, self.radius_m)
        nb, ok = cache[c]
        return nb[rows, :k], ok[rows, :k]


def _class_pairs(
    P: np.ndarray,
    J: np.ndarray | None,
    samples: Samples,
    hoods: _ClassNeighbourhoods,
    c: int,
    qry: np.ndarray,
    rule: _PairRule,
):
    """The pairs of the queries ``qry`` (of class c + 2) with the planes of class c: residuals,
    their derivatives (None without J), the query and reference blocks, the queries and the
    normals; None when no query hits a reference."""
    ref = hoods.members[c]
    cq = (c + 2) % 4
    Pr = P[ref]
    # the query's own surface (its neighbours in its own class, from nearby times)
    mq, nq_own, planar_q, _ = _planes(
        P[hoods.members[cq]],
        *hoods.hood(cq, np.searchsorted(hoods.members[cq], qry), rule.own_neighbours),
        rule.plane_ratio,
    )
    where = mq if J is None else _onto_own_surface(P[qry], J[qry, :, 7], mq, nq_own)
    qry, where, nq_own = qry[planar_q], where[planar_q], nq_own[planar_q]
    d, h = hoods.trees[c].query(where, k=1, distance_upper_bound=rule.hit_radius_m, workers=-1)
    hit = np.isfinite(d)
    qry, h = qry[hit], h[hit]
    if not len(qry):
        return None
    uh, inv = np.unique(h, return_inverse=True)
    m, n, planar, A = _planes(Pr, *hoods.hood(c, uh, rule.neighbours), rule.plane_ratio)
    good = planar[inv]
    good &= np.abs(np.einsum("qi,qi->q", nq_own[hit], n[inv])) >= rule.cos_max
    qry, h, iu = qry[good], h[good], inv[good]
    e = np.einsum("qi,qi->q", n[iu], P[qry] - m[iu])
    de = None
    if J is not None:
        # mean derivative of each plane's samples
        Jm = (A @ J[ref].reshape(len(ref), 24)).reshape(len(uh), 3, 8)
        de = np.einsum("qi,qij->qj", n[iu], J[qry] - Jm[iu])
    return e, de, samples.block[qry], samples.block[ref[h]], qry, n[iu]


def _onto_own_surface(Pq: np.ndarray, dP_drange: np.ndarray, mq: np.ndarray, nq_own: np.ndarray) -> np.ndarray:
    """The queries Pq (Q, 3) moved back along their beams (the derivative by the range offset,
    (Q, 3)) onto their own surfaces (mean mq, normal nq_own); the surface's mean for a beam that
    grazes it (see :func:`find_pairs`)."""
    wq = -dP_drange
    wq /= np.maximum(np.linalg.norm(wq, axis=1, keepdims=True), 1e-12)
    cw = np.einsum("qi,qi->q", nq_own, wq)
    steep = np.abs(cw) > 0.2
    lam = np.einsum("qi,qi->q", nq_own, Pq - mq) / np.where(steep, cw, 1.0)
    return np.where(steep[:, None], Pq - lam[:, None] * wq, mq)


def _joined_pairs(parts: list, nq: int, with_J: bool) -> Pairs:
    """The pairs of every class in one :class:`Pairs` (``nq`` queries tried)."""
    if not parts:
        z = np.zeros(0)
        return Pairs(
            z, np.zeros((0, 8)), z.astype(np.int64), z.astype(np.int64), z.astype(np.int64), nq, np.zeros((0, 3))
        )
    es, Js, bs, rbs, qs, ns = zip(*parts)
    return Pairs(
        np.concatenate(es),
        np.concatenate(Js) if with_J else np.zeros((0, 8)),
        np.concatenate(bs),
        np.concatenate(rbs),
        np.concatenate(qs),
        nq,
        np.concatenate(ns),
    )


def robust_scale(e: np.ndarray) -> float:
    """1.4826 x median absolute residual (the standard deviation for Gaussian residuals)."""
    return float(1.4826 * np.median(np.abs(e))) if len(e) else float("nan")


@dataclass(frozen=True)
class Step:
    """One Gauss-Newton step on fixed pairs.

    x : (8,) the step (zero for inactive components); w : (M,) the final Cauchy weights;
    H : (8, 8) weighted normal matrix of the data (J^T W J, all components); g : (8,) J^T W e at
    the start; scale_m : robust residual scale; c_m : Cauchy scale.
    """

    x: np.ndarray
    w: np.ndarray
    H: np.ndarray
    scale_m: float
    c_m: float


def gauss_newton(
    pairs: Pairs,
    active: np.ndarray,
    prior_info: np.ndarray | None,
    prior_offset: np.ndarray,
    cauchy_c: float,
    passes: int = 5,
    min_scale_m: float = 0.0,
) -> Step:
    """Robust step on fixed pairs, ``active`` (8,) bool the components that move.

    prior_info : (8,) inverse prior variances, or None for no prior; prior_offset : (8,) the
    current parameters minus the initial ones (the prior pulls them back by prior_info).
    """
    e, J = pairs.e_m, pairs.J
    s = robust_scale(e)
    c = cauchy_c * max(s, min_scale_m, 1e-6)
    a = np.nonzero(active)[0]
    x = np.zeros(8)
    w = np.ones(len(e))
    for _ in range(passes):
        r = e + J @ x
        w = 1.0 / (1.0 + (r / c) ** 2)
        Ja = J[:, a]
        Ha = np.einsum("q,qi,qj->ij", w, Ja, Ja)
        ga = Ja.T @ (w * e)
        if prior_info is not None:
            # the prior is on the parameters themselves: info * (offset + x) joins the gradient,
            # in the units of the data term (squared residuals): times the residual variance
            pi = prior_info[a] * max(s, 1e-3) ** 2
            Ha = Ha + np.diag(pi)
            ga = ga + pi * prior_offset[a]
        x = np.zeros(8)
        x[a] = -np.linalg.solve(Ha + 1e-18 * np.eye(len(a)), ga)
    r = e + J @ x
    w = 1.0 / (1.0 + (r / c) ** 2)
    H = np.einsum("q,qi,qj->ij", w, J, J)
    return Step(x=x, w=w, H=H, scale_m=s, c_m=c)


def information(pairs: Pairs, step: Step) -> np.ndarray:
    """(8, 8) formal information of the data (inverse covariance for independent residuals):
    J^T W J divided by the weighted residual variance."""
    r = pairs.e_m + pairs.J @ step.x
    var = float(np.sum(step.w * r * r) / max(np.sum(step.w), 1.0))
    return step.H / max(var, 1e-18)


def jackknife(pairs: Pairs, step: Step, active: np.ndarray, use_ref_block: bool = True) -> np.ndarray:
    """(8,) delete-one-block jackknife standard deviations of the step (inactive: 0).

    Deleting block k removes every residual whose query lies in block k, and (``use_ref_block``)
    every residual whose reference sample does: both sides of a pair carry the block's errors.
    """
    a = np.nonzero(active)[0]
    out = np.zeros(8)
    if not len(a) or not len(pairs.e_m):
        return out
    blocks = np.unique(np.concatenate([pairs.block, pairs.ref_block]) if use_ref_block else pairs.block)
    nb = len(blocks)
    if nb < 3:
        return np.full(8, np.inf) * active
    r = pairs.e_m + pairs.J @ step.x  # residuals after the step: the jackknife re-solves around it
    w = step.w
    Ja = pairs.J[:, a]
    na = len(a)
    bq = np.searchsorted(blocks, pairs.block)
    Hb = np.zeros((nb, na, na))
    gb = np.zeros((nb, na))
    WJ = w[:, None] * Ja
    flat = np.einsum("qi,qj->qij", WJ, Ja).reshape(len(r), na * na)
    g_all = WJ * r[:, None]
    for i in range(na * na):
        Hb[:, i // na, i % na] = np.bincount(bq, flat[:, i], minlength=nb)
    for i in range(na):
        gb[:, i] = np.bincount(bq, g_all[:, i], minlength=nb)
    if use_ref_block:
        br = np.searchsorted(blocks, pairs.ref_block)
        other = br != bq  # a pair inside one block is removed once
        for i in range(na * na):
            Hb[:, i // na, i % na] += np.bincount(br[other], flat[other, i], minlength=nb)
        for i in range(na):
            gb[:, i] += np.bincount(br[other], g_all[other, i], minlength=nb)
    H = np.einsum("qi,qj->ij", WJ, Ja)
    g = g_all.sum(axis=0)
    Hk = H[None] - Hb + 1e-18 * np.eye(na)[None]
    xk = -np.linalg.solve(Hk, (g[None] - gb)[..., None])[..., 0]
    var = (nb - 1) / nb * np.sum((xk - xk.mean(axis=0)) ** 2, axis=0)
    out[a] = np.sqrt(var)
    return out
