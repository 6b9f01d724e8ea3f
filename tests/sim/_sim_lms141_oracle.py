"""Independent float64 geometry for the scene/scanner tests (no Embree, no trimesh proximity)."""

from __future__ import annotations

import numpy as np


def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Exact distance (P,) from points p (P, 3) to triangles tri (P, 3, 3) (Ericson, RTCD 5.1.5)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v_in, w_in = vb * denom, vc * denom
        q = a + ab * v_in[:, None] + ac * w_in[:, None]  # inside the face region
        # edge regions
        v_ab = d1 / (d1 - d3)
        q_ab = a + ab * v_ab[:, None]
        w_ac = d2 / (d2 - d6)
        q_ac = a + ac * w_ac[:, None]
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q_bc = b + (c - b) * w_bc[:, None]
    conds = [
        ((d1 <= 0) & (d2 <= 0), a),
        ((d3 >= 0) & (d4 <= d3), b),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), q_ab),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), q_ac),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), q_bc),
    ]
    out = q.copy()
    done = np.zeros(len(p), bool)
    for cond, val in conds:
        sel = cond & ~done
        out[sel] = val[sel]
        done |= sel
    return np.linalg.norm(p - out, axis=1)


def distance_to_mesh(p: np.ndarray, triangles: np.ndarray, chunk: int = 64) -> np.ndarray:
    """(P,) distance from every point to the nearest of all triangles (F, 3, 3), brute force."""
    out = np.empty(len(p))
    F = len(triangles)
    for s in range(0, len(p), chunk):
        pp = p[s : s + chunk]
        k = len(pp)
        d = point_triangle_distance(np.repeat(pp, F, axis=0), np.tile(triangles, (k, 1, 1)))
        out[s : s + chunk] = d.reshape(k, F).min(axis=1)
    return out


def first_hit_bruteforce(o: np.ndarray, d: np.ndarray, triangles: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(R,) float64 distance to the first triangle hit by each ray (inf if none), Moller-Trumbore
    over every triangle. ``margin`` > 0 counts only hits at least that far inside a triangle (in
    barycentric units): rays that only touch an edge or a vertex are ambiguous."""
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    out = np.full(len(o), np.inf)
    for i in range(0, len(o), 32):
        oo, dd = o[i : i + 32, None, :], d[i : i + 32, None, :]
        pvec = np.cross(dd, e2[None])
        det = np.einsum("rfj,fj->rf", pvec, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = oo - v0[None]
            u = np.einsum("rfj,rfj->rf", tvec, pvec) * inv
            qvec = np.cross(tvec, e1[None])
            v = np.einsum("rfj,rfj->rf", np.broadcast_to(dd, qvec.shape), qvec) * inv
            t = np.einsum("rfj,fj->rf", qvec, e2) * inv
        ok = (np.abs(det) > 1e-15) & (u >= margin) & (v >= margin) & (u + v <= 1 - margin) & (t > 0)
        out[i : i + 32] = np.where(ok, t, np.inf).min(axis=1)
    return out
