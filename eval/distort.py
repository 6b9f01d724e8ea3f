"""Trajectory distortions: the paper's linear and sinusoidal offsets (section 4.2) and a random walk, on any axis.

Time base. tau = (t - t_first) / (t_last - t_first) in [0, 1] over the survey's profile stamps:
distortions are functions of TIME, not of the profile index (gaps and rate changes stay honest).

- linear:     offset(tau) = amplitude * tau (0 at the first profile, the amplitude at the last:
              the paper's "incremental error over time");
- sinusoidal: offset(tau) = amplitude * sin(2 pi * wavenumber * tau), wavenumber = number of
              periods over the whole trajectory (the paper's 12.5, 20, 40);
- random walk: a velocity random walk (white noise on the acceleration, the drift of odometry or
              of an inertial navigation system), seeded, scaled so that its largest excursion
              over the survey is the amplitude (see :func:`random_walk`).

Axes. ``x``, ``y``, ``z`` translate the sensor position in the base (world) frame, metres;
``roll``, ``pitch``, ``yaw`` rotate the sensor about its OWN x, y, z axes (about the sensor
origin, right-multiplied), radians here (degrees only at the CLI). Several specs combine: offsets
on the same axis add; the rotation of the three angles is applied as
R <- R @ Rz(yaw) @ Ry(pitch) @ Rx(roll).

The points follow: a :class:`~slam.types.Survey` computes its points from the profiles and the
trajectory, so a distorted survey re-projects its cloud with the distorted poses.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam import se3
from slam.errors import InputError
from slam.types import Survey, Trajectory

Axis = Literal["x", "y", "z", "roll", "pitch", "yaw"]
AXES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
ROTATION_AXES = ("roll", "pitch", "yaw")


class DistortionSpec(BaseModel):
    """One distortion: kind, axis, amplitude (m for x/y/z, rad for roll/pitch/yaw), wavenumber."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["linear", "sine", "random-walk"]
    axis: Axis
    amplitude: float = Field(description="m for x, y, z; rad for roll, pitch, yaw")
    wavenumber: float = Field(0.0, ge=0, description="periods over the whole trajectory (sine only)")
    seed: int = Field(0, ge=0, description="seed of the random walk (random-walk only); each axis draws its own")

    @model_validator(mode="after")
    def _check(self) -> DistortionSpec:
        if not np.isfinite(self.amplitude):
            raise ValueError("amplitude must be finite")
        if self.kind == "sine" and self.wavenumber <= 0:
            raise ValueError("a sinusoidal distortion needs a positive wavenumber")
        if self.kind != "sine" and self.wavenumber != 0:
            raise ValueError(f"a {self.kind} distortion has no wavenumber")
        if self.kind != "random-walk" and self.seed != 0:
            raise ValueError(f"a {self.kind} distortion has no seed")
        return self

    def offset(self, tau: np.ndarray) -> np.ndarray:
        """(N,) offset at normalised times tau (N,) in [0, 1]."""
        if self.kind == "linear":
            return self.amplitude * tau
        if self.kind == "random-walk":
            return self.amplitude * random_walk(tau, self.seed, AXES.index(self.axis))
        return self.amplitude * np.sin(2 * np.pi * self.wavenumber * tau)

    def label(self) -> str:
        amp = np.rad2deg(self.amplitude) if self.axis in ROTATION_AXES else self.amplitude
        unit = "deg" if self.axis in ROTATION_AXES else "m"
        if self.kind == "linear":
            return f"linear {self.axis} {amp:g} {unit}"
        if self.kind == "random-walk":
            return f"random walk {self.axis} {amp:g} {unit} (seed {self.seed})"
        return f"sine {self.axis} {amp:g} {unit} x {self.wavenumber:g} periods"


RANDOM_WALK_STEPS = 1024
"""Intervals of the random walk's acceleration over the survey: the walk's shape depends on its
seed and axis only, not on the number of profiles (the acceleration is constant within each of
these intervals, so the offset is exact and C1 at every profile time)."""


def random_walk(tau: np.ndarray, seed: int, stream: int = 0) -> np.ndarray:
    """A velocity random walk at normalised times ``tau`` (N,) in [0, 1], scaled so that its
    largest absolute value over these times is 1.

    White noise on the acceleration, piecewise constant over :data:`RANDOM_WALK_STEPS` equal
    intervals of [0, 1], integrated exactly twice from rest (offset and velocity 0 at tau = 0).
    ``seed`` and ``stream`` (the axis) choose the draw: the same pair gives the same walk, up to
    the scale, on any set of times. Times that are all 0 give zeros (the walk starts at rest).
    """
    K = RANDOM_WALK_STEPS
    a = np.random.default_rng([seed, stream]).standard_normal(K)
    h = 1.0 / K
    v = np.concatenate([[0.0], np.cumsum(a * h)])  # velocity at the K + 1 knots
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * h + 0.5 * a * h * h)])
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    k = np.minimum((tau * K).astype(np.int64), K - 1)
    s = tau - k * h
    xt = x[k] + v[k] * s + 0.5 * a[k] * s * s
    peak = float(np.abs(xt).max(initial=0.0))
    return xt / peak if peak > 0 else np.zeros_like(xt)


