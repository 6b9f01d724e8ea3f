"""Surface normals of the reduced points, for the point-to-plane metric.

A normal comes from the principal axes of the point's neighbourhood among points measured close
in TIME (within ``window_s``): over a second or two a smooth distortion moves the sensor rigidly
to well below the neighbourhood radius, so the local shape is that of the true surface even in a
distorted survey. Normals are computed once, at the input trajectory, and stored in the frame of
each point's sensor pose so that they turn with their profile from then on.

A normal is kept only where the neighbourhood is a plane: the smallest principal variance is
small against the total (``max_curvature``) and the two largest are both substantial (points
along one profile line alone define no plane).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def estimate_normals(
    src_xyz: np.ndarray,
    src_t: np.ndarray,
    q_xyz: np.ndarray,
    q_t: np.ndarray,
    radius_m: float,
    k: int = 12,
    window_s: float = 1.0,
    max_curvature: float = 0.04,
    min_spread: float = 0.02,
    workers: int = -1,
    chunk: int = 200_000,
    return_centroids: bool = False,
) -> tuple[np.ndarray, ...]:
    """Unit normals (Q, 3) at the query points and a (Q,) bool mask of the reliable ones
    (and, with ``return_centroids``, the (Q, 3) mean of each neighbourhood: a point on the local
    plane with the noise of its neighbours averaged).

    Parameters
    ----------
    src_xyz, src_t : (P, 3) points (metres) and (P,) times (seconds) the neighbourhoods come from.
    q_xyz, q_t : (Q, 3), (Q,) the points that need a normal.
    radius_m : neighbourhood radius; k : neighbours at most.
    window_s : neighbours only among source points in the query's time block of this length or
        the two next to it.
    max_curvature : largest lambda_min / sum(lambda) of a plane.
    min_spread : smallest lambda_mid / sum(lambda) (rejects lines).
    """
    Q = len(q_xyz)
    normals = np.zeros((Q, 3))
    ok = np.zeros(Q, dtype=bool)
    centroids = np.array(q_xyz, dtype=float, copy=True)
    if Q == 0 or len(src_xyz) == 0:
        return (normals, ok, centroids) if return_centroids else (normals, ok)
    t0 = min(float(src_t.min()), float(q_t.min()))
    s_order = np.argsort(src_t, kind="stable")
    s_blk = np.floor((src_t[s_order] - t0) / window_s).astype(np.int64)
    q_order = np.argsort(q_t, kind="stable")
    q_blk = np.floor((q_t[q_order] - t0) / window_s).astype(np.int64)
    nb = int(max(s_blk[-1], q_blk[-1])) + 1
    s_start = np.searchsorted(s_blk, np.arange(nb + 2))
    q_start = np.searchsorted(q_blk, np.arange(nb + 1))
    for b in range(nb):  # a loop over time blocks, each vectorised over its points
        qs, qe = q_start[b], q_start[b + 1]
        if qe == qs:
            continue
        src = s_order[s_start[max(b - 1, 0)] : s_start[min(b + 2, nb)]]
        if len(src) == 0:
            continue
        src_pts = src_xyz[src]
        tree = cKDTree(src_pts, leafsize=16, balanced_tree=False, compact_nodes=False)
        for c0 in range(qs, qe, chunk):
            qi = q_order[c0 : min(qe, c0 + chunk)]
            kk = min(k, len(src))
            d, i = tree.query(q_xyz[qi], k=kk, distance_upper_bound=radius_m, workers=1 if len(qi) < 4000 else workers)
            if kk == 1:
                d, i = d[:, None], i[:, None]
            m = np.isfinite(d)
            pts = src_pts[np.where(m, i, 0)]
            cnt = m.sum(axis=1)
            w = m.astype(float)
            inv = 1.0 / np.maximum(cnt, 1)
            mean = np.einsum("pk,pki->pi", w, pts) * inv[:, None]
            # the deviations coordinate first, (3, P, k): each product below reads two contiguous
            # blocks; the six entries of the covariance as products of columns are several times
            # faster than one einsum over the (P, k, 3) blocks
            dlt = pts.transpose(2, 0, 1) - mean.T[:, :, None]
            dlt *= w
            cxx, cyy, czz = ((dlt[a] * dlt[a]).sum(axis=1) * inv for a in range(3))
            cxy = (dlt[0] * dlt[1]).sum(axis=1) * inv
            cxz = (dlt[0] * dlt[2]).sum(axis=1) * inv
            cyz = (dlt[1] * dlt[2]).sum(axis=1) * inv
            lam, vec = symmetric3_smallest(cxx, cyy, czz, cxy, cxz, cyz)
            tot = lam.sum(axis=1)
            good = (cnt >= 5) & (tot > 0)
            tot = np.where(tot > 0, tot, 1.0)
            good &= (lam[:, 0] / tot <= max_curvature) & (lam[:, 1] / tot >= min_spread)
            normals[qi] = vec
            ok[qi] = good
            centroids[qi] = np.where((cnt > 0)[:, None], mean, q_xyz[qi])
    return (normals, ok, centroids) if return_centroids else (normals, ok)


def symmetric3_smallest(
    cxx: np.ndarray, cyy: np.ndarray, czz: np.ndarray, cxy: np.ndarray, cxz: np.ndarray, cyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (P, 3), ascending, and the unit eigenvector of the smallest (P, 3) of the
    symmetric 3x3 matrices with the given entries (each (P,)), in closed form.

    The eigenvalues by the trigonometric solution of the characteristic cubic; the eigenvector
    of the smallest as the largest cross product of two rows of C - lambda_min I (a row of that
    matrix is orthogonal to the eigenvector). Twice as fast as ``np.linalg.eigh`` on stacks of
    3x3 matrices and as accurate (1e-15 on random covariances). Where the two smallest eigenvalues
    coincide (a line, not a plane) the vector is any unit vector of their plane; matrices equal to
    a multiple of the identity give (1, 0, 0).
    """
    q = (cxx + cyy + czz) / 3.0
    a, b, c = cxx - q, cyy - q, czz - q
    p2 = (a * a + b * b + c * c + 2.0 * (cxy * cxy + cxz * cxz + cyz * cyz)) / 6.0
    p = np.sqrt(p2)
    ps = np.where(p > 0, p, 1.0)
    a, b, c, d, e, f = a / ps, b / ps, c / ps, cxy / ps, cxz / ps, cyz / ps
    det = a * (b * c - f * f) - d * (d * c - f * e) + e * (d * f - b * e)
    phi = np.arccos(np.clip(0.5 * det, -1.0, 1.0)) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    r0 = (cxx - l3, cxy, cxz)
    r1 = (cxy, cyy - l3, cyz)
    r2 = (cxz, cyz, czz - l3)
    best = None
    best_n = None
    for u, v in ((r0, r1), (r0, r2), (r1, r2)):  # three candidate cross products
        x = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
        n = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
        if best is None:
            best, best_n = np.stack(x, axis=1), n
        else:
            take = n > best_n
            best[take] = np.stack(x, axis=1)[take]
            best_n = np.where(take, n, best_n)
    norm = np.sqrt(best_n)
    vec = np.where((norm > 0)[:, None], best / np.where(norm > 0, norm, 1.0)[:, None], np.array([1.0, 0.0, 0.0]))
    return np.stack([l3, l2, l1], axis=1), vec
