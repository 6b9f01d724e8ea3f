"""A Survey on disk: ``trajectory.tum`` + ``cloud.ply`` + ``survey.json``.

- ``trajectory.tum``: one line per profile, in profile order, at the profile stamps.
- ``cloud.ply``: :meth:`Survey.points_world` (x y z float64, intensity float32, profile beam
  int32, time float64), see :func:`slam.io.ply.write_cloud`.
- ``survey.json``: what is needed to rebuild the profiles: the beam angles (angle_min,
  increment, count; the full list only when they are not evenly spaced), beam_dt_s,
  per_beam_poses, the range limits, the profile count and the profile ids of the TUM lines (as
  runs ``[first_id, count]``, compact for the usual contiguous ids), plus ``extra``.

:func:`read_survey` inverts this: every point is taken back into the sensor frame with the pose
that built it (the profile pose, or with per-beam poses the C2 spline of the trajectory at the
point's time), its range is the distance to the sensor origin and its beam the ``beam`` column.
Without ``survey.json`` (a TUM + PLY pair from elsewhere) poses are per profile and the beams
follow the LMS141 layout.

Writing goes into an existing (or new) folder; commands wrap it in
:func:`slam.io.outdir.atomic_output_dir` so that a folder is complete or absent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slam import se3
from slam.errors import InputError
from slam.io.outdir import read_json, write_json
from slam.io.ply import read_cloud, write_cloud
from slam.io.tum import read_tum, write_tum
from slam.types import Profiles, Survey

FORMAT = "ctbench-survey"
VERSION = 1
TRAJECTORY = "trajectory.tum"
CLOUD = "cloud.ply"
META = "survey.json"

# LMS141 layout for third-party files without survey.json (DESIGN.md reference facts;
# slam may not import sim, so the constants are repeated here)
LMS141_N_BEAMS = 541
LMS141_ANGLE_MIN_RAD = -2.35619449019234492  # -135 deg
LMS141_ANGLE_INCREMENT_RAD = np.deg2rad(0.5)
LMS141_BEAM_DT_S = 1.0 / 36000.0
LMS141_RANGE_MIN_M = 0.5
LMS141_RANGE_MAX_M = 40.0


def _runs(ids: np.ndarray) -> list[list[int]]:
    """[[first, count], ...] of consecutive integer runs."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return []
    brk = np.nonzero(np.diff(ids) != 1)[0] + 1
    starts = np.concatenate([[0], brk])
    ends = np.concatenate([brk, [ids.size]])
    return [[int(ids[s]), int(e - s)] for s, e in zip(starts, ends)]


def ids_of_runs(runs: Any) -> np.ndarray | None:
    """The profile ids of survey.json's ``profile_id_runs`` ([[first, count], ...]), or None when
    it is not a list of integer pairs with counts >= 0."""
    if not isinstance(runs, list) or not all(
        isinstance(r, list)
        and len(r) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in r)
        and r[1] >= 0
        for r in runs
    ):
        return None
    if not runs:
        return np.zeros(0, np.int64)
    return np.concatenate([np.arange(a, a + n, dtype=np.int64) for a, n in runs])


def _from_runs(runs: Any, where: str) -> np.ndarray:
    ids = ids_of_runs(runs)
    if ids is None:
        raise InputError(f"{where}: 'profile_id_runs' must be a list of [first_id, count] integer pairs")
    return ids


def survey_meta(survey: Survey, extra: dict | None = None) -> dict:
    """The content of survey.json for ``survey``."""
    P = survey.profiles
    a = P.angles_rad
    inc = float((a[-1] - a[0]) / (len(a) - 1)) if len(a) > 1 else 0.0
    meta: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "n_profiles": len(P),
        "n_beams": P.n_beams,
        "angle_min_rad": float(a[0]) if len(a) else 0.0,
        "angle_increment_rad": inc,
        "beam_dt_s": P.beam_dt_s,
        "per_beam_poses": bool(survey.per_beam_poses),
        "range_min_m": P.range_min_m,
        "range_max_m": P.range_max_m,
        "profile_id_runs": _runs(P.profile_id),
        "extra": extra or {},
    }
    if len(a) and np.any(a != a[0] + inc * np.arange(len(a))):
        meta["angles_rad"] = [float(v) for v in a]  # exact angles when the formula does not reproduce them
    return meta


