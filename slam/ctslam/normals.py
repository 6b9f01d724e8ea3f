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


def estimate_normals(src_xyz: np.ndarray, src_t: np.ndarray, q_xyz: np.ndarray, q_t: np.ndarray, radius_m: float,
                     k: int = 12, window_s: float = 1.0, max_curvature: float = 0.04, min_spread: float = 0.02,
                     workers: int = -1, chunk: int = 200_000,
                     return_centroids: bool = False) -> tuple[np.ndarray, ...]:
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
        src = s_order[s_start[max(b - 1, 0)]:s_start[min(b + 2, nb)]]
        if len(src) == 0:
            continue
        tree = cKDTree(src_xyz[src], leafsize=16, balanced_tree=False, compact_nodes=False)
        for c0 in range(qs, qe, chunk):
            qi = q_order[c0:min(qe, c0 + chunk)]
            kk = min(k, len(src))
            d, i = tree.query(q_xyz[qi], k=kk, distance_upper_bound=radius_m, workers=1 if len(qi) < 4000 else workers)
            if kk == 1:
                d, i = d[:, None], i[:, None]
            m = np.isfinite(d)
            pts = src_xyz[src[np.where(m, i, 0)]]
            cnt = m.sum(axis=1)
            w = m[:, :, None].astype(float)
            mean = (pts * w).sum(axis=1) / np.maximum(cnt, 1)[:, None]
            dlt = (pts - mean[:, None, :]) * w
            cov = np.einsum("pki,pkj->pij", dlt, dlt) / np.maximum(cnt, 1)[:, None, None]
            lam, vec = np.linalg.eigh(cov)
            tot = lam.sum(axis=1)
            good = (cnt >= 5) & (tot > 0)
            tot = np.where(tot > 0, tot, 1.0)
            good &= (lam[:, 0] / tot <= max_curvature) & (lam[:, 1] / tot >= min_spread)
            normals[qi] = vec[:, :, 0]
            ok[qi] = good
            centroids[qi] = np.where((cnt > 0)[:, None], mean, q_xyz[qi])
    return (normals, ok, centroids) if return_centroids else (normals, ok)
