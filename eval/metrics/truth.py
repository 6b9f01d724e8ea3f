"""Errors against the simulated truth: per-point (same profile and beam) and to the scene mesh."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from eval.metrics.stats import Stats, spatial_order, subsample_indices
from slam.errors import InputError


@dataclass(frozen=True)
class TruthPointErrors:
    """Distance of each measured point to the truth point of the same (profile, beam).

    errors_m : (P,) metres, NaN where the truth has no point for that (profile, beam).
    truth_index : (P,) int64 row of the matched truth point, -1 where unmatched.
    """

    errors_m: np.ndarray
    truth_index: np.ndarray
    n_unmatched: int
    stats: Stats


def truth_point_errors(
    xyz_m: np.ndarray,
    profile: np.ndarray,
    beam: np.ndarray,
    truth_xyz_m: np.ndarray,
    truth_profile: np.ndarray,
    truth_beam: np.ndarray,
) -> TruthPointErrors:
    """Per-point truth error, matching measured and truth points by (profile id, beam index).

    Measured (P, 3) + (P,) + (P,), truth (T, 3) + (T,) + (T,); raises :class:`InputError` if
    the truth holds the same (profile, beam) twice.
    """
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    txyz = np.asarray(truth_xyz_m, dtype=float).reshape(-1, 3)
    p, b = np.asarray(profile, dtype=np.int64), np.asarray(beam, dtype=np.int64)
    tp, tb = np.asarray(truth_profile, dtype=np.int64), np.asarray(truth_beam, dtype=np.int64)
    if not (len(p) == len(b) == len(xyz)) or not (len(tp) == len(tb) == len(txyz)):
        raise InputError("truth_point_errors: xyz, profile and beam lengths differ")
    nb = int(max(b.max(initial=0), tb.max(initial=0))) + 1
    key, tkey = p * nb + b, tp * nb + tb
    order = np.argsort(tkey, kind="stable")
    sk = tkey[order]
    if len(sk) > 1 and np.any(sk[1:] == sk[:-1]):
        k = int(np.argmax(sk[1:] == sk[:-1]))
        raise InputError(f"truth points: (profile {sk[k] // nb}, beam {sk[k] % nb}) appears twice")
    pos = np.clip(np.searchsorted(sk, key), 0, max(0, len(sk) - 1))
    ok = (sk[pos] == key) if len(sk) else np.zeros(len(key), dtype=bool)
    ti = np.where(ok, order[pos] if len(sk) else 0, -1).astype(np.int64)
    err = np.full(len(xyz), np.nan)
    err[ok] = np.linalg.norm(xyz[ok] - txyz[ti[ok]], axis=1)
    return TruthPointErrors(errors_m=err, truth_index=ti, n_unmatched=int((~ok).sum()), stats=Stats.of(err))


@dataclass(frozen=True)
class SurfaceDistances:
    """Distance of points to the truth surface (the scene mesh).

    distances_m : (S,) metres, for the points ``index`` (S,) of the input (all of them unless
    the input had more than ``max_points``; then every k-th point, ``subsampled`` True).
    """

    distances_m: np.ndarray
    index: np.ndarray
    n_total: int
    subsampled: bool
    stats: Stats


def _closest_on_triangles(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Squared distance of points p (K, 3) to triangles tri (K, 3, 3) (Ericson, region tests)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = vb / denom
        w = vc / denom
        # interior by default, then overwrite by the Voronoi regions in reverse priority
        q = a + ab * v[:, None] + ac * w[:, None]
        # edge bc
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        q = np.where(m[:, None], b + (c - b) * t_bc[:, None], q)
        # edge ac
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        q = np.where(m[:, None], a + ac * t_ac[:, None], q)
        # edge ab
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        q = np.where(m[:, None], a + ab * t_ab[:, None], q)
        # vertices
        q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, q)
        q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, q)
        q = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, q)
    bad = ~np.all(np.isfinite(q), axis=1)  # degenerate triangle: nearest of its vertices
    if np.any(bad):
        dv = np.linalg.norm(tri[bad] - p[bad][:, None, :], axis=2)
        q[bad] = tri[bad][np.arange(int(bad.sum())), np.argmin(dv, axis=1)]
    e = p - q
    return np.einsum("ij,ij->i", e, e)


class _TriangleIndex:
    """Exact nearest-surface queries over triangle centroids.

    The mesh is subdivided until no edge is longer than ``max_edge_m``, so that every triangle
    lies within R (the largest centroid-to-vertex distance) of its centroid. For a point p, the
    best of the k nearest centroids' triangles gives an upper bound d on the distance; a
    triangle closer than d has its centroid within d + R of p. Points whose bound is not already
    proven by the k-th centroid (d <= c_k - R) get every triangle with a centroid within d + R
    (a variable-radius ball query) as candidates, which makes the result exact. Cost grows with
    the distance of the points from the surface (bigger balls).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, max_edge_m: float):
        import trimesh  # eval may import scenes' dependency

        v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
        if max_edge_m > 0:
            v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge_m, max_iter=20)
        self.tri = v[f]
        self.centroid = self.tri.mean(axis=1)
        self.radius = float(np.max(np.linalg.norm(self.tri - self.centroid[:, None, :], axis=2)))
        self.tree = cKDTree(self.centroid)

    def distances(self, p: np.ndarray, chunk: int = 100_000, k: int = 8, max_pairs: int = 4_000_000) -> np.ndarray:
        import itertools

        out = np.empty(len(p))
        kk = min(k, len(self.tri))
        for s in range(0, len(p), chunk):
            pp = p[s : s + chunk]
            cd, ci = self.tree.query(pp, k=kk, workers=-1)
            cd, ci = cd.reshape(len(pp), kk), ci.reshape(len(pp), kk)
            d2 = _closest_on_triangles(self.tri[ci.ravel()], np.repeat(pp, kk, axis=0)).reshape(len(pp), kk)
            best = np.sqrt(d2.min(axis=1))
            todo = np.nonzero(best > cd[:, -1] - self.radius)[0] if kk < len(self.tri) else np.zeros(0, np.int64)
            # ball queries in batches whose pair count stays bounded
            start = 0
            while start < len(todo):
                sub = todo[start : start + max(1, min(len(todo) - start, 20_000))]
                r = best[sub] * (1 + 1e-9) + self.radius
                lists = self.tree.query_ball_point(pp[sub], r, workers=-1, return_sorted=False)
                lens = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
                cum = np.cumsum(lens)
                take = max(1, int(np.searchsorted(cum, max_pairs, side="right")))  # points in this batch
                sub, lists, lens = sub[:take], lists[:take], lens[:take]
                flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
                owner = np.repeat(np.arange(len(sub)), lens)
                dd = _closest_on_triangles(self.tri[flat], pp[sub][owner])
                m2 = np.full(len(sub), np.inf)
                np.minimum.at(m2, owner, dd)
                best[sub] = np.minimum(best[sub], np.sqrt(m2))
                start += take
            out[s : s + len(pp)] = best
        return out


def surface_distances(
    xyz_m: np.ndarray,
    mesh: Any,
    *,
    max_points: int | None = 500_000,
    max_edge_m: float = 0.25,
) -> SurfaceDistances:
    """Exact distance of points (P, 3) to the surface of ``mesh`` (a trimesh.Trimesh), metres.

    Big clouds are subsampled deterministically to at most ``max_points`` (every k-th point;
    ``subsampled`` says so). Exact (see :class:`_TriangleIndex`).
    """
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    if len(mesh.faces) == 0:
        raise InputError("surface_distances: the truth mesh has no faces")
    idx = subsample_indices(len(xyz), max_points)
    index = _TriangleIndex(mesh.vertices, mesh.faces, max_edge_m)
    order = spatial_order(xyz[idx])
    d = np.empty(len(idx))
    d[order] = index.distances(xyz[idx][order])
    return SurfaceDistances(distances_m=d, index=idx, n_total=len(xyz), subsampled=len(idx) < len(xyz), stats=Stats.of(d))
