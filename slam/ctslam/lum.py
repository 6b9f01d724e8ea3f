"""Rigid 6D SLAM on metascans: globally consistent scan matching (LUM, Borrmann et al. 2008).

Each edge (a, b) of the pose graph carries the linearised pose difference and its covariance
from its m closest-point pairs (a_k from metascan a, b_k from b, Z_k = a_k - b_k, u_k midpoint):

    H = sum M(u)^T M(u),  g = sum M(u)^T Z,  Dbar = H^-1 g,
    s^2 = sum |Z - M(u) Dbar|^2 / (2m - 3) = (sum Z.Z - g.Dbar) / (2m - 3),  C^-1 = H / s^2,

and the maximum-likelihood update of all poses solves one sparse SPD system (first metascan
fixed). In our sign convention (``geometry``: an update is the global motion delta applied on the
left) an edge asks for ``delta_a - delta_b = -Dbar``: G_aa += C^-1, G_bb += C^-1,
G_ab = G_ba -= C^-1, rhs_a -= g / s^2, rhs_b += g / s^2.

With ``metric="plane"`` the same edge statistics come from point-to-plane residuals
e_k = n_k.(Z_k + M(u_k) D) with the target's normal n_k: H = sum J J^T, g = sum J e,
J = M(u)^T n, s^2 = (sum e^2 - g.Dbar) / (m - 6). (Point-to-point pairs between two samplings of
the same surface are offset along the surface by up to half the sampling step; that offset
biases every edge a little, and the bias does not average out. The plane metric measures only
the offset across the surface.)

Consecutive metascans are tied by the smoothness term of the semi-rigid step (see
:func:`register_metascans`); without it (``prior=None``) a very weak chain (1 m, 1 rad) keeps
the system SPD where the data leave a metascan unlinked.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from slam.ctslam import geometry as geo
from slam.ctslam.metascans import Metascan
from slam.ctslam.pairs import query_workers
from slam.ctslam.params import SlamParams
from slam.ctslam.semirigid import smoothness_terms

log = logging.getLogger(__name__)

S2_FLOOR_M2 = 1e-8
"""Floor of an edge's residual variance (0.1 mm^2): identical clouds would be infinitely stiff."""
CHAIN_SIGMA = (1.0, 1.0)
"""Standard deviation (m, rad) of the weak edges between consecutive metascans."""


@dataclass
class EdgeSet:
    """Edges of the metascan graph with their statistics (E edges)."""

    ab: np.ndarray  # (E, 2) metascan indices a < b
    H: np.ndarray  # (E, 6, 6)
    g: np.ndarray  # (E, 6)
    s2: np.ndarray  # (E,)
    m: np.ndarray  # (E,) pair counts


def edge_statistics(
    H: np.ndarray, g: np.ndarray, zz: np.ndarray, m: np.ndarray, metric: str = "point"
) -> tuple[np.ndarray, np.ndarray]:
    """Dbar (E, 6) and s^2 (E,) from summed H, g, squared residuals and pair counts (module doc)."""
    # a rank-deficient H (all pairs on one line) still has a least-squares Dbar
    Dbar = _batched_lstsq(H, g)
    dof = geo.residual_dof(metric, m)
    s2 = np.maximum((zz - np.einsum("ei,ei->e", g, Dbar)) / dof, S2_FLOOR_M2)
    return Dbar, s2


