"""Map quality without a reference: mean map entropy and mean plane variance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from eval.metrics.stats import subsample_indices
from slam.errors import InputError


@dataclass(frozen=True)
class MapQuality:
    """Mean map entropy and mean plane variance (Razlaw et al. 2015).

    mean_map_entropy : mean over evaluated points of h(p) = 0.5 ln |2 pi e Sigma(p)|, Sigma the
        covariance of the points within ``radius_m`` (lower = crisper map; unit: nats, relative
        to metres).
    mean_plane_variance_m2 : mean over the same points of the smallest eigenvalue of Sigma(p), m^2.
    n_evaluated : query points (every ``query_step``-th point); n_solitary of them had at most
        ``min_neighbors`` neighbours in the cloud (or a degenerate covariance) and are left out;
        n_used remain.
    cloud_step : the covariances use every ``cloud_step``-th point of the cloud (see
        :func:`map_quality`; covariances of surface patches do not depend on the sampling density).
    """

    mean_map_entropy: float
    mean_plane_variance_m2: float
    radius_m: float
    min_neighbors: int
    n_evaluated: int
    n_used: int
    n_solitary: int
    query_step: int
    cloud_step: int


#: points of the cloud's sample on which the median neighbour count is taken (see map_quality)
PROBE_POINTS = 500_000
#: samples of the cloud (steps s, 2s, 4s, 8s) among which each neighbourhood takes the sparsest
#: that still holds about target_neighbors points (see map_quality)
ADAPTIVE_LEVELS = 4


def _local_covariances(
    q: np.ndarray, tree: cKDTree, cloud: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour count (m,) and covariance (m, 3, 3) of the cloud points within radius of q (m, 3)."""
    m = len(q)
    # sparse neighbour lists as arrays (no Python list per point)
    pairs = cKDTree(q).sparse_distance_matrix(tree, radius_m, output_type="ndarray")
    i = pairs["i"].astype(np.int64)
    nb = cloud[pairs["j"]] - q[i]  # centred on the query point: no cancellation in E[xx^T] - mu mu^T
    n = np.bincount(i, minlength=m).astype(float)
    s1 = np.stack([np.bincount(i, weights=nb[:, a], minlength=m) for a in range(3)], axis=1)
    s2 = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s2[:, a, b] = s2[:, b, a] = np.bincount(i, weights=nb[:, a] * nb[:, b], minlength=m)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = s1 / n[:, None]
        cov = s2 / n[:, None, None] - np.einsum("ki,kj->kij", mu, mu)
    return n, cov


