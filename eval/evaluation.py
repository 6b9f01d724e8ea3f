"""One evaluation of a corrected survey: the library behind ``ctbench evaluate`` (and ``run``).

:func:`evaluate` works on in-memory objects and returns every result; :func:`evaluate_dirs`
reads the folders (surveys, a simulated dataset as truth), and writes ``metrics.json``,
``report.md``, the figures and optionally the rerun recording into one atomic output folder.

What is measured, with the primary reference being the truth when given, else the reference
survey:

- ``trajectory.*``, ``ape.*``, ``rpe.*``: the estimate's trajectory against the primary one;
- ``cloud.*``: C2C of the estimate's cloud to the primary cloud (truth points or the reference
  survey's cloud);
- ``truth.*`` (truth only): per-point error against the truth point of the same (profile, beam),
  over the beams the simulator did not flag as mixed pixels (``truth.point_error_all_*`` over
  every point; ``truth.mixed_pixel_share``, ``truth.dropout_share``), and the distance to the
  truth surface (the scene mesh, when it can be rebuilt);
- ``map.*``: mean map entropy / plane variance of the estimate (no reference needed);
- ``input.*``: the same for the input (distorted) survey when given, so that the report can put
  distorted and corrected side by side; ``reference.*``: against the reference survey when a
  truth is the primary one.

Speed: a survey is read as its trajectory, profile ids and stored cloud (:func:`read_survey_cloud`;
the cloud file holds the points the survey's poses give, so nothing is recomputed); the truth is
matched by a table of (profile, beam); the C2C kd-tree is built once and queried in its own
order; map quality and the surface distance run in a second thread beside the C2C.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from eval import metrics as M
from eval.evaluation_inputs import SurveyCloud, Truth, load_truth, read_survey_cloud
from slam.errors import InputError
from slam.types import PointCloud, Survey, Trajectory

log = logging.getLogger(__name__)

__all__ = [
    "EvaluateOptions",
    "Truth",
    "SurveyCloud",
    "read_survey_cloud",
    "Evaluation",
    "load_truth",
    "evaluate",
    "evaluate_dirs",
    "EvaluateDirsResult",
]

Progress = Callable[[str, float], None]

#: the rerun recording draws the arm at this rate (its joints come every 12 ms)
ARM_RATE_HZ = 25.0


class EvaluateOptions(BaseModel):
    """Knobs of an evaluation (defaults follow CloudCompare's C2C and evo's APE/RPE)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    c2c_local_model: Literal["none", "plane"] = Field("none", description="CloudCompare's local model")
    c2c_k: int = Field(6, ge=3, description="neighbours of the plane model (CloudCompare's kNN default)")
    c2c_max_distance_m: float | None = Field(None, gt=0, description="points farther are counted apart")
    c2c_exact_within_m: float = Field(
        2.0,
        gt=0,
        description="C2C distances up to this are exact; farther ones (a failed correction, metres "
        "off) are measured to within c2c_far_tolerance at a bounded cost when there are "
        "more than 200 000 of them",
    )
    c2c_far_tolerance: float | None = Field(
        0.05,
        gt=0,
        description="largest relative overestimate of a C2C distance beyond c2c_exact_within_m "
        "(None: exact everywhere, at a cost growing with the distance)",
    )
    histogram_bins: int = Field(64, ge=2)
    input_c2c_max_points: int | None = Field(
        500_000,
        ge=1,
        description="C2C of the input (distorted) cloud on a systematic subsample of at most this many "
        "points (None: all); its far-off points make exact queries slow",
    )
    ape_align: bool = Field(
        False, description="Umeyama SE(3) alignment before APE (off: the first pose fixes the frame)"
    )
    rpe_delta: float = Field(100.0, gt=0)
    rpe_delta_unit: Literal["profiles", "m"] = "profiles"
    rpe_all_pairs: bool = False
    interpolate: bool = Field(False, description="interpolate the reference trajectory at estimate stamps")
    truth_surface: bool = Field(True, description="distance to the scene mesh (truth only)")
    surface_max_points: int = Field(200_000, ge=1, description="subsample for the (exact, costly) surface distance")
    map_quality: bool = True
    mme_radius_m: float = Field(0.3, gt=0)
    mme_min_neighbors: int = Field(15, ge=3)
    mme_max_query_points: int = Field(10_000, ge=1)
    figures: bool = True
    figure_max_points: int = Field(4_000_000, ge=1000)
    rrd_max_points: int = Field(500_000, ge=1000)


