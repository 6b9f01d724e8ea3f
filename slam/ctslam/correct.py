"""``correct``: the paper's continuous-time SLAM from a Survey to a corrected Survey.

Schedule (Koch et al. 2017, section 3; Elseberg et al. 2013; Borrmann et al. 2008):

1. Points: the valid points of every profile, reduced once to one per ``voxel_m`` cell of the
   scan plane; coordinates re-centred on their mean (rotations about a far origin are badly
   conditioned; the result does not depend on the origin). Pair targets: one point per
   ``target_voxel_m`` voxel per ``target_block_s`` block of time (consecutive profiles overlap
   almost completely); queries: ``queries_per_profile`` points of every profile. Surface normals
   of both from their neighbours measured within about a second (point-to-plane metric).
2. Metascans (``metascans``) from the input trajectory, registered rigidly: a sequential pass
   (each metascan against the earlier ones, carrying the correction forward, so that a drift far
   larger than d_max is absorbed step by step), then LUM (``lum``) over the coarse-to-fine d_max
   schedule, consecutive metascans tied by the smoothness term. The corrections of the
   representatives are interpolated in time to every profile.
3. Semi-rigid iterations (``semirigid``): fresh point pairs at least td apart in time and at most
   d_max apart (coarse-to-fine if asked), one sparse SPD system over all profile poses (profile 0
   fixed), every pose updated by a left-multiplied global motion; until the mean pose change falls
   below the convergence thresholds or ``iterations`` is reached.

The frame. Profile 0 fixes it, but a single profile cannot hold a map: the queries of the first
``anchor_s`` seconds (which have no past to pair with) also pair with the rest of the trajectory,
so that the map is tied to the first stretch, and the first stretch to profile 0 through the
smoothness term. The last stretch, whose points no later query takes as targets, pairs likewise
with what came before it (``pairs.anchor_end``).

Unconstrained parts. Profiles whose surroundings (a window of td) hold fewer than
``min_pairs_per_s`` pairs per second are reported (and a warning logged): there the smoothness
term keeps the input's relative motions and the correction bridges between the constrained
neighbours. Metascans without edges to the first are reported too. Steps in the input (a link
whose motion differs from its neighbours' by more than ``jump_m`` / ``jump_rad``) are reported,
and the smoothness term does not hold them.

The code follows the schedule: ``_correct`` runs the steps in turn (``_select_points``,
``_planar_points``, ``_find_jumps``, ``_checked_metascans``, ``_semi_rigid``, then the reports and
the output), and ``_iteration`` is one semi-rigid iteration (``_find_pairs``, ``_system``,
``_solve``, ``_estimate_sigmas``, the pose update); ``_SemiRigid`` holds what the iterations keep
fixed and ``_IterationState`` what they change.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from slam import se3
from slam.arrays import true_runs
from slam.ctslam import geometry as geo
from slam.ctslam.lum import _ranges, register_metascans
from slam.ctslam.metascans import build_metascans, metascan_windows, spread_corrections
from slam.ctslam.normals import estimate_normals
from slam.ctslam.pairs import (
    PointSet,
    TimeForest,
    block_voxel_subset,
    per_profile_subset,
    profile_tangents,
    query_past_by_orientation,
    reduce_points,
    sensor_origins,
    world_points,
)
from slam.ctslam.params import (
    NormalOptions,
    PairOptions,
    PointOptions,
    PriorOptions,
    RangeOffsetOptions,
    SlamParams,
    SolverOptions,
)
from slam.ctslam.semirigid import (
    KnotMap,
    SystemParts,
    accel_terms,
    assemble,
    data_terms,
    input_jumps,
    range_offset_terms,
    smoothness_terms,
    solve_system,
)
from slam.errors import SlamError
from slam.types import Survey, Trajectory

log = logging.getLogger(__name__)

Progress = Callable[[int, int, str], None]
"""progress(done, total, stage): stage "metascans" (LUM iterations) or "semi-rigid" (iterations)."""

FOREST_BLOCKS_PER_TD = 8
"""Time blocks of the pair search per td (finer: fewer candidates filtered, more kd-trees)."""


@dataclass
class IterationStats:
    """One semi-rigid iteration."""

    iteration: int
    pairs: int
    profile_pairs: int
    mean_dt_m: float
    mean_dr_rad: float
    max_dt_m: float
    rms_pair_m: float
    pair_sigma_m: float
    t_pairs_s: float
    t_assembly_s: float
    t_solve_s: float
    solver: dict
    range_bias_m: float = 0.0
    normals_renewed: bool = False
    normals_tilt_rad: float | None = None
    sigmas: dict = field(default_factory=dict)
    vce: dict = field(default_factory=dict)


@dataclass
class SlamReport:
    """What ``correct`` did: parameters, per-iteration statistics, wall times, warnings."""

    params: dict
    n_profiles: int
    n_points: int
    n_queries: int
    n_metascans: int
    n_targets: int = 0
    range_bias_m: float = 0.0
    range_offset_lever: float | None = None
    metascan_stats: list[dict] = field(default_factory=list)
    metascans_unplaced: list[int] = field(default_factory=list)
    iterations: list[IterationStats] = field(default_factory=list)
    converged: bool = False
    unconstrained: list[dict] = field(default_factory=list)
    input_jumps: list[int] = field(default_factory=list)
    metascan_check: dict = field(default_factory=dict)
    d_max_factors: list = field(default_factory=list)
    turn_thresholds_deg_s: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    wall_s: dict = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return d


@dataclass(frozen=True)
class SlamResult:
    """The corrected survey and the report."""

    survey: Survey
    report: SlamReport


def _check_input(survey: Survey, params: SlamParams) -> None:
    N = len(survey)
    params.check_against(N)
    T = survey.trajectory.T_world_sensor
    if not np.all(np.isfinite(T)):
        bad = int(np.nonzero(~np.isfinite(T).all(axis=(1, 2)))[0][0])
        raise SlamError(f"trajectory pose {bad} contains NaN or infinite values")
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(err > 1e-6) or np.any(np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-9):
        bad = int(np.argmax(err))
        raise SlamError(f"trajectory pose {bad} is not a rigid transform (rotation error {err[bad]:.2e})")
    if np.any(np.diff(survey.profiles.stamps_s) <= 0):
        raise SlamError("profile stamps must increase strictly")


def _translate(c: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = c
    return T


def _motion_stats(delta: np.ndarray, T: np.ndarray) -> tuple[float, float, float]:
    disp = delta[:, :3] + geo.cross(delta[:, 3:], T[:, :3, 3])
    n = np.linalg.norm(disp, axis=1)
    return float(n.mean()), float(np.linalg.norm(delta[:, 3:], axis=1).mean()), float(n.max())


def unconstrained_stretches(
    pairs_per_profile: np.ndarray, stamps_rel_s: np.ndarray, td: float, min_per_s: float
) -> list[dict]:
    """Runs of profiles whose td-window (centred) holds fewer than ``min_per_s`` pairs per second."""
    if min_per_s <= 0:
        return []
    c = np.concatenate([[0.0], np.cumsum(pairs_per_profile)])
    lo = np.searchsorted(stamps_rel_s, stamps_rel_s - td / 2, side="left")
    hi = np.searchsorted(stamps_rel_s, stamps_rel_s + td / 2, side="right")
    span = np.maximum(stamps_rel_s[np.maximum(hi - 1, 0)] - stamps_rel_s[lo], td / 2)
    rate = (c[hi] - c[lo]) / span
    out = []
    for s, e in true_runs(rate < min_per_s):
        out.append(
            {
                "first_profile": int(s),
                "last_profile": int(e - 1),
                "t_start_s": float(stamps_rel_s[s]),
                "t_end_s": float(stamps_rel_s[e - 1]),
                "min_pairs_per_s": float(rate[s:e].min()),
            }
        )
    return out


MIN_TURNING_DEG_S = 1.0
"""A survey whose median turn rate is below this (deg/s) does not turn: the relative turn
thresholds of the pairs are off (every profile then sees through nearly one scan plane)."""


def turn_thresholds(turn_deg_s: np.ndarray, pairs) -> tuple[float, float]:
    """The turn rates (deg/s) above which profiles give pair targets and below which the scan-line
    test applies: the absolute settings, or the relative ones times the survey's median turn rate
    (0: off)."""
    med = float(np.median(turn_deg_s))
    rel = med if med >= MIN_TURNING_DEG_S else 0.0
    return (
        max(pairs.target_min_turn_deg_s, pairs.target_min_turn_rel * rel),
        max(pairs.tangent_max_turn_deg_s, pairs.tangent_max_turn_rel * rel),
    )


def _metascan_stage(
    T: np.ndarray,
    ps: PointSet,
    n_sensor: np.ndarray | None,
    members: np.ndarray,
    stamps_rel: np.ndarray,
    params: SlamParams,
    factors: tuple[float, ...],
    sequential: bool,
    report: SlamReport,
    progress: Progress | None,
    jumps: np.ndarray | None = None,
) -> np.ndarray:
    """Register the metascans at trajectory T; returns the corrected trajectory."""
    windows = metascan_windows(len(T), params.metascans.k, params.metascans.l)
    report.n_metascans = len(windows)
    if len(windows) < 2 or params.metascans.iterations == 0:
        return T
    X = world_points(T, ps)
    nW = None if n_sensor is None else np.einsum("pij,pj->pi", T[ps.profile, :3, :3], n_sensor)
    scans = build_metascans(X, ps, windows, stamps_rel, params.points.voxel_m, nW, members)
    rep_cut = None
    if jumps is not None and np.any(jumps):
        # a link between representatives crosses a jump if any profile link between them does
        cj = np.concatenate([[0], np.cumsum(jumps)])
        rep_cut = (cj[windows.rep[1:]] - cj[windows.rep[:-1]]) > 0
    reg = register_metascans(
        scans, T[windows.rep], stamps_rel[windows.rep], params, factors, sequential, progress, rep_cut
    )
    report.metascan_stats += [s.as_dict() for s in reg.stats]
    if reg.sequential_move_m is not None:
        report.metascan_check["sequential_move_m"] = reg.sequential_move_m
    if reg.skipped:
        report.metascan_check["skipped"] = True
        return T
    if reg.unplaced:
        msg = (
            f"{len(reg.unplaced)} of {len(windows)} metascans have no closest-point pairs linking them to "
            f"the first (metascans {_ranges(reg.unplaced)}); they follow their neighbours"
        )
        if msg not in report.warnings:
            report.warnings.append(msg)
        report.metascans_unplaced = reg.unplaced
    t_rep = stamps_rel[windows.rep]
    E = spread_corrections(reg.E, t_rep, stamps_rel)
    return np.einsum("nij,njk->nik", E, T)


def _consistency(
    T: np.ndarray, ps: PointSet, n_sensor: np.ndarray | None, tgt_idx: np.ndarray, q_idx: np.ndarray, params: SlamParams
) -> float:
    """How well the surfaces agree at trajectory T: the mean over the queries of the squared
    point-to-plane distance to their nearest allowed-past target within d_max whose normal agrees,
    capped at d_max^2 (also for queries without such a target), m^2. Lower is better."""
    X = world_points(T, ps)
    d_max = params.pairs.d_max_m
    forest = TimeForest(X[tgt_idx], ps.t_s[tgt_idx], params.pairs.td_s / FOREST_BLOCKS_PER_TD)
    d, j = forest.query_past(X[q_idx], ps.t_s[q_idx], params.pairs.td_s, d_max, params.workers)
    ok = j >= 0
    e2 = np.full(len(q_idx), d_max**2)
    if ok.any():
        qi, tj = q_idx[ok], tgt_idx[j[ok]]
        if n_sensor is not None:
            nq = np.einsum("pij,pj->pi", T[ps.profile[qi], :3, :3], n_sensor[qi])
            nt = np.einsum("pij,pj->pi", T[ps.profile[tj], :3, :3], n_sensor[tj])
            agree = np.abs(np.einsum("pi,pi->p", nq, nt)) >= np.cos(np.deg2rad(params.normals.max_angle_deg))
            e = np.einsum("pi,pi->p", nt, X[qi] - X[tj])
            e2[np.nonzero(ok)[0][agree]] = np.minimum(e[agree] ** 2, d_max**2)
        else:
            e2[ok] = np.minimum(d[ok] ** 2, d_max**2)
    return float(e2.mean())


def _sensor_normals(X: np.ndarray, T: np.ndarray, ps: PointSet, params: SlamParams):
    """Surface normals of the points X (P, 3; world, placed by the poses T (N, 4, 4)) and their
    neighbourhood means, both in each point's own sensor frame (they move with its profile).

    Returns (P, 3) unit normals, (P,) bool planar neighbourhood, and (P, 3) offsets of the means
    from the points (None unless ``params.pairs.means``).
    """
    n_w, planar, cen_w = estimate_normals(
        X,
        ps.t_s,
        X,
        ps.t_s,
        params.normals.radius_m,
        k=params.normals.neighbours,
        window_s=params.normals.window_s,
        workers=params.workers,
        return_centroids=True,
    )
    R = T[ps.profile, :3, :3]
    n_sensor = np.einsum("pji,pj->pi", R, n_w)
    cen_offset = np.einsum("pji,pj->pi", R, cen_w - X) if params.pairs.means else None
    return n_sensor, planar, cen_offset


def _anchor_pairs(X: np.ndarray, q: np.ndarray, tgt: np.ndarray, d_max: float, workers: int):
    """The nearest of the targets ``tgt`` within ``d_max`` of each query ``q`` (indices into the
    (P, 3) world points ``X``): (queries, targets, distances) of those that found one."""
    if len(q) == 0 or len(tgt) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    tree = cKDTree(X[tgt], leafsize=16, balanced_tree=False, compact_nodes=False)
    de, je = tree.query(X[q], k=1, distance_upper_bound=d_max, workers=workers)
    found = np.isfinite(de)
    return q[found], tgt[je[found]], de[found]


def _means(X: np.ndarray, T: np.ndarray, idx: np.ndarray, prof: np.ndarray, offset_sensor: np.ndarray) -> np.ndarray:
    """(len(idx), 3) world positions of the neighbourhood means of points idx (profiles prof)."""
    return X[idx] + np.einsum("pij,pj->pi", T[prof, :3, :3], offset_sensor[idx])


def _with_range_offset(ps: PointSet, unit: np.ndarray, xyz0: np.ndarray, bias_m: float) -> PointSet:
    """The points with every range shortened by ``bias_m`` (moved along their rays towards the sensor)."""
    return PointSet(xyz0 - bias_m * unit, ps.profile, ps.alpha, ps.t_s, ps.beam)


def correct(survey: Survey, params: SlamParams, progress: Progress | None = None) -> SlamResult:
    """Continuous-time SLAM of a survey (see the module doc and :func:`_correct`).

    Dense linear algebra runs on one BLAS thread: the dense blocks here are small (6x6, 3x3, the
    coarse preconditioner), where OpenBLAS' threads cost more than they bring (a 366 x 366
    Cholesky factorisation: 5 ms on one thread, 140 ms on two threads of a busy 2-core machine),
    and the kd-tree queries already use every core.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _correct(survey, params, progress)


