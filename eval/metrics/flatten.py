"""Flattening metric results into the ``metrics.json`` keys."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from eval.metrics.cloud import C2CResult
from eval.metrics.quality import MapQuality
from eval.metrics.stats import Stats
from eval.metrics.trajectory import ApeResult, RpeResult, TrajectoryErrors
from eval.metrics.truth import SurfaceDistances, TruthPointErrors

_DEG = 180.0 / math.pi


def _put_stats(out: dict, prefix: str, st: Stats, unit: str, factor: float = 1.0, count: str = "n") -> None:
    for name in ("max", "mean", "median", "rmse", "p95", "p99", "std", "min"):
        out[f"{prefix}_{name}_{unit}"] = getattr(st, name) * factor
    out[f"{prefix}_{count}"] = st.n


def metrics_to_dict(
    *,
    trajectory: TrajectoryErrors | None = None,
    ape_result: ApeResult | None = None,
    rpe_result: RpeResult | None = None,
    cloud: C2CResult | None = None,
    truth_points: TruthPointErrors | None = None,
    truth_surface: SurfaceDistances | None = None,
    quality: MapQuality | None = None,
    prefix: str = "",
) -> dict[str, float | int | str | None]:
    """Flatten results into ``{"section.name_stat_unit": value}`` (degrees for angles).

    Sections: ``trajectory.`` (position_error, orientation_error, viewing_angle, per-axis
    x/y/z/roll/pitch/yaw_error), ``ape.``, ``rpe.``, ``cloud.`` (c2c_*), ``truth.``
    (point_error_* over the points the simulator did not flag as mixed pixels, point_error_all_*
    over all, mixed_pixel_*, surface_distance_*), ``map.`` (entropy, plane variance). ``prefix`` is put
    before every key (e.g. "input." for the distorted survey).
    """
    out: dict[str, Any] = {}
    if trajectory is not None:
        _put_trajectory(out, trajectory)
    if ape_result is not None:
        _put_stats(out, "ape.translation", ape_result.translation, "m")
        _put_stats(out, "ape.rotation", ape_result.rotation, "deg", _DEG)
        out["ape.aligned"] = bool(ape_result.aligned)
    if rpe_result is not None:
        _put_stats(out, "rpe.translation", rpe_result.translation, "m")
        _put_stats(out, "rpe.rotation", rpe_result.rotation, "deg", _DEG)
        out["rpe.delta"] = rpe_result.delta
        out["rpe.delta_unit"] = rpe_result.delta_unit
        out["rpe.all_pairs"] = bool(rpe_result.all_pairs)
    if cloud is not None:
        _put_cloud(out, cloud)
    if truth_points is not None:
        _put_truth_points(out, truth_points)
    if truth_surface is not None:
        _put_stats(out, "truth.surface_distance", truth_surface.stats, "m", count="points")
        out["truth.surface_distance_subsampled"] = bool(truth_surface.subsampled)
    if quality is not None:
        _put_quality(out, quality)
    return _json_values(out, prefix)


def _put_trajectory(out: dict, t: TrajectoryErrors) -> None:
    """The ``trajectory.`` keys: position, orientation, viewing angle and per-axis errors."""
    _put_stats(out, "trajectory.position_error", t.position, "m")
    _put_stats(out, "trajectory.orientation_error", t.orientation, "deg", _DEG)
    _put_stats(out, "trajectory.viewing_angle", t.viewing, "deg", _DEG)
    for key, st in t.axes.items():
        name, unit = key.rsplit("_", 1)
        if unit == "rad":
            _put_stats(out, f"trajectory.{name}_error", st, "deg", _DEG)
        else:
            _put_stats(out, f"trajectory.{name}_error", st, unit)
    out["trajectory.matched_by"] = t.matched_by
    out["trajectory.profiles"] = int(len(t.stamps_s))


def _put_cloud(out: dict, cloud: C2CResult) -> None:
    """The ``cloud.c2c_`` keys: the distance statistics and how they were computed."""
    _put_stats(out, "cloud.c2c", cloud.stats, "m", count="points")
    out["cloud.c2c_beyond_max_points"] = cloud.n_beyond
    out["cloud.c2c_max_distance_m"] = cloud.max_distance_m
    out["cloud.c2c_local_model"] = cloud.local_model
    out["cloud.c2c_subsample_step"] = cloud.step
    out["cloud.c2c_far_points"] = cloud.n_far
    out["cloud.c2c_approximate_points"] = cloud.n_approximate
    # the approximation, when there is one: those points' distances are too large by at most
    # this fraction of themselves (they are farther than far_exact_m; the others are exact)
    out["cloud.c2c_approximate_tolerance"] = cloud.far_tolerance if cloud.n_approximate else None
    out["cloud.c2c_exact_within_m"] = cloud.far_exact_m


def _put_truth_points(out: dict, tp: TruthPointErrors) -> None:
    """The ``truth.point_error`` and ``truth.mixed_pixel`` keys."""
    _put_stats(out, "truth.point_error", tp.stats, "m", count="points")
    _put_stats(
        out, "truth.point_error_all", tp.stats_all if tp.stats_all is not None else tp.stats, "m", count="points"
    )
    out["truth.point_error_unmatched_points"] = tp.n_unmatched
    matched = len(tp.errors_m) - tp.n_unmatched
    out["truth.point_error_excludes"] = "mixed pixels" if tp.flagged is not None else "nothing (no flags in the truth)"
    out["truth.mixed_pixel_points"] = tp.n_flagged if tp.flagged is not None else None
    out["truth.mixed_pixel_share"] = (tp.n_flagged / matched if matched else None) if tp.flagged is not None else None


def _put_quality(out: dict, quality: MapQuality) -> None:
    """The ``map.`` keys: map entropy, plane variance and the evaluation's settings."""
    out["map.mean_map_entropy"] = quality.mean_map_entropy
    out["map.mean_plane_variance_m2"] = quality.mean_plane_variance_m2
    out["map.radius_m"] = quality.radius_m
    out["map.min_neighbors"] = quality.min_neighbors
    out["map.points_evaluated"] = quality.n_evaluated
    out["map.points_solitary"] = quality.n_solitary
    out["map.query_step"] = quality.query_step
    out["map.cloud_step"] = quality.cloud_step


def _json_values(out: dict, prefix: str) -> dict[str, Any]:
    """``out`` with ``prefix`` before every key, numpy scalars as Python numbers and non-finite
    floats as None."""
    clean: dict[str, Any] = {}
    for k, v in out.items():
        if isinstance(v, (float, np.floating)) and not math.isfinite(float(v)):
            v = None  # JSON has no NaN; null says "not defined" (e.g. no points)
        elif isinstance(v, np.floating):
            v = float(v)
        elif isinstance(v, np.integer):
            v = int(v)
        clean[prefix + k] = v
    return clean