@dataclass(frozen=True)
class Evaluation:
    """Everything one evaluation computed; ``metrics`` is the flat metrics.json content."""

    metrics: Mapping[str, Any]
    primary: str  # "truth" or "reference"
    trajectory: M.TrajectoryErrors
    c2c: M.C2CResult
    estimate_cloud: PointCloud
    input_trajectory: M.TrajectoryErrors | None
    input_cloud: PointCloud | None
    truth_points: M.TruthPointErrors | None
    truth_surface: M.SurfaceDistances | None
    quality: M.MapQuality | None
    wall_time_s: Mapping[str, float]
    notes: tuple[str, ...] = ()


def _traj_vs(
    estimate: SurveyCloud, ref_traj: Trajectory, ref_ids: np.ndarray | None, opts: EvaluateOptions
) -> tuple[M.TrajectoryErrors, dict]:
    """Trajectory errors, matching by stamp first and by profile id when the stamps differ."""
    kw: dict[str, Any] = {}
    try:
        e = M.trajectory_errors(estimate.trajectory, ref_traj, interpolate=opts.interpolate)
    except InputError:
        kw = {"estimate_ids": estimate.profile_id, "reference_ids": ref_ids}
        e = M.trajectory_errors(estimate.trajectory, ref_traj, **kw)
    return e, kw


def _trajectory_metrics(estimate: SurveyCloud, ref_traj: Trajectory, ref_ids, opts: EvaluateOptions, prefix: str = ""):
    e, kw = _traj_vs(estimate, ref_traj, ref_ids, opts)
    if kw:  # APE/RPE on the id-matched reference poses
        idx, T_ref, _ = M.match_poses(estimate.trajectory, ref_traj, **kw)
        ref_traj = Trajectory(estimate.trajectory.stamps_s, T_ref)
    a = M.ape(estimate.trajectory, ref_traj, align=opts.ape_align, interpolate=opts.interpolate)
    out = M.metrics_to_dict(trajectory=e, ape_result=a, prefix=prefix)
    if len(estimate) > (opts.rpe_delta if opts.rpe_delta_unit == "profiles" else 1):
        try:
            r = M.rpe(
                estimate.trajectory,
                ref_traj,
                delta=opts.rpe_delta,
                delta_unit=opts.rpe_delta_unit,
                all_pairs=opts.rpe_all_pairs,
                interpolate=opts.interpolate,
            )
            if len(r.pairs):
                out.update(M.metrics_to_dict(rpe_result=r, prefix=prefix))
        except InputError as ex:
            log.info("RPE skipped: %s", ex)
    return e, out


def _tree_order(tree, truth_rows: np.ndarray) -> np.ndarray | None:
    """Query order of points matched to truth rows (-1: unmatched): the tree's own order of their
    truth points (neighbouring queries touch neighbouring leaves), unmatched points last; None
    when the matching is not one to one."""
    ok = truth_rows >= 0
    est_of = np.full(tree.n, -1, np.int64)
    est_of[truth_rows[ok]] = np.flatnonzero(ok)
    order = est_of[tree.indices]
    order = np.concatenate([order[order >= 0], np.flatnonzero(~ok)])
    return order if len(order) == len(truth_rows) else None


def _c2c_notes(c2c: M.C2CResult, what: str, n_points: int) -> list[str]:
    notes = []
    if c2c.step > 1:
        notes.append(f"{what} C2C on a systematic subsample: every {c2c.step}th of {n_points} points")
    if c2c.n_approximate:
        notes.append(
            f"{what} C2C: {c2c.n_approximate} of {len(c2c.distances_m)} points are farther than "
            f"{c2c.far_exact_m:g} m from the reference; their distances are measured on the reference "
            f"thinned to one point per voxel and are too large by at most {100 * c2c.far_tolerance:g} % "
            f"(the others are exact)"
        )
    return notes


