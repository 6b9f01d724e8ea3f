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
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.interpolate import CubicSpline

from slam import se3
from slam.errors import InputError, SyncError
from slam.sync import SyncOptions, SyncResult, detect_arm_activity, synchronise
from slam.types import Recording, Survey, Trajectory

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]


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
        robot, mount, arm stream kind, interpolation, warnings, timings.
    """

    survey: Survey
    sync: SyncResult | None
    meta: dict[str, Any] = field(default_factory=dict)


def _arm_columns(names: tuple[str, ...], arm_names: tuple[str, ...], robot: str) -> np.ndarray:
    """Column order of the stream's joints for the arm, or an InputError naming both lists."""
    if tuple(names) == tuple(arm_names):
        return np.arange(len(names))
    from slam.io.bag import match_joint_names

    idx = match_joint_names(tuple(names), tuple(arm_names))
    if idx is None:
        raise InputError(f"joint names {list(names)} of the recording do not match arm {robot!r} {list(arm_names)}; "
                         f"pass --robot NAME for the arm that recorded it")
    return idx


def _strictly_increasing(t: np.ndarray) -> np.ndarray:
    """Mask keeping the samples whose stamp exceeds every earlier one."""
    if len(t) < 2:
        return np.ones(len(t), bool)
    prev_max = np.maximum.accumulate(t)
    return np.concatenate([[True], t[1:] > prev_max[:-1]])


def assemble(recording: Recording, options: AssembleOptions | None = None,
             progress: Progress | None = None) -> AssembleResult:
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
    tick = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str) -> None:
        nonlocal tick
        now = time.perf_counter()
        timings[name] = round(now - tick, 4)
        tick = now

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    warnings: list[str] = []
    P = recording.profiles
    if len(P) == 0:
        raise InputError("the recording has no laser profiles")
    if o.range_offset_m != 0.0:
        from dataclasses import replace

        P = replace(P, ranges_m=P.ranges_m - np.float32(o.range_offset_m))
    T_fs = np.asarray(recording.T_flange_sensor, dtype=float)
    robot_name = o.robot or recording.robot
    arm = None
    q = None
    if recording.joints is not None:
        import robots

        arm = robots.load_arm(robot_name)
        js = recording.joints
        cols = _arm_columns(js.names, arm.joint_names, robot_name)
        t_arm = js.stamps_s
        q = js.q_rad[:, cols]
        kind = "joints"
    else:
        t_arm = recording.poses.stamps_s
        kind = "poses"
    keep = _strictly_increasing(t_arm)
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
    T_bs = T_bf @ T_fs
    report("kinematics", 1.0)
    lap("kinematics")

    # ---- the offset
    if o.no_sync or o.offset_s is not None:
        delay = 0.0 if o.no_sync else float(o.offset_s)
        method = "none" if o.no_sync else "forced"
        arm_act = None
        moving = None
        if not o.keep_all:
            try:
                arm_act = detect_arm_activity(t_arm, q_rad=q, T_base_flange=None if q is not None else T_bs,
                                              options=o.sync)
                moving = (arm_act.moving_s[0] - delay, arm_act.moving_s[1] - delay)
            except SyncError as e:
                warnings.append(f"no standstills in the arm stream ({e}); keeping every profile")
                log.warning("assemble: %s", warnings[-1])
        sync = SyncResult(rsi_delay_s=delay, uncertainty_s=0.0, method=method, arm=arm_act,
                          moving_interval_s=moving, counts={"profiles": len(P), "arm_samples": len(t_arm)})
    else:
        sync = synchronise(P, t_arm, T_bs, q_rad=q, options=o.sync)
        moving = sync.moving_interval_s
    report("sync", 1.0)
    lap("sync")

    # ---- profiles kept
    t_l = t_arm - sync.rsi_delay_s  # arm samples on the laser clock
    sweep = (P.n_beams - 1) * P.beam_dt_s
    sel = np.ones(len(P), bool)
    n_standstill = 0
    if not o.keep_all and moving is not None:
        inside = (P.stamps_s >= moving[0]) & (P.stamps_s + sweep <= moving[1])
        n_standstill = int((~inside).sum())
        sel &= inside
    covered = (P.stamps_s >= t_l[0]) & (P.stamps_s <= t_l[-1])
    n_outside = int((sel & ~covered).sum())
    if n_outside:
        warnings.append(f"dropped {n_outside} profile(s) outside the arm stream's time span "
                        f"[{t_l[0]:.3f}, {t_l[-1]:.3f}] s (laser clock)")
        log.warning("assemble: %s", warnings[-1])
    sel &= covered
    if not sel.any():
        raise InputError(
            f"empty interval: no laser profile (stamps {P.stamps_s[0]:.3f} .. {P.stamps_s[-1]:.3f} s) lies in the arm "
            f"stream (laser clock {t_l[0]:.3f} .. {t_l[-1]:.3f} s after an offset of {sync.rsi_delay_s * 1e3:.3f} ms)"
            + ("" if moving is None else f" and the moving interval {moving[0]:.3f} .. {moving[1]:.3f} s"))
    kept = P.select(np.nonzero(sel)[0])

    # ---- one pose per profile
    ts = kept.stamps_s
    if q is not None and o.interpolation == "joint" and len(t_l) >= 4:
        q_s = CubicSpline(t_l, q, axis=0)(ts)
        T = arm.fk(q_s) @ T_fs
        interp = "joint cubic spline + FK"
    else:
        T = se3.interpolate_poses(t_l, T_bs, ts)
        interp = "pose SLERP + linear"
    report("poses", 1.0)
    lap("poses")
    survey = Survey(profiles=kept, trajectory=Trajectory(ts, T), per_beam_poses=o.per_beam_poses)
    meta = {
        "robot": robot_name if arm is None else arm.name,
        "arm_stream": kind,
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
            "arm_samples": int(len(t_arm)),
            "valid_points": int(np.isfinite(kept.ranges_m).sum()),
        },
        "warnings": warnings,
        "timings_s": timings,
    }
    log.info("assemble: %d of %d profiles kept, offset %.3f ms (%s)", len(kept), len(P), sync.rsi_delay_s * 1e3,
             sync.method)
    return AssembleResult(survey=survey, sync=sync, meta=meta)
