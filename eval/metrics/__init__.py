"""Metrics of a corrected survey: trajectory, cloud to cloud, truth, and reference-free map quality.

Every metric is a typed function over arrays or the core types that returns a frozen result
dataclass; :func:`metrics_to_dict` flattens results into the ``metrics.json`` keys (units in the
key names, degrees only there). Nothing here prints or plots.

Conventions: poses ``T_world_sensor`` (N, 4, 4); errors of an estimate against a reference are
``t_est - t_ref`` (world = robot base frame) and ``R_ref^T R_est`` (expressed in the reference
sensor frame). Angles are radians inside.

Modules: :mod:`eval.metrics.stats` (statistics, subsamples, spatial order),
:mod:`eval.metrics.trajectory` (per-pose errors, APE, RPE), :mod:`eval.metrics.cloud` (C2C),
:mod:`eval.metrics.truth` (per-point truth error, distance to the scene mesh),
:mod:`eval.metrics.quality` (map entropy, plane variance), :mod:`eval.metrics.flatten`
(``metrics.json`` keys). Every public name is importable from here.
"""

from eval.metrics.cloud import C2CResult, build_reference_tree, cloud_to_cloud
from eval.metrics.flatten import metrics_to_dict
from eval.metrics.quality import MapQuality, map_quality
from eval.metrics.stats import Histogram, Stats, spatial_order, subsample_indices
from eval.metrics.trajectory import (
    ApeResult,
    RpeResult,
    TrajectoryErrors,
    ape,
    match_poses,
    rpe,
    trajectory_errors,
    umeyama_alignment,
)
from eval.metrics.truth import SurfaceDistances, TruthLookup, TruthPointErrors, surface_distances, truth_point_errors

__all__ = [
    "Stats",
    "Histogram",
    "TrajectoryErrors",
    "ApeResult",
    "RpeResult",
    "C2CResult",
    "TruthPointErrors",
    "TruthLookup",
    "SurfaceDistances",
    "MapQuality",
    "match_poses",
    "trajectory_errors",
    "umeyama_alignment",
    "ape",
    "rpe",
    "cloud_to_cloud",
    "build_reference_tree",
    "truth_point_errors",
    "surface_distances",
    "map_quality",
    "subsample_indices",
    "spatial_order",
    "metrics_to_dict",
]