def _side_jobs(pool, est_pc: PointCloud, in_pc: PointCloud | None, truth: Truth | None, opts: EvaluateOptions):
    """Map quality and the truth-surface distance, in the pool's thread (cKDTree and numpy
    release the GIL): futures of (result, wall time) keyed by name."""

    def timed(fn, *a, **kw):
        t0 = time.perf_counter()
        return fn(*a, **kw), round(time.perf_counter() - t0, 3)

    def quality():
        q = M.map_quality(
            est_pc.xyz_m,
            radius_m=opts.mme_radius_m,
            min_neighbors=opts.mme_min_neighbors,
            max_query_points=opts.mme_max_query_points,
        )
        qi = None
        if in_pc is not None and len(in_pc):
            qi = M.map_quality(
                in_pc.xyz_m,
                radius_m=opts.mme_radius_m,
                min_neighbors=opts.mme_min_neighbors,
                max_query_points=opts.mme_max_query_points,
                cloud_step=q.cloud_step,
            )
        return q, qi

    jobs = {}
    if opts.map_quality and len(est_pc):
        jobs["map"] = pool.submit(timed, quality)
    if truth is not None and opts.truth_surface and truth.scene is not None:
        mesh = getattr(truth.scene, "mesh", truth.scene)
        jobs["surface"] = pool.submit(
            timed, M.surface_distances, est_pc.xyz_m, mesh, max_points=opts.surface_max_points
        )
    return jobs


def _truth_metrics(est_pc: PointCloud, in_pc: PointCloud | None, truth: Truth, metrics: dict):
    """Per-point truth errors of the estimate (and the input) into ``metrics``; returns the
    estimate's :class:`TruthPointErrors` and the input's truth rows (or None)."""
    lookup = M.TruthLookup(truth.profile, truth.beam)
    tp = M.truth_point_errors(
        est_pc.xyz_m,
        est_pc.profile,
        est_pc.beam,
        truth.xyz_m,
        truth.profile,
        truth.beam,
        truth_flags=truth.mixed,
        lookup=lookup,
    )
    metrics.update(M.metrics_to_dict(truth_points=tp))
    metrics["truth.dropout_share"] = truth.dropout_share
    rows_in = None
    if in_pc is not None:
        tpi = M.truth_point_errors(
            in_pc.xyz_m,
            in_pc.profile,
            in_pc.beam,
            truth.xyz_m,
            truth.profile,
            truth.beam,
            truth_flags=truth.mixed,
            lookup=lookup,
        )
        metrics.update(M.metrics_to_dict(truth_points=tpi, prefix="input."))
        metrics["input.truth.dropout_share"] = truth.dropout_share
        rows_in = tpi.truth_index
    return tp, rows_in


