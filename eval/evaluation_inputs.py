"""The inputs of an evaluation: the simulated truth of a dataset folder and survey folders read
for evaluation (trajectory, profile ids and the stored cloud). Used by :mod:`eval.evaluation`,
which re-exports these names."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slam.errors import InputError
from slam.types import PointCloud, Survey, Trajectory

__all__ = ["Truth", "load_truth", "SurveyCloud", "read_survey_cloud"]


@dataclass(frozen=True)
class Truth:
    """The simulated truth of a dataset folder.

    trajectory : true sensor pose per ``/scan`` message (row = profile id).
    xyz_m, profile, beam : truth hit points (T, 3), (T,), (T,).
    mesh : the scene (a :class:`scenes.Scene`) or None when it could not be rebuilt.
    meta : dataset.json.
    mixed : (T,) bool, the beam's range was changed by a mixed pixel (``mixed`` property of
        points.ply); None for a dataset without it.
    """

    trajectory: Trajectory
    xyz_m: np.ndarray
    profile: np.ndarray
    beam: np.ndarray
    scene: Any | None
    meta: Mapping[str, Any]
    path: Path | None = None
    mixed: np.ndarray | None = None

    @property
    def dropout_share(self) -> float | None:
        """Share of the beams hitting the scene whose return the simulator dropped (dataset.json)."""
        c = self.meta.get("counts", {}) if isinstance(self.meta, Mapping) else {}
        hit, dropped = c.get("beams_hit"), c.get("beams_dropped")
        return float(dropped) / float(hit) if isinstance(hit, int) and isinstance(dropped, int) and hit else None


def load_truth(dataset_dir: Path | str, *, with_scene: bool = True) -> tuple[Truth, list[str]]:
    """Read ``truth/trajectory.tum``, ``truth/points.ply``, ``dataset.json`` (and the scene).

    Returns the truth and notes (e.g. why the scene is missing). Raises :class:`InputError`
    when a truth file is missing or malformed.
    """
    from slam.io.outdir import read_json
    from slam.io.ply import read_ply, read_truth_points
    from slam.io.tum import read_tum

    d = Path(dataset_dir)
    if not d.is_dir():
        raise InputError(
            f"--truth {d}: not a dataset folder (need truth/trajectory.tum, truth/points.ply, dataset.json)"
        )
    for rel in ("truth/trajectory.tum", "truth/points.ply", "dataset.json"):
        if not (d / rel).is_file():
            raise InputError(f"--truth {d}: {rel} is missing (is this a folder written by `ctbench simulate`?)")
    meta = read_json(d / "dataset.json")
    traj = read_tum(d / "truth" / "trajectory.tum")
    notes: list[str] = []
    cols = read_ply(d / "truth" / "points.ply")
    mixed = None
    if "mixed" in cols:
        xyz, prof, beam = _truth_columns(d / "truth" / "points.ply", cols)
        mixed = cols["mixed"].astype(bool)
    else:
        xyz, prof, beam = read_truth_points(d / "truth" / "points.ply")
        notes.append(
            "the truth points carry no mixed-pixel flags (a dataset of an older ctbench): the per-point "
            "truth error is over every point"
        )
    scene = None
    if with_scene:
        cfg = meta.get("config", {}) if isinstance(meta, dict) else {}
        spec = cfg.get("scene", meta.get("scene", "lab") if isinstance(meta, dict) else "lab")
        seed = int(cfg.get("seed", meta.get("seed", 0) if isinstance(meta, dict) else 0))
        try:
            from scenes import load_scene

            if spec not in ("lab", "laboratory") and not Path(spec).exists() and (d / str(spec)).exists():
                spec = str(d / str(spec))
            scene = load_scene(spec, seed=seed)
        except Exception as e:  # the truth surface is optional; say why it is missing
            notes.append(f"truth surface skipped: scene {spec!r} could not be rebuilt ({e})")
    return Truth(traj, xyz, prof, beam, scene, meta, d, mixed), notes


def _truth_columns(p: Path, cols: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x y z, profile, beam of truth points from read_ply's columns (as read_truth_points)."""
    for c in ("x", "y", "z", "profile", "beam"):
        if c not in cols:
            raise InputError(f"{p}: PLY file has no '{c}' property")
    xyz = np.column_stack([cols[c].astype(np.float64) for c in ("x", "y", "z")])
    out = []
    for c in ("profile", "beam"):
        a = cols[c]
        if a.dtype.kind == "f":
            if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
                raise InputError(f"{p}: property '{c}' holds non-integer values")
        out.append(a.astype(np.int32))
    return xyz, out[0], out[1]


