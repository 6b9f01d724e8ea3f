"""Rerun recordings (``.rrd``) of a run, written without a viewer (rerun-sdk 0.41).

Everything is on the timeline ``time`` (seconds since the first profile, a duration) except the
static parts. Entity paths (see :data:`ENTITY_PATHS` for the fixed ones):

- ``world`` — view coordinates (right-handed, z up; the robot base frame)
- ``world/scene`` — the scene mesh, grey by reflectance
- ``world/arm/skeleton`` — the arm as a polyline through its link frames, over time;
  ``world/arm/links/<link>`` — each link frame (Transform3D + axes), over time
- ``world/scanner`` — the scanner pose over time; ``world/scanner/rays`` — its current profile
  as rays (sensor frame)
- ``world/trajectory/<name>`` — trajectories (truth, distorted, corrected, ...), static
- ``world/cloud/<name>`` — clouds coloured by reflectance; ``world/error/<name>`` — by error
- ``errors/position_m/<name>``, ``errors/orientation_deg/<name>``, ``errors/viewing_deg/<name>``
  — error time series (rr.Scalars)

Big inputs are decimated: clouds to ``max_points`` (every k-th point), rays to every
``ray_profile_step``-th profile and ``ray_beam_step``-th beam, the arm to ``arm_rate_hz``.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval.metrics import TrajectoryErrors, subsample_indices
from slam import se3
from slam.errors import InputError
from slam.types import JointStream, PointCloud, Survey, Trajectory

log = logging.getLogger(__name__)

__all__ = [
    "ENTITY_PATHS",
    "TIMELINE",
    "RecordingInfo",
    "SpawnResult",
    "write_recording",
    "arm_samples",
    "spawn_viewer",
    "find_viewer",
]

TIMELINE = "time"
ENTITY_PATHS = {
    "world": "world",
    "scene": "world/scene",
    "arm": "world/arm",
    "arm_skeleton": "world/arm/skeleton",
    "arm_links": "world/arm/links",
    "scanner": "world/scanner",
    "rays": "world/scanner/rays",
    "trajectory": "world/trajectory",
    "cloud": "world/cloud",
    "error": "world/error",
    "series": "errors",
}

_TRAJ_COLOURS = {
    "truth": (40, 200, 80),
    "reference": (40, 200, 80),
    "distorted": (230, 60, 50),
    "input": (230, 60, 50),
    "corrected": (50, 120, 240),
}


@dataclass(frozen=True)
class RecordingInfo:
    """What :func:`write_recording` logged: the file, its entity paths, the time span."""

    path: Path
    entity_paths: tuple[str, ...]
    t0_s: float
    duration_s: float


@dataclass(frozen=True)
class SpawnResult:
    spawned: bool
    message: str


def _rr():
    import rerun as rr

    return rr


def _grey(values: np.ndarray, hi: float | None = None) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    top = hi if hi is not None else (float(np.percentile(v, 99)) if v.size else 1.0)
    g = np.clip(v / (top if top > 0 else 1.0), 0.0, 1.0)
    g8 = (40 + 215 * g).astype(np.uint8)  # never fully black: visible on the dark background
    return np.stack([g8, g8, g8], axis=1)


def _heat(values: np.ndarray, vmax: float | None = None) -> np.ndarray:
    from matplotlib import colormaps

    v = np.asarray(values, dtype=float)
    finite = v[np.isfinite(v)]
    top = vmax if vmax is not None else (float(np.percentile(finite, 99)) if finite.size else 1.0)
    c = colormaps["turbo"](np.clip(np.nan_to_num(v, nan=0.0) / (top if top > 0 else 1.0), 0.0, 1.0))
    rgb = (c[:, :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(v)] = (128, 128, 128)
    return rgb


def _name(s: str) -> str:
    """An entity path part: letters, digits, _ and - only."""
    out = "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in str(s))
    return out or "_"


def arm_samples(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the joint samples (stamps t_s (M,), increasing) that :func:`write_recording`
    draws: about ``rate_hz`` of them per second, the first and the last included. A stream
    reduced to these samples gives the same ones again."""
    t = np.asarray(t_s, dtype=float)
    if not len(t):
        return np.zeros(0, np.int64)
    if not rate_hz > 0:
        return np.zeros(1, np.int64)
    grid = np.arange(t[0], t[-1], 1.0 / rate_hz)
    return np.unique(np.concatenate([np.searchsorted(t, grid), [len(t) - 1]])).astype(np.int64)