def _c2c_metrics(est_pc, in_pc, ref_xyz, rows_est, rows_in, opts: EvaluateOptions, metrics: dict, notes: list, lap):
    """C2C of the estimate (and of a subsample of the input) to the primary cloud into
    ``metrics``, on one tree queried in its own order of the matching truth points (when the
    truth is the primary); returns the estimate's result and the keyword arguments used."""
    tree = M.build_reference_tree(ref_xyz)
    lap("c2c_tree")
    c2c_kw = dict(
        local_model=opts.c2c_local_model,
        k=opts.c2c_k,
        max_distance_m=opts.c2c_max_distance_m,
        bins=opts.histogram_bins,
        reference_tree=tree,
        far_exact_m=opts.c2c_exact_within_m,
        far_tolerance=opts.c2c_far_tolerance,
        near_m=min(0.05, opts.c2c_exact_within_m),
    )
    c2c = M.cloud_to_cloud(
        est_pc.xyz_m, ref_xyz, **c2c_kw, order=_tree_order(tree, rows_est) if rows_est is not None else None
    )
    metrics.update(M.metrics_to_dict(cloud=c2c))
    notes += _c2c_notes(c2c, "the estimate's", len(est_pc))
    if in_pc is not None and len(in_pc):
        step = max(1, -(-len(in_pc) // opts.input_c2c_max_points)) if opts.input_c2c_max_points else 1
        order = _tree_order(tree, rows_in[::step]) if rows_in is not None else None
        c2c_in = M.cloud_to_cloud(in_pc.xyz_m, ref_xyz, **c2c_kw, max_points=opts.input_c2c_max_points, order=order)
        metrics.update(M.metrics_to_dict(cloud=c2c_in, prefix="input."))
        notes += _c2c_notes(c2c_in, "input", len(in_pc))
    lap("c2c")
    return c2c, {**c2c_kw, "reference_tree": None}  # the tree (hundreds of MB) is not kept


def _side_results(side: dict, metrics: dict, notes: list, wall: dict):
    """Wait for the second thread's map quality and surface distance; into ``metrics``."""
    ts = q = None
    if "surface" in side:
        ts, wall["surface"] = side["surface"].result()
        metrics.update(M.metrics_to_dict(truth_surface=ts))
        if ts.subsampled:
            notes.append(
                f"truth surface distance on a deterministic subsample: one point in "
                f"{int(ts.index[1] - ts.index[0])} ({len(ts.index)} of {ts.n_total})"
            )
    if "map" in side:
        (q, qi), wall["map"] = side["map"].result()
        metrics.update(M.metrics_to_dict(quality=q))
        if qi is not None:
            metrics.update(M.metrics_to_dict(quality=qi, prefix="input."))
    return ts, q


def evaluate(
    estimate: Survey | SurveyCloud,
    *,
    reference: Survey | SurveyCloud | None = None,
    truth: Truth | None = None,
    input_survey: Survey | SurveyCloud | None = None,
    options: EvaluateOptions | None = None,
    progress: Progress | None = None,
) -> Evaluation:
    """Compute all metrics of ``estimate`` (see the module docstring). Needs reference or truth.

    Surveys are :class:`Survey` objects or :class:`SurveyCloud` (as :func:`read_survey_cloud`
    reads them). ``wall_time_s``: the stages of this thread; ``map`` and ``surface`` ran in a
    second thread meanwhile (``side_wait``: time spent waiting for it at the end).
    """
    opts = options or EvaluateOptions()
    if reference is None and truth is None:
        raise InputError("evaluate: give a reference survey (--reference) or a truth dataset (--truth), or both")
    report = progress or (lambda stage, frac: None)
    notes: list[str] = []
    lap = _Laps()
    est = SurveyCloud.of(estimate)
    inp = SurveyCloud.of(input_survey) if input_survey is not None else None
    ref = SurveyCloud.of(reference) if reference is not None else None
    est_pc, in_pc = est.cloud, (inp.cloud if inp is not None else None)
    primary, ref_traj, ref_ids, ref_xyz = _primary_reference(truth, ref)
    lap("clouds")

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="eval-side") as pool:
        side = _side_jobs(pool, est_pc, in_pc, truth, opts)
        report("trajectory", 0.0)
        traj_e, in_traj_e, metrics = _estimate_and_input_trajectories(est, inp, ref_traj, ref_ids, opts)
        lap("trajectory")

        tp, rows_est, rows_in = None, None, None
        if truth is not None:
            report("truth", 0.0)
            tp, rows_in = _truth_metrics(est_pc, in_pc, truth, metrics)
            rows_est = tp.truth_index
            lap("truth")

        report("c2c", 0.0)
        c2c, c2c_kw = _c2c_metrics(est_pc, in_pc, ref_xyz, rows_est, rows_in, opts, metrics, notes, lap)
        if truth is not None and ref is not None:  # also against the reference survey, as the paper did
            metrics.update(_reference_metrics(est, ref, opts, c2c_kw))
            lap("reference")

        report("map", 0.0)
        ts, q = _side_results(side, metrics, notes, lap.wall)
        lap("side_wait")
    metrics["evaluation.primary"] = primary
    metrics["evaluation.points"] = int(len(est_pc))
    metrics["evaluation.profiles"] = int(len(est))
    report("done", 1.0)
    return Evaluation(
        metrics=dict(sorted(metrics.items())),
        primary=primary,
        trajectory=traj_e,
        c2c=c2c,
        estimate_cloud=est_pc,
        input_trajectory=in_traj_e,
        input_cloud=in_pc,
        truth_points=tp,
        truth_surface=ts,
        quality=q,
        wall_time_s=lap.wall,
        notes=tuple(notes),
    )


class _Laps:
    """Wall times of consecutive stages: ``lap(name)`` records the time since the previous lap
    (or since construction) under ``name``, in seconds rounded to the millisecond."""

    def __init__(self):
        self.wall: dict[str, float] = {}
        self._t = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.wall[name] = round(now - self._t, 3)
        self._t = now


def _primary_reference(truth: Truth | None, ref: SurveyCloud | None):
    """The primary reference ("truth" when given, else "reference") and its trajectory, profile
    ids (None for the truth) and cloud (P, 3); raises when that cloud is empty."""
    primary = "truth" if truth is not None else "reference"
    if truth is not None:
        ref_traj, ref_ids, ref_xyz = truth.trajectory, None, truth.xyz_m
    else:
        assert ref is not None
        ref_traj, ref_ids, ref_xyz = ref.trajectory, ref.profile_id, ref.cloud.xyz_m
    if len(ref_xyz) == 0:
        raise InputError(f"evaluate: the {primary} cloud is empty")
    return primary, ref_traj, ref_ids, ref_xyz


def _estimate_and_input_trajectories(
    est: SurveyCloud, inp: SurveyCloud | None, ref_traj: Trajectory, ref_ids, opts: EvaluateOptions
) -> tuple[M.TrajectoryErrors, M.TrajectoryErrors | None, dict]:
    """Trajectory errors of the estimate and of the input (None without one) against the primary
    reference, and their metrics (the input's under ``input.``)."""
    traj_e, metrics = _trajectory_metrics(est, ref_traj, ref_ids, opts)
    in_traj_e = None
    if inp is not None:
        in_traj_e, m_in = _trajectory_metrics(inp, ref_traj, ref_ids, opts, prefix="input.")
        metrics.update(m_in)
    return traj_e, in_traj_e, metrics


def _reference_metrics(est: SurveyCloud, ref: SurveyCloud, opts: EvaluateOptions, c2c_kw: dict) -> dict:
    """Trajectory and C2C metrics of the estimate against the reference survey, under ``reference.``."""
    _, m_ref = _trajectory_metrics(est, ref.trajectory, ref.profile_id, opts, prefix="reference.")
    m_ref.update(
        M.metrics_to_dict(cloud=M.cloud_to_cloud(est.cloud.xyz_m, ref.cloud.xyz_m, **c2c_kw), prefix="reference.")
    )
    return m_ref


@dataclass(frozen=True)
class EvaluateDirsResult:
    out_dir: Path
    metrics_path: Path
    report_path: Path | None
    rrd_path: Path | None
    evaluation: Evaluation


def _place_rrd(rrd: Path, out: Path, tmp: Path, write: Callable[[Path], None]) -> Path:
    """Write the recording with ``write(path)`` where it can be moved into place atomically."""
    write_to, final = _resolve_rrd(rrd, out, tmp)
    try:
        write(write_to)
    except BaseException:  # a recording outside ``out`` is not cleaned up with the temp folder
        if write_to.name.startswith(".tmp-"):
            write_to.unlink(missing_ok=True)
        raise
    if write_to.name.startswith(".tmp-"):
        write_to.replace(rrd.resolve())
    return final


def _resolve_rrd(rrd: Path, out: Path, tmp: Path) -> tuple[Path, Path | None]:
    """Where to write the recording now, and where it ends up (inside out -> into the temp dir)."""
    rrd_abs, out_abs = rrd.resolve(), out.resolve()
    try:
        rel = rrd_abs.relative_to(out_abs)
        return tmp / rel, rrd
    except ValueError:
        return rrd_abs.parent / f".tmp-{rrd_abs.name}", rrd


def evaluate_dirs(
    estimate_dir: Path | str,
    out_dir: Path | str,
    *,
    reference_dir: Path | str | None = None,
    truth_dir: Path | str | None = None,
    input_dir: Path | str | None = None,
    rrd: Path | str | None = None,
    force: bool = False,
    options: EvaluateOptions | None = None,
    title: str | None = None,
    progress: Progress | None = None,
) -> EvaluateDirsResult:
    """Read the folders, evaluate, and write metrics.json, report.md, figures (and the .rrd).

    ``out_dir`` appears complete or not at all (:func:`slam.io.outdir.atomic_output_dir`);
    ``rrd`` may lie inside it (e.g. ``OUT/recording.rrd``) or elsewhere.
    """
    from slam.io.outdir import atomic_output_dir, check_output_dir, write_json

    opts = options or EvaluateOptions()
    if reference_dir is None and truth_dir is None:
        raise InputError("ctbench evaluate: give --reference DIR or --truth DATASET (or both)")
    out = Path(out_dir)
    check_output_dir(out, force)
    if rrd is not None and not force and Path(rrd).exists():
        raise InputError(f"--rrd {rrd} exists; pass --force to overwrite it")
    inputs = _read_inputs(estimate_dir, reference_dir, truth_dir, input_dir, opts, rrd is not None)
    rrd_final: Path | None = None
    with (
        atomic_output_dir(out, force) as tmp,
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="eval-views") as pool,
    ):
        # the reflectance figures need no metric: drawn (matplotlib, mostly under the GIL) while
        # the metrics are computed (kd-trees and numpy, mostly outside it)
        views = _submit_views(pool, tmp, inputs, opts) if opts.figures else None
        ev = evaluate(
            inputs.estimate,
            reference=inputs.reference,
            truth=inputs.truth,
            input_survey=inputs.input_survey,
            options=opts,
            progress=progress,
        )
        notes = list(inputs.notes) + list(ev.notes)
        wall = {"read": inputs.read_s, **ev.wall_time_s}
        meta = _report_meta(inputs, ev)
        report_path = None
        if views is not None:
            report_path = out / _write_report(tmp, views, inputs, ev, meta, notes, title, opts, wall).name
        if rrd is not None:
            t1 = time.perf_counter()
            rrd_final = _place_rrd(Path(rrd), out, tmp, lambda p: _write_rrd(p, inputs, ev, opts, notes))
            wall["rrd"] = round(time.perf_counter() - t1, 3)
        write_json(tmp / "metrics.json", _metrics_doc(ev, wall, opts, meta, notes))
    return EvaluateDirsResult(
        out_dir=out, metrics_path=out / "metrics.json", report_path=report_path, rrd_path=rrd_final, evaluation=ev
    )