@dataclass(frozen=True)
class _Points:
    """The points of the pair search, after the reduction (step 1 of the module doc).

    Attributes
    ----------
    ps : the reduced points that are pair targets or queries (P of them; sensor frame, with their
        profiles, angles, times and beams).
    X0 : (P, 3) their world positions at the input trajectory (not re-centred), m.
    tgt_idx : (n_t,) indices into ``ps`` of the pair targets.
    q_idx : (n_q,) indices into ``ps`` of the queries.
    tangents : (P, 3) scan-line tangents in the sensor frame (NaN where the scan-line test is off),
        or None (no scan-line test).
    n_reduced : points after the voxel reduction, before keeping only the targets and queries.
    """

    ps: PointSet
    X0: np.ndarray
    tgt_idx: np.ndarray
    q_idx: np.ndarray
    tangents: np.ndarray | None
    n_reduced: int


def _turn_rates(T_in: np.ndarray, stamps_rel: np.ndarray) -> np.ndarray:
    """The input's turn rate per profile (N,), deg/s, from the poses T_in (N, 4, 4) at the times
    stamps_rel (N,), s (the last profile repeats the last link's rate).

    Where the scanner hardly turns, a point's neighbourhood spreads by the trajectory's
    translation alone: its normal carries the trajectory's errors.
    """
    turn_deg_s = np.rad2deg(se3.step_angles(T_in[:, :3, :3])) / np.maximum(np.diff(stamps_rel), 1e-9)
    return np.append(turn_deg_s, turn_deg_s[-1])  # (N,): _check_input makes N >= 2


