"""Point reduction and closest-point pairs with a time threshold.

Pairs are the expensive part of ct-SLAM: everything here is numpy over arrays plus
``scipy.spatial.cKDTree`` queries with ``distance_upper_bound`` and all workers.

Time threshold. A point must never pair with its own or a neighbouring profile (consecutive
profiles of a slowly moving scanner see the same surface and would only confirm the input).
Pairs are taken only between points at least ``td`` seconds apart (the paper's td, in TIME, not
in profile index). A single kd-tree cannot exclude a time window, and the k nearest neighbours of
a point are all from its own few profiles; :class:`TimeForest` therefore splits time into blocks
and keeps kd-trees over dyadic ranges of blocks (a Fenwick-style forest): the allowed past
``t' <= t - td`` of a query is a union of O(log n_blocks) trees, plus one partially allowed
block searched with a few neighbours and filtered exactly. Every pair returned satisfies the
threshold exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from slam import se3
from slam.types import Profiles


@dataclass(frozen=True)
class PointSet:
    """Reduced points of a survey, in their sensor frames.

    xyz_sensor_m : (P, 3) point in the frame of its profile's sensor pose, metres.
    profile : (P,) int64 row of the profile in the survey (0..N-1), not the profile id.
    alpha : (P,) interpolation fraction towards the next profile's pose (per-beam poses), 0..1.
    t_s : (P,) measurement time relative to the first profile stamp, seconds.
    beam : (P,) int64 beam index.
    """

    xyz_sensor_m: np.ndarray
    profile: np.ndarray
    alpha: np.ndarray
    t_s: np.ndarray
    beam: np.ndarray

    def __len__(self) -> int:
        return len(self.profile)

    def subset(self, idx: np.ndarray) -> PointSet:
        return PointSet(self.xyz_sensor_m[idx], self.profile[idx], self.alpha[idx], self.t_s[idx], self.beam[idx])


def _voxel_first(keys: np.ndarray) -> np.ndarray:
    """Indices of the first element of each distinct key (sorted by index)."""
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def voxel_keys(profile: np.ndarray, xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """One int64 key per (profile, voxel) cell; integer voxel coordinates wrap within 2^16."""
    g = np.floor(xyz / voxel_m).astype(np.int64) & 0xFFFF
    return (profile.astype(np.int64) << 48) | (g[:, 0] << 32) | (g[:, 1] << 16) | g[:, 2]


def depth_edges(ranges_m: np.ndarray, edge_m: float) -> np.ndarray:
    """(N, B) bool: beams that float between two surfaces at a depth edge (mixed pixels).

    A beam whose footprint straddles a near and a far surface returns a range in between: a
    point off both surfaces, always on the same side of them for a given viewpoint, which biases
    the registration (and a range-offset estimate). Its signature in the profile: it differs from
    BOTH neighbours by more than ``edge_m``, in the same direction (between them), while each
    neighbour continues its own surface (its gap to the next beam outward is less than half of
    that). A slanted plane, whose ranges also change quickly from beam to beam, changes by similar
    steps along several beams and is kept; the last real points on either side of the edge are
    kept. Beams next to a missing return are not judged.
    """
    r = np.asarray(ranges_m, dtype=np.float64)
    out = np.zeros(r.shape, dtype=bool)
    if edge_m <= 0 or r.shape[1] < 5:
        return out
    g = np.diff(r, axis=1)  # g[:, b] = r[b + 1] - r[b]
    gl, gr = g[:, 1:-2], g[:, 2:-1]  # gaps left and right of beams 2 .. B-3
    ol, orr = np.abs(g[:, :-3]), np.abs(g[:, 3:])  # the next gaps outward
    with np.errstate(invalid="ignore"):
        small = np.minimum(np.abs(gl), np.abs(gr))
        out[:, 2:-2] = (small > edge_m) & (np.sign(gl) == np.sign(gr)) & (ol < 0.5 * small) & (orr < 0.5 * small)
    return out


def reduce_points(profiles: Profiles, voxel_m: float, per_beam: bool, edge_m: float = 0.0) -> PointSet:
    """The valid points of every profile, reduced to one per voxel of ``voxel_m`` in the scan
    plane (the first beam of each voxel, so that the choice does not depend on the pose).
    With ``edge_m`` > 0 the beams at depth edges (:func:`depth_edges`) are left out first.

    The reduction happens once, in sensor coordinates: within one profile the grid in the sensor
    frame and one in the world frame differ by a rigid motion only.
    """
    valid = np.isfinite(profiles.ranges_m)
    valid &= (profiles.ranges_m >= profiles.range_min_m) & (profiles.ranges_m <= profiles.range_max_m)
    if edge_m > 0:
        valid &= ~depth_edges(profiles.ranges_m, edge_m)
    n_idx, b_idx = np.nonzero(valid)
    r = profiles.ranges_m[n_idx, b_idx].astype(float)
    a = profiles.angles_rad[b_idx]
    xyz = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=1)
    keep = _voxel_first(voxel_keys(n_idx, xyz, voxel_m))
    n_idx, b_idx, xyz = n_idx[keep], b_idx[keep], xyz[keep]
    stamps = profiles.stamps_s - profiles.stamps_s[0]
    dt_beam = b_idx * profiles.beam_dt_s
    t = stamps[n_idx] + dt_beam
    if per_beam and len(stamps) > 1:
        gap = np.diff(stamps)
        nxt = np.minimum(n_idx, len(stamps) - 2)
        alpha = np.where(n_idx < len(stamps) - 1, np.clip(dt_beam / gap[nxt], 0.0, 1.0), 0.0)
    else:
        alpha = np.zeros(len(n_idx))
    return PointSet(xyz, n_idx.astype(np.int64), alpha, t, b_idx.astype(np.int64))


def block_voxel_subset(ps: PointSet, xyz: np.ndarray, voxel_m: float, block_s: float) -> np.ndarray:
    """Indices (sorted) of one point per world voxel of ``voxel_m`` per time block of ``block_s``.

    Consecutive profiles of a slow scanner overlap almost completely; one point per voxel over a
    short block removes that redundancy (the pair targets), while every block keeps the surfaces
    it saw. ``xyz``: (P, 3) world points of ``ps`` (at the input trajectory).
    """
    blk = np.floor((ps.t_s - ps.t_s.min()) / block_s).astype(np.int64)
    keys = voxel_keys(blk, xyz, voxel_m)
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def per_profile_subset(ps: PointSet, n_per_profile: int) -> np.ndarray:
    """Indices of up to ``n_per_profile`` points per profile, evenly spread in beam order."""
    prof = ps.profile
    if len(prof) == 0:
        return np.zeros(0, dtype=np.int64)
    start = np.searchsorted(prof, prof, side="left")
    count = np.searchsorted(prof, prof, side="right") - start
    rank = np.arange(len(prof)) - start
    slot = (rank * n_per_profile) // count
    prev = ((rank - 1) * n_per_profile) // count
    keep = (rank == 0) | (slot != prev)
    return np.nonzero(keep)[0]


def _small_rotate(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """exp([w]x) v for small rotation vectors w (P, 3) (rad): v + w x v + (w x (w x v)) / 2.

    The error is |w|^3 |v| / 6: for the rotation between two profiles 20 ms apart (< 1 deg even
    for a fast wrist roll) below 1e-6 |v|.
    """
    wv = se3.cross(w, v)
    return v + wv + 0.5 * se3.cross(w, wv)


def sensor_origins(T: np.ndarray, profile: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(P, 3) world positions of the sensor when it measured each point (profile rows (P,) and
    fractions ``alpha`` (P,) towards the next pose, :class:`PointSet`) with poses T (N, 4, 4):
    the origin of each point's ray, by the interpolation :func:`world_points` places points with."""
    nxt = np.minimum(profile + 1, len(T) - 1)
    return T[profile, :3, 3] * (1 - alpha)[:, None] + T[nxt, :3, 3] * alpha[:, None]


