"""From a :class:`Recording` to a :class:`Survey`: sync, direct kinematics, interpolation, mount.

Paper section 2.2.3: the tool pose comes from the joint angles by direct kinematics, the laser
profiles are placed with the tool pose at their own time and the mount ``T_flange_sensor``;
section 2.2.4: the two clocks are synchronised with the standstills (:mod:`slam.sync`).

Steps of :func:`assemble`:

1. The arm stream: flange poses ``T_base_flange`` of every sample (``arm.fk`` of every joint
   sample, or the pose stream as it is), the sensor poses ``T_base_sensor = T_base_flange @
   T_flange_sensor``.
2. The offset: estimated (:func:`slam.sync.synchronise`), forced (``offset_s``) or zero
   (``no_sync``); arm stamps move to the laser clock as ``t - rsi_delay_s``.
3. The profiles kept: those whose whole sweep lies in the moving interval between the
   standstills (unless ``keep_all``), and that the arm stream covers (others are dropped with a
   warning count; none left is an "empty interval" error).
4. One sensor pose per profile at its stamp (time of its first beam). For a joint stream the
   joints are interpolated (cubic spline, C2 like the executed motion) and put through the
   kinematics, which is exact for the arm's own motion; ``interpolation="pose"`` (and every pose
   stream) interpolates the sensor poses instead (SLERP + linear, :func:`slam.se3.interpolate_poses`).
   With ``per_beam_poses`` the Survey is flagged so that every beam takes the pose interpolated at
   its own time (:meth:`Survey.points_world`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.interpolate import CubicSpline

from slam import se3
from slam.arrays import strictly_increasing
from slam.errors import InputError, SyncError
from slam.sync import SyncOptions, SyncResult, detect_arm_activity, synchronise
from slam.timing import Progress, Stopwatch
from slam.types import Recording, Survey, Trajectory

log = logging.getLogger(__name__)


class AssembleOptions(BaseModel):
    """How a recording becomes a survey.

    robot : arm name overriding the recording's (joint streams only).
    offset_s : force ``rsi_delay_s`` (arm stamp minus laser stamp), seconds; excludes ``no_sync``.
    no_sync : take the stamps as they are (offset 0).
    per_beam_poses : every beam takes the pose at its own time (else one pose per profile).
    keep_all : keep every profile the arm stream covers (else only the moving interval).
    range_offset_m : the scanner's constant range error (measured minus true range, as a
        calibration file's ``range_offset_m``), subtracted from every range, metres.
    interpolation : "joint" (cubic spline of the joints, then FK; joint streams) or "pose".
    sync : options of the standstill sync.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: str | None = None
    offset_s: float | None = Field(None, description="forced delay of the arm stream behind the laser, s")
    no_sync: bool = False
    per_beam_poses: bool = False
    keep_all: bool = False
    range_offset_m: float = Field(0.0, allow_inf_nan=False, description="subtracted from every measured range, m")
    interpolation: Literal["joint", "pose"] = "joint"
    sync: SyncOptions = Field(default_factory=SyncOptions)

    @model_validator(mode="after")
    def _exclusive(self):
        if self.no_sync and self.offset_s is not None:
            raise ValueError("give either offset_s (--offset-ms) or no_sync (--no-sync), not both")
        if self.offset_s is not None and not np.isfinite(self.offset_s):
            raise ValueError("offset_s must be a finite number of seconds")
        return self


@dataclass(frozen=True)
class AssembleResult:
    """The survey, the sync that placed it in time, and what happened on the way.

    meta : counts (profiles in / kept / outside the arm stream / outside the moving interval),
        robot, mount, arm stream kind, interpolation, warnings, wall time per stage (``timings_s``).
    cpu_s : CPU time per stage (every thread, seconds; the sync's stages as ``sync.<stage>``).
    """

    survey: Survey
    sync: SyncResult | None
    meta: dict[str, Any] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)


def _arm_columns(names: tuple[str, ...], arm_names: tuple[str, ...], robot: str) -> np.ndarray:
    """Column order of the stream's joints for the arm, or an InputError naming both lists."""
    if tuple(names) == tuple(arm_names):
        return np.arange(len(names))
    from slam.io.bag import match_joint_names

    idx = match_joint_names(tuple(names), tuple(arm_names))
    if idx is None:
        raise InputError(
            f"joint names {list(names)} of the recording do not match arm {robot!r} {list(arm_names)}; "
            f"pass --robot NAME for the arm that recorded it"
        )
    return idx


