"""Cloud-to-cloud distances as CloudCompare's C2C tool computes them, in bounded time.

Cost of an exact nearest-neighbour query. A kd-tree answers a point lying on the reference
surfaces after visiting a few leaves; a point at distance d from them has to visit every leaf
within d (about 2 pi d / h of them on a surface, h the size of a leaf), so the cost grows with
the distance: a cloud distorted by a 1 m drift has most of its cost in the points metres off.
What keeps it down here:

- the tree (:func:`build_reference_tree`) keeps its nodes' split boxes (``compact_nodes=False``):
  the search then prunes far queries an order of magnitude better than with boxes shrunk to the
  points (the same distances; the build is faster too);
- the points are searched in an order in which neighbouring queries touch neighbouring leaves
  (Morton order, or any order given), first with the upper bound ``near_m`` (exact for every
  point nearer than that, cheap for the others), then the others with the bound ``far_exact_m``
  (exact for every point nearer than that; the search never looks farther);
- when more than ``far_exact_max_points`` points are farther than ``far_exact_m``, those are
  measured against the reference thinned to one point per voxel, the voxel chosen per point so
  that the distance comes out at most ``far_tolerance`` (a fraction of it) too large and never too
  small (:class:`_ThinnedLevels`). Their cost is bounded too, so the whole C2C costs at most
  about that of every point being ``far_exact_m`` off plus ``far_exact_max_points`` exact far
  queries, however large the distortion. ``far_tolerance=None``: exact everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from eval.metrics.stats import Histogram, Stats, _spread_bits, spatial_order
from slam.errors import InputError

#: leaf size of :func:`build_reference_tree` (measured on a 7 M point Multiline truth: 32 is as fast as
#: 16 for queries on the surfaces and 20 % faster for far ones)
LEAF_SIZE = 32


def build_reference_tree(reference_xyz_m: np.ndarray) -> cKDTree:
    """The kd-tree :func:`cloud_to_cloud` searches (split boxes kept: see the module docstring)."""
    ref = np.asarray(reference_xyz_m, dtype=float).reshape(-1, 3)
    return cKDTree(ref, leafsize=LEAF_SIZE, balanced_tree=False, compact_nodes=False)


@dataclass(frozen=True)
class C2CResult:
    """Cloud-to-cloud distances as CloudCompare's C2C tool computes them.

    distances_m : (P,) distance of each compared point to the reference, metres; NaN beyond
        ``max_distance_m`` (those are counted in ``n_beyond`` and left out of stats/histogram).
    stats : statistics over the points within the max distance.
    histogram : of the distances, bins over [0, max_distance_m or the largest distance].
    local_model : "none" (nearest point) or "plane" (least-squares plane through the k nearest
        reference neighbours of the nearest reference point; the distance is the smaller of the
        nearest-point and plane distances, as CloudCompare does).
    """

    distances_m: np.ndarray
    stats: Stats
    histogram: Histogram
    n_beyond: int
    max_distance_m: float | None
    local_model: str
    k: int
    step: int = 1
    """1: every compared point; n: a systematic subsample (every n-th point, ``max_points``)."""
    n_far: int = 0
    """Points farther than ``near_m`` from the reference."""
    n_approximate: int = 0
    """Far points measured on a thinned reference: their distance is too large by at most
    ``far_tolerance`` times itself (0 when every distance is exact)."""
    far_tolerance: float | None = None
    far_exact_m: float | None = None
    """Every point nearer than this to the reference has its exact distance (None: every point)."""


def _plane_distance(query: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    """|distance| of query (K, 3) to the least-squares plane through nbrs (K, k, 3)."""
    c = nbrs.mean(axis=1)
    d = nbrs - c[:, None, :]
    cov = np.einsum("kni,knj->kij", d, d)
    _, vec = np.linalg.eigh(cov)
    normal = vec[:, :, 0]  # eigenvector of the smallest eigenvalue
    return np.abs(np.einsum("ki,ki->k", query - c, normal))


class _ThinnedLevels:
    """The reference thinned to one point per voxel, voxels of ``v0 * 2**j`` metres.

    Every reference point lies within sqrt(3) v of the kept point of its voxel, so the distance
    d_v of a query to level v satisfies d <= d_v <= d + sqrt(3) v (d: to the whole reference).
    One sort of Morton codes at the finest voxel gives every level (a coarser voxel is a run of
    finer ones). A far point is first measured on the coarsest level, which bounds its distance
    from below (L = d_v - sqrt(3) v); it is then measured once more on the coarsest level with
    sqrt(3) v <= tolerance x L (the whole reference if none is that fine), which is its result:
    too large by at most tolerance x d. The cost of that query is about d / v leaves, bounded.
    """

    def __init__(self, ref: np.ndarray, v0_m: float = 0.01, n_levels: int = 5):
        lo = ref.min(axis=0)
        cells = np.floor((ref - lo) / v0_m).astype(np.uint64)
        if cells.max(initial=0) >= 2**21:
            raise InputError(f"cloud_to_cloud: reference spans more than {2**21 * v0_m:.0f} m; cannot thin it")
        code = (
            _spread_bits(cells[:, 0])
            | (_spread_bits(cells[:, 1]) << np.uint64(1))
            | (_spread_bits(cells[:, 2]) << np.uint64(2))
        )
        self._order = np.argsort(code, kind="stable")
        self._code = code[self._order]
        self._ref = ref
        self.voxel_m = [v0_m * 2**j for j in range(n_levels)]
        self._levels: dict[int, tuple[cKDTree, np.ndarray]] = {}

    def level(self, j: int) -> tuple[cKDTree, np.ndarray]:
        """Tree of level j and the reference rows of its points."""
        if j not in self._levels:
            c = self._code >> np.uint64(3 * j)
            first = np.flatnonzero(np.concatenate([[True], c[1:] != c[:-1]]))
            rows = np.sort(self._order[first])
            self._levels[j] = (build_reference_tree(self._ref[rows]), rows)
        return self._levels[j]

    def distances(self, q: np.ndarray, lower_m: float, tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (Q,) and reference row (Q,) of queries q at least ``lower_m`` from the
        reference, and (Q,) bool: not measured (no level fine enough; the caller measures exactly)."""
        top = len(self.voxel_m) - 1
        tree, rows = self.level(top)
        d, i = tree.query(q, k=1, workers=-1)
        L = np.maximum(d - math.sqrt(3.0) * self.voxel_m[top], lower_m)  # d >= L
        # the coarsest level fine enough for each point (-1: none)
        fine_enough = math.sqrt(3.0) * np.asarray(self.voxel_m)[None, :] <= tolerance * L[:, None]
        n = fine_enough.shape[1]
        lev = np.where(fine_enough.any(axis=1), n - 1 - np.argmax(fine_enough[:, ::-1], axis=1), -1)
        dist, ref_row = d.copy(), rows[np.minimum(i, len(rows) - 1)]
        for j in np.unique(lev):
            if j < 0 or j == top:
                continue
            sel = np.flatnonzero(lev == j)
            tree, rows = self.level(int(j))
            dist[sel], ij = tree.query(q[sel], k=1, workers=-1)
            ref_row[sel] = rows[ij]
        return dist, ref_row, lev < 0