def world_points(T: np.ndarray, ps: PointSet) -> np.ndarray:
    """(P, 3) world coordinates of the points with poses T (N, 4, 4).

    With per-beam poses (alpha > 0) the pose is interpolated exactly as
    :func:`slam.se3.interpolate_poses` does (SLERP of rotation, linear position).
    """
    R = T[ps.profile, :3, :3]
    t = T[ps.profile, :3, 3]
    u = ps.xyz_sensor_m
    if not np.any(ps.alpha > 0):
        return np.einsum("pij,pj->pi", R, u) + t
    N = len(T)
    nxt = np.minimum(ps.profile + 1, N - 1)
    Rrel = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])  # R_i^T R_{i+1}
    wrel = np.concatenate([se3.rotvec_from_R(Rrel), np.zeros((1, 3))])
    w = wrel[ps.profile] * ps.alpha[:, None]
    if float(np.max(np.einsum("pi,pi->p", w, w), initial=0.0)) < 1e-4:  # every angle below 0.01 rad
        v = _small_rotate(w, u)
    else:
        v = np.einsum("pij,pj->pi", se3.R_from_rotvec(w), u)
    p = np.einsum("pij,pj->pi", R, v)
    return p + t * (1 - ps.alpha)[:, None] + T[nxt, :3, 3] * ps.alpha[:, None]


