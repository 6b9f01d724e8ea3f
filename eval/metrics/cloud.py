"""Cloud-to-cloud distances as CloudCompare's C2C tool computes them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from eval.metrics.stats import Histogram, Stats, spatial_order
from slam.errors import InputError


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


def _plane_distance(query: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    """|distance| of query (K, 3) to the least-squares plane through nbrs (K, k, 3)."""
    c = nbrs.mean(axis=1)
    d = nbrs - c[:, None, :]
    cov = np.einsum("kni,knj->kij", d, d)
    _, vec = np.linalg.eigh(cov)
    normal = vec[:, :, 0]  # eigenvector of the smallest eigenvalue
    return np.abs(np.einsum("ki,ki->k", query - c, normal))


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
) -> C2CResult:
    """C2C distance of every compared point (P, 3) to the reference cloud (R, 3), metres.

    ``local_model="plane"`` follows CloudCompare's "local model: least square plane" with a kNN
    neighbourhood of ``k`` (CloudCompare's default 6) around the nearest reference point; the
    result is min(nearest-point distance, plane distance), which only removes sampling noise.
    ``reference_tree`` reuses a cKDTree built on ``reference_xyz_m``.

    ``max_points``: measure only every n-th compared point, n = ceil(P / max_points) (the result's
    ``step``; ``distances_m`` then has ceil(P / n) entries). An exact nearest-neighbour query costs
    about 100x more for a point 0.3 m off the reference surfaces than for one on them (the kd-tree
    must visit every cell that reaches into the empty ball around it), so a cloud with a 1 m drift
    takes minutes; its statistics from a systematic subsample are the same to well under 1 %.
    """
    q = np.asarray(compared_xyz_m, dtype=float).reshape(-1, 3)
    step = 1
    if max_points is not None:
        if max_points < 1:
            raise InputError(f"cloud_to_cloud: max_points must be >= 1, got {max_points}")
        step = max(1, -(-len(q) // int(max_points)))
        q = q[::step]
    ref = np.asarray(reference_xyz_m, dtype=float).reshape(-1, 3)
    if len(ref) == 0:
        raise InputError("cloud_to_cloud: the reference cloud is empty")
    if local_model not in ("none", "plane"):
        raise InputError(f"cloud_to_cloud: local_model must be 'none' or 'plane', got {local_model!r}")
    if local_model == "plane" and (k < 3 or k > len(ref)):
        raise InputError(f"cloud_to_cloud: the plane model needs 3 <= k <= {len(ref)} neighbours, got k={k}")
    tree = reference_tree if reference_tree is not None else cKDTree(ref, balanced_tree=False)
    ub = np.inf if max_distance_m is None else float(max_distance_m)
    order = spatial_order(q)
    qs = q[order]
    dist_s = np.empty(len(q))
    for s in range(0, len(q), chunk):
        sl = slice(s, min(s + chunk, len(q)))
        d, j = tree.query(qs[sl], k=1, workers=-1, distance_upper_bound=ub)
        if local_model == "plane":
            ok = np.isfinite(d)
            if np.any(ok):
                _, nb = tree.query(ref[j[ok]], k=k, workers=-1)
                dp = _plane_distance(qs[sl][ok], ref[nb])
                d = d.copy()
                d[ok] = np.minimum(d[ok], dp)
        dist_s[sl] = d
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
    )
