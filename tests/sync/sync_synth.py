"""Synthetic laser + arm streams for the sync / assembly tests (independent of the simulator).

A sensor moves in an analytic room (a box with a few spheres and a slanted panel): standstill,
smooth motion (cosine-blended trapezoid), standstill. The "arm" is a toy 6-DOF chain whose joints
are (x, y, z, yaw, pitch, roll) of the sensor, so that ``toy_fk`` is an independent oracle; the
laser is ray cast analytically at every beam's own time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam import se3
from slam.types import JointStream, Profiles

EPOCH = 1496275200.0
B = 541
ANGLES = -2.35619449 + np.arange(B) * np.radians(0.5)
BEAM_DT = 1.0 / 36000.0
NAMES = tuple(f"j{i}" for i in range(6))


def smooth_u(t: np.ndarray, t0: float, dur: float, ramp: float) -> np.ndarray:
    """Cosine-blended trapezoid progress in [0, 1] starting at t0, lasting dur, ramps of ramp."""
    x = np.clip(t - t0, 0.0, dur)
    v = 1.0 / (dur - ramp)

    def up(s):
        return v * (s / 2.0 - ramp / (2 * np.pi) * np.sin(np.pi * s / ramp))

    u = np.where(x < ramp, up(x), v * (ramp / 2.0 + (x - ramp)))
    te = dur - x
    return np.where(te < ramp, 1.0 - up(te), u)


def toy_fk(q: np.ndarray) -> np.ndarray:
    """(M,4,4) pose from q = (x, y, z, yaw, pitch, roll): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    q = np.atleast_2d(q)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYX", q[:, 3:6]).as_matrix()
    return se3.make_T(R, q[:, :3])


@dataclass(frozen=True)
class Motion:
    standstill_s: float = 1.0
    duration_s: float = 2.5
    ramp_s: float = 0.3
    q0: tuple = (0.3, -0.2, 1.2, 0.1, 0.4, 0.0)
    dq: tuple = (0.6, 0.3, 0.1, 0.5, 0.0, 4.0)  # metres / radians over the motion

    @property
    def total_s(self) -> float:
        return 2 * self.standstill_s + self.duration_s

    def q(self, t: np.ndarray) -> np.ndarray:
        u = smooth_u(np.asarray(t, float), self.standstill_s, self.duration_s, self.ramp_s)
        return np.asarray(self.q0)[None, :] + u[:, None] * np.asarray(self.dq)[None, :]

    def moving_interval(self) -> tuple[float, float]:
        return self.standstill_s, self.standstill_s + self.duration_s


SPHERES = np.array([[2.0, 1.0, 1.0, 0.5], [-1.5, -2.0, 0.8, 0.7], [1.0, -2.2, 2.2, 0.4], [3.0, -1.5, 0.5, 0.6]])
BOX_LO = np.array([-3.0, -3.0, 0.0])
BOX_HI = np.array([4.0, 3.5, 3.0])
# slanted panel: points with n.x = c inside a disc
PANEL_N = np.array([0.6, 0.5, 0.62]) / np.linalg.norm([0.6, 0.5, 0.62])
PANEL_C = np.array([-2.0, 2.0, 1.5]) @ PANEL_N
PANEL_P = np.array([-2.0, 2.0, 1.5])


def raycast(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ranges (R,) of rays from o (R,3) along unit d (R,3) in the room (always hit the box)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tb = np.where(d > 0, (BOX_HI - o) / d, (BOX_LO - o) / d)
    t = np.min(np.where(np.isfinite(tb) & (tb > 0), tb, np.inf), axis=1)
    for cx, cy, cz, rad in SPHERES:
        oc = o - np.array([cx, cy, cz])
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - rad * rad
        disc = b * b - c
        ok = disc > 0
        th = -b - np.sqrt(np.where(ok, disc, 0))
        t = np.where(ok & (th > 0) & (th < t), th, t)
    den = d @ PANEL_N
    with np.errstate(divide="ignore", invalid="ignore"):
        tp = (PANEL_C - o @ PANEL_N) / den
    hit = o + tp[:, None] * d
    inside = np.linalg.norm(hit - PANEL_P, axis=1) < 1.0
    t = np.where(np.isfinite(tp) & (tp > 0) & inside & (tp < t), tp, t)
    return t


def make_profiles(
    motion: Motion,
    T_flange_sensor: np.ndarray | None = None,
    *,
    rate_hz: float = 50.0,
    phase_s: float = 0.0071,
    noise_m: float = 0.0,
    dropout: float = 0.0,
    seed: int = 0,
    laser_offset_s: float = 0.0,
    fk=toy_fk,
) -> tuple[Profiles, np.ndarray]:
    """Laser profiles of the motion and the true sensor pose (N,4,4) at every first beam."""
    rng = np.random.default_rng(seed)
    Tfs = np.eye(4) if T_flange_sensor is None else T_flange_sensor
    sweep = (B - 1) * BEAM_DT
    t_first = phase_s + np.arange(int((motion.total_s - sweep - phase_s) * rate_hz)) / rate_hz
    tb = (t_first[:, None] + np.arange(B)[None, :] * BEAM_DT).ravel()
    T = fk(motion.q(tb)) @ Tfs
    ds = np.stack([np.cos(ANGLES), np.sin(ANGLES), np.zeros(B)], axis=1)
    dirs = np.einsum("pij,pj->pi", T[:, :3, :3], np.tile(ds, (len(t_first), 1)))
    r = raycast(T[:, :3, 3], dirs).reshape(len(t_first), B)
    if noise_m > 0:
        r = r + rng.normal(0, noise_m, r.shape)
    if dropout > 0:
        r[rng.random(r.shape) < dropout] = np.nan
    prof = Profiles(
        stamps_s=EPOCH + t_first + laser_offset_s,
        ranges_m=r.astype(np.float32),
        intensities=np.where(np.isfinite(r), 0.5, 0.0).astype(np.float32),
        angles_rad=ANGLES,
        beam_dt_s=BEAM_DT,
    )
    T_first = fk(motion.q(t_first)) @ Tfs
    return prof, T_first


def make_joints(
    motion: Motion,
    *,
    period_s: float = 0.012,
    delay_s: float = 0.0,
    jitter_s: float = 0.0,
    quantum_rad: float = 0.0,
    noise_rad: float = 0.0,
    seed: int = 1,
) -> JointStream:
    """The toy arm's joint stream: samples every period, stamps = true time + delay (+ jitter)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, motion.total_s, period_s)
    q = motion.q(t)
    if noise_rad > 0:
        q = q + rng.normal(0, noise_rad, q.shape)
    if quantum_rad > 0:
        q = np.round(q / quantum_rad) * quantum_rad
    st = EPOCH + t + delay_s
    if jitter_s > 0:
        st = st + rng.normal(0, jitter_s, len(t))
        st = np.maximum.accumulate(st)
    return JointStream(st, q, NAMES)