def _far_pass(tree, ref, qs, far, dist_s, nn_s, ub, far_exact_m, far_tolerance, far_exact_max_points, chunk) -> int:
    """Distances (in place) of the points ``far`` that the first pass left beyond ``near_m``:
    exact up to ``far_exact_m``, beyond it on thinned references when there are more than
    ``far_exact_max_points`` (see cloud_to_cloud); returns how many are approximate."""
    n_approx = 0
    bound = ub if far_tolerance is None else min(ub, far_exact_m)
    for s in range(0, len(far), chunk):
        sl = far[s : s + chunk]
        dist_s[sl], nn_s[sl] = tree.query(qs[sl], k=1, workers=-1, distance_upper_bound=bound)
    very_far = far[~np.isfinite(dist_s[far])]
    if len(very_far) > far_exact_max_points and ub > bound:
        d_f, i_f, exact = _ThinnedLevels(ref).distances(qs[very_far], bound, far_tolerance)
        approx = very_far[~exact]
        dist_s[approx], nn_s[approx] = d_f[~exact], i_f[~exact]
        n_approx = len(approx)
        very_far = very_far[exact]
    if len(very_far) and ub > bound:  # few enough (or no tolerance): exact, however far
        for s in range(0, len(very_far), chunk):
            sl = very_far[s : s + chunk]
            dist_s[sl], nn_s[sl] = tree.query(qs[sl], k=1, workers=-1, distance_upper_bound=ub)
    beyond = dist_s[far] > ub  # an approximate distance beyond the max distance counts as beyond
    dist_s[far[beyond]] = np.inf
    return n_approx