@dataclass(frozen=True)
class _Inputs:
    """The folders of an evaluation as read: their paths as given (None: not given), the surveys,
    the truth, the notes of reading it, and the time the reading took (with the imports warmed
    meanwhile)."""

    paths: dict[str, str | None]
    estimate: SurveyCloud
    reference: SurveyCloud | None
    input_survey: SurveyCloud | None
    truth: Truth | None
    notes: list[str]
    read_s: float

    @property
    def primary_name(self) -> str:
        return "truth" if self.truth is not None else "reference survey"


def _read_inputs(estimate_dir, reference_dir, truth_dir, input_dir, opts: EvaluateOptions, rrd: bool) -> _Inputs:
    """Read the surveys and the truth (with its scene when the surface distance or the recording
    needs it) while the figures' and the recording's imports are warmed in another thread."""
    t0 = time.perf_counter()
    warm = threading.Thread(target=_warm_imports, args=(opts.figures, rrd), name="eval-imports", daemon=True)
    warm.start()  # while the folders are read and the metrics computed (mostly outside the GIL)
    # the folders read side by side: most of a read is copying columns out of the mapped files,
    # which numpy does outside the GIL (the demo's three: 2.7 -> 1.5 s with a warm page cache)
    with ThreadPoolExecutor(max_workers=4, thread_name_prefix="eval-read") as pool:
        jobs = [
            pool.submit(read_survey_cloud, d) if d is not None else None
            for d in (estimate_dir, reference_dir, input_dir)
        ]
        truth_job = (
            pool.submit(load_truth, truth_dir, with_scene=opts.truth_surface or rrd) if truth_dir is not None else None
        )
        # results in a fixed order: of several bad inputs the error names the estimate's first
        estimate, reference, input_survey = (j.result() if j is not None else None for j in jobs)
        truth, notes = truth_job.result() if truth_job is not None else (None, [])
    paths = {
        "estimate": str(estimate_dir),
        "reference": str(reference_dir) if reference_dir is not None else None,
        "truth": str(truth_dir) if truth_dir is not None else None,
        "input": str(input_dir) if input_dir is not None else None,
    }
    return _Inputs(paths, estimate, reference, input_survey, truth, notes, round(time.perf_counter() - t0, 3))