@dataclass(frozen=True)
class SurveyCloud:
    """A survey as the evaluation uses it: trajectory, profile ids (N,) and the world cloud.

    ``survey`` is the full :class:`Survey` when there is one (given in memory, or read because
    the folder has no survey.json); the rerun recording draws the scanner's rays from the cloud
    otherwise.
    """

    trajectory: Trajectory
    profile_id: np.ndarray
    cloud: PointCloud
    per_beam_poses: bool = False
    survey: Survey | None = None

    def __len__(self) -> int:
        return len(self.trajectory)

    @classmethod
    def of(cls, s: Survey | SurveyCloud) -> SurveyCloud:
        if isinstance(s, SurveyCloud):
            return s
        return cls(s.trajectory, s.profiles.profile_id, s.points_world(), bool(s.per_beam_poses), s)


def read_survey_cloud(in_dir: Path | str) -> SurveyCloud:
    """Read a survey folder for evaluation: ``trajectory.tum``, ``cloud.ply`` and ``survey.json``.

    The cloud is the file's (what :meth:`Survey.points_world` gave when it was written), so the
    per-beam poses need not be inverted into ranges and evaluated again. A folder without
    survey.json (a TUM + PLY pair from another tool) is read with
    :func:`slam.io.survey_io.read_survey`, which decides the profile ids. Raises
    :class:`InputError` for missing or inconsistent files.
    """
    from slam.io import survey_io as sio
    from slam.io.outdir import read_json
    from slam.io.ply import read_cloud
    from slam.io.tum import read_tum

    d = Path(in_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder (expected {sio.TRAJECTORY} + {sio.CLOUD} [+ {sio.META}])")
    if not (d / sio.META).exists():
        s = sio.read_survey(d)
        return SurveyCloud(s.trajectory, s.profiles.profile_id, read_cloud(d / sio.CLOUD), bool(s.per_beam_poses), s)
    traj = read_tum(d / sio.TRAJECTORY, allow_empty=True)
    cloud = read_cloud(d / sio.CLOUD)
    meta = read_json(d / sio.META)
    checked = _check_survey_cloud(traj, cloud, meta)
    if checked is None:  # something does not fit: the full reader says what, in its own words
        sio.read_survey(d)
        raise InputError(f"{d}: {sio.CLOUD}, {sio.TRAJECTORY} and {sio.META} do not fit together")
    ids, per_beam = checked
    return SurveyCloud(traj, ids, cloud, per_beam, None)


def _check_survey_cloud(traj: Trajectory, cloud: PointCloud, meta) -> tuple[np.ndarray, bool] | None:
    """Profile ids (N,) and the per-beam flag of a survey folder, or None when its files do not
    fit together (what read_survey checks: format, counts, ids, every point's profile and beam
    known, no beam twice)."""
    from slam.io import survey_io as sio

    if not isinstance(meta, dict) or meta.get("format") != sio.FORMAT:
        return None
    ids, B, per_beam = sio.ids_of_runs(meta.get("profile_id_runs")), meta.get("n_beams"), meta.get("per_beam_poses")
    if ids is None:
        return None
    if not isinstance(B, int) or isinstance(B, bool) or B < 0 or not isinstance(per_beam, bool):
        return None
    N = len(traj)
    if meta.get("n_profiles") != N or len(ids) != N or (N > 1 and np.any(np.diff(ids) <= 0)):
        return None
    pr, bm = cloud.profile.astype(np.int64), cloud.beam.astype(np.int64)
    if not len(pr):
        return ids, per_beam
    if not N or bm.min() < 0 or bm.max() >= B:
        return None
    row = np.searchsorted(ids, pr)
    if np.any(row >= N) or not np.array_equal(ids[np.minimum(row, N - 1)], pr):
        return None
    flat = row * B + bm
    if len(flat) > 1 and not np.all(np.diff(flat) > 0) and np.bincount(flat, minlength=N * B).max() > 1:
        return None
    return ids, per_beam