@dataclass(frozen=True)
class _ArmStream:
    """The arm stream ready for the sync: stamps (M,) strictly increasing (arm clock), joints (M, J)
    in the arm's order (None for a pose stream), sensor poses T_base_sensor (M, 4, 4)."""

    kind: str
    arm: Any
    stamps_s: np.ndarray
    q_rad: np.ndarray | None
    T_base_sensor: np.ndarray


def _arm_stream(recording: Recording, robot_name: str, T_fs: np.ndarray, warnings: list[str]) -> _ArmStream:
    """Step 1: the sensor poses of every arm sample (FK of the joints, or the pose stream), with the
    samples whose stamp does not increase dropped."""
    arm = q = None
    if recording.joints is not None:
        import robots

        arm = robots.load_arm(robot_name)
        js = recording.joints
        cols = _arm_columns(js.names, arm.joint_names, robot_name)
        t_arm, q, kind = js.stamps_s, js.q_rad[:, cols], "joints"
    else:
        t_arm, kind = recording.poses.stamps_s, "poses"
    keep = strictly_increasing(t_arm)
    if not keep.all():
        n = int((~keep).sum())
        warnings.append(f"dropped {n} arm sample(s) whose stamp does not increase")
        log.warning("assemble: %s", warnings[-1])
    t_arm = t_arm[keep]
    if len(t_arm) < 2:
        raise InputError(f"the arm stream has {len(t_arm)} usable sample(s); need at least 2")
    if q is not None:
        q = q[keep]
        T_bf = arm.fk(q)
    else:
        T_bf = recording.poses.T_base_flange[keep]
    return _ArmStream(kind, arm, t_arm, q, T_bf @ T_fs)


def _offset(
    P, arm: _ArmStream, o: AssembleOptions, warnings: list[str]
) -> tuple[SyncResult, tuple[float, float] | None]:
    """Step 2: the offset (estimated, forced or zero) and the moving interval on the laser clock
    (None: unknown, every profile the arm stream covers is kept)."""
    q, t_arm, T_bs = arm.q_rad, arm.stamps_s, arm.T_base_sensor
    if not (o.no_sync or o.offset_s is not None):
        sync = synchronise(P, t_arm, T_bs, q_rad=q, options=o.sync)
        return sync, sync.moving_interval_s
    delay = 0.0 if o.no_sync else float(o.offset_s)
    arm_act = moving = None
    if not o.keep_all:
        try:
            arm_act = detect_arm_activity(
                t_arm, q_rad=q, T_base_flange=None if q is not None else T_bs, options=o.sync.standstills
            )
            moving = (arm_act.moving_s[0] - delay, arm_act.moving_s[1] - delay)
        except SyncError as e:
            warnings.append(f"no standstills in the arm stream ({e}); keeping every profile")
            log.warning("assemble: %s", warnings[-1])
    sync = SyncResult(
        rsi_delay_s=delay,
        uncertainty_s=0.0,
        method="none" if o.no_sync else "forced",
        arm=arm_act,
        moving_interval_s=moving,
        counts={"profiles": len(P), "arm_samples": len(t_arm)},
    )
    return sync, moving


def _profiles_kept(
    P, t_l: np.ndarray, moving: tuple[float, float] | None, keep_all: bool, delay_s: float, warnings: list[str]
) -> tuple[Any, int, int]:
    """Step 3: the profiles whose whole sweep lies in ``moving`` (unless ``keep_all`` or it is None)
    and that the arm stream (``t_l``, laser clock) covers, with the counts of those outside either."""
    sweep = (P.n_beams - 1) * P.beam_dt_s
    sel = np.ones(len(P), bool)
    n_standstill = 0
    if not keep_all and moving is not None:
        inside = (P.stamps_s >= moving[0]) & (P.stamps_s + sweep <= moving[1])
        n_standstill = int((~inside).sum())
        sel &= inside
    covered = (P.stamps_s >= t_l[0]) & (P.stamps_s <= t_l[-1])
    n_outside = int((sel & ~covered).sum())
    if n_outside:
        warnings.append(
            f"dropped {n_outside} profile(s) outside the arm stream's time span "
            f"[{t_l[0]:.3f}, {t_l[-1]:.3f}] s (laser clock)"
        )
        log.warning("assemble: %s", warnings[-1])
    sel &= covered
    if not sel.any():
        raise InputError(
            f"empty interval: no laser profile (stamps {P.stamps_s[0]:.3f} .. {P.stamps_s[-1]:.3f} s) lies in the arm "
            f"stream (laser clock {t_l[0]:.3f} .. {t_l[-1]:.3f} s after an offset of {delay_s * 1e3:.3f} ms)"
            + ("" if moving is None else f" and the moving interval {moving[0]:.3f} .. {moving[1]:.3f} s")
        )
    return P.select(np.nonzero(sel)[0]), n_standstill, n_outside