def _select_points(
    survey: Survey,
    T_in: np.ndarray,
    stamps_rel: np.ndarray,
    points: PointOptions,
    pairs: PairOptions,
    report: SlamReport,
) -> tuple[_Points, np.ndarray]:
    """Reduce the survey's points and choose the pair targets and the queries.

    Parameters
    ----------
    survey : the input.
    T_in : (N, 4, 4) its trajectory, T_world_sensor.
    stamps_rel : (N,) profile times from the first, s.
    points, pairs : ``params.points`` and ``params.pairs``.
    report : gets ``turn_thresholds_deg_s``.

    Returns
    -------
    The points (:class:`_Points`) and c (3,), the world mean of all reduced points at T_in, m (the
    origin of the re-centred frame).
    """
    ps = reduce_points(survey.profiles, points.voxel_m, survey.per_beam_poses, points.edge_filter_m)
    if len(ps) == 0:
        raise SlamError("the survey has no valid points")
    X0 = world_points(T_in, ps)
    c = X0.mean(axis=0)
    # pair targets: one point per voxel per short time block; queries: a few per profile
    tgt_idx = block_voxel_subset(ps, X0, points.target_voxel_m, points.target_block_s)
    q_idx = per_profile_subset(ps, points.queries_per_profile)
    # from here on only the points that are targets or queries (every iteration re-projects them)
    used_mask = np.zeros(len(ps), dtype=bool)
    used_mask[tgt_idx] = True
    used_mask[q_idx] = True
    used = np.nonzero(used_mask)[0]  # (sorted, as np.union1d but without its sort)
    turn_deg_s = _turn_rates(T_in, stamps_rel)
    target_turn, tangent_turn = turn_thresholds(turn_deg_s, pairs)
    report.turn_thresholds_deg_s = {
        "median_turn": float(np.median(turn_deg_s)),
        "targets_min": target_turn,
        "scan_line_max": tangent_turn,
    }
    if target_turn > 0:
        tgt_idx = tgt_idx[turn_deg_s[ps.profile[tgt_idx]] > target_turn]
        if len(tgt_idx) == 0:
            raise SlamError(
                f"pairs.target_min_turn_deg_s={pairs.target_min_turn_deg_s:g}: the input trajectory never turns "
                f"faster than that, so no point can be a pair target (lower it or set it to 0)"
            )
        # (the points dropped as targets stay in the neighbourhoods of the normals)
    tangents = None
    if pairs.by_orientation and pairs.tangent_max_angle_deg > 0:
        tangents = profile_tangents(ps)[used]  # from all reduced points: their neighbours are 5 cm apart
        if tangent_turn > 0:
            # the scan-line test only where the scanner hardly turns
            tangents[(turn_deg_s > tangent_turn)[ps.profile[used]]] = np.nan
    tgt_idx, q_idx = np.searchsorted(used, tgt_idx), np.searchsorted(used, q_idx)
    return _Points(ps.subset(used), X0[used], tgt_idx, q_idx, tangents, len(ps)), c


def _planar_points(
    pts: _Points, T_in: np.ndarray, params: SlamParams, report: SlamReport
) -> tuple[_Points, np.ndarray | None, np.ndarray | None]:
    """The normals of the point-to-plane metric, and the targets and queries kept where the
    neighbourhood is planar (both need a normal: the pair's normals must agree).

    Parameters
    ----------
    pts : the points (:func:`_select_points`).
    T_in : (N, 4, 4) the input trajectory, T_world_sensor (its X0 places the points).
    params : ``normals``, ``pairs.metric``, ``pairs.means`` and ``workers`` are used.
    report : gets the wall time ``normals``.

    Returns
    -------
    The points with the non-planar targets and queries dropped, (P, 3) unit normals in the sensor
    frame, and (P, 3) offsets of the neighbourhood means in the sensor frame, m (None unless
    ``pairs.means``); with ``pairs.metric == "point"`` the points unchanged and None, None.
    """
    if params.pairs.metric != "plane":
        return pts, None, None
    t0 = time.perf_counter()
    # neighbourhoods from the same points (one per voxel per 0.2 s block: dense over a second)
    n_sensor, planar, cen_offset = _sensor_normals(pts.X0, T_in, pts.ps, params)
    pts = replace(pts, tgt_idx=pts.tgt_idx[planar[pts.tgt_idx]], q_idx=pts.q_idx[planar[pts.q_idx]])
    report.wall_s["normals"] = time.perf_counter() - t0
    if len(pts.tgt_idx) == 0:
        raise SlamError(
            "no point has a planar neighbourhood: the point-to-plane metric cannot work (use pairs.metric='point')"
        )
    return pts, n_sensor, cen_offset


def _find_jumps(T_input: np.ndarray, prior: PriorOptions, report: SlamReport) -> np.ndarray:
    """The steps of the input trajectory T_input (N, 4, 4): (N - 1,) bool per link, which the
    smoothness term does not hold (``prior.jump_m``, ``prior.jump_rad``); reported and warned of."""
    jumps = input_jumps(T_input, prior.jump_m, prior.jump_rad)
    report.input_jumps = [int(i) for i in np.nonzero(jumps)[0]]
    if report.input_jumps:
        msg = (
            f"the input trajectory jumps between {len(report.input_jumps)} pair(s) of consecutive profiles "
            f"(first after profile {report.input_jumps[0]}); the smoothness term does not hold those steps"
        )
        log.warning("ct-SLAM: %s", msg)
        report.warnings.append(msg)
    return jumps