SMALL_QUERY = 4000
"""Queries below this many points run on one thread (starting threads costs more than it saves)."""


def query_workers(n: int, workers: int) -> int:
    return 1 if n < SMALL_QUERY else workers


def _tree(xyz: np.ndarray) -> cKDTree:
    return cKDTree(xyz, leafsize=16, balanced_tree=False, compact_nodes=False)


def nearest_with_time(
    tree: cKDTree,
    tree_t: np.ndarray,
    q: np.ndarray,
    qt: np.ndarray,
    td: float,
    d_max: float,
    workers: int,
    k: int = 8,
    past_only: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """For each query the nearest tree point within ``d_max`` whose time differs by at least
    ``td`` (only earlier points with ``past_only``), searched among its ``k`` nearest.

    Returns (distance (Q,), index (Q,)) with inf / -1 where there is none.
    """
    if len(q) == 0 or tree.n == 0:
        return np.full(len(q), np.inf), np.full(len(q), -1, dtype=np.int64)
    kk = min(k, tree.n)
    d, i = tree.query(q, k=kk, distance_upper_bound=d_max, workers=query_workers(len(q), workers))
    if kk == 1:
        d, i = d[:, None], i[:, None]
    ok = np.isfinite(d)
    ii = np.where(ok, i, 0)
    dt = qt[:, None] - tree_t[ii]
    ok &= (dt >= td) if past_only else (np.abs(dt) >= td)
    first = np.argmax(ok, axis=1)
    has = ok[np.arange(len(q)), first]
    dist = np.where(has, d[np.arange(len(q)), first], np.inf)
    idx = np.where(has, i[np.arange(len(q)), first], -1).astype(np.int64)
    return dist, idx


class TimeForest:
    """kd-trees over aligned ranges of time blocks, for nearest neighbours in the allowed past.

    Blocks of ``block_s`` seconds; level L holds one tree per aligned run of ``base**L`` blocks.
    The allowed past of a query, ``t' <= t - td``, is the prefix of whole blocks before the
    block of ``t - td`` (the digits of its index in base ``base``: at most base - 1 trees per
    level), plus that block itself, searched with a few neighbours and filtered exactly. Every
    point sits in one tree per level, so building costs ``levels`` times one tree over all
    points; a larger base means fewer levels (cheaper builds) and more trees per query.

    Parameters
    ----------
    xyz : (P, 3) target points (world frame, metres).
    t_s : (P,) their times, seconds.
    block_s : duration of a time block, seconds.
    base : branching of the levels.
    """

    def __init__(self, xyz: np.ndarray, t_s: np.ndarray, block_s: float, base: int = 8) -> None:
        order = np.argsort(t_s, kind="stable")
        self.order = order
        self.xyz = xyz[order]
        self.t = t_s[order]
        self.t0 = float(self.t[0]) if len(self.t) else 0.0
        self.block_s = float(block_s)
        self.base = int(base)
        blk = np.floor((self.t - self.t0) / self.block_s).astype(np.int64)
        self.n_blocks = int(blk[-1]) + 1 if len(blk) else 0
        # point index range of every block: [starts[b], starts[b + 1])
        self.starts = np.searchsorted(blk, np.arange(self.n_blocks + 1))
        self.levels = 1
        while self.base**self.levels <= self.n_blocks:
            self.levels += 1
        self._trees: dict[tuple[int, int], cKDTree | None] = {}
        self._whole: cKDTree | None = None  # every target, for the first pass of query_past

    def _tree(self, level: int, m: int) -> cKDTree | None:
        key = (level, m)
        if key not in self._trees:
            span = self.base**level
            b0 = min(m * span, self.n_blocks)
            b1 = min((m + 1) * span, self.n_blocks)
            s, e = self.starts[b0], self.starts[b1]
            self._trees[key] = _tree(self.xyz[s:e]) if e > s else None
        return self._trees[key]

    def _query_group(self, level: int, m: np.ndarray, sel: np.ndarray, q, d_max, workers, best_d, best_i):
        """Query the trees (level, m[k]) with the queries sel[k] (grouped by tree)."""
        order = np.argsort(m, kind="stable")
        sel, m = sel[order], m[order]
        cuts = np.nonzero(np.diff(m))[0] + 1
        span = self.base**level
        for grp in np.split(np.arange(len(sel)), cuts):  # a loop over trees, vectorised over queries
            mm = int(m[grp[0]])
            tree = self._tree(level, mm)
            if tree is None:
                continue
            qi = sel[grp]
            d, i = tree.query(q[qi], k=1, distance_upper_bound=d_max, workers=query_workers(len(qi), workers))
            better = d < best_d[qi]
            base = self.starts[min(mm * span, self.n_blocks)]
            best_d[qi[better]] = d[better]
            best_i[qi[better]] = i[better] + base

    def query_past(
        self,
        q: np.ndarray,
        qt: np.ndarray,
        td: float,
        d_max: float,
        workers: int = -1,
        k_partial: int = 8,
        k_first: int = 8,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest target within ``d_max`` with time ``<= qt - td`` for every query (Q, 3).

        First the ``k_first`` nearest of all targets (one tree): where one of them is allowed the
        first allowed one is the answer (every nearer target is among them), and where fewer than
        ``k_first`` lie within ``d_max`` with none allowed there is none. Only the other queries (their
        ``k_first`` nearest all too recent; most of a slow scanner's near targets are) search the
        trees of the allowed past. ``k_first=0``: the trees for every query.

        Returns (distance (Q,), index into the targets as given (Q,)), inf / -1 where none.
        """
        Q = len(q)
        best_d = np.full(Q, np.inf)
        best_i = np.full(Q, -1, dtype=np.int64)
        if Q == 0 or self.n_blocks == 0:
            return best_d, best_i
        rest = np.arange(Q)
        if k_first > 0:
            rest = self._query_first(q, qt, td, d_max, workers, k_first, best_d, best_i)
        if len(rest):
            d, i = self._query_forest(q[rest], qt[rest], td, d_max, workers, k_partial)
            best_d[rest], best_i[rest] = d, i
        found = best_i >= 0
        best_i[found] = self.order[best_i[found]]
        return best_d, best_i

    def _query_first(self, q, qt, td, d_max, workers, k, best_d, best_i) -> np.ndarray:
        """The first pass of :meth:`query_past` into ``best_d`` / ``best_i`` (rows of the sorted
        targets); returns the queries it leaves to the trees."""
        if self._whole is None:
            self._whole = _tree(self.xyz)
        kk = min(k, len(self.xyz))
        d, i = self._whole.query(q, k=kk, distance_upper_bound=d_max, workers=query_workers(len(q), workers))
        if kk == 1:
            d, i = d[:, None], i[:, None]
        within = np.isfinite(d)
        allowed = within & (self.t[np.where(within, i, 0)] <= (qt - td)[:, None])
        has = allowed.any(axis=1)
        first = np.argmax(allowed, axis=1)
        rows = np.nonzero(has)[0]
        best_d[rows] = d[rows, first[rows]]
        best_i[rows] = i[rows, first[rows]]
        # all kk within d_max and none allowed: an allowed one may lie farther
        return np.nonzero(~has & within[:, -1])[0] if kk < len(self.xyz) else np.zeros(0, dtype=np.int64)

    def _query_forest(self, q, qt, td, d_max, workers, k_partial) -> tuple[np.ndarray, np.ndarray]:
        """The trees of the allowed past (the class doc) for every query: (Q,) distances and rows
        of the sorted targets, inf / -1 where none."""
        Q = len(q)
        best_d = np.full(Q, np.inf)
        best_i = np.full(Q, -1, dtype=np.int64)
        c = qt - td  # latest allowed target time
        bc = np.floor((c - self.t0) / self.block_s).astype(np.int64)
        usable = bc >= 0
        bcc = np.clip(bc, 0, self.n_blocks)
        # whole blocks [0, bc): base-B digits of bc, digit d at level L -> trees m0 .. m0 + d - 1
        for level in range(self.levels):
            span = self.base**level
            digit = (bcc // span) % self.base
            m0 = (bcc // (span * self.base)) * self.base
            for d in range(self.base - 1):
                sel = np.nonzero(usable & (digit > d))[0]
                if len(sel):
                    self._query_group(level, m0[sel] + d, sel, q, d_max, workers, best_d, best_i)
        # the partially allowed block bc: its points with t <= c, filtered exactly
        part = usable & (bc < self.n_blocks)
        sel = np.nonzero(part)[0]
        if len(sel):
            order = np.argsort(bc[sel], kind="stable")
            sel = sel[order]
            b = bc[sel]
            cuts = np.nonzero(np.diff(b))[0] + 1
            for grp in np.split(np.arange(len(sel)), cuts):
                bb = int(b[grp[0]])
                tree = self._tree(0, bb)
                if tree is None:
                    continue
                qi = sel[grp]
                base = self.starts[bb]
                d, i = nearest_with_time(
                    tree,
                    self.t[base : self.starts[bb + 1]],
                    q[qi],
                    qt[qi],
                    td,
                    d_max,
                    workers,
                    k=k_partial,
                    past_only=True,
                )
                better = d < best_d[qi]
                best_d[qi[better]] = d[better]
                best_i[qi[better]] = i[better] + base
        return best_d, best_i


HORIZONTAL_NZ = float(np.sqrt(0.5))
"""A surface counts as horizontal (floor, table, ceiling) if its normal is within 45 deg of z."""


def query_past_by_orientation(
    xyz: np.ndarray,
    t_s: np.ndarray,
    normals_w: np.ndarray,
    tgt_idx: np.ndarray,
    q_idx: np.ndarray,
    block_s: float,
    td: float,
    d_max: float,
    cos_max: float,
    workers: int = -1,
    tangents_w: np.ndarray | None = None,
    sin_tangent: float = 0.0,
    tangent_all_targets: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest allowed-past target of every query, searched among horizontal and among other
    surfaces separately; of the two candidates the nearer one whose normal agrees with the query's.

    A point whose trajectory is off by more than the distance to the nearest other surface is
    matched to that surface by a plain nearest-neighbour search (a floor point 0.3 m too high
    next to a wall finds the wall) and the pair is then dropped for its normal; searching the
    horizontal surfaces on their own finds the floor. The z axis of the world is vertical.

    Parameters
    ----------
    xyz : (P, 3) world points, m; t_s : (P,) their times, s; normals_w : (P, 3) world unit normals.
    tgt_idx, q_idx : indices into the points of the targets and the queries.
    block_s, td, d_max : as :meth:`TimeForest.query_past`.
    cos_max : a pair's normals agree if ``|n_q . n_t| >= cos_max``.
    tangents_w : optional (P, 3) world directions of the points' scan lines (NaN: none,
        :func:`profile_tangents`); a candidate whose normal does not agree with the query's is still
        accepted, ranked after agreeing ones, if the target is horizontal and the query's scan line
        lies in the target's plane, ``|t_q . n_t| <= sin_tangent``: the query's own normal comes from
        many profiles and is wrong where the trajectory is (a floor seen by a scanner that moves up
        and down fast looks tilted), its scan line is not. By default only for horizontal targets:
        a line along x on the floor also lies in every wall facing y, and walls are near floors.
    tangent_all_targets : the scan-line test for the other targets too (walls, where a rotation about the
        scan plane's normal tilts the walls' many-profile normals). A scan line that lies in
        both a floor's and a wall's plane (parallel to their edge) is matched to the nearer one.

    Returns
    -------
    (Q,) distances (inf where none), (Q,) indices into the points (-1 where none) and (Q,) the
    candidate's agreement: 2 normals agree, 1 only the scan line, 0 neither (or none found).
    """
    Q = len(q_idx)
    best_d = np.full(Q, np.inf)
    best_j = np.full(Q, -1, dtype=np.int64)
    best_ok = np.zeros(Q, dtype=np.int8)
    horizontal = np.abs(normals_w[tgt_idx, 2]) >= HORIZONTAL_NZ
    for cls, by_line in ((horizontal, True), (~horizontal, False)):
        sub = tgt_idx[cls]
        if len(sub) == 0:
            continue
        d, j = TimeForest(xyz[sub], t_s[sub], block_s).query_past(xyz[q_idx], t_s[q_idx], td, d_max, workers)
        found = j >= 0
        jj = np.where(found, sub[np.maximum(j, 0)], -1)
        n_t = normals_w[np.maximum(jj, 0)]
        ok = (found & (np.abs(np.einsum("pi,pi->p", normals_w[q_idx], n_t)) >= cos_max)).astype(np.int8) * 2
        if tangents_w is not None and (by_line or tangent_all_targets):
            with np.errstate(invalid="ignore"):
                in_plane = np.abs(np.einsum("pi,pi->p", tangents_w[q_idx], n_t)) <= sin_tangent
            ok = np.maximum(ok, (found & in_plane).astype(np.int8))
        # an agreeing candidate beats one that does not, then the nearer one
        better = found & ((ok > best_ok) | ((ok == best_ok) & (d < best_d)))
        best_d[better], best_j[better], best_ok[better] = d[better], jj[better], ok[better]
    return best_d, best_j, best_ok


def profile_tangents(ps: PointSet, max_step_m: float = 0.25, max_bend_deg: float = 20.0) -> np.ndarray:
    """Unit direction of each point's scan line in its own sensor frame (P, 3), NaN where the
    line is not straight there.

    From the point's two neighbours in its profile (by beam): the chord between them, kept where
    both are within ``max_step_m`` and the line bends by less than ``max_bend_deg``. A profile
    is measured in 20 ms, so the tangent does not depend on the trajectory, unlike a normal
    estimated from the points of many profiles; the surface normal at the point is perpendicular
    to it.
    """
    P = len(ps)
    out = np.full((P, 3), np.nan)
    if P < 3:
        return out
    order = np.lexsort((ps.beam, ps.profile))
    x = ps.xyz_sensor_m[order]
    prof = ps.profile[order]
    a, b = x[1:-1] - x[:-2], x[2:] - x[1:-1]
    la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    same = (prof[:-2] == prof[1:-1]) & (prof[2:] == prof[1:-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_bend = np.einsum("pi,pi->p", a, b) / (la * lb)
        ok = (
            same
            & (la <= max_step_m)
            & (lb <= max_step_m)
            & (la > 0)
            & (lb > 0)
            & (cos_bend >= np.cos(np.deg2rad(max_bend_deg)))
        )
        chord = x[2:] - x[:-2]
        chord = chord / np.linalg.norm(chord, axis=1)[:, None]
    mid = np.full((P, 3), np.nan)
    mid[1:-1][ok] = chord[ok]
    out[order] = mid
    return out
