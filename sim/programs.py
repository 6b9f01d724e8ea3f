"""The paper's robot programs (Koch et al. 2017, section 4.1) as Cartesian flange paths.

Each program is a pydantic model of its parameters; :func:`plan` turns one into a
:class:`CartesianPath`: flange poses in the robot base frame, sampled in time, with a standstill
at the start and at the end (the paper shows 7 s; the time sync needs them).

Geometry. The flange x axis is the wrist roll axis (a6). It points away from the robot,
horizontally outward, pitched down by ``tool_pitch_deg``: the pitch keeps the wrist bent (a5 away
from 0, where a4 and a6 align and the roll would be ambiguous) over the whole path. The roll angle
rotates the flange about its own x axis; the scanner's scan plane contains that axis, so rolling
sweeps the room.

Default durations give the paper's profile counts in the moving part at 50 Hz:
Circle 15,194, Multiline 12,321, X 8,400 (tests check within 1 %).

Time law. Every motion follows a smooth trapezoid in its path parameter: a cosine-blended ramp of
``ramp_s`` at both ends (continuous acceleration), constant speed between. ``time_scale`` scales
every duration (ramps and standstills included), which makes short, faster versions for tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from robots.errors import CtbenchError
from slam import se3

PROFILE_RATE_HZ = 50.0


class ProgramError(CtbenchError):
    """A program's parameters cannot produce a path."""