def _checked_metascans(
    T: np.ndarray,
    pts: _Points,
    n_sensor: np.ndarray | None,
    stamps_rel: np.ndarray,
    jumps: np.ndarray,
    params: SlamParams,
    report: SlamReport,
    progress: Progress | None,
) -> np.ndarray:
    """The metascan stage (step 2 of the module doc) at the trajectory T (N, 4, 4), re-centred:
    the corrected trajectory, or T itself if ``metascans.check`` finds that the surfaces agree
    worse after it at the fine d_max (then ``report.metascan_check`` says so)."""
    is_tgt = np.zeros(len(pts.ps), dtype=bool)
    is_tgt[pts.tgt_idx] = True
    T_meta = _metascan_stage(
        T,
        pts.ps,
        n_sensor,
        is_tgt,
        stamps_rel,
        params,
        params.metascans.d_max_factors,
        params.metascans.sequential,
        report,
        progress,
        jumps,
    )
    if params.metascans.check and T_meta is not T:
        # keep the metascan correction only if it makes the surfaces agree better at the fine scale:
        # a metascan of several seconds is rigid only if the trajectory error changes slowly over it
        before = _consistency(T, pts.ps, n_sensor, pts.tgt_idx, pts.q_idx, params)
        after = _consistency(T_meta, pts.ps, n_sensor, pts.tgt_idx, pts.q_idx, params)
        report.metascan_check.update(before=before, after=after, kept=after < before)
        return T_meta if after < before else T
    return T_meta


def _report_unconstrained(
    pairs_per_profile: np.ndarray, stamps_rel: np.ndarray, params: SlamParams, report: SlamReport
) -> None:
    """Report (and warn of) the stretches the last iteration's pairs (N,) per profile leave
    unconstrained (fewer than ``min_pairs_per_s`` pairs per second over ``pairs.td_s``)."""
    report.unconstrained = unconstrained_stretches(
        pairs_per_profile, stamps_rel, params.pairs.td_s, params.min_pairs_per_s
    )
    if report.unconstrained and params.solver.iterations > 0:
        N = len(pairs_per_profile)
        n_bad = sum(u["last_profile"] - u["first_profile"] + 1 for u in report.unconstrained)
        msg = (
            f"{n_bad} of {N} profiles in {len(report.unconstrained)} stretch(es) have fewer than "
            f"{params.min_pairs_per_s:g} point pairs per second: the data do not constrain them; there the "
            f"correction keeps the input's relative motions"
        )
        log.warning("ct-SLAM: %s", msg)
        report.warnings.append(msg)


def _output_trajectory(T: np.ndarray, c: np.ndarray, T_in: np.ndarray) -> np.ndarray:
    """The corrected poses (N, 4, 4), T_world_sensor, from the re-centred ones T: moved back by c
    (3,), m, profile 0 set to the input's T_in[0], rotations re-orthonormalised."""
    T_out = np.einsum("ij,njk->nik", _translate(c), T)
    # profile 0 fixes the frame: remove any round-off of its pose
    fix = T_in[0] @ se3.inv_T(T_out[0])
    T_out = np.einsum("ij,njk->nik", fix, T_out)
    R = T_out[:, :3, :3]
    U, _, Vt = np.linalg.svd(R)  # re-orthonormalise after many small updates
    T_out[:, :3, :3] = U @ Vt
    return T_out


def _kept_range_offset(bias: float, bias_lim: float, range_offset: RangeOffsetOptions, report: SlamReport) -> float:
    """The estimated range offset ``bias`` (m) the output keeps: 0 (with a warning) if it ran to
    its limit ``bias_lim`` (m); sets ``report.range_bias_m``."""
    if range_offset.estimate and abs(bias) >= bias_lim * (1 - 1e-9):
        msg = (
            f"the range offset ran to its limit ({1000 * bias:+.0f} mm = 3 x range_offset.prior_m): the pairs do not "
            f"determine it; the corrected cloud keeps the measured ranges"
        )
        log.warning("ct-SLAM: %s", msg)
        report.warnings.append(msg)
        bias = 0.0
    report.range_bias_m = bias
    return bias


def _output_survey(survey: Survey, T_out: np.ndarray, bias: float) -> Survey:
    """The survey with the trajectory T_out (N, 4, 4) and every range shortened by ``bias`` (m)."""
    out = survey.with_trajectory(Trajectory(survey.trajectory.stamps_s, T_out))
    if bias != 0.0:
        # the corrected cloud without the estimated range offset
        P = survey.profiles
        out = Survey(
            replace(P, ranges_m=(P.ranges_m.astype(np.float64) - bias).astype(np.float32)),
            out.trajectory,
            out.per_beam_poses,
        )
    return out


@dataclass(frozen=True)
class _SemiRigid:
    """What the semi-rigid iterations (step 3 of the module doc) hold fixed.

    Attributes
    ----------
    ps0 : the points (P of them) with their measured ranges, sensor frame.
    xyz0 : (P, 3) their sensor-frame coordinates, m.
    unit : (P, 3) their unit rays (the range offset moves them along these).
    tgt_idx, q_idx : indices into ``ps0`` of the pair targets and the queries.
    tangents : (P, 3) scan-line tangents in the sensor frame, or None (:class:`_Points`).
    T_input : (N, 4, 4) the input trajectory re-centred, T_world_sensor (the smoothness prior's).
    stamps_rel : (N,) profile times from the first, s.
    jumps : (N - 1,) bool, the input's steps the prior does not hold.
    block_s : time blocks of the pair search's forest, s.
    bias_lim : largest range offset, m (3 prior sigmas).
    use_means : pairs between neighbourhood means (``pairs.means`` with normals).
    use_accel : the second-order prior is on.
    floors : the smallest sigma per group the estimation may choose.
    knots : the knots of the solve, or None (one unknown pose per profile).
    cos_normal : cosine of ``normals.max_angle_deg``.
    sin_tangent : sine of ``pairs.tangent_max_angle_deg``.
    """

    ps0: PointSet
    xyz0: np.ndarray
    unit: np.ndarray
    tgt_idx: np.ndarray
    q_idx: np.ndarray
    tangents: np.ndarray | None
    T_input: np.ndarray
    stamps_rel: np.ndarray
    jumps: np.ndarray
    block_s: float
    bias_lim: float
    use_means: bool
    use_accel: bool
    floors: dict
    knots: KnotMap | None
    cos_normal: float
    sin_tangent: float


@dataclass
class _IterationState:
    """What one semi-rigid iteration changes.

    Attributes
    ----------
    T : (N, 4, 4) the trajectory, re-centred, T_world_sensor.
    bias : the range offset estimated so far, m.
    sig : the sigmas of the pairs (float, m) and of the priors ((3,) per world axis, per group).
    n_sensor : (P, 3) the points' unit normals in the sensor frame, or None (point-to-point).
    cen_offset : (P, 3) offsets of the neighbourhood means in the sensor frame, m, or None.
    pairs_per_profile : (N,) pairs per profile of the last iteration.
    probe_rng : the random stream of the trace probes.
    T_normals : (N, 4, 4) the trajectory the normals were last estimated at (first the input's).
    offset_on : whether the range offset is estimated (decided at the first iteration from its
        lever, ``range_offset.min_lever``; None before).
    """

    T: np.ndarray
    bias: float
    sig: dict
    n_sensor: np.ndarray | None
    cen_offset: np.ndarray | None
    pairs_per_profile: np.ndarray
    probe_rng: np.random.Generator
    T_normals: np.ndarray
    offset_on: bool | None = None


@dataclass(frozen=True)
class _Pairs:
    """The point pairs of one iteration (n of them).

    Attributes
    ----------
    qi, tj : (n,) indices into the points of the queries and of their targets.
    pi, pj : (n,) the profiles of the queries and of the targets.
    d : (n,) the pairs' distances at the search, m.
    """

    qi: np.ndarray
    tj: np.ndarray
    pi: np.ndarray
    pj: np.ndarray
    d: np.ndarray