def normalised_time(stamps_s: np.ndarray) -> np.ndarray:
    """tau (N,) in [0, 1]: 0 at the first stamp, 1 at the last."""
    s = np.asarray(stamps_s, dtype=float)
    if len(s) < 2 or s[-1] <= s[0]:
        return np.zeros(len(s))
    return (s - s[0]) / (s[-1] - s[0])


def offsets(stamps_s: np.ndarray, specs: Sequence[DistortionSpec]) -> dict[str, np.ndarray]:
    """Summed offsets per axis (each (N,)); axes without a spec are zero."""
    tau = normalised_time(stamps_s)
    out = {a: np.zeros(len(tau)) for a in AXES}
    for s in specs:
        out[s.axis] = out[s.axis] + s.offset(tau)
    return out


def distort_trajectory(traj: Trajectory, specs: Sequence[DistortionSpec]) -> Trajectory:
    """The trajectory with the distortions applied (see the module doc)."""
    off = offsets(traj.stamps_s, specs)
    T = np.array(traj.T_world_sensor, copy=True)
    T[:, :3, 3] += np.stack([off["x"], off["y"], off["z"]], axis=1)
    if any(np.any(off[a] != 0) for a in ROTATION_AXES):
        Rd = np.einsum(
            "nij,njk,nkl->nil",
            _rot_stack(2, off["yaw"]),
            _rot_stack(1, off["pitch"]),
            _rot_stack(0, off["roll"]),
        )
        T[:, :3, :3] = np.einsum("nij,njk->nik", T[:, :3, :3], Rd)
    return Trajectory(traj.stamps_s, T)


def _rot_stack(axis: int, angles: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations by ``angles`` (N,) rad about coordinate axis 0, 1 or 2 (x, y, z)."""
    w = np.zeros((len(angles), 3))
    w[:, axis] = angles
    return se3.R_from_rotvec(w)


def distort(survey: Survey, specs: Sequence[DistortionSpec]) -> Survey:
    """A new survey whose trajectory carries the distortions (points re-project with it)."""
    if not len(survey):
        raise InputError("distort: the survey has no profiles")
    return survey.with_trajectory(distort_trajectory(survey.trajectory, specs))


KINDS = ("linear", "sine", "random-walk")
_FORMS = {"linear": ("AXIS:AMP",), "sine": ("AXIS:AMP:WAVENUMBER",), "random-walk": ("AXIS:AMP", "AXIS:AMP:SEED")}


def parse_spec(kind: str, text: str) -> DistortionSpec:
    """Parse ``AXIS:AMP`` (linear), ``AXIS:AMP:WAVENUMBER`` (sine) or ``AXIS:AMP[:SEED]``
    (random walk, seed 0 by default); amplitudes of roll, pitch and yaw in degrees. Raises
    :class:`InputError` naming the option."""
    if kind not in KINDS:
        raise InputError(f"distortion kind {kind!r}: choose one of {', '.join(KINDS)}")
    opt = f"--{kind}"
    parts = [p.strip() for p in text.split(":")]
    forms = _FORMS[kind]
    form = " or ".join(forms)
    if len(parts) not in [f.count(":") + 1 for f in forms]:
        raise InputError(f"{opt} {text!r}: expected {form}")
    axis = parts[0].lower()
    if axis not in AXES:
        raise InputError(f"{opt} {text!r}: unknown axis {parts[0]!r}; choose one of {', '.join(AXES)}")
    try:
        nums = [float(p) for p in parts[1:]]
    except ValueError:
        raise InputError(f"{opt} {text!r}: expected {form} with numbers") from None
    if not all(np.isfinite(nums)):
        raise InputError(f"{opt} {text!r}: numbers must be finite")
    amp = np.deg2rad(nums[0]) if axis in ROTATION_AXES else nums[0]
    if kind == "sine":
        if nums[1] <= 0:
            raise InputError(f"{opt} {text!r}: the wavenumber (periods over the trajectory) must be positive")
        return DistortionSpec(kind=kind, axis=axis, amplitude=amp, wavenumber=nums[1])
    if kind == "random-walk":
        seed = nums[1] if len(nums) > 1 else 0.0
        if seed < 0 or seed != int(seed):
            raise InputError(f"{opt} {text!r}: the seed must be a whole number >= 0")
        return DistortionSpec(kind=kind, axis=axis, amplitude=amp, seed=int(seed))
    return DistortionSpec(kind=kind, axis=axis, amplitude=amp)


def parse_distortion(text: str) -> DistortionSpec:
    """One ``KIND:...`` string (``linear:x:1.0``, ``sine:z:0.2:20``, ``random-walk:yaw:2:3``) as
    used by ``ctbench run --distortion``; errors name the string."""
    kind, _, rest = text.partition(":")
    try:
        return parse_spec(kind, rest)
    except InputError as e:
        msg = str(e)
        head = f"--{kind} {rest!r}: "
        raise InputError(f"--distortion {text!r}: {msg[len(head) :] if msg.startswith(head) else msg}") from None