def _scanner_rays(scanner, profile_step: int, beam_step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps (R,) of every profile_step-th profile, ray ends (S, 3) in its sensor frame (every
    beam_step-th beam with a return) and the rays per profile (R,).

    From a :class:`Survey`'s ranges; from a survey given as trajectory + profile ids + cloud
    (:class:`eval.evaluation.SurveyCloud`) the ends are the cloud points in the frame of their
    profile's pose, so that each ray ends on its drawn point.
    """
    tr = scanner.trajectory
    rows = np.arange(0, len(tr), profile_step)
    if hasattr(scanner, "profiles"):
        P = scanner.profiles
        beams = np.arange(0, P.n_beams, beam_step)
        r = P.ranges_m[np.ix_(rows, beams)].astype(float)
        ok = np.isfinite(r)
        ca, sa = np.cos(P.angles_rad[beams]), np.sin(P.angles_rad[beams])
        ends = np.stack([r * ca[None, :], r * sa[None, :], np.zeros_like(r)], axis=2)[ok]
        return P.stamps_s[rows], ends, ok.sum(axis=1).astype(np.int64)
    pc = scanner.cloud
    row = np.searchsorted(scanner.profile_id, pc.profile.astype(np.int64))
    pick = np.flatnonzero((row % profile_step == 0) & (pc.beam % beam_step == 0))
    row = row[pick]
    T = tr.T_world_sensor[row]
    ends = np.einsum("pji,pj->pi", T[:, :3, :3], pc.xyz_m[pick] - T[:, :3, 3])  # R^T (x - t)
    order = np.argsort(row, kind="stable")
    counts = np.bincount(row // profile_step, minlength=len(rows)).astype(np.int64)
    return tr.stamps_s[rows], ends[order], counts


def write_recording(
    path: Path | str,
    *,
    scene: Any | None = None,
    arm: Any | None = None,
    joints: JointStream | None = None,
    joint_time_offset_s: float = 0.0,
    scanner: Survey | None = None,
    trajectories: Mapping[str, Trajectory] | None = None,
    clouds: Mapping[str, PointCloud] | None = None,
    error_clouds: Mapping[str, tuple[PointCloud, np.ndarray]] | None = None,
    error_series: Mapping[str, TrajectoryErrors] | None = None,
    t0_s: float | None = None,
    max_points: int | None = 500_000,
    ray_profile_step: int = 5,
    ray_beam_step: int = 4,
    arm_rate_hz: float = 25.0,
    error_vmax_m: float | None = None,
    application_id: str = "ctbench",
    recording_id: str | None = None,
) -> RecordingInfo:
    """Write a ``.rrd`` file with everything that is given (all inputs are optional).

    Parameters
    ----------
    scene : a :class:`scenes.Scene` (``mesh`` + per-face ``reflectance``) or a trimesh.Trimesh.
    arm, joints : an arm with ``fk_links(q (M, J)) -> (M, L, 4, 4)`` and ``link_names`` (the
        robots contract) and the joint stream to animate; ``joint_time_offset_s`` is subtracted
        from the joint stamps (e.g. the RSI delay) to put them on the laser clock.
    scanner : the survey whose poses move ``world/scanner`` and whose profiles are drawn as rays
        (a :class:`Survey`, or trajectory + profile ids + cloud as :class:`eval.evaluation.SurveyCloud`).
    trajectories : name -> trajectory drawn as a static line (e.g. truth, distorted, corrected).
    clouds : name -> cloud coloured by reflectance; error_clouds : name -> (cloud, error (P,) m).
    error_series : name -> trajectory errors plotted over time.
    t0_s : timeline origin (absolute seconds); default the first scanner / trajectory stamp.
    recording_id : fixed id (default derived from the file name), so reruns are comparable.
    """
    rr = _rr()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    trajectories = dict(trajectories or {})
    clouds = dict(clouds or {})
    error_clouds = dict(error_clouds or {})
    error_series = dict(error_series or {})
    if t0_s is None:
        t0_s = _timeline_origin(scanner, trajectories, error_series, joints, joint_time_offset_s)
    rec = rr.RecordingStream(application_id, recording_id=recording_id or f"ctbench-{out.stem}")
    rec.save(out)
    w = _Writer(rec, t0_s)
    w.static(ENTITY_PATHS["world"], rr.ViewCoordinates.RIGHT_HAND_Z_UP)
    if scene is not None:
        _log_scene(w, scene)
    if arm is not None and joints is not None and len(joints):
        _log_arm(w, arm, joints, joint_time_offset_s, arm_rate_hz)
    if scanner is not None and len(scanner):
        _log_scanner(w, scanner, ray_profile_step, ray_beam_step)
    _log_trajectories(w, trajectories)
    _log_clouds(w, clouds, max_points)
    _log_error_clouds(w, error_clouds, max_points, error_vmax_m)
    _log_error_series(w, error_series)
    rec.flush()
    rec.disconnect()
    uniq = tuple(dict.fromkeys(w.paths))
    log.info("wrote %s: %d entities over %.1f s", out, len(uniq), w.t_end)
    return RecordingInfo(path=out, entity_paths=uniq, t0_s=float(t0_s), duration_s=w.t_end)


def _timeline_origin(
    scanner,
    trajectories: Mapping[str, Trajectory],
    error_series: Mapping[str, TrajectoryErrors],
    joints,
    offset_s: float,
) -> float:
    """The first scanner, trajectory or error-series stamp; without any, the first joint stamp on
    the laser clock; else 0."""
    starts = [float(scanner.trajectory.stamps_s[0])] if scanner is not None and len(scanner) else []
    starts += [float(t.stamps_s[0]) for t in trajectories.values() if len(t)]
    starts += [float(e.stamps_s[0]) for e in error_series.values() if len(e.stamps_s)]
    if joints is not None and len(joints) and not starts:
        starts.append(float(joints.stamps_s[0]) - offset_s)
    return min(starts) if starts else 0.0


class _Writer:
    """A recording stream being written: its timeline origin, the entity paths logged (in order)
    and the end of the timeline so far (seconds after the origin)."""

    def __init__(self, rec, t0_s: float):
        self.rec = rec
        self.t0_s = t0_s
        self.paths: list[str] = []
        self.t_end = 0.0

    def static(self, entity: str, archetype) -> None:
        self.rec.log(entity, archetype, static=True)
        self.paths.append(entity)

    def columns(self, entity: str, times_s: np.ndarray, cols) -> None:
        """Rows of ``cols`` at absolute times ``times_s`` on the timeline."""
        rr = _rr()
        rel = np.asarray(times_s, dtype=float) - self.t0_s
        self.rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=rel)], columns=cols)
        self.paths.append(entity)
        if rel.size:
            self.t_end = max(self.t_end, float(rel.max()))


def _log_scene(w: _Writer, scene) -> None:
    """The scene mesh, each face grey by its reflectance (mid-grey without one)."""
    rr = _rr()
    mesh = getattr(scene, "mesh", scene)
    refl = getattr(scene, "reflectance", None)
    F = np.asarray(mesh.faces, dtype=np.int64)
    V = np.asarray(mesh.vertices, dtype=np.float32)
    # one vertex per corner so that every face keeps its own reflectance
    tri_v = V[F].reshape(-1, 3)
    face_grey = _grey(np.full(len(F), 0.5) if refl is None else np.asarray(refl), hi=1.0)
    w.static(
        ENTITY_PATHS["scene"],
        rr.Mesh3D(
            vertex_positions=tri_v,
            triangle_indices=np.arange(len(tri_v), dtype=np.uint32).reshape(-1, 3),
            vertex_colors=np.repeat(face_grey, 3, axis=0),
        ),
    )


def _log_arm(w: _Writer, arm, joints: JointStream, offset_s: float, rate_hz: float) -> None:
    """The arm's skeleton and link frames at the joint samples of :func:`arm_samples`."""
    rr = _rr()
    t = joints.stamps_s - offset_s
    sel = arm_samples(t, rate_hz)
    T_links = np.asarray(arm.fk_links(joints.q_rad[sel]))  # (M, L, 4, 4) in the base = world frame
    names = list(arm.link_names)
    if T_links.ndim != 4 or T_links.shape[1] != len(names):
        raise InputError(f"write_recording: fk_links gave {T_links.shape} for {len(names)} link names")
    origins = T_links[:, :, :3, 3]
    w.columns(
        ENTITY_PATHS["arm_skeleton"],
        t[sel],
        rr.LineStrips3D.columns(strips=origins).partition(np.ones(len(sel), dtype=np.int64)),
    )
    for k, ln in enumerate(names):
        ent = f"{ENTITY_PATHS['arm_links']}/{_name(ln)}"
        q = se3.quat_xyzw_from_R(T_links[:, k, :3, :3])
        w.columns(ent, t[sel], rr.Transform3D.columns(translation=origins[:, k], quaternion=q))
        w.static(ent, rr.TransformAxes3D(0.1))


def _log_scanner(w: _Writer, scanner, ray_profile_step: int, ray_beam_step: int) -> None:
    """The scanner pose over time and its current profile as rays (see :func:`_scanner_rays`)."""
    rr = _rr()
    tr = scanner.trajectory
    q = se3.quat_xyzw_from_R(tr.T_world_sensor[:, :3, :3])
    w.columns(ENTITY_PATHS["scanner"], tr.stamps_s, rr.Transform3D.columns(translation=tr.positions_m, quaternion=q))
    w.static(ENTITY_PATHS["scanner"], rr.TransformAxes3D(0.15))
    stamps, ends, counts = _scanner_rays(scanner, max(1, ray_profile_step), max(1, ray_beam_step))
    strips = np.stack([np.zeros_like(ends), ends], axis=1)
    w.columns(ENTITY_PATHS["rays"], stamps, rr.LineStrips3D.columns(strips=strips).partition(counts))


def _log_trajectories(w: _Writer, trajectories: Mapping[str, Trajectory]) -> None:
    rr = _rr()
    for name, traj in trajectories.items():
        col = _TRAJ_COLOURS.get(name, (200, 200, 200))
        w.static(
            f"{ENTITY_PATHS['trajectory']}/{_name(name)}",
            rr.LineStrips3D([traj.positions_m], colors=[col], radii=[0.003]),
        )


def _log_clouds(w: _Writer, clouds: Mapping[str, PointCloud], max_points: int | None) -> None:
    rr = _rr()
    for name, pc in clouds.items():
        sel = subsample_indices(len(pc), max_points)
        w.static(
            f"{ENTITY_PATHS['cloud']}/{_name(name)}",
            rr.Points3D(pc.xyz_m[sel], colors=_grey(pc.intensity[sel]), radii=[0.004]),
        )


def _log_error_clouds(
    w: _Writer,
    error_clouds: Mapping[str, tuple[PointCloud, np.ndarray]],
    max_points: int | None,
    vmax_m: float | None,
) -> None:
    rr = _rr()
    for name, (pc, err) in error_clouds.items():
        err = np.asarray(err, dtype=float)
        if err.shape != (len(pc),):
            raise InputError(f"write_recording: error cloud {name!r} has {len(pc)} points but {err.shape} errors")
        sel = subsample_indices(len(pc), max_points)
        w.static(
            f"{ENTITY_PATHS['error']}/{_name(name)}",
            rr.Points3D(pc.xyz_m[sel], colors=_heat(err[sel], vmax_m), radii=[0.004]),
        )


def _log_error_series(w: _Writer, error_series: Mapping[str, TrajectoryErrors]) -> None:
    rr = _rr()
    base = ENTITY_PATHS["series"]
    for name, e in error_series.items():
        n = _name(name)
        w.columns(f"{base}/position_m/{n}", e.stamps_s, rr.Scalars.columns(scalars=e.position_error_m))
        w.columns(
            f"{base}/orientation_deg/{n}", e.stamps_s, rr.Scalars.columns(scalars=np.degrees(e.orientation_error_rad))
        )
        w.columns(f"{base}/viewing_deg/{n}", e.stamps_s, rr.Scalars.columns(scalars=np.degrees(e.viewing_angle_rad)))


def find_viewer() -> str | None:
    """Path of the ``rerun`` viewer executable (PATH, then beside this Python), or None."""
    exe = shutil.which("rerun")
    if exe:
        return exe
    cand = Path(sys.executable).parent / "rerun"
    return str(cand) if cand.is_file() and os.access(cand, os.X_OK) else None


def spawn_viewer(rrd_path: Path | str) -> SpawnResult:
    """Open ``rrd_path`` in the rerun viewer when one is installed and a display exists.

    Never raises for a missing viewer: the result says what happened and how to open the file.
    """
    p = Path(rrd_path)
    exe = find_viewer()
    if exe is None:
        return SpawnResult(
            False, f"no rerun viewer found (install rerun-sdk or put `rerun` on PATH); open {p} later with `rerun {p}`"
        )
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return SpawnResult(
            False, f"no display (DISPLAY / WAYLAND_DISPLAY unset); open {p} on a desktop with `rerun {p}`"
        )
    proc = subprocess.Popen(
        [exe, str(p)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    return SpawnResult(True, f"started the rerun viewer (pid {proc.pid}) on {p}")