@dataclass(frozen=True)
class _System:
    """The linear system of one iteration over the pose steps of profiles 1 .. N-1.

    Attributes
    ----------
    parts : its blocks (:class:`SystemParts`): :func:`assemble` makes the (6(N-1), 6(N-1))
        sparse SPD matrix and the right-hand side of them, :meth:`KnotMap.reduce` the knots'.
    Xq, Xt : (n, 3) world positions of the pairs' queries and targets (or their neighbourhood
        means), m.
    nq : (n, 3) world normals at the targets (point-to-plane), or None.
    sigma : the pairs' sigma of this system, m.
    profile_pairs : pairs of profiles the data terms couple.
    offset : the range offset's terms (C (N, 6), h, e: :func:`range_offset_terms`), or None.
    """

    parts: SystemParts
    Xq: np.ndarray
    Xt: np.ndarray
    nq: np.ndarray | None
    sigma: float
    profile_pairs: int
    offset: tuple[np.ndarray, float, float] | None


@dataclass(frozen=True)
class _Step:
    """The solution of one iteration's system.

    Attributes
    ----------
    x : (6(N-1),) the pose steps of profiles 1 .. N-1 (translation m, rotation rad, world frame).
    Yp : (6(N-1), m) A^-1 times the probes; probes : (6(N-1), m) the random +-1 probes.
    beta : the range offset's step, m (0 if not estimated).
    bias : the range offset after the step, m.
    sinfo : the solver's information (:func:`solve_system`).
    """

    x: np.ndarray
    Yp: np.ndarray
    probes: np.ndarray
    beta: float
    bias: float
    sinfo: dict


def _initial_sigmas(pairs: PairOptions, prior: PriorOptions) -> dict:
    """The sigmas of the pairs (one, m) and of the priors (one per world axis); the estimation
    changes them."""
    return {
        "pair": pairs.sigma_m,
        "vel_m": np.full(3, prior.vel_sigma_m),
        "vel_rad": np.full(3, prior.vel_sigma_rad),
        "acc_m": np.full(3, prior.acc_sigma_m),
        "acc_rad": np.full(3, prior.acc_sigma_rad),
    }


def _semi_rigid_setup(
    pts: _Points,
    n_sensor: np.ndarray | None,
    T_input: np.ndarray,
    stamps_rel: np.ndarray,
    jumps: np.ndarray,
    params: SlamParams,
) -> _SemiRigid:
    """The fixed inputs of the semi-rigid iterations (:class:`_SemiRigid`) from the points, their
    normals (P, 3) or None, the re-centred input trajectory (N, 4, 4), the times (N,), s, and the
    input's jumps (N - 1,)."""
    ps = pts.ps
    # the range offset (scanner bias): the points move along their rays, ps0 keeps the measured ones
    xyz0 = ps.xyz_sensor_m
    prior = params.prior
    return _SemiRigid(
        ps0=ps,
        xyz0=xyz0,
        unit=xyz0 / np.linalg.norm(xyz0, axis=1)[:, None],
        tgt_idx=pts.tgt_idx,
        q_idx=pts.q_idx,
        tangents=pts.tangents,
        T_input=T_input,
        stamps_rel=stamps_rel,
        jumps=jumps,
        block_s=params.pairs.td_s / FOREST_BLOCKS_PER_TD,
        bias_lim=3.0 * params.range_offset.prior_m,
        use_means=params.pairs.means and n_sensor is not None,
        use_accel=prior.acc_sigma_m > 0 and prior.acc_sigma_rad > 0,
        floors={
            "vel_m": prior.vel_min_m,
            "vel_rad": prior.vel_min_rad,
            "acc_m": prior.acc_min_m,
            "acc_rad": prior.acc_min_rad,
            "pair": 1e-4,
        },
        knots=KnotMap.build(stamps_rel, params.solver.knot_s) if params.solver.knot_s > 0 else None,
        cos_normal=float(np.cos(np.deg2rad(params.normals.max_angle_deg))),
        sin_tangent=float(np.sin(np.deg2rad(params.pairs.tangent_max_angle_deg))),
    )


def _semi_rigid(
    s: _IterationState, fx: _SemiRigid, params: SlamParams, report: SlamReport, progress: Progress | None
) -> None:
    """The semi-rigid iterations: until convergence, ``solver.iterations``, or an iteration
    without pairs; they update ``s`` and append to ``report.iterations``."""
    for it in range(params.solver.iterations):
        done = _iteration(it, s, fx, params, report)
        if done is None:
            break
        st, beta = done
        report.iterations.append(st)
        _log_iteration(st)
        if progress is not None:
            progress(it + 1, params.solver.iterations, "semi-rigid")
        if _converged(st, beta, len(params.pairs.d_max_factors), params.solver):
            report.converged = True
            break


def _iteration(
    it: int, s: _IterationState, fx: _SemiRigid, params: SlamParams, report: SlamReport
) -> tuple[IterationStats, float] | None:
    """One semi-rigid iteration ``it``: pairs at the trajectory ``s.T``, the system, its solve
    (with the range offset and the variance components if asked), the pose update.

    Returns the iteration's statistics and the range offset's step (m), or None (and a warning in
    the report) if no pair was found.
    """
    t0 = time.perf_counter()
    ps = fx.ps0 if s.bias == 0.0 else _with_range_offset(fx.ps0, fx.unit, fx.xyz0, s.bias)
    X = world_points(s.T, ps)
    renew, tilt = False, None
    if s.n_sensor is not None and _renews_normals(it, params.normals):
        tilt = _normal_tilt(s.T_normals, s.T, fx.stamps_rel, params.normals)
        renew = tilt > _renew_tilt_limit(s.sig["pair"], params)
    if renew:
        # the first normals came from the input trajectory, whose errors tilt them (a floor seen
        # while the wave moves the scanner up and down); after the coarse iterations the
        # trajectory is closer, and with renormal_every closer again every few iterations.
        # The planar selection of targets and queries is kept.
        s.n_sensor, _, s.cen_offset = _sensor_normals(X, s.T, ps, params)
        s.T_normals = s.T.copy()
    f = params.pairs.d_max_factors
    factor = f[min(it, len(f) - 1)]
    d_max = params.pairs.d_max_m * factor
    pairs = _find_pairs(X, s.T, ps, s.n_sensor, fx, params.pairs, d_max, factor, params.workers)
    t_pairs = time.perf_counter() - t0
    if len(pairs.qi) == 0:
        msg = "no point pairs at least td apart within d_max: the data cannot constrain the trajectory"
        log.warning("ct-SLAM: %s", msg)
        report.warnings.append(msg)
        return None
    t0 = time.perf_counter()
    system = _system(X, s, fx, pairs, params)
    if system.offset is not None and s.offset_on is None:
        system = _decide_offset(system, s, params.range_offset, report)
    t_asm = time.perf_counter() - t0
    do_vce = params.prior.estimate and it >= params.prior.estimate_from
    nprobe = params.prior.probes if do_vce else 0
    step = _solve(system, s.probe_rng, nprobe, s.bias, fx, params)
    s.bias = step.bias
    vce_info = {}
    sig_used = {g: (float(v) if np.ndim(v) == 0 else np.asarray(v).tolist()) for g, v in s.sig.items()}
    if do_vce and params.pairs.metric == "plane":
        vce_info = _estimate_sigmas(system, step, pairs, s, fx, params.prior, nprobe)
    t1 = time.perf_counter()
    N = len(s.T)
    delta = np.zeros((N, 6))
    delta[1:] = step.x.reshape(N - 1, 6)
    s.T = geo.apply_motion(delta, s.T)
    t_solve = step.sinfo["solve_s"] + time.perf_counter() - t1
    mdt, mdr, xdt = _motion_stats(delta, s.T)
    s.pairs_per_profile = (np.bincount(pairs.pi, minlength=N) + np.bincount(pairs.pj, minlength=N)).astype(float)
    st = IterationStats(
        it,
        int(len(pairs.qi)),
        system.profile_pairs,
        mdt,
        mdr,
        xdt,
        float(np.sqrt(np.mean(pairs.d**2))),
        system.sigma,
        t_pairs,
        t_asm,
        t_solve,
        step.sinfo,
        s.bias,
        renew,
        tilt,
        sig_used,
        vce_info,
    )
    return st, step.beta


