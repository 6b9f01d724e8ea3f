"""Errors against the simulated truth: per-point (same profile and beam) and to the scene mesh."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from eval.metrics.stats import Stats, spatial_order, subsample_indices
from slam.errors import InputError


class TruthLookup:
    """Rows of truth points by (profile id, beam index), for any number of measured points.

    A dense table over profile x beam when it is not much bigger than the truth (a simulated
    dataset: every message index, 541 beams), else a sorted key; built once per truth.
    """

    def __init__(self, truth_profile: np.ndarray, truth_beam: np.ndarray, n_beams: int | None = None):
        tp, tb = np.asarray(truth_profile, dtype=np.int64), np.asarray(truth_beam, dtype=np.int64)
        if len(tp) != len(tb):
            raise InputError("truth points: profile and beam lengths differ")
        if len(tp) and (tp.min() < 0 or tb.min() < 0):
            raise InputError("truth points: negative profile or beam index")
        self.n = len(tp)
        self.nb = int(n_beams if n_beams is not None else tb.max(initial=0) + 1)
        if len(tb) and tb.max() >= self.nb:
            raise InputError(f"truth points: beam {int(tb.max())} beyond the {self.nb} beams")
        key = tp * self.nb + tb
        size = int(key.max(initial=-1)) + 1
        self._table = None
        if size <= 4 * max(self.n, 1) + 1024:
            table = np.full(size, -1, np.int64)
            table[key] = np.arange(self.n)
            if self.n and not np.array_equal(table[key], np.arange(self.n)):
                k = int(key[np.flatnonzero(table[key] != np.arange(self.n))[0]])
                raise InputError(f"truth points: (profile {k // self.nb}, beam {k % self.nb}) appears twice")
            self._table = table
        else:
            order = np.argsort(key, kind="stable")
            sk = key[order]
            if len(sk) > 1 and np.any(sk[1:] == sk[:-1]):
                k = int(sk[np.argmax(sk[1:] == sk[:-1])])
                raise InputError(f"truth points: (profile {k // self.nb}, beam {k % self.nb}) appears twice")
            self._order, self._sorted = order, sk

    def rows(self, profile: np.ndarray, beam: np.ndarray) -> np.ndarray:
        """(P,) int64 truth row of each (profile, beam), -1 where the truth has none."""
        p, b = np.asarray(profile, dtype=np.int64), np.asarray(beam, dtype=np.int64)
        key = p * self.nb + b
        valid = (p >= 0) & (b >= 0) & (b < self.nb)
        if self._table is not None:
            valid &= key < len(self._table)
            return np.where(valid, self._table[np.where(valid, key, 0)] if len(self._table) else -1, -1)
        if len(self._sorted) == 0:
            return np.full(len(key), -1, np.int64)
        pos = np.clip(np.searchsorted(self._sorted, key), 0, len(self._sorted) - 1)
        ok = valid & (self._sorted[pos] == key)
        return np.where(ok, self._order[pos], -1)


@dataclass(frozen=True)
class TruthPointErrors:
    """Distance of each measured point to the truth point of the same (profile, beam).

    errors_m : (P,) metres, NaN where the truth has no point for that (profile, beam).
    truth_index : (P,) int64 row of the matched truth point, -1 where unmatched.
    stats : over the matched points the simulator did not flag (all matched points when the
        truth carries no flags): the informative figure. A mixed pixel (the footprint on two
        surfaces at a depth edge) may report a range metres off its central ray's truth point.
    stats_all : over every matched point.
    flagged : (P,) bool, the matched truth point is flagged (a mixed pixel); None without flags.
    """

    errors_m: np.ndarray
    truth_index: np.ndarray
    n_unmatched: int
    stats: Stats
    stats_all: Stats | None = None
    flagged: np.ndarray | None = None

    @property
    def n_flagged(self) -> int:
        return 0 if self.flagged is None else int(self.flagged.sum())


def truth_point_errors(
    xyz_m: np.ndarray,
    profile: np.ndarray,
    beam: np.ndarray,
    truth_xyz_m: np.ndarray,
    truth_profile: np.ndarray,
    truth_beam: np.ndarray,
    *,
    truth_flags: np.ndarray | None = None,
    lookup: TruthLookup | None = None,
) -> TruthPointErrors:
    """Per-point truth error, matching measured and truth points by (profile id, beam index).

    Measured (P, 3) + (P,) + (P,), truth (T, 3) + (T,) + (T,); ``truth_flags`` (T,) bool marks
    truth points to keep out of ``stats`` (mixed pixels); ``lookup`` reuses a
    :class:`TruthLookup` of this truth. Raises :class:`InputError` if the truth holds the same
    (profile, beam) twice.
    """
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    txyz = np.asarray(truth_xyz_m, dtype=float).reshape(-1, 3)
    if not (len(profile) == len(beam) == len(xyz)) or not (len(truth_profile) == len(truth_beam) == len(txyz)):
        raise InputError("truth_point_errors: xyz, profile and beam lengths differ")
    if lookup is None:
        nb = int(max(np.max(beam, initial=0), np.max(truth_beam, initial=0))) + 1
        lookup = TruthLookup(truth_profile, truth_beam, nb)
    elif lookup.n != len(txyz):
        raise InputError(f"truth_point_errors: the lookup holds {lookup.n} truth points, the truth {len(txyz)}")
    ti = lookup.rows(profile, beam)
    ok = ti >= 0
    err = np.full(len(xyz), np.nan)
    d = xyz[ok] - txyz[ti[ok]]
    err[ok] = np.sqrt(np.einsum("ij,ij->i", d, d))
    all_stats = Stats.of(err)
    if truth_flags is None:
        return TruthPointErrors(
            errors_m=err,
            truth_index=ti,
            n_unmatched=int((~ok).sum()),
            stats=all_stats,
            stats_all=all_stats,
            flagged=None,
        )
    tf = np.asarray(truth_flags, dtype=bool)
    if tf.shape != (len(txyz),):
        raise InputError(f"truth_point_errors: {tf.shape} truth flags for {len(txyz)} truth points")
    flagged = np.zeros(len(xyz), bool)
    flagged[ok] = tf[ti[ok]]
    return TruthPointErrors(
        errors_m=err,
        truth_index=ti,
        n_unmatched=int((~ok).sum()),
        stats=Stats.of(err[~flagged]),
        stats_all=all_stats,
        flagged=flagged,
    )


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
    the distance of the points from the surface (bigger balls). A candidate is measured exactly
    only if its plane is nearer than the best distance so far (the distance to a triangle is at
    least that to its plane), which leaves out most: a point near a wall has the wall's coplanar
    triangles and a few others as candidates, and one exact test decides it.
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
        n = np.cross(self.tri[:, 1] - self.tri[:, 0], self.tri[:, 2] - self.tri[:, 0])
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 0
        n[ok] /= norm[ok, None]
        n[~ok] = 0.0  # degenerate: plane distance 0, always measured
        self.normal = n
        self.offset = np.einsum("ij,ij->i", n, self.tri[:, 0])

    def _plane_d(self, tri_idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        """|distance| of points p (K, 3) to the planes of triangles tri_idx (K,): a lower bound."""
        return np.abs(np.einsum("ij,ij->i", self.normal[tri_idx], p) - self.offset[tri_idx])

    def _pruned(self, tri_idx: np.ndarray, p: np.ndarray, owner: np.ndarray, best: np.ndarray) -> np.ndarray:
        """Best distance per owner (len(best),) over candidate triangles tri_idx (K,) of points p
        (K, 3) belonging to owner (K,), measuring only candidates whose plane beats ``best``."""
        keep = np.flatnonzero(self._plane_d(tri_idx, p) < best[owner])
        out = best.copy()
        if len(keep):
            d = np.sqrt(_closest_on_triangles(self.tri[tri_idx[keep]], p[keep]))
            np.minimum.at(out, owner[keep], d)
        return out

    def distances(self, p: np.ndarray, chunk: int = 100_000, k: int = 8, max_pairs: int = 4_000_000) -> np.ndarray:
        import itertools

        out = np.empty(len(p))
        kk = min(k, len(self.tri))
        for s in range(0, len(p), chunk):
            pp = p[s : s + chunk]
            cd, ci = self.tree.query(pp, k=kk, workers=-1)
            cd, ci = cd.reshape(len(pp), kk), ci.reshape(len(pp), kk)
            # the candidate with the nearest plane first, then the others that can beat it
            pd = self._plane_d(ci.ravel(), np.repeat(pp, kk, axis=0)).reshape(len(pp), kk)
            first = ci[np.arange(len(pp)), np.argmin(pd, axis=1)]
            best = np.sqrt(_closest_on_triangles(self.tri[first], pp))
            best = self._pruned(ci.ravel(), np.repeat(pp, kk, axis=0), np.repeat(np.arange(len(pp)), kk), best)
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
                best[sub] = self._pruned(flat, pp[sub][owner], owner, best[sub])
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
    return SurfaceDistances(
        distances_m=d, index=idx, n_total=len(xyz), subsampled=len(idx) < len(xyz), stats=Stats.of(d)
    )