def map_quality(
    xyz_m: np.ndarray,
    *,
    radius_m: float = 0.3,
    min_neighbors: int = 15,
    max_query_points: int | None = 20_000,
    max_cloud_points: int | None = 4_000_000,
    target_neighbors: int | None = 512,
    cloud_step: int | None = None,
    chunk: int = 2_000,
) -> MapQuality:
    """Mean map entropy (MME) and mean plane variance (MPV) of a cloud (P, 3) without reference.

    Definitions from J. Razlaw, D. Droeschel, D. Holz, S. Behnke, "Evaluation of registration
    methods for sparse 3D laser scans", ECMR 2015 (also the AIS-Bonn / Autoware
    ``mean_map_entropy`` tool: radius 0.3 m, a point needs more than 15 neighbours, the
    normalised covariance Sigma = 1/n sum (p - mu)(p - mu)^T, entropy 0.5 ln det(2 pi e Sigma)).
    MPV here is the mean smallest eigenvalue of Sigma(p) (the variance of the patch along its
    normal); the tool's "plane variance" variant (mean distance of the farthest quarter of the
    points to a RANSAC plane) is not reproduced.

    Cost control, reported in the result: the scores are averaged over every k-th point
    (``max_query_points``); the cloud is every j-th point of the input (at most
    ``max_cloud_points``); the covariances use every ``cloud_step``-th point of the input, the step
    chosen so that a median neighbourhood keeps about ``target_neighbors`` points (None: all),
    because a dense scan has thousands of points within 0.3 m and the covariance of a sampled
    surface patch does not depend on the sampling density; a neighbourhood that would still hold
    more than twice that (near the scanner the density is many times the median) uses every
    2nd, 4th or 8th of those points instead (:data:`ADAPTIVE_LEVELS`), so that each keeps about
    ``target_neighbors`` and the cost is that many per query point. The median neighbour count is taken
    on every p-th point of the cloud (p chosen to keep about :data:`PROBE_POINTS` points) times p,
    not counted point by point. A query point is solitary when the cloud holds at most
    ``min_neighbors`` points within the radius: decided on the sampled points when they alone are
    more, on the whole cloud otherwise (a subset has no more points than the whole). Neighbourhoods
    left with fewer than 10 sampled points are computed from the whole cloud. The sampling biases
    the entropy slightly low (log det of an estimated covariance: about -0.02 at 512 points,
    measured on a Multiline cloud), so compare clouds at the same ``cloud_step``: pass the step of
    one result as ``cloud_step`` (a stride over the input points) to evaluate another cloud the
    same way.
    """
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    if len(xyz) == 0:
        raise InputError("map_quality: empty cloud")
    qi = subsample_indices(len(xyz), max_query_points)
    ci = subsample_indices(len(xyz), max_cloud_points)
    cloud = _SampledCloud(xyz[ci], radius_m)
    q_all = xyz[qi]
    cstride = int(ci[1] - ci[0]) if len(ci) > 1 else 1
    p = max(1, len(cloud.xyz) // PROBE_POINTS)
    step = _covariance_step(cloud, q_all, p, cstride, cloud_step, target_neighbors, min_neighbors)
    lev = _levels(cloud, q_all, step, target_neighbors)
    n_sub, cov = _leveled_covariances(cloud, q_all, lev, step, chunk)
    dense = n_sub > min_neighbors
    if step > 1:
        _recount_sparse(cloud, q_all, dense, cov, n_sub, p, step, min_neighbors)
    ent, pv = _entropy_and_plane_variance(cov, dense)
    used = np.isfinite(ent)
    return MapQuality(
        mean_map_entropy=float(ent[used].mean()) if np.any(used) else float("nan"),
        mean_plane_variance_m2=float(pv[used].mean()) if np.any(used) else float("nan"),
        radius_m=float(radius_m),
        min_neighbors=int(min_neighbors),
        n_evaluated=int(len(qi)),
        n_used=int(used.sum()),
        n_solitary=int(len(qi) - used.sum()),
        query_step=int(qi[1] - qi[0]) if len(qi) > 1 else 1,
        cloud_step=int(step * cstride),
    )


class _SampledCloud:
    """The cloud (C, 3) of :func:`map_quality` and the kd-trees of its every stride-th point,
    each built once, searched within ``radius_m``."""

    def __init__(self, xyz: np.ndarray, radius_m: float):
        self.xyz = xyz
        self.radius_m = radius_m
        self._trees: dict[int, cKDTree] = {}

    def tree(self, stride: int) -> cKDTree:
        if stride not in self._trees:
            self._trees[stride] = cKDTree(self.xyz[::stride], balanced_tree=False, compact_nodes=False)
        return self._trees[stride]

    def counts(self, stride: int, q: np.ndarray) -> np.ndarray:
        """Points of every stride-th point within the radius of each of q (m, 3)."""
        return np.asarray(
            self.tree(stride).query_ball_point(q, self.radius_m, return_length=True, workers=-1), np.int64
        )


def _covariance_step(
    cloud: _SampledCloud,
    q_all: np.ndarray,
    p: int,
    cstride: int,
    cloud_step: int | None,
    target_neighbors: int | None,
    min_neighbors: int,
) -> int:
    """The stride over the cloud whose median neighbourhood holds about ``target_neighbors``
    points (the median count taken on every p-th point), or the one of ``cloud_step`` (a stride
    over the input points, the cloud being every cstride-th)."""
    step = 1
    if cloud_step is not None:
        step = max(1, int(round(cloud_step / cstride)))
    elif target_neighbors:
        est = cloud.counts(p, q_all) * p
        med = float(np.median(est[est > min_neighbors])) if np.any(est > min_neighbors) else 0.0
        step = max(1, int(med // target_neighbors))
    return step


def _levels(cloud: _SampledCloud, q_all: np.ndarray, step: int, target_neighbors: int | None) -> np.ndarray:
    """Level j (Q,) of each query: its neighbourhood from every (step << j)-th point, the sparsest
    sample that still holds about target_neighbors points (:data:`ADAPTIVE_LEVELS`)."""
    lev = np.zeros(len(q_all), np.int64)
    if target_neighbors and ADAPTIVE_LEVELS > 1:
        top = ADAPTIVE_LEVELS - 1
        n_top = cloud.counts(step << top, q_all)
        for j in range(1, ADAPTIVE_LEVELS):
            lev[n_top * (1 << (top - j)) >= target_neighbors] = j
    return lev


def _leveled_covariances(
    cloud: _SampledCloud, q_all: np.ndarray, lev: np.ndarray, step: int, chunk: int
) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour count (Q,) and covariance (Q, 3, 3) of each query from its level's sample, in
    chunks of ``chunk`` queries."""
    n_sub = np.empty(len(q_all), np.int64)
    cov = np.empty((len(q_all), 3, 3))
    for j in np.unique(lev):
        stride = step << int(j)
        sel = np.flatnonzero(lev == j)
        for s in range(0, len(sel), chunk):
            sl = sel[s : s + chunk]
            n_sub[sl], cov[sl] = _local_covariances(q_all[sl], cloud.tree(stride), cloud.xyz[::stride], cloud.radius_m)
    return n_sub, cov


def _recount_sparse(
    cloud: _SampledCloud,
    q_all: np.ndarray,
    dense: np.ndarray,
    cov: np.ndarray,
    n_sub: np.ndarray,
    p: int,
    step: int,
    min_neighbors: int,
) -> None:
    """In place: ``dense`` of the queries a sample left at or below min_neighbors, and ``cov`` of
    the dense ones left with fewer than 10 sampled points, from the whole cloud."""
    # a sample holds no more points than the whole cloud: only the queries it leaves at or
    # below min_neighbors are counted again, on the probe's sample first, then on the cloud
    open_ = np.flatnonzero(~dense)
    for stride in ([p] if 1 < p < step else []) + [1]:
        if len(open_) == 0:
            break
        dense[open_] = cloud.counts(stride, q_all[open_]) > min_neighbors
        open_ = open_[~dense[open_]]
    redo = np.flatnonzero(dense & (n_sub < 10))
    if len(redo):
        _, cov[redo] = _local_covariances(q_all[redo], cloud.tree(1), cloud.xyz, cloud.radius_m)


def _entropy_and_plane_variance(cov: np.ndarray, dense: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entropy 0.5 ln det(2 pi e Sigma) and smallest eigenvalue (Q,) of the dense queries'
    covariances; NaN for the others and for a covariance that is not positive definite."""
    ent = np.full(len(cov), np.nan)
    pv = np.full(len(cov), np.nan)
    ok = np.flatnonzero(dense)
    if len(ok):
        c = cov[ok]
        sign, logdet = np.linalg.slogdet(2.0 * math.pi * math.e * c)
        good = sign > 0
        lam = np.linalg.eigvalsh(c)[:, 0]
        ent[ok] = np.where(good, 0.5 * logdet, np.nan)
        pv[ok] = np.where(good, np.maximum(lam, 0.0), np.nan)
    return ent, pv