def _normal_tilt(T_then: np.ndarray, T_now: np.ndarray, stamps_rel: np.ndarray, normals: NormalOptions) -> float:
    """How far the trajectory's change from T_then to T_now (N, 4, 4) can tilt normals estimated at
    T_then, rad: a normal is fitted to the points of about ``normals.window_s`` of profiles within
    ``normals.radius_m``, so what tilts it is the change of the relative motion between a profile and
    the one ``window_s`` later (its rotation, plus its translation over the radius). The 99th
    percentile over the profiles: a few outlying stretches do not decide for the whole run."""
    # the last profile at most window_s later (1 ns of slack for the stamps' rounding)
    j = np.searchsorted(stamps_rel, stamps_rel + normals.window_s + 1e-9, side="right") - 1

    def relative(T):
        R = T[:, :3, :3]
        return np.einsum("nji,njk->nik", R, T[j, :3, :3]), np.einsum("nji,nj->ni", R, T[j, :3, 3] - T[:, :3, 3])

    (Ra, ta), (Rb, tb) = relative(T_then), relative(T_now)
    dr = np.linalg.norm(se3.rotvec_from_R(np.einsum("nji,njk->nik", Ra, Rb)), axis=1)
    tilt = dr + np.linalg.norm(tb - ta, axis=1) / normals.radius_m
    return float(np.percentile(tilt, 99))


def _renew_tilt_limit(pair_sigma_m, params: SlamParams) -> float:
    """The normal tilt (rad) above which a scheduled renewal is done: the one that moves a pair's
    point-to-plane residual at the fine d_max by ``normals.renew_residual_share`` of the pair
    sigma (m, the current estimate; its largest per-axis value if it is per axis)."""
    return params.normals.renew_residual_share * float(np.max(pair_sigma_m)) / params.pairs.d_max_m


def _renews_normals(it: int, normals: NormalOptions) -> bool:
    """Whether iteration ``it`` estimates the normals again (``normals.renew_iteration``, then
    every ``normals.renew_every``)."""
    r0, r_every = normals.renew_iteration, normals.renew_every
    return r0 > 0 and (it == r0 or (r_every > 0 and it > r0 and (it - r0) % r_every == 0))


def _find_pairs(
    X: np.ndarray,
    T: np.ndarray,
    ps: PointSet,
    n_sensor: np.ndarray | None,
    fx: _SemiRigid,
    pairs: PairOptions,
    d_max: float,
    factor: float,
    workers: int,
) -> _Pairs:
    """The point pairs at the world points X (P, 3) placed by T (N, 4, 4): each query's nearest
    allowed target at least ``pairs.td_s`` before it within ``d_max`` (m), the anchors' extra pairs,
    then those whose normals (P, 3, sensor frame, or None) agree, trimmed unless the d_max
    ``factor`` of the iteration is coarse (> 1)."""
    d, j, agree = _nearest_past(X, T, ps, n_sensor, fx, pairs, d_max, workers)
    ok = j >= 0
    q_idx_all = fx.q_idx
    if pairs.anchor_s > 0:
        q_idx_all, d, j, ok = _with_anchor_pairs(X, ps, fx, q_idx_all, d, j, ok, pairs, d_max, workers)
    if n_sensor is not None and ok.any():
        ok &= _normals_agree(T, ps, n_sensor, q_idx_all, j, agree, fx.cos_normal)
    if pairs.trim > 0 and factor <= 1.0 and ok.any():
        # (not in the coarse iterations: there the far pairs carry the large corrections)
        ok &= d <= pairs.trim * np.median(d[ok])
    qi, tj = q_idx_all[ok], j[ok]
    return _Pairs(qi, tj, ps.profile[qi], ps.profile[tj], d[ok])