def _submit_views(pool, tmp: Path, inputs: _Inputs, opts: EvaluateOptions):
    """The future of the reflectance figures of the estimate and the input, drawn in ``pool``."""
    from eval import report as R

    input_survey = inputs.input_survey
    return pool.submit(
        R.draw_cloud_views,
        tmp,
        corrected=inputs.estimate,
        corrected_cloud=inputs.estimate.cloud,
        input_survey=input_survey,
        input_cloud=input_survey.cloud if input_survey else None,
        max_points=opts.figure_max_points,
    )


def _report_meta(inputs: _Inputs, ev: Evaluation) -> dict:
    """The inputs, the primary reference, the counts and the simulated program of the report."""
    meta = {
        **inputs.paths,
        "primary reference": inputs.primary_name,
        "profiles": len(inputs.estimate),
        "points": len(ev.estimate_cloud),
    }
    truth = inputs.truth
    if truth is not None and isinstance(truth.meta, dict):
        for k in ("program", "robot", "seed"):
            if k in truth.meta:
                meta[k] = truth.meta[k]
    return meta


def _write_report(
    tmp: Path,
    views,
    inputs: _Inputs,
    ev: Evaluation,
    meta: dict,
    notes: list[str],
    title: str | None,
    opts: EvaluateOptions,
    wall: dict,
) -> Path:
    """report.md and its figures into ``tmp``, once the figures of ``views`` are drawn: the
    report's path. The time spent waiting for the figures and writing goes into ``wall``."""
    from eval import report as R

    t1 = time.perf_counter()
    v = views.result()
    wall["figures_wait"] = round(time.perf_counter() - t1, 3)
    series = []
    if ev.input_trajectory is not None:
        series.append(("distorted (input)", ev.input_trajectory))
    series.append(("corrected", ev.trajectory))
    rep = R.write_report(
        tmp,
        ev.metrics,
        corrected=inputs.estimate,
        corrected_cloud=ev.estimate_cloud,
        input_survey=inputs.input_survey,
        input_cloud=ev.input_cloud,
        point_errors_m=ev.c2c.distances_m,
        error_label=f"C2C distance to the {inputs.primary_name} [m]",
        trajectory_series=series,
        title=title or "ctbench evaluation",
        meta=meta,
        notes=notes,
        max_points=opts.figure_max_points,
        views=v,
    )
    wall["figures"] = round(time.perf_counter() - t1, 3)
    return rep.markdown


