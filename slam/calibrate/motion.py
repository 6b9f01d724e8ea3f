"""The flange motion as a C2 function of time, with its velocity, and the recording's samples.

:class:`FlangeMotion` holds cubic splines through the flange positions and through the unit
quaternions of the arm stream (signs made continuous, the quaternion renormalised after
evaluation, as :class:`slam.se3.SplinePoseInterpolator`), and returns the linear and angular
velocity analytically from the splines' derivatives: the time offset enters every point through
the velocity of its pose.

:func:`build_samples` turns laser profiles into samples: the mean of ``group_beams``
consecutive beams of one profile (a fixed split by beam index, so that which beams are averaged
never depends on their noise; a mean of points on a plane lies on the plane and has the range
noise divided by the square root of the group size), with the mean beam direction (the
derivative by a range offset) and the mean measurement time (the pose changes by far less than
a millimetre over the 0.1 ms of a group).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from slam import se3
from slam.types import Profiles


def _quat_to_R(q: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotations of unit quaternions (M, 4) in x, y, z, w order."""
    x, y, z, w = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


class FlangeMotion:
    """C2 flange pose ``T_base_flange(t)`` through the samples of an arm stream, with velocities.

    Parameters
    ----------
    stamps_s : (M,) strictly increasing arm stamps, seconds (the arm clock).
    T_base_flange : (M, 4, 4) flange poses in the base frame at those stamps, metres.
    """

    def __init__(self, stamps_s: np.ndarray, T_base_flange: np.ndarray):
        t = np.asarray(stamps_s, dtype=float)
        T = np.asarray(T_base_flange, dtype=float)
        if len(t) < 4 or T.shape != (len(t), 4, 4):
            raise ValueError(f"FlangeMotion: need >= 4 stamps and (M,4,4) poses, got {t.shape}, {T.shape}")
        q = se3.quat_xyzw_from_R(T[:, :3, :3])
        flip = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0  # q and -q are one rotation: stay on one side
        sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
        self.t0 = float(t[0])
        self.span_s = (float(t[0]), float(t[-1]))
        x = t - self.t0
        self._pos = CubicSpline(x, T[:, :3, 3], axis=0)
        self._quat = CubicSpline(x, q * sign[:, None], axis=0)
        self._dpos = self._pos.derivative()
        self._dquat = self._quat.derivative()

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pose and velocity at arm-clock times ``t_s`` (M,), clamped to the stream's span.

        Returns
        -------
        p : (M, 3) flange position, m; R : (M, 3, 3) flange rotation; v : (M, 3) linear velocity
        of the flange origin, m/s; w : (M, 3) angular velocity in base axes, rad/s.
        """
        x = np.clip(np.asarray(t_s, dtype=float) - self.t0, 0.0, self.span_s[1] - self.t0)
        p = self._pos(x)
        v = self._dpos(x)
        q = self._quat(x)
        dq = self._dquat(x)
        n = np.linalg.norm(q, axis=1, keepdims=True)
        qh = q / n
        dqh = dq / n - qh * np.einsum("ij,ij->i", qh, dq)[:, None] / n
        # world angular velocity of R(q): w = 2 vec(dq (x) conj(q)) for a unit quaternion
        vq, wq = qh[:, :3], qh[:, 3:]
        dv, dw = dqh[:, :3], dqh[:, 3:]
        w = 2.0 * (wq * dv - dw * vq - np.cross(dv, vq))
        return p, _quat_to_R(qh), v, w


@dataclass(frozen=True)
class Samples:
    """Beam-group samples of a recording in their sensor frames.

    y_m : (S, 3) mean sensor-frame point of the group's beams as measured, metres.
    u : (S, 3) mean unit beam direction (sensor frame): the point moves by ``-b u`` for a range
        offset ``b`` (measured minus true range).
    t_s : (S,) mean measurement time of the group's beams, laser clock, seconds.
    profile : (S,) row of the sample's profile in the profiles given.
    block : (S,) time block index (blocks of ``block_s`` from the first sample's profile).
    block_s : float, block length, seconds.
    """

    y_m: np.ndarray
    u: np.ndarray
    t_s: np.ndarray
    profile: np.ndarray
    block: np.ndarray
    block_s: float

    def __len__(self) -> int:
        return len(self.t_s)

    def subset(self, idx: np.ndarray) -> Samples:
        return Samples(self.y_m[idx], self.u[idx], self.t_s[idx], self.profile[idx], self.block[idx], self.block_s)


def build_samples(
    profiles: Profiles,
    rows: np.ndarray,
    *,
    group_beams: int,
    max_extent_m: float,
    max_line_rms_m: float,
    edge_m: float,
    min_range_m: float,
    t_start_s: float,
    block_s: float,
    edge_guard: bool = True,
) -> Samples:
    """Samples of the profiles at ``rows`` (see the module docstring).

    A group is kept when all its beams have a return within the scanner's range (and above
    ``min_range_m``), none of them is a mixed pixel at a depth edge
    (:func:`slam.ctslam.pairs.depth_edges` with ``edge_m``), it spans at most ``max_extent_m``
    and its points lie on a line to ``max_line_rms_m`` RMS (a group across a corner is dropped).
    """
    from slam.ctslam.pairs import depth_edges

    rows = np.asarray(rows, dtype=np.int64)
    G = int(group_beams)
    B = profiles.n_beams
    n_g = B // G
    r = profiles.ranges_m[rows].astype(float)
    lo = max(float(profiles.range_min_m), float(min_range_m))
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(r) & (r >= lo) & (r <= profiles.range_max_m)
    if edge_m > 0:
        ok &= ~depth_edges(profiles.ranges_m[rows], edge_m)
    r = np.where(ok, r, 0.0)[:, : n_g * G].reshape(len(rows), n_g, G)
    okg = ok[:, : n_g * G].reshape(len(rows), n_g, G).all(axis=2)
    if edge_m > 0 and edge_guard:
        # no range step above edge_m from one beam before the group to one after it: a beam next to
        # a depth edge can be a mixed pixel whose range moved by less than edge_m (its footprint
        # partly on the other surface), which depth_edges keeps; such points lie off their surface
        # along the beam, on the far side for the near surface, and would bias the range offset
        with np.errstate(invalid="ignore"):
            step = np.abs(np.diff(profiles.ranges_m[rows].astype(float), axis=1)) > edge_m  # (n, B-1)
        step |= ~np.isfinite(np.diff(profiles.ranges_m[rows].astype(float), axis=1))
        # differences (first-1, first) .. (last, last+1) of group g: indices g*G-1 .. g*G+G-1
        pad = np.concatenate([np.ones((len(rows), 1), bool), step, np.ones((len(rows), 1), bool)], axis=1)
        c = np.concatenate([np.zeros((len(rows), 1), np.int64), np.cumsum(pad, axis=1)], axis=1)
        lo_i = np.arange(n_g) * G  # pad index of the difference (first-1, first)
        okg &= (c[:, lo_i + G + 1] - c[:, lo_i]) == 0
    a = profiles.angles_rad[: n_g * G].reshape(n_g, G)
    ca, sa = np.cos(a), np.sin(a)
    n_i, g_i = np.nonzero(okg)
    rr = r[n_i, g_i]  # (S, G)
    px, py = rr * ca[g_i], rr * sa[g_i]
    mx, my = px.mean(axis=1), py.mean(axis=1)
    keep = np.ones(len(n_i), bool)
    if G >= 2:
        ext = np.hypot(px[:, -1] - px[:, 0], py[:, -1] - py[:, 0])
        keep &= ext <= max_extent_m
    if G >= 3:
        dx, dy = px - mx[:, None], py - my[:, None]
        sxx, syy, sxy = (dx * dx).mean(1), (dy * dy).mean(1), (dx * dy).mean(1)
        lam0 = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)  # smallest eigenvalue
        keep &= np.sqrt(np.maximum(lam0, 0.0)) <= max_line_rms_m
    n_i, g_i, mx, my = n_i[keep], g_i[keep], mx[keep], my[keep]
    ux, uy = ca.mean(axis=1)[g_i], sa.mean(axis=1)[g_i]
    y = np.stack([mx, my, np.zeros_like(mx)], axis=1)
    u = np.stack([ux, uy, np.zeros_like(ux)], axis=1)
    t = profiles.stamps_s[rows[n_i]] + (g_i * G + 0.5 * (G - 1)) * profiles.beam_dt_s
    block = np.floor((t - t_start_s) / block_s).astype(np.int64)
    return Samples(y_m=y, u=u, t_s=t, profile=rows[n_i], block=block, block_s=float(block_s))