def write_survey(out_dir: Path | str, survey: Survey, extra: dict | None = None) -> None:
    """Write ``trajectory.tum``, ``cloud.ply`` and ``survey.json`` into ``out_dir``.

    Parameters
    ----------
    out_dir : folder (created if missing; existing files of these names are replaced).
    survey : the survey; the cloud is ``survey.points_world()``.
    extra : JSON-serialisable information stored under ``"extra"`` in survey.json.
    """
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    write_tum(d / TRAJECTORY, survey.trajectory)
    write_cloud(d / CLOUD, survey.points_world())
    write_json(d / META, survey_meta(survey, extra))


def _get(meta: dict, key: str, kind, where: str):
    if key not in meta:
        raise InputError(f"{where}: missing key {key!r}")
    v = meta[key]
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise InputError(f"{where}: {key!r} must be a finite number")
        return float(v)
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InputError(f"{where}: {key!r} must be a non-negative integer")
        return v
    if kind is bool:
        if not isinstance(v, bool):
            raise InputError(f"{where}: {key!r} must be true or false")
        return v
    return v


def read_survey(in_dir: Path | str) -> Survey:
    """Rebuild a :class:`Survey` from a folder written by :func:`write_survey` (or a TUM + PLY
    pair from another tool: ``trajectory.tum`` + ``cloud.ply`` with x y z profile beam time).

    Profile n is TUM line n; its id comes from survey.json (without it: the sorted unique ids
    of the cloud when there are as many as TUM lines, or the line index when all ids are below
    the line count). A profile without valid points is all NaN.

    Raises
    ------
    InputError when files are missing or malformed, when trajectory and cloud disagree (profile
    counts, ids not in the trajectory, beams beyond the beam count, a beam twice).
    """
    d = Path(in_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder (expected {TRAJECTORY} + {CLOUD} [+ {META}])")
    traj = read_tum(d / TRAJECTORY, allow_empty=True)
    cloud = read_cloud(d / CLOUD)
    N = len(traj)
    mp = d / META
    meta = read_json(mp) if mp.exists() else None
    lay = _layout_from_meta(meta, str(mp), d, N) if meta is not None else _layout_without_meta(cloud, d, N)
    row, beam = _cells(cloud, lay, d, N)
    ranges = np.full((N, lay.B), np.nan, dtype=np.float32)
    inten = np.zeros((N, lay.B), dtype=np.float32)
    ranges[row, beam] = _ranges(cloud, traj, lay, row).astype(np.float32)
    inten[row, beam] = cloud.intensity
    prof = Profiles(
        stamps_s=traj.stamps_s,
        ranges_m=ranges,
        intensities=inten,
        angles_rad=lay.angles,
        beam_dt_s=lay.dt,
        profile_id=lay.ids,
        range_min_m=lay.rmin,
        range_max_m=lay.rmax,
    )
    return Survey(profiles=prof, trajectory=traj, per_beam_poses=lay.per_beam)


@dataclass(frozen=True)
class _Layout:
    """What the profiles of a survey folder look like: beam count B, beam time dt (s), per-beam
    poses, range limits (m), beam angles (B,) rad, and the profile id of each TUM line (N,)."""

    B: int
    dt: float
    per_beam: bool
    rmin: float
    rmax: float
    angles: np.ndarray
    ids: np.ndarray


def _layout_from_meta(meta: Any, where: str, d: Path, N: int) -> _Layout:
    """The layout that survey.json states, checked against the trajectory's N poses."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(f'{where}: not a ctbench survey.json (no "format": "{FORMAT}")')
    n_prof = _get(meta, "n_profiles", int, where)
    B = _get(meta, "n_beams", int, where)
    a0 = _get(meta, "angle_min_rad", float, where)
    inc = _get(meta, "angle_increment_rad", float, where)
    dt = _get(meta, "beam_dt_s", float, where)
    per_beam = _get(meta, "per_beam_poses", bool, where)
    rmin = _get(meta, "range_min_m", float, where)
    rmax = _get(meta, "range_max_m", float, where)
    ids = _from_runs(meta.get("profile_id_runs"), where)
    if "angles_rad" in meta:
        try:
            angles = np.asarray(meta["angles_rad"], dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"{where}: 'angles_rad' must be a list of numbers") from None
        if angles.shape != (B,):
            raise InputError(f"{where}: 'angles_rad' has {angles.size} values, n_beams is {B}")
    else:
        angles = a0 + inc * np.arange(B)
    if n_prof != N:
        raise InputError(f"{d}: {TRAJECTORY} has {N} poses but {META} says {n_prof} profiles")
    if len(ids) != N:
        raise InputError(f"{where}: {len(ids)} profile ids for {N} trajectory poses")
    if N > 1 and np.any(np.diff(ids) <= 0):
        raise InputError(f"{where}: profile ids are not increasing")
    return _Layout(B, dt, per_beam, rmin, rmax, angles, ids)


def _layout_without_meta(cloud, d: Path, N: int) -> _Layout:
    """A TUM + PLY pair from another tool: the LMS141 layout, the profile ids from the cloud."""
    B, dt, per_beam = LMS141_N_BEAMS, LMS141_BEAM_DT_S, False
    rmin, rmax = LMS141_RANGE_MIN_M, LMS141_RANGE_MAX_M
    angles = LMS141_ANGLE_MIN_RAD + LMS141_ANGLE_INCREMENT_RAD * np.arange(B)
    pr = cloud.profile.astype(np.int64)
    if len(pr) > 1 and np.all(np.diff(pr) >= 0):
        uniq = pr[np.concatenate([[True], np.diff(pr) > 0])]
    else:
        uniq = np.unique(pr)
    if len(uniq) == N:
        ids = uniq
    elif len(uniq) == 0 or (uniq.min() >= 0 and uniq.max() < N):
        ids = np.arange(N, dtype=np.int64)
    else:
        raise InputError(
            f"{d}: {TRAJECTORY} has {N} poses but {CLOUD} has {len(uniq)} profile ids "
            f"(range {uniq.min()}..{uniq.max()}); cannot match them without {META}"
        )
    return _Layout(B, dt, per_beam, rmin, rmax, angles, ids)


def _cells(cloud, lay: _Layout, d: Path, N: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, beam) of every cloud point: its TUM line and beam, each cell at most once."""
    ids, B = lay.ids, lay.B
    P = len(cloud)
    row = np.searchsorted(ids, cloud.profile.astype(np.int64))
    ok = (row < N) & (ids[np.minimum(row, max(N - 1, 0))] == cloud.profile) if N else np.zeros(P, bool)
    if P and not ok.all():
        k = int(np.nonzero(~ok)[0][0])
        raise InputError(
            f"{d}: {CLOUD} point {k} has profile id {int(cloud.profile[k])}, which is not in {TRAJECTORY} "
            f"({N} profiles)"
        )
    beam = cloud.beam.astype(np.int64)
    if P and (beam.min() < 0 or beam.max() >= B):
        k = int(np.nonzero((beam < 0) | (beam >= B))[0][0])
        raise InputError(f"{d}: {CLOUD} point {k} has beam {int(beam[k])}, outside 0..{B - 1}")
    flat = row * B + beam
    # (np.unique is slow on millions of points; points come sorted, else count occupancy)
    if P > 1 and not np.all(np.diff(flat) > 0):
        cnt = np.bincount(flat, minlength=N * B)
        if cnt.max() > 1:
            f = int(np.argmax(cnt > 1))
            raise InputError(f"{d}: {CLOUD} holds profile {int(ids[f // B])} beam {f % B} more than once")
    return row, beam


def _ranges(cloud, traj, lay: _Layout, row: np.ndarray) -> np.ndarray:
    """(P,) range of every point: its distance to the sensor origin of the pose that built it
    (the origin alone: a distance needs no rotation)."""
    N, P, per_beam = len(traj), len(cloud), lay.per_beam
    r = np.empty(P)
    origins = traj.T_world_sensor[:, :3, 3]
    step = 1 << 18  # points per chunk: bounded memory for the temporaries
    # the same C2 spline that Survey.points_world used to build the points
    spline = se3.SplinePoseInterpolator(traj.stamps_s, traj.T_world_sensor) if per_beam and N > 1 else None
    for s in range(0, P, step):
        sl = slice(s, min(s + step, P))
        o = spline.positions(cloud.stamp_s[sl]) if spline is not None else origins[row[sl]]
        r[sl] = np.linalg.norm(cloud.xyz_m[sl] - o, axis=1)
    return r