def _metrics_doc(ev: Evaluation, wall: dict, opts: EvaluateOptions, meta: dict, notes: list[str]) -> dict:
    """The content of metrics.json: the metrics, then the wall times, options, inputs and notes."""
    doc = dict(ev.metrics)
    doc["wall_time_s"] = wall
    doc["evaluation.options"] = opts.model_dump(mode="json")
    doc["evaluation.inputs"] = {k: meta[k] for k in ("estimate", "reference", "truth", "input")}
    doc["evaluation.notes"] = notes
    return doc


def _warm_imports(figures: bool, rrd: bool) -> None:
    """Import what the figures and the recording need (a second or two of module code)."""
    try:
        if figures:
            from eval.report import _mpl

            _mpl()
        if rrd:
            import rerun  # noqa: F401
            from rosbags.rosbag1 import Reader  # noqa: F401
            from rosbags.typesys import Stores, get_typestore

            get_typestore(Stores.ROS1_NOETIC)
    except Exception:  # the real import, later, reports any problem
        log.debug("warm-up imports failed", exc_info=True)


def _bag_joints(bag: Path, robot: str, offset_s: float, rate_hz: float):
    """The arm and the joint samples of a bag's ``/rsi/joint_states`` that the recording draws
    (:func:`eval.viz.arm_samples` at ``rate_hz``): only those messages are decoded (their
    stamps are read from the raw header), the scans not at all."""
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore

    from eval.viz import arm_samples
    from robots import load_arm
    from slam.io.bag import JOINT_TYPE, match_joint_names, sec_nsec_to_stamps
    from slam.types import JointStream

    arm = load_arm(robot)
    store = get_typestore(Stores.ROS1_NOETIC)
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == "/rsi/joint_states" and c.msgtype == JOINT_TYPE]
        if not conns:
            return None, None
        raws = [raw for _, _, raw in r.messages(connections=conns)]
    if not raws:
        return None, None
    # ROS1 std_msgs/Header first: uint32 seq, uint32 sec, uint32 nsec (little-endian)
    sn = np.frombuffer(b"".join(bytes(raw[4:12]) for raw in raws), dtype="<u4").reshape(-1, 2)
    t_all = sec_nsec_to_stamps(sn[:, 0].astype(np.int64), sn[:, 1].astype(np.int64))
    order = np.argsort(t_all, kind="stable")
    keep = order[arm_samples(t_all[order] - offset_s, rate_hz)]
    msgs = [store.deserialize_ros1(raws[int(i)], JOINT_TYPE) for i in keep]
    cols = match_joint_names(list(msgs[0].name), tuple(arm.joint_names))
    if cols is None:
        raise InputError(f"{bag}: joint names {list(msgs[0].name)} do not match arm {robot}")
    q = np.stack([np.asarray(m.position, dtype=float)[cols] for m in msgs])
    return arm, JointStream(t_all[keep], q, tuple(arm.joint_names))