def _batched_lstsq(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    # symmetric PSD 6x6 blocks: eigen-decomposition with a relative cut-off
    w, V = np.linalg.eigh(H)
    cut = w[:, -1:] * 1e-12
    winv = np.where(w > cut, 1.0 / np.where(w > cut, w, 1.0), 0.0)
    return np.einsum("eij,ej,ekj,ek->ei", V, winv, V, g)


def solve_graph(
    n_nodes: int,
    edges: EdgeSet,
    prior: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    chain_sigma: tuple[float, float] = CHAIN_SIGMA,
) -> np.ndarray:
    """The LUM update delta (n_nodes, 6) of every metascan, node 0 fixed (delta_0 = 0).

    ``prior``: optional (diag (n, 6, 6), sub (n-1, 6, 6) block (i+1, i), rhs (n, 6)) of a term
    between consecutive metascans (the smoothness of ``semirigid``); without it, the weak chain
    of :data:`CHAIN_SIGMA` keeps the system SPD.
    """
    n = n_nodes
    if n < 2:
        return np.zeros((n, 6))
    a, b = edges.ab[:, 0], edges.ab[:, 1]
    L = edges.H / edges.s2[:, None, None]  # C^-1
    r = edges.g / edges.s2[:, None]
    rhs = np.zeros((n, 6))
    np.add.at(rhs, a, -r)  # a loop-free scatter over E edges (E is small: metascan pairs)
    np.add.at(rhs, b, r)
    bi = [a, b, a, b]
    bj = [a, b, b, a]
    vals = [L, L, -L, -L]
    ca = np.arange(n - 1)
    if prior is None:
        cw = np.concatenate([np.full(3, 1 / chain_sigma[0] ** 2), np.full(3, 1 / chain_sigma[1] ** 2)])
        Lc = np.repeat(np.diag(cw)[None], n - 1, axis=0)
        bi += [ca, ca + 1, ca, ca + 1]
        bj += [ca, ca + 1, ca + 1, ca]
        vals += [Lc, Lc, -Lc, -Lc]
    else:
        pdiag, psub, prhs = prior
        bi += [np.arange(n), ca + 1, ca]
        bj += [np.arange(n), ca, ca + 1]
        vals += [pdiag, psub, np.swapaxes(psub, 1, 2)]
        rhs += prhs
    G = _block_coo(np.concatenate(bi), np.concatenate(bj), np.concatenate(vals), n)
    G = G[6:, 6:].tocsc()
    x = spla.spsolve(G, rhs[1:].ravel())
    out = np.zeros((n, 6))
    out[1:] = np.asarray(x).reshape(n - 1, 6)
    return out


def _block_coo(bi: np.ndarray, bj: np.ndarray, vals: np.ndarray, n_blocks: int) -> sp.csr_matrix:
    """Sum 6x6 blocks vals (K, 6, 6) at block positions (bi, bj) into a (6n, 6n) CSR matrix."""
    r = (bi[:, None, None] * 6 + np.arange(6)[None, :, None]) + np.zeros((1, 1, 6), dtype=np.int64)
    c = (bj[:, None, None] * 6 + np.arange(6)[None, None, :]) + np.zeros((1, 6, 1), dtype=np.int64)
    return sp.coo_matrix((vals.ravel(), (r.ravel(), c.ravel())), shape=(6 * n_blocks, 6 * n_blocks)).tocsr()


def _centroid_motion(delta: np.ndarray, centroids: np.ndarray) -> tuple[float, float]:
    """Mean displacement (m) of the metascan centroids and mean rotation (rad) of an update."""
    disp = delta[:, :3] + geo.cross(delta[:, 3:], centroids)
    return float(np.linalg.norm(disp, axis=1).mean()), float(np.linalg.norm(delta[:, 3:], axis=1).mean())


def _query_indices(n: int, n_query: int) -> np.ndarray:
    """An evenly spread, deterministic subsample of n_query of n points."""
    if n <= n_query:
        return np.arange(n)
    return np.linspace(0, n - 1, n_query).round().astype(np.int64)


def _pairs(tree: cKDTree, q: np.ndarray, d_max: float, workers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query index, tree index, distance) of the queries q with a tree point within d_max."""
    d, i = tree.query(q, k=1, distance_upper_bound=d_max, workers=query_workers(len(q), workers))
    ok = np.isfinite(d)
    return np.nonzero(ok)[0], i[ok], d[ok]


def _edge_sums(metric: str, A: np.ndarray, B: np.ndarray, nA: np.ndarray | None) -> np.ndarray:
    """Summed summands (C,) of the pairs (A target, B query), residual Z = A - B."""
    return geo.summands(metric, 0.5 * (A + B), A - B, nA).sum(axis=0)


def _move(scan: Metascan, G: np.ndarray) -> None:
    """Apply the world transform G (4, 4) to a metascan's points and normals."""
    scan.xyz = scan.xyz @ G[:3, :3].T + G[:3, 3]
    if scan.normals is not None:
        scan.normals = scan.normals @ G[:3, :3].T


def _targets(scan: Metascan, metric: str) -> np.ndarray:
    """Indices of the points of a metascan that may be pair targets (planar ones for "plane")."""
    if metric == "plane" and scan.planar is not None:
        return np.nonzero(scan.planar)[0]
    return np.arange(len(scan.xyz))


@dataclass
class LumStats:
    """One LUM (or sequential) iteration."""

    stage: str
    iteration: int
    d_max_m: float
    edges: int
    pairs: int
    mean_dt_m: float
    mean_dr_rad: float
    t_pairs_s: float
    t_solve_s: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class MetascanRegistration:
    """The result of registering metascans: corrections E (M, 4, 4) applied to each metascan's
    world points, with statistics."""

    E: np.ndarray
    stats: list[LumStats] = field(default_factory=list)
    unplaced: list[int] = field(default_factory=list)
    edges_final: int = 0
    sequential_move_m: float | None = None
    skipped: bool = False


def _solve6(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Minimiser delta of |Z + M delta|^2: H delta = -g (least squares for a singular H)."""
    return -_batched_lstsq(H[None], g[None])[0]


@dataclass(frozen=True)
class SequentialOptions:
    """What the sequential pass takes from the parameters (see :func:`sequential_pass`):
    td and d_max (s, m), the window of earlier metascans (s), queries per metascan, the overlap
    an edge needs (pairs, fraction of the queries), ICP iterations and their convergence (m),
    kd-tree workers, the pair trimming, the metric and the cosine the normals must agree to."""

    td: float
    d_max: float
    window_s: float
    n_query: int
    min_pairs: int
    min_overlap: float
    iterations: int
    workers: int
    conv_m: float
    trim: float = 0.0
    metric: str = "point"
    normal_cos: float = 0.0


def sequential_pass(scans: list[Metascan], E: np.ndarray, opts: SequentialOptions, stats: list[LumStats]) -> None:
    """Register every metascan against the earlier ones (within ``opts.window_s``), in time order,
    each starting from the previous metascan's correction (updates scans and E in place).

    A drift that grows slowly in time is then never more than one metascan step away from the
    already registered part, whatever its total size. A metascan whose overlap with the earlier
    ones is too small (fewer than ``min_pairs`` pairs or the fraction ``min_overlap`` of its query
    points), or whose ICP wanders further than d_max, keeps the carried-forward correction.
    """
    for a in range(1, len(scans)):
        t0 = time.perf_counter()
        _carry_forward(scans[a], E, a)
        n_parts, target = _earlier_targets(scans, a, opts)
        status, n_pairs = _register_one(scans[a], E, a, target, opts)
        moved = float(np.linalg.norm(E[a][:3, 3] - E[a - 1][:3, 3]))
        stats.append(
            LumStats(
                f"sequential ({status})", a, opts.d_max, n_parts, n_pairs, moved, 0.0, time.perf_counter() - t0, 0.0
            )
        )


def _carry_forward(scan: Metascan, E: np.ndarray, a: int) -> None:
    """Start metascan a from the previous metascan's correction."""
    step = E[a - 1] @ np.linalg.inv(E[a])
    if not np.allclose(step, np.eye(4)):
        _move(scan, step)
        E[a] = step @ E[a]


def _earlier_targets(scans: list[Metascan], a: int, opts: SequentialOptions):
    """The targets of metascan a: the points of the metascans of the window before it, at least td
    before its first point (one cut for the whole set: a per-pair time filter would bias every
    pair towards the allowed side). Returns the number of metascans in the window and (kd-tree,
    points (T, 3), normals (T, 3) or None), or None if there is nothing to register against."""
    cut = (scans[a].t_s.min() if len(scans[a].t_s) else np.inf) - opts.td
    parts = [b for b in range(a) if scans[a].t_rep_s - scans[b].t_rep_s <= opts.window_s]
    tsel = [_targets(scans[b], opts.metric) for b in parts]
    tsel = [i[scans[b].t_s[i] <= cut] for b, i in zip(parts, tsel)]
    txyz = [scans[b].xyz[i] for b, i in zip(parts, tsel)]
    tnrm = [scans[b].normals[i] for b, i in zip(parts, tsel)] if opts.metric == "plane" else None
    if not (txyz and sum(len(x) for x in txyz) and len(scans[a].xyz)):
        return len(parts), None
    txyz_all = np.concatenate(txyz)
    tnrm_all = np.concatenate(tnrm) if tnrm is not None else None
    tree = cKDTree(txyz_all, leafsize=16, balanced_tree=False, compact_nodes=False)
    return len(parts), (tree, txyz_all, tnrm_all)


def _register_one(scan: Metascan, E: np.ndarray, a: int, target, opts: SequentialOptions) -> tuple[str, int]:
    """ICP of metascan a against its targets; a registration that fails or moves a point more than
    d_max is undone. Returns the status and the last iteration's pair count."""
    if target is None:
        return "no target", 0
    start_E = E[a].copy()
    start_xyz = scan.xyz.copy()
    status, n_pairs = _icp(scan, E, a, target, opts)
    if status != "converged" or np.abs(scan.xyz - start_xyz).max() > opts.d_max:
        if status == "converged":
            status = "moved more than d_max"
        _move(scan, start_E @ np.linalg.inv(E[a]))
        E[a] = start_E
    return status, n_pairs


def _icp(scan: Metascan, E: np.ndarray, a: int, target, opts: SequentialOptions) -> tuple[str, int]:
    """Point-to-point or point-to-plane ICP of the metascan (moved in place, E[a] updated) against
    the target (kd-tree, points, normals); returns "converged" or "too little overlap" and the
    last iteration's pair count."""
    tree, txyz_all, tnrm_all = target
    qidx = _query_indices(len(scan.xyz), opts.n_query)
    n_pairs = 0
    for _ in range(opts.iterations):
        q = scan.xyz[qidx]
        qi, ti, dd = _pairs(tree, q, opts.d_max, opts.workers)
        if tnrm_all is not None and opts.normal_cos > 0 and len(qi):
            keep = np.abs(np.einsum("pi,pi->p", tnrm_all[ti], scan.normals[qidx[qi]])) >= opts.normal_cos
            qi, ti, dd = qi[keep], ti[keep], dd[keep]
        if len(qi) < max(opts.min_pairs, opts.min_overlap * len(qidx)):
            return "too little overlap", n_pairs
        if opts.trim > 0:
            keep = dd <= opts.trim * np.median(dd)
            qi, ti = qi[keep], ti[keep]
        n_pairs = len(qi)
        # residual target - query: the query metascan moves by -delta of that edge
        S = _edge_sums(opts.metric, txyz_all[ti], q[qi], tnrm_all[ti] if tnrm_all is not None else None)
        H, g, _ = geo.to_normal(opts.metric, S[None])
        delta = -_solve6(H[0], g[0])
        G = geo.motion_matrix(delta)
        _move(scan, G)
        E[a] = G @ E[a]
        c = scan.xyz.mean(axis=0)
        if np.linalg.norm(delta[:3] + geo.cross(delta[3:], c)) < opts.conv_m:
            break
    return "converged", n_pairs


def lum_iteration(
    scans: list[Metascan],
    td: float,
    d_max: float,
    n_query: int,
    min_pairs: int,
    workers: int,
    d_graph: float | None = None,
    min_overlap: float = 0.0,
    trim: float = 0.0,
    metric: str = "point",
    candidates: np.ndarray | None = None,
    normal_cos: float = 0.0,
) -> tuple[EdgeSet, float]:
    """Pairs within ``d_max`` for every candidate edge at the current poses; returns the edges and
    the time taken.

    The overlap heuristic: an edge exists if at least ``min_pairs`` of its pairs are closer than
    ``d_graph`` (default d_max), and at least the fraction ``min_overlap`` of its query points
    has one (metascans that see different surfaces still have accidental pairs where surfaces
    come close: corners, edges; those pairs are wrong and biased). With a coarse d_max almost any two metascans have "pairs" (any
    point has some neighbour within a metre); counting the overlap at the fine distance keeps
    metascans that do not see the same surfaces out of the graph.

    ``trim`` > 0 drops the pairs of an edge farther apart than trim times the edge's median pair
    distance: where two metascans overlap only partly, query points beyond the overlap pair with
    the border of the other metascan, and those pairs pull systematically.

    ``candidates`` (E, 2): only these metascan pairs (the graph of an earlier iteration);
    default: every pair whose bounding boxes are within d_max and whose times are td apart.
    """
    d_graph = d_max if d_graph is None else min(d_graph, d_max)
    t0 = time.perf_counter()
    M = len(scans)
    tidx = [_targets(s, metric) for s in scans]
    trees = [
        cKDTree(s.xyz[i], leafsize=16, balanced_tree=False, compact_nodes=False) if len(i) else None
        for s, i in zip(scans, tidx)
    ]
    lo = np.array([s.lo for s in scans])
    hi = np.array([s.hi for s in scans])
    tmin = np.array([s.t_s.min() if len(s.t_s) else np.inf for s in scans])
    tmax = np.array([s.t_s.max() if len(s.t_s) else -np.inf for s in scans])
    if candidates is None:
        a_, b_ = np.triu_indices(M, 1)
        ok = ~np.any((lo[b_] > hi[a_] + d_max) | (lo[a_] > hi[b_] + d_max), axis=1)  # boxes within d_max
        # closer than td in time (or sharing profiles): no edge. Filtering single pairs by time
        # instead would bias them towards the allowed side of the time cut.
        ok &= np.maximum(tmin[b_] - tmax[a_], tmin[a_] - tmax[b_]) >= td
        candidates = np.stack([a_[ok], b_[ok]], axis=1)
    ab, moms, counts = [], [], []
    for a, b in candidates:  # a loop over metascan pairs, each vectorised over its points
        a, b = int(a), int(b)
        if trees[a] is None or trees[b] is None:
            continue
        qidx = _query_indices(len(scans[b].xyz), n_query)
        qi, ti, dist = _pairs(trees[a], scans[b].xyz[qidx], d_max, workers)
        if metric == "plane" and normal_cos > 0 and len(qi):
            keep = (
                np.abs(np.einsum("pi,pi->p", scans[a].normals[tidx[a][ti]], scans[b].normals[qidx[qi]])) >= normal_cos
            )
            qi, ti, dist = qi[keep], ti[keep], dist[keep]
        if np.count_nonzero(dist <= d_graph) < max(min_pairs, min_overlap * len(qidx)):
            continue
        if trim > 0:
            keep = dist <= trim * np.median(dist)
            qi, ti = qi[keep], ti[keep]
        ti = tidx[a][ti]
        nA = scans[a].normals[ti] if metric == "plane" else None
        moms.append(_edge_sums(metric, scans[a].xyz[ti], scans[b].xyz[qidx[qi]], nA))
        ab.append((a, b))
        counts.append(len(qi))
    if not ab:
        empty = np.zeros((0, 6, 6))
        return EdgeSet(
            np.zeros((0, 2), dtype=np.int64), empty, np.zeros((0, 6)), np.zeros(0), np.zeros(0)
        ), time.perf_counter() - t0
    S = np.array(moms)
    H, g, zz = geo.to_normal(metric, S)
    m = np.array(counts, dtype=float)
    _, s2 = edge_statistics(H, g, zz, m, metric)
    return EdgeSet(np.array(ab, dtype=np.int64), H, g, s2, m), time.perf_counter() - t0


def connected_to_anchor(n: int, ab: np.ndarray) -> np.ndarray:
    """(n,) bool: metascans connected to metascan 0 through data edges."""
    adj = sp.coo_matrix((np.ones(len(ab)), (ab[:, 0], ab[:, 1])), shape=(n, n))
    _, lab = connected_components(adj, directed=False)
    return lab == lab[0]


def register_metascans(
    scans: list[Metascan],
    T_rep: np.ndarray,
    t_rep_s: np.ndarray,
    params: SlamParams,
    factors: tuple[float, ...],
    sequential: bool,
    progress=None,
    cut: np.ndarray | None = None,
) -> MetascanRegistration:
    """Sequential pre-registration (optional), then LUM over the coarse-to-fine d_max schedule.

    T_rep (M, 4, 4) and t_rep_s (M,): the representatives' poses and times at the start of the
    stage. Consecutive metascans are tied by the smoothness term of the semi-rigid step applied
    to the representatives (the input's relative motion between them, trusted to
    metascans.smooth_sigma_m * sqrt(dt)): metascans of a rolling scanner that see disjoint parts of the room
    (a 90 deg wedge of scan planes covers two opposite quadrants) have no real overlap with their
    neighbours, and without that term their relative pose would rest on the few accidental pairs.

    Returns the corrections E (M, 4, 4) of the metascans (world-frame transforms applied on the
    left); the scans' points are updated in place.
    """
    M = len(scans)
    E = np.repeat(np.eye(4)[None], M, axis=0)
    reg = MetascanRegistration(E)
    if M < 2:
        return reg
    if sequential:
        sequential_pass(scans, E, _sequential_options(params), reg.stats)
        reg.sequential_move_m = largest_point_move(scans, E)
        # the pass's verdict stands on most of the survey (those without overlap with the earlier
        # ones, e.g. in the raises between the Multiline lines, keep the carried-forward correction)
        registered = sum(st.stage == "sequential (converged)" for st in reg.stats) > 0.5 * (M - 1)
        if registered and reg.sequential_move_m < params.metascans.skip_share * params.pairs.d_max_m:
            # most metascans were registered against the earlier ones and none had to move by more
            # than the registration's own noise: LUM would refine noise
            reg.E[:] = np.eye(4)
            reg.skipped = True
            return reg
    edges = _lum_stages(scans, E, T_rep, t_rep_s, params, factors, progress, cut, reg.stats)
    if edges is not None:
        _mark_unplaced(reg, edges, M)
    return reg


def largest_point_move(scans: list[Metascan], E: np.ndarray) -> float:
    """The largest displacement (m) the corrections E (M, 4, 4) gave any point of the metascans
    (whose points are already moved by them)."""
    move = 0.0
    for scan, e in zip(scans, E):
        if len(scan.xyz):
            ei = np.linalg.inv(e)
            before = scan.xyz @ ei[:3, :3].T + ei[:3, 3]
            move = max(move, float(np.sqrt(np.max(np.einsum("pi,pi->p", scan.xyz - before, scan.xyz - before)))))
    return move


def _sequential_options(params: SlamParams) -> SequentialOptions:
    """The sequential pass's options from the SLAM parameters (10 ICP iterations per metascan)."""
    return SequentialOptions(
        params.pairs.td_s,
        params.pairs.d_max_m,
        params.metascans.sequential_window_s,
        params.metascans.queries,
        params.metascans.min_pairs,
        params.metascans.min_overlap,
        10,
        params.workers,
        params.metascans.convergence_m,
        params.pairs.trim,
        params.pairs.metric,
        float(np.cos(np.deg2rad(params.normals.max_angle_deg))),
    )


def _lum_stages(
    scans: list[Metascan],
    E: np.ndarray,
    T_rep: np.ndarray,
    t_rep_s: np.ndarray,
    params: SlamParams,
    factors: tuple[float, ...],
    progress,
    cut: np.ndarray | None,
    stats: list[LumStats],
) -> EdgeSet | None:
    """LUM over the coarse-to-fine d_max schedule (``factors`` times pairs.d_max_m), each stage
    until its mean metascan motion falls below the convergence thresholds or
    ``metascans.iterations`` is spent; updates scans and E in place. Returns the last edges."""
    M = len(scans)
    td, d_max = params.pairs.td_s, params.pairs.d_max_m
    sig_m = params.metascans.smooth_sigma_m or params.prior.vel_sigma_m
    sig_rad = params.metascans.smooth_sigma_rad or params.prior.vel_sigma_rad
    normal_cos = float(np.cos(np.deg2rad(params.normals.max_angle_deg)))
    total = max(1, len(factors) * params.metascans.iterations)
    done = 0
    edges = None
    for f in factors:
        graph = None  # the overlap heuristic at the first iteration of each stage fixes its graph
        for it in range(params.metascans.iterations):
            edges, tpairs = lum_iteration(
                scans,
                td,
                d_max * f,
                params.metascans.queries,
                params.metascans.min_pairs,
                params.workers,
                d_graph=d_max,
                min_overlap=params.metascans.min_overlap,
                trim=params.pairs.trim,
                metric=params.pairs.metric,
                candidates=graph,
                normal_cos=normal_cos,
            )
            if graph is None:
                graph = edges.ab
            t1 = time.perf_counter()
            T_now = np.einsum("nij,njk->nik", E, T_rep)
            pd, psub, prhs, _ = smoothness_terms(T_now, T_rep, t_rep_s, sig_m, sig_rad, cut)
            delta = solve_graph(M, edges, (pd, psub, prhs))
            for a in range(1, M):
                G = geo.motion_matrix(delta[a])
                _move(scans[a], G)
                E[a] = G @ E[a]
            tsolve = time.perf_counter() - t1
            cent = np.array([s.xyz.mean(axis=0) if len(s.xyz) else np.zeros(3) for s in scans])
            dt_m, dr = _centroid_motion(delta, cent)
            stats.append(LumStats("lum", it, d_max * f, len(edges.ab), int(edges.m.sum()), dt_m, dr, tpairs, tsolve))
            done += 1
            if progress is not None:
                progress(done, total, "metascans")
            if dt_m < params.metascans.convergence_m and dr < params.metascans.convergence_rad:
                break
    return edges


def _mark_unplaced(reg: MetascanRegistration, edges: EdgeSet, M: int) -> None:
    """Record (and log) the metascans that the last edges do not connect to the first."""
    ok = connected_to_anchor(M, edges.ab) if len(edges.ab) else np.arange(M) == 0
    reg.unplaced = [int(i) for i in np.nonzero(~ok)[0]]
    reg.edges_final = len(edges.ab)
    if reg.unplaced:
        log.warning(
            "ct-SLAM: %d of %d metascans have no closest-point pairs linking them to the first "
            "(metascans %s); they keep their neighbours' correction",
            len(reg.unplaced),
            M,
            _ranges(reg.unplaced),
        )


def _ranges(idx: list[int]) -> str:
    """'3-5, 9' style summary of sorted integers."""
    out, start, prev = [], None, None
    for i in idx:
        if start is None:
            start = prev = i
        elif i == prev + 1:
            prev = i
        else:
            out.append(f"{start}-{prev}" if prev > start else f"{start}")
            start = prev = i
    if start is not None:
        out.append(f"{start}-{prev}" if prev > start else f"{start}")
    return ", ".join(out)