def _profile_poses(
    ts: np.ndarray, arm: _ArmStream, t_l: np.ndarray, T_fs: np.ndarray, interpolation: str
) -> tuple[np.ndarray, str]:
    """Step 4: one sensor pose (N, 4, 4) per profile stamp ``ts`` and how it was interpolated."""
    q = arm.q_rad
    if q is not None and interpolation == "joint" and len(t_l) >= 4:
        return arm.arm.fk(CubicSpline(t_l, q, axis=0)(ts)) @ T_fs, "joint cubic spline + FK"
    return se3.interpolate_poses(t_l, arm.T_base_sensor, ts), "pose SLERP + linear"


def assemble(
    recording: Recording, options: AssembleOptions | None = None, progress: Progress | None = None
) -> AssembleResult:
    """Build the survey of ``recording`` (see the module docstring).

    Parameters
    ----------
    recording : profiles + joints (or poses) + robot + nominal mount.
    options : :class:`AssembleOptions`.
    progress : optional callback ``(stage, fraction)`` with stages "kinematics", "sync", "poses".

    Returns
    -------
    AssembleResult(survey, sync, meta); ``sync`` holds the offset used (method "fit"/"onset",
    "forced" or "none").

    Raises
    ------
    SyncError when the offset is to be estimated and the standstills cannot be found;
    InputError for joints that do not fit the arm or an empty interval; RobotError for an unknown arm.
    """
    o = options or AssembleOptions()
    clock = Stopwatch(progress, digits=4)
    warnings: list[str] = []
    P = recording.profiles
    if len(P) == 0:
        raise InputError("the recording has no laser profiles")
    if o.range_offset_m != 0.0:
        from dataclasses import replace

        P = replace(P, ranges_m=P.ranges_m - np.float32(o.range_offset_m))
    T_fs = np.asarray(recording.T_flange_sensor, dtype=float)
    robot_name = o.robot or recording.robot
    arm = _arm_stream(recording, robot_name, T_fs, warnings)
    clock.report("kinematics", 1.0)
    clock.lap("kinematics")
    sync, moving = _offset(P, arm, o, warnings)
    clock.report("sync", 1.0)
    clock.lap("sync")
    clock.timings_s.update({f"sync.{k}": v for k, v in sync.timings_s.items()})
    clock.cpu_s.update({f"sync.{k}": v for k, v in sync.cpu_s.items()})
    t_l = arm.stamps_s - sync.rsi_delay_s  # arm samples on the laser clock
    kept, n_standstill, n_outside = _profiles_kept(P, t_l, moving, o.keep_all, sync.rsi_delay_s, warnings)
    T, interp = _profile_poses(kept.stamps_s, arm, t_l, T_fs, o.interpolation)
    clock.report("poses", 1.0)
    clock.lap("poses")
    survey = Survey(profiles=kept, trajectory=Trajectory(kept.stamps_s, T), per_beam_poses=o.per_beam_poses)
    meta = {
        "robot": robot_name if arm.arm is None else arm.arm.name,
        "arm_stream": arm.kind,
        "T_flange_sensor": T_fs.tolist(),
        "interpolation": interp,
        "per_beam_poses": bool(o.per_beam_poses),
        "rsi_delay_s": float(sync.rsi_delay_s),
        "range_offset_m": float(o.range_offset_m),
        "counts": {
            "profiles_in": int(len(P)),
            "profiles_kept": int(len(kept)),
            "profiles_outside_moving_interval": n_standstill,
            "profiles_outside_arm_stream": n_outside,
            "arm_samples": int(len(arm.stamps_s)),
            "valid_points": int(np.isfinite(kept.ranges_m).sum()),
        },
        "warnings": warnings,
        "timings_s": clock.timings_s,
    }
    log.info(
        "assemble: %d of %d profiles kept, offset %.3f ms (%s)", len(kept), len(P), sync.rsi_delay_s * 1e3, sync.method
    )
    return AssembleResult(survey=survey, sync=sync, meta=meta, cpu_s=clock.cpu_s)