def _write_rrd(path: Path, inputs: _Inputs, ev: Evaluation, opts: EvaluateOptions, notes: list[str]) -> None:
    """The rerun recording of an evaluation: the truth's scene and arm, the estimate's scanner,
    every trajectory, the clouds and the estimate's C2C errors (a note when the arm is left out)."""
    from eval import viz

    estimate, truth = inputs.estimate, inputs.truth
    trajs: dict[str, Trajectory] = {}
    if truth is not None:
        trajs["truth"] = truth.trajectory
    if inputs.reference is not None:
        trajs["reference"] = inputs.reference.trajectory
    if inputs.input_survey is not None:
        trajs["distorted"] = inputs.input_survey.trajectory
    trajs["corrected"] = estimate.trajectory
    clouds = {"corrected": ev.estimate_cloud}
    if ev.input_cloud is not None:
        clouds["distorted"] = ev.input_cloud
    series = {"corrected": ev.trajectory}
    if ev.input_trajectory is not None:
        series["distorted"] = ev.input_trajectory
    arm, joints, offset = _truth_arm(truth, notes)
    viz.write_recording(
        path,
        scene=truth.scene if truth is not None else None,
        arm=arm,
        joints=joints,
        joint_time_offset_s=offset,
        scanner=estimate.survey if estimate.survey is not None else estimate,
        trajectories=trajs,
        clouds=clouds,
        error_clouds={"corrected": (ev.estimate_cloud, ev.c2c.distances_m)},
        error_series=series,
        max_points=opts.rrd_max_points,
        arm_rate_hz=ARM_RATE_HZ,
    )


def _truth_arm(truth: Truth | None, notes: list[str]):
    """The arm and the joint samples the recording draws, from the truth dataset's bag, and the
    arm's delay behind the laser (s). The arm is a bonus: without a readable bag there is none
    (and a note says why)."""
    arm = joints = None
    offset = 0.0
    if truth is not None and truth.path is not None and (truth.path / "recording.bag").is_file():
        try:
            robot = truth.meta.get("robot", "kr16") if isinstance(truth.meta, dict) else "kr16"
            tm = truth.meta.get("truth", {}) if isinstance(truth.meta, dict) else {}
            offset = float(
                tm.get("arm_behind_laser_s", tm.get("rsi_delay_s", 0.0) - tm.get("laser_clock_offset_s", 0.0))
            )
            arm, joints = _bag_joints(truth.path / "recording.bag", str(robot), offset, ARM_RATE_HZ)
        except Exception as e:
            notes.append(f"rerun: arm not shown ({e})")
            arm = joints = None
    return arm, joints, offset