class _Program(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    standstill_s: float = Field(7.0, gt=0, description="standstill before and after the motion, s")
    ramp_s: float = Field(1.0, ge=0, description="acceleration ramp at each end of every motion, s")
    tool_pitch_deg: float = Field(-30.0, ge=-80, le=80, description="roll axis pitch, deg (negative: down)")


class CircleProgram(_Program):
    """Horizontal circular arc around the base at constant height; the wrist rolls ``roll_deg``
    ``n_rolls`` times, reversing each time (paper: four 480 deg rotations)."""

    name: Literal["circle"] = "circle"
    radius_m: float = Field(1.25, gt=0, description="flange distance from the base axis, m")
    height_m: float = Field(1.0, description="flange height above the floor, m")
    arc_deg: float = Field(140.0, gt=0, le=340, description="arc swept around the base, deg")
    speed_m_s: float = Field(0.010084, gt=0, description="flange speed along the arc, m/s")
    roll_deg: float = Field(480.0, ge=0, description="roll angle of each rotation, deg")
    n_rolls: int = Field(4, ge=1)


class MultilineProgram(_Program):
    """Straight horizontal lines at constant speed while rolling ``roll_deg`` in one direction;
    ``n_lines`` segments, raised ``raise_m`` after each, translation and roll reversed each time."""

    name: Literal["multiline"] = "multiline"
    distance_m: float = Field(1.20, gt=0, description="flange distance in front of the base (x), m")
    length_m: float = Field(1.14, gt=0, description="length of each line (along y), m")
    height_m: float = Field(0.85, description="height of the first line, m")
    # 40 deg down keeps a5 >= 11 deg over all four lines (30 deg lets it pass near 0 on the top line)
    tool_pitch_deg: float = Field(-40.0, ge=-80, le=80, description="roll axis pitch, deg (negative: down)")
    raise_m: float = Field(0.20, description="height step after each line, m")
    n_lines: int = Field(4, ge=1)
    speed_m_s: float = Field(0.020058, gt=0, description="flange speed along the lines, m/s")
    raise_speed_m_s: float = Field(0.05, gt=0, description="flange speed while raising, m/s")
    roll_deg: float = Field(450.0, ge=0, description="roll during each line, deg")


class XProgram(_Program):
    """Straight horizontal line at constant speed, no roll, scan plane tilted by ``tilt_deg``;
    ``n_passes`` times back and forth, the scanner turned 90 deg before each next segment."""

    name: Literal["x"] = "x"
    distance_m: float = Field(1.30, gt=0)
    length_m: float = Field(1.14, gt=0)
    height_m: float = Field(1.2)
    n_passes: int = Field(2, ge=1, description="back-and-forth passes (each two segments)")
    speed_m_s: float = Field(0.03, gt=0)
    tilt_deg: float = Field(45.0, description="scan plane tilt, deg; alternates by 90 deg")
    turn_speed_deg_s: float = Field(30.0, gt=0, description="roll speed of the 90 deg turns, deg/s")


Program = Annotated[CircleProgram | MultilineProgram | XProgram, Field(discriminator="name")]
PROGRAMS = {"circle": CircleProgram, "multiline": MultilineProgram, "x": XProgram}


def program_from_name(name: str, overrides: dict | None = None) -> CircleProgram | MultilineProgram | XProgram:
    """The named program with parameter overrides (unknown keys rejected by pydantic)."""
    key = name.lower()
    if key not in PROGRAMS:
        raise ProgramError(f"unknown program {name!r}; choose one of {', '.join(PROGRAMS)}")
    return PROGRAMS[key](**(overrides or {}))


@dataclass(frozen=True)
class CartesianPath:
    """Flange poses over time.

    stamps_s : (M,) seconds from the start of the recording, uniformly spaced.
    T_base_flange : (M, 4, 4) flange poses in the robot base frame.
    moving_interval_s : (start, end) of the motion between the two standstills, seconds.
    """

    stamps_s: np.ndarray
    T_base_flange: np.ndarray
    moving_interval_s: tuple[float, float]
    program: str

    @property
    def duration_s(self) -> float:
        return float(self.stamps_s[-1])


# --- time law -------------------------------------------------------------------------------


def smooth_progress(t: np.ndarray, duration: float, ramp: float) -> np.ndarray:
    """Path parameter u(t) in [0, 1] of a cosine-blended trapezoid of length ``duration`` s.

    Velocity rises as (1 - cos(pi t / ramp)) / 2 over ``ramp`` s, is constant, and falls
    symmetrically; acceleration is continuous. Clamped to [0, 1] outside [0, duration].
    """
    t = np.clip(np.asarray(t, dtype=float), 0.0, duration)
    if duration <= 0:
        return np.ones_like(t)
    r = min(ramp, duration / 2.0)
    if r <= 0:
        return t / duration
    v = 1.0 / (duration - r)

    def ramp_up(x):
        return v * (x / 2.0 - r / (2.0 * np.pi) * np.sin(np.pi * x / r))

    u = np.where(t < r, ramp_up(t), v * (r / 2.0 + (t - r)))
    te = duration - t
    u = np.where(te < r, 1.0 - ramp_up(te), u)
    return u


def motion_duration(distance: float, speed: float, ramp: float) -> float:
    """Duration of a smooth-trapezoid motion over ``distance`` at cruise ``speed`` (ramps included)."""
    return abs(distance) / speed + ramp


# --- orientation ----------------------------------------------------------------------------


def flange_rotation(heading_rad: np.ndarray, pitch_rad: float, roll_rad: np.ndarray) -> np.ndarray:
    """(M,3,3) flange rotations: x axis along the roll axis with the given heading (about base z)
    and pitch (positive up), then rolled about that axis. At zero roll flange z points up-ish."""
    heading_rad = np.broadcast_to(np.asarray(heading_rad, dtype=float), np.shape(roll_rad))
    roll_rad = np.asarray(roll_rad, dtype=float)
    # Rz(heading) Ry(-pitch) puts x at the given heading and elevation; Rx(roll) rolls about it.
    Rz = se3.R_from_rotvec(np.stack([np.zeros_like(heading_rad), np.zeros_like(heading_rad), heading_rad], -1))
    Ry = se3.rot_y(-pitch_rad)
    Rx = se3.R_from_rotvec(np.stack([roll_rad, np.zeros_like(roll_rad), np.zeros_like(roll_rad)], -1))
    return np.einsum("mij,jk,mkl->mil", Rz, Ry, Rx)


# --- programs -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Motion:
    """One motion of a sequential program: position, heading and roll interpolated by u(t)."""

    duration_s: float
    p0: np.ndarray
    p1: np.ndarray
    roll0_rad: float
    roll1_rad: float


def _sequential(
    motions: list[_Motion], heading_rad: float, pitch_rad: float, ramp_s: float, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (M,3) and rotations (M,3,3) of a sequence of motions at times t (0 = first motion)."""
    pos = np.empty((len(t), 3))
    roll = np.empty(len(t))
    t0 = 0.0
    for k, m in enumerate(motions):
        last = k == len(motions) - 1
        sel = (t >= t0) & ((t < t0 + m.duration_s) | last)
        u = smooth_progress(t[sel] - t0, m.duration_s, ramp_s)
        pos[sel] = m.p0 + (m.p1 - m.p0) * u[:, None]
        roll[sel] = m.roll0_rad + (m.roll1_rad - m.roll0_rad) * u
        t0 += m.duration_s
    return pos, flange_rotation(np.full(len(t), heading_rad), pitch_rad, roll)


def _moving_duration(prog) -> float:
    if isinstance(prog, CircleProgram):
        return motion_duration(prog.radius_m * np.radians(prog.arc_deg), prog.speed_m_s, prog.ramp_s)
    return sum(m.duration_s for m in _motions(prog))


def _motions(prog) -> list[_Motion]:
    if isinstance(prog, MultilineProgram):
        out = []
        half = prog.length_m / 2.0
        roll_half = np.radians(prog.roll_deg) / 2.0
        for k in range(prog.n_lines):
            z = prog.height_m + k * prog.raise_m
            sgn = 1.0 if k % 2 == 0 else -1.0
            p0 = np.array([prog.distance_m, -sgn * half, z])
            p1 = np.array([prog.distance_m, sgn * half, z])
            out.append(
                _Motion(
                    motion_duration(prog.length_m, prog.speed_m_s, prog.ramp_s),
                    p0,
                    p1,
                    -sgn * roll_half,
                    sgn * roll_half,
                )
            )
            if k < prog.n_lines - 1 and prog.raise_m != 0:
                out.append(
                    _Motion(
                        motion_duration(prog.raise_m, prog.raise_speed_m_s, prog.ramp_s),
                        p1,
                        p1 + np.array([0, 0, prog.raise_m]),
                        sgn * roll_half,
                        sgn * roll_half,
                    )
                )
        return out
    if isinstance(prog, XProgram):
        out = []
        half = prog.length_m / 2.0
        tilt = np.radians(prog.tilt_deg)
        n_seg = 2 * prog.n_passes
        # roll 90 deg +- tilt: at roll 90 deg the scan plane is vertical (push-broom), the tilt
        # leans it; alternating signs give the paper's X pattern.
        for k in range(n_seg):
            sgn = 1.0 if k % 2 == 0 else -1.0
            roll = np.pi / 2 + (tilt if k % 2 == 0 else -tilt)
            p0 = np.array([prog.distance_m, -sgn * half, prog.height_m])
            p1 = np.array([prog.distance_m, sgn * half, prog.height_m])
            if k > 0:
                prev = out[-1]
                turn = np.degrees(abs(roll - prev.roll1_rad))
                out.append(
                    _Motion(motion_duration(turn, prog.turn_speed_deg_s, prog.ramp_s), p0, p0, prev.roll1_rad, roll)
                )
            out.append(_Motion(motion_duration(prog.length_m, prog.speed_m_s, prog.ramp_s), p0, p1, roll, roll))
        return out
    raise ProgramError(f"no sequential motions for {type(prog).__name__}")


def _circle_poses(prog: CircleProgram, t: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
    arc = np.radians(prog.arc_deg)
    u = smooth_progress(t, duration, prog.ramp_s)
    theta = -arc / 2 + arc * u
    pos = np.stack(
        [prog.radius_m * np.cos(theta), prog.radius_m * np.sin(theta), np.full_like(theta, prog.height_m)], axis=-1
    )
    # n_rolls sub-motions between -roll/2 and +roll/2, reversing each time
    roll_amp = np.radians(prog.roll_deg)
    seg = duration / prog.n_rolls
    k = np.minimum((t // seg).astype(int), prog.n_rolls - 1)
    uk = smooth_progress(t - k * seg, seg, prog.ramp_s)
    direction = np.where(k % 2 == 0, 1.0, -1.0)
    roll = direction * (-roll_amp / 2 + roll_amp * uk)
    return pos, flange_rotation(theta, np.radians(prog.tool_pitch_deg), roll)


def _scaled(prog, F: float):
    """The program with every duration multiplied by F (speeds divided by F)."""
    upd = {"ramp_s": prog.ramp_s * F, "speed_m_s": prog.speed_m_s / F}
    if isinstance(prog, MultilineProgram):
        upd["raise_speed_m_s"] = prog.raise_speed_m_s / F
    if isinstance(prog, XProgram):
        upd["turn_speed_deg_s"] = prog.turn_speed_deg_s / F
    return prog.model_copy(update=upd)


def plan(prog, time_scale: float = 1.0, rate_hz: float = 100.0) -> CartesianPath:
    """Sample a program's flange path at ``rate_hz``.

    Parameters
    ----------
    prog : CircleProgram | MultilineProgram | XProgram
    time_scale : float > 0, multiplies every duration (0.1 = ten times faster and shorter).
    rate_hz : sampling rate of the returned path.

    Returns
    -------
    CartesianPath with the standstills included; ``moving_interval_s`` spans the motion.
    """
    if not time_scale > 0 or not np.isfinite(time_scale):
        raise ProgramError(f"--time-scale must be a positive number, got {time_scale}")
    F = float(time_scale)
    scaled = _scaled(prog, F)
    stand = prog.standstill_s * F
    D = _moving_duration(scaled)
    total = stand + D + stand
    n = int(np.floor(total * rate_hz + 1e-9)) + 1
    t = np.arange(n) / rate_hz
    tm = np.clip(t - stand, 0.0, D)
    if isinstance(scaled, CircleProgram):
        pos, R = _circle_poses(scaled, tm, D)
    else:
        heading = 0.0
        pos, R = _sequential(_motions(scaled), heading, np.radians(prog.tool_pitch_deg), scaled.ramp_s, tm)
    return CartesianPath(
        stamps_s=t, T_base_flange=se3.make_T(R, pos), moving_interval_s=(stand, stand + D), program=prog.name
    )


def expected_moving_profiles(prog, time_scale: float = 1.0) -> int:
    """Number of 50 Hz profiles in the moving part of ``prog`` (the paper's count at scale 1)."""
    scaled = _scaled(prog, float(time_scale))
    return int(round(_moving_duration(scaled) * PROFILE_RATE_HZ))