def cloud_to_cloud(
    compared_xyz_m: np.ndarray,
    reference_xyz_m: np.ndarray,
    *,
    local_model: Literal["none", "plane"] = "none",
    k: int = 6,
    max_distance_m: float | None = None,
    bins: int = 64,
    chunk: int = 500_000,
    reference_tree: cKDTree | None = None,
    max_points: int | None = None,
    order: np.ndarray | None = None,
    near_m: float = 0.05,
    far_exact_m: float = 2.0,
    far_tolerance: float | None = 0.05,
    far_exact_max_points: int = 200_000,
) -> C2CResult:
    """C2C distance of every compared point (P, 3) to the reference cloud (R, 3), metres.

    ``local_model="plane"`` follows CloudCompare's "local model: least square plane" with a kNN
    neighbourhood of ``k`` (CloudCompare's default 6) around the nearest reference point; the
    result is min(nearest-point distance, plane distance), which only removes sampling noise.
    ``reference_tree`` reuses a tree built on ``reference_xyz_m`` (best :func:`build_reference_tree`).

    ``max_points``: measure only every n-th compared point, n = ceil(P / max_points) (the result's
    ``step``; ``distances_m`` then has ceil(P / n) entries).
    ``order``: a permutation of the (subsampled) compared points in which to query them (default
    Morton order): neighbouring queries should touch neighbouring leaves.
    ``near_m``, ``far_exact_m``, ``far_tolerance``, ``far_exact_max_points``: every point nearer
    than ``far_exact_m`` gets its exact distance; when more than ``far_exact_max_points`` points
    are farther, those are measured to within ``far_tolerance`` (a fraction of their distance; too
    large, never too small) at a bounded cost each (see the module docstring), else exactly too;
    ``far_tolerance=None``: exact everywhere.
    """
    q, step = _compared_points(compared_xyz_m, max_points)
    ref = np.asarray(reference_xyz_m, dtype=float).reshape(-1, 3)
    _check_c2c_options(len(ref), local_model, k, far_tolerance, near_m, far_exact_m)
    tree = reference_tree if reference_tree is not None else build_reference_tree(ref)
    ub = np.inf if max_distance_m is None else float(max_distance_m)
    if order is None:
        order = spatial_order(q)
    elif len(order) != len(q):
        raise InputError(f"cloud_to_cloud: order has {len(order)} entries for {len(q)} compared points")
    qs = q[order]
    dist_s, nn_s = _near_pass(tree, qs, min(near_m, ub), chunk)
    far = np.flatnonzero(~np.isfinite(dist_s))
    n_approx = 0
    if ub > near_m and len(far):
        n_approx = _far_pass(
            tree, ref, qs, far, dist_s, nn_s, ub, far_exact_m, far_tolerance, far_exact_max_points, chunk
        )
    if local_model == "plane":
        _plane_pass(tree, ref, qs, dist_s, nn_s, k, chunk)
    dist = np.empty(len(q))
    dist[order] = dist_s
    beyond = ~np.isfinite(dist)
    dist[beyond] = np.nan
    return C2CResult(
        distances_m=dist,
        stats=Stats.of(dist),
        histogram=Histogram.of(dist, bins=bins, upper=max_distance_m),
        n_beyond=int(beyond.sum()),
        max_distance_m=None if max_distance_m is None else float(max_distance_m),
        local_model=local_model,
        k=int(k),
        step=step,
        n_far=int(len(far)),
        n_approximate=int(n_approx),
        far_tolerance=far_tolerance if n_approx else None,
        far_exact_m=None if far_tolerance is None else float(far_exact_m),
    )


def _compared_points(compared_xyz_m: np.ndarray, max_points: int | None) -> tuple[np.ndarray, int]:
    """The compared points (P', 3) to measure, every n-th for at most ``max_points``, and n."""
    q = np.asarray(compared_xyz_m, dtype=float).reshape(-1, 3)
    step = 1
    if max_points is not None:
        if max_points < 1:
            raise InputError(f"cloud_to_cloud: max_points must be >= 1, got {max_points}")
        step = max(1, -(-len(q) // int(max_points)))
        q = q[::step]
    return q, step


def _check_c2c_options(
    n_ref: int, local_model: str, k: int, far_tolerance: float | None, near_m: float, far_exact_m: float
) -> None:
    """Raise for an empty reference (of ``n_ref`` points) or an option :func:`cloud_to_cloud` cannot use."""
    if n_ref == 0:
        raise InputError("cloud_to_cloud: the reference cloud is empty")
    if local_model not in ("none", "plane"):
        raise InputError(f"cloud_to_cloud: local_model must be 'none' or 'plane', got {local_model!r}")
    if local_model == "plane" and (k < 3 or k > n_ref):
        raise InputError(f"cloud_to_cloud: the plane model needs 3 <= k <= {n_ref} neighbours, got k={k}")
    if far_tolerance is not None and not far_tolerance > 0:
        raise InputError(f"cloud_to_cloud: far_tolerance must be positive or None, got {far_tolerance}")
    if not 0 < near_m <= far_exact_m:
        raise InputError(f"cloud_to_cloud: need 0 < near_m <= far_exact_m, got {near_m} and {far_exact_m}")


def _near_pass(tree: cKDTree, qs: np.ndarray, bound: float, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Distance (Q,) and nearest reference row (Q,) of the queries qs within ``bound`` (inf and
    the tree's size beyond it), in chunks of ``chunk`` queries."""
    dist_s = np.empty(len(qs))
    nn_s = np.empty(len(qs), np.int64)
    for s in range(0, len(qs), chunk):
        sl = slice(s, min(s + chunk, len(qs)))
        dist_s[sl], nn_s[sl] = tree.query(qs[sl], k=1, workers=-1, distance_upper_bound=bound)
    return dist_s, nn_s


def _plane_pass(
    tree: cKDTree, ref: np.ndarray, qs: np.ndarray, dist_s: np.ndarray, nn_s: np.ndarray, k: int, chunk: int
) -> None:
    """In place: the distance of every measured query, the smaller of its nearest-point distance
    and its distance to the plane through the k nearest references of its nearest reference."""
    ok = np.flatnonzero(np.isfinite(dist_s))
    for s in range(0, len(ok), chunk):
        sl = ok[s : s + chunk]
        _, nb = tree.query(ref[nn_s[sl]], k=k, workers=-1)
        dist_s[sl] = np.minimum(dist_s[sl], _plane_distance(qs[sl], ref[nb]))