def _nearest_past(
    X: np.ndarray,
    T: np.ndarray,
    ps: PointSet,
    n_sensor: np.ndarray | None,
    fx: _SemiRigid,
    pairs: PairOptions,
    d_max: float,
    workers: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Each query's nearest target at least td before it within d_max (m): (n_q,) distances, m,
    (n_q,) target indices into the points (-1: none), and with ``pairs.by_orientation`` the
    (n_q,) agreement of the normals (:func:`query_past_by_orientation`), else None."""
    if pairs.by_orientation and n_sensor is not None:
        R = T[ps.profile, :3, :3]
        n_world = np.einsum("pij,pj->pi", R, n_sensor)
        tan_w = None if fx.tangents is None else np.einsum("pij,pj->pi", R, fx.tangents)
        return query_past_by_orientation(
            X,
            ps.t_s,
            n_world,
            fx.tgt_idx,
            fx.q_idx,
            fx.block_s,
            pairs.td_s,
            d_max,
            fx.cos_normal,
            workers,
            tan_w,
            fx.sin_tangent,
            pairs.tangent_all_targets,
        )
    forest = TimeForest(X[fx.tgt_idx], ps.t_s[fx.tgt_idx], fx.block_s)
    d, j = forest.query_past(X[fx.q_idx], ps.t_s[fx.q_idx], pairs.td_s, d_max, workers)
    j = np.where(j >= 0, fx.tgt_idx[np.maximum(j, 0)], -1)
    return d, j, None


def _with_anchor_pairs(
    X: np.ndarray,
    ps: PointSet,
    fx: _SemiRigid,
    q_idx_all: np.ndarray,
    d: np.ndarray,
    j: np.ndarray,
    ok: np.ndarray,
    pairs: PairOptions,
    d_max: float,
    workers: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The candidate pairs (queries, distances in m, targets, found) with the anchors' extra pairs
    appended: the queries of the first (and with ``pairs.anchor_end`` the last) ``pairs.anchor_s``
    seconds with the nearest target on the other side, at least td beyond."""
    # the two ends are held by half the pairs of the middle (the first stretch has no past,
    # the last none of the later queries that would take its points as targets): their
    # queries also pair with the other side, everything at least td beyond anchor_s, so
    # that the map is tied to the first profiles, which fix the frame, and the last
    # profiles to the map
    a_s, td = pairs.anchor_s, pairs.td_s
    t_q, t_t, t_end = ps.t_s[fx.q_idx], ps.t_s[fx.tgt_idx], float(ps.t_s.max())
    sides = [(t_q < a_s, t_t >= a_s + td)]
    if pairs.anchor_end:
        sides.append((t_q > t_end - a_s, t_t <= t_end - a_s - td))
    for sel_q, sel_t in sides:
        extra_q, extra_t, de = _anchor_pairs(X, fx.q_idx[sel_q], fx.tgt_idx[sel_t], d_max, workers)
        q_idx_all = np.concatenate([q_idx_all, extra_q])
        d = np.concatenate([d, de])
        j = np.concatenate([j, extra_t])
        ok = np.concatenate([ok, np.ones(len(extra_q), dtype=bool)])
    return q_idx_all, d, j, ok


def _normals_agree(
    T: np.ndarray,
    ps: PointSet,
    n_sensor: np.ndarray,
    q_idx_all: np.ndarray,
    j: np.ndarray,
    agree: np.ndarray | None,
    cos_normal: float,
) -> np.ndarray:
    """Per candidate pair (queries q_idx_all, targets j), whether the two normals (P, 3, sensor
    frame, turned to the world by T (N, 4, 4)) differ by less than the angle of ``cos_normal``."""
    # the normals of a pair must agree (a point matched to another surface nearby is wrong)
    # (the orientation search already ranked the queries' own candidates: only the anchor's
    # extra pairs after them are checked here)
    start = 0 if agree is None else len(agree)
    qa, ja = q_idx_all[start:], np.maximum(j[start:], 0)
    nq_w = np.einsum("pij,pj->pi", T[ps.profile[qa], :3, :3], n_sensor[qa])
    nt_w = np.einsum("pij,pj->pi", T[ps.profile[ja], :3, :3], n_sensor[ja])
    agrees = np.abs(np.einsum("pi,pi->p", nq_w, nt_w)) >= cos_normal
    if agree is not None:
        agrees = np.concatenate([agree >= 1, agrees])
    return agrees


def _system(X: np.ndarray, s: _IterationState, fx: _SemiRigid, pairs: _Pairs, params: SlamParams) -> _System:
    """The iteration's linear system at the world points X (P, 3): the pairs' data terms (and
    the range offset's, with ``range_offset.estimate``), the smoothness prior, the damping."""
    T, N = s.T, len(s.T)
    qi, tj, pi, pj = pairs.qi, pairs.tj, pairs.pi, pairs.pj
    nq = None
    if params.pairs.metric == "plane":
        nq = np.einsum("pij,pj->pi", T[pj, :3, :3], s.n_sensor[tj])
    # the pairs' weight: 1 / pair_sigma^2, fixed. (Estimating sigma from the residuals, as LUM
    # does per edge, would turn a large misalignment into a large sigma and let the
    # smoothness term win exactly when the data have the most to say.)
    sigma = s.sig["pair"]
    w = 1.0 / sigma**2
    if fx.use_means:
        Xq, Xt = _means(X, T, qi, pi, s.cen_offset), _means(X, T, tj, pj, s.cen_offset)
    else:
        Xq, Xt = X[qi], X[tj]
    diag_d, rhs_d, off_ij, off_H = data_terms(Xq, Xt, pi, pj, w, N, params.pairs.metric, nq)
    offset = None
    if params.range_offset.estimate and s.offset_on is not False:
        # unit rays, sensor origin to point, of the pairs' two points
        pq = np.concatenate([qi, tj])
        Dr = X[pq] - sensor_origins(T, fx.ps0.profile[pq], fx.ps0.alpha[pq])
        Dr /= np.linalg.norm(Dr, axis=1)[:, None]
        offset = range_offset_terms(Xq, Xt, Dr[: len(qi)], Dr[len(qi) :], pi, pj, w, N, params.pairs.metric, nq)
    diag_s, sub, rhs_s, _ = smoothness_terms(T, fx.T_input, fx.stamps_rel, s.sig["vel_m"], s.sig["vel_rad"], fx.jumps)
    diag = diag_d + diag_s
    sub2 = None
    if fx.use_accel:
        diag_a, sub_a, sub2, rhs_a, _ = accel_terms(
            T, fx.T_input, fx.stamps_rel, s.sig["acc_m"], s.sig["acc_rad"], fx.jumps
        )
        diag, sub, rhs_s = diag + diag_a, sub + sub_a, rhs_s + rhs_a
    if params.solver.damping_m > 0:
        diag = diag + _damping(T, params.solver)
    parts = SystemParts(diag, sub, off_ij, off_H, rhs_d + rhs_s, sub2)
    return _System(parts, Xq, Xt, nq, sigma, int(len(off_ij)), offset)


def _decide_offset(
    system: _System, s: _IterationState, range_offset: RangeOffsetOptions, report: SlamReport
) -> _System:
    """At the first iteration: whether the range offset is estimated (sets ``s.offset_on`` and
    ``report.range_offset_lever``); the system without the offset's terms if not.

    The lever is the RMS over the pairs of g, the change of a pair's residual per metre of
    offset (``h = sum w g^2`` with the pairs' one weight w = 1 / sigma^2). A residual that the
    pairs carry systematically (mixed pixels at the same edges, normals of curved surfaces) moves
    the estimate by about its size over the lever.
    """
    _, h, _ = system.offset
    lever = float(np.sqrt(h * system.sigma**2 / max(len(system.Xq), 1)))
    report.range_offset_lever = lever
    s.offset_on = lever >= range_offset.min_lever
    if s.offset_on:
        return system
    msg = (
        f"the range offset is not estimated: its lever is {lever:.3f} m/m, below range_offset.min_lever="
        f"{range_offset.min_lever:g} (the surfaces are seen from too few directions: a systematic pair residual of "
        f"1 mm would move it by about {1.0 / max(lever, 1e-9):.0f} mm); the corrected cloud keeps the measured "
        f"ranges"
    )
    log.warning("ct-SLAM: %s", msg)
    report.warnings.append(msg)
    return replace(system, offset=None)


def _damping(T: np.ndarray, solver: SolverOptions) -> np.ndarray:
    """(N, 6, 6) Levenberg-Marquardt damping blocks at the poses T (N, 4, 4).

    The step is damped in the sensor's own terms (its displacement d + w x t and its rotation w,
    with ``solver.damping_m`` and ``solver.damping_rad``): directions the data barely see (e.g.
    the whole map moving against the first profile) cannot jump on a few wrong pairs; at
    convergence the step is zero and the damping has no effect on the solution.
    """
    N = len(T)
    J = np.zeros((N, 6, 6))
    J[:, :3, :3] = np.eye(3)
    J[:, :3, 3:] = -geo.skew(T[:, :3, 3])
    J[:, 3:, 3:] = np.eye(3)
    lam = np.concatenate([np.full(3, 1 / solver.damping_m**2), np.full(3, 1 / solver.damping_rad**2)])
    return np.einsum("nki,k,nkj->nij", J, lam, J)


def _solve(
    system: _System, probe_rng: np.random.Generator, nprobe: int, bias: float, fx: _SemiRigid, params: SlamParams
) -> _Step:
    """Solve the system for the pose steps (and the range offset's step), with ``nprobe``
    random probes (drawn from ``probe_rng``) for the variance components; over the knots if
    there are any, expanded to every profile."""
    knots, solver = fx.knots, params.solver
    if knots is not None:
        # the unknowns are the knots' steps; every profile's step is interpolated between them
        A_s, b_s, parts_s = knots.reduce(system.parts)
        coarse_s = max(2, int(round(solver.coarse_profiles / knots.per_knot))) if solver.coarse_profiles else 0
    else:
        (A_s, b_s), parts_s, coarse_s = assemble(system.parts), system.parts, solver.coarse_profiles
    probes = probe_rng.choice([-1.0, 1.0], size=(len(b_s), nprobe)) if nprobe else np.zeros((len(b_s), 0))
    if system.offset is not None:
        # one more unknown beta (the offset's step) coupled to all poses: its Schur complement,
        # with A x1 = b and A y = C solved with one preconditioner
        C_b, h_b, e_b = system.offset
        prior = 1.0 / params.range_offset.prior_m**2
        damp = 1.0 / solver.damping_m**2 if solver.damping_m > 0 else 0.0
        Cf = C_b[1:].ravel()
        Cf_s = Cf if knots is None else knots.project(Cf)
        rhs = np.column_stack([b_s, Cf_s, probes])
        tols = np.array([solver.cg_tol, solver.cg_tol] + [params.prior.probe_tol] * nprobe)
        xy, sinfo = solve_system(
            A_s, rhs, parts_s, solver.method, solver.cg_tol, solver.cg_maxiter, coarse_s, rhs_tol=tols
        )
        x1, y = xy[:, 0], xy[:, 1]
        Yp = xy[:, 2:]
        schur = h_b + prior + damp - Cf_s @ y
        if schur > 4.0 * prior:
            beta = float((-e_b - prior * bias - Cf_s @ x1) / schur)
            # a range offset beyond 3 prior sigmas (90 mm by default; the LMS141's largest
            # systematic error is 40 mm) is not a scanner bias but wrong pairs: held at the limit
            beta = float(np.clip(bias + beta, -fx.bias_lim, fx.bias_lim) - bias)
        else:
            beta = 0.0  # the data barely see the offset (less than 3x the prior's information)
        x = x1 - beta * y
        bias += beta
    else:
        beta = 0.0
        rhs = np.column_stack([b_s, probes])
        tols = np.array([solver.cg_tol] + [params.prior.probe_tol] * nprobe)
        xs, sinfo = solve_system(
            A_s, rhs, parts_s, solver.method, solver.cg_tol, solver.cg_maxiter, coarse_s, rhs_tol=tols
        )
        x, Yp = xs[:, 0], xs[:, 1:]
    if knots is not None:
        x, Yp, probes = knots.expand(x), knots.expand(Yp), knots.expand(probes)
    return _Step(x, Yp, probes, beta, bias, sinfo)


def _estimate_sigmas(
    system: _System, step: _Step, pairs: _Pairs, s: _IterationState, fx: _SemiRigid, prior: PriorOptions, nprobe: int
) -> dict:
    """Variance-component estimation (:mod:`slam.ctslam.vce`) from the solve at the trajectory
    ``s.T`` (before the step): the groups of ``prior.groups`` get their new sigmas in ``s.sig``
    (not below ``fx.floors``); returns the estimation's report."""
    from slam.ctslam.vce import PriorJacobians, estimate_components

    t_v = time.perf_counter()
    N = len(s.T)
    xN = np.zeros((N, 6))
    xN[1:] = step.x.reshape(N - 1, 6)
    Zp = np.zeros((N, 6, nprobe))
    Zp[1:] = step.probes.reshape(N - 1, 6, nprobe)
    Yn = np.zeros((N, 6, nprobe))
    Yn[1:] = step.Yp.reshape(N - 1, 6, nprobe)
    Xq, Xt, nq = system.Xq, system.Xt, system.nq
    u = 0.5 * (Xq + Xt)
    pJ = np.concatenate([nq, geo.cross(u, nq)], axis=1)
    e_pairs = np.einsum("pi,pi->p", nq, Xq - Xt)
    pri = PriorJacobians.at(s.T, fx.T_input, fx.stamps_rel, fx.jumps)
    est = estimate_components(pJ, e_pairs, pairs.pi, pairs.pj, xN, Zp, Yn, pri, s.sig, fx.use_accel)
    floors = fx.floors
    for g, ge in est.items():
        if g in prior.groups:
            s.sig[g] = np.maximum(ge.sigma_new, floors[g]) if g != "pair" else max(float(ge.sigma_new), floors[g])
    vce_info = {g: ge.as_dict() for g, ge in est.items()}
    vce_info["t_s"] = time.perf_counter() - t_v
    return vce_info


def _log_iteration(st: IterationStats) -> None:
    """Log one iteration's statistics."""
    log.info(
        "ct-SLAM iteration %d: %d pairs, mean change %.2e m %.2e rad, rms pair %.4f m, sigma %.4f m, "
        "pairs %.2f s, assembly %.2f s, solve %.2f s (%s)",
        st.iteration,
        st.pairs,
        st.mean_dt_m,
        st.mean_dr_rad,
        st.rms_pair_m,
        st.pair_sigma_m,
        st.t_pairs_s,
        st.t_assembly_s,
        st.t_solve_s,
        st.solver.get("iterations"),
    )


def _converged(st: IterationStats, beta: float, n_factors: int, solver: SolverOptions) -> bool:
    """Whether the iteration's mean pose change (and the range offset's step ``beta``, m) fell
    below the convergence thresholds after the coarse-to-fine schedule of ``n_factors`` steps."""
    return (
        st.mean_dt_m < solver.convergence_m
        and st.mean_dr_rad < solver.convergence_rad
        and abs(beta) < solver.convergence_m
        and st.iteration >= n_factors - 1
    )


def _correct(survey: Survey, params: SlamParams, progress: Progress | None = None) -> SlamResult:
    """Continuous-time SLAM of a survey (see the module doc).

    Parameters
    ----------
    survey : the input; its first profile's pose fixes the frame of the result.
    params : :class:`SlamParams`.
    progress : optional callback ``progress(done, total, stage)`` after every iteration, stage
        "metascans" (LUM iterations, total = the cap) or "semi-rigid" (total = ``iterations``).

    Returns
    -------
    SlamResult with the corrected survey (same profiles, new trajectory) and the report.
    """
    t_start = time.perf_counter()
    _check_input(survey, params)
    N = len(survey)
    stamps_rel = survey.profiles.stamps_s - survey.profiles.stamps_s[0]
    report = SlamReport(params=params.model_dump(mode="json"), n_profiles=N, n_points=0, n_queries=0, n_metascans=0)

    t0 = time.perf_counter()
    T_in = survey.trajectory.T_world_sensor
    pts, c = _select_points(survey, T_in, stamps_rel, params.points, params.pairs, report)
    T = np.einsum("ij,njk->nik", _translate(-c), T_in)
    T_input = T.copy()
    report.wall_s["reduce"] = time.perf_counter() - t0
    pts, n_sensor, cen_offset = _planar_points(pts, T_in, params, report)
    report.n_points, report.n_targets, report.n_queries = pts.n_reduced, len(pts.tgt_idx), len(pts.q_idx)
    jumps = _find_jumps(T_input, params.prior, report)

    t0 = time.perf_counter()
    T = _checked_metascans(T, pts, n_sensor, stamps_rel, jumps, params, report, progress)
    report.wall_s["metascans"] = time.perf_counter() - t0

    if report.metascan_check.get("skipped"):
        # the survey is within a tenth of d_max of itself at the metascans' scale: no coarse stage
        params = params.with_overrides({"pairs.d_max_factors": (params.pairs.d_max_factors[-1],)})
    report.d_max_factors = list(params.pairs.d_max_factors)
    t_semi = time.perf_counter()
    fx = _semi_rigid_setup(pts, n_sensor, T_input, stamps_rel, jumps, params)
    s = _IterationState(
        T,
        0.0,
        _initial_sigmas(params.pairs, params.prior),
        n_sensor,
        cen_offset,
        np.zeros(N),
        np.random.default_rng(params.seed + 7),
        T_input,  # the first normals come from the input (its re-centring tilts nothing)
    )
    _semi_rigid(s, fx, params, report, progress)
    report.wall_s["semi_rigid"] = time.perf_counter() - t_semi

    _report_unconstrained(s.pairs_per_profile, stamps_rel, params, report)
    T_out = _output_trajectory(s.T, c, T_in)
    bias = _kept_range_offset(s.bias, fx.bias_lim, params.range_offset, report)
    out = _output_survey(survey, T_out, bias)
    report.wall_s["total"] = time.perf_counter() - t_start
    return SlamResult(out, report)
