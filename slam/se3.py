"""Small SE(3)/SO(3) helpers over stacks of 4x4 matrices (numpy, vectorised).

Conventions: ``T_a_b`` maps points from frame b into frame a; rotations are matrices
internally, quaternions only in files (x, y, z, w order as TUM and ROS use).

Conversions go through :class:`scipy.spatial.transform.Rotation`. The interpolators are our own
where scipy's are slower for what the pipeline asks of them (``benchmarks/bench_cloud.py
--interpolators --programs multiline --noise default``: the 12,314 profile poses and 6.66 M beams
of the full Multiline, numpy 2.4, scipy 1.17, 2 cores at a load average of 6: the ratios hold, the
seconds are inflated); each docstring gives its figure.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply T (4,4) or (P,4,4) to points (P,3)."""
    T = np.asarray(T)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return np.einsum("pij,pj->pi", T[:, :3, :3], p) + T[:, :3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of vectors (..., 3): skew(v) @ x = v x x."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of (..., 3) arrays, broadcast.

    The same values as ``np.cross``, 4.6 times faster on (200000, 3) rows (2.2 vs 10.0 ms; 5.1
    times on 10000 rows, equal on 2 M rows where memory bounds both; numpy 2.4); ct-SLAM takes
    these products of its point pairs every iteration.
    """
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def quat_xyzw_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in x, y, z, w order, w >= 0, from rotation matrices."""
    q = Rotation.from_matrix(np.asarray(R).reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(np.asarray(R).shape[:-2] + (4,))


def R_from_quat_xyzw(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in x, y, z, w order."""
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rotvec_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) in radians from matrices (..., 3, 3)."""
    R = np.asarray(R)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def R_from_rotvec(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3) in radians."""
    w = np.asarray(w, dtype=float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in [0, pi], of matrices (..., 3, 3); robust near 0 and pi."""
    return np.linalg.norm(rotvec_from_R(R), axis=-1)


def step_angles(R: np.ndarray) -> np.ndarray:
    """(N - 1,) rotation angle, radians, between consecutive rotations of R (N, 3, 3): the angle of
    R_n^T R_(n+1)."""
    return rotation_angle(np.einsum("nji,njk->nik", R[:-1], R[1:]))


def interpolate_poses(stamps_s: np.ndarray, T: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """SLERP + linear interpolation of poses (N,4,4) given at increasing stamps (N,) to t_s (M,).

    ``t_s`` must lie within [stamps_s[0], stamps_s[-1]]; callers clamp or check. Returns (M,4,4).

    Only the intervals asked for are converted: 1.3 times faster than scipy's ``Slerp`` at one time
    per pose (37 vs 46 ms at 12,314 times) and 90 times at a few (0.30 vs 27 ms at 50 times:
    ``Slerp`` converts every interval first); the two agree to 7e-16.
    """
    t_s = np.asarray(t_s, dtype=float)
    n = len(stamps_s)
    if n == 1:
        return np.repeat(T[:1], len(t_s), axis=0)
    i = np.clip(np.searchsorted(stamps_s, t_s, side="right") - 1, 0, n - 2)
    dt = stamps_s[i + 1] - stamps_s[i]
    a = np.where(dt > 0, (t_s - stamps_s[i]) / np.where(dt > 0, dt, 1.0), 0.0)
    R0 = T[i, :3, :3]
    R1 = T[i + 1, :3, :3]
    dR = np.einsum("nji,njk->nik", R0, R1)  # R0^T R1
    w = rotvec_from_R(dR) * a[:, None]
    R = np.einsum("nij,njk->nik", R0, R_from_rotvec(w))
    p = T[i, :3, 3] * (1 - a)[:, None] + T[i + 1, :3, 3] * a[:, None]
    return make_T(R, p)


def euler_xyz_from_R(R: np.ndarray) -> np.ndarray:
    """Angles (..., 3) in radians with R = Rx(a) @ Ry(b) @ Rz(c) (3DTK's convention)."""
    R = np.asarray(R)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("XYZ").reshape(R.shape[:-2] + (3,))


def R_from_euler_xyz(a: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_xyz_from_R`."""
    a = np.asarray(a, dtype=float)
    return Rotation.from_euler("XYZ", a.reshape(-1, 3)).as_matrix().reshape(a.shape[:-1] + (3, 3))


# Exact cos / sin entries: Rotation.from_euler("x", a).as_matrix() goes through a quaternion and
# differs by up to 2.2e-16; the simulated programs are built from these and keep their bytes.


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rotate_rows(R9: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Rows of flat rotation matrices R9 (M, 9) applied to the vectors (x, y, z) (M,) each: (M, 3)."""
    out = np.empty((len(R9), 3))
    out[:, 0] = R9[:, 0] * x + R9[:, 1] * y + R9[:, 2] * z
    out[:, 1] = R9[:, 3] * x + R9[:, 4] * y + R9[:, 5] * z
    out[:, 2] = R9[:, 6] * x + R9[:, 7] * y + R9[:, 8] * z
    return out


class PoseInterpolator:
    """Fast SLERP + linear interpolation of a pose sequence, for every point or beam.

    Precomputes, once, the relative rotation vector w_k = log(R_k^T R_k+1) of every interval;
    a pose at fraction a of interval k is then R_k exp(a [w_k]x), t_k + a (t_k+1 - t_k), which is
    exactly what :func:`interpolate_poses` computes, without a rotation conversion per query:
    2.9 times faster than ``Slerp(t).apply`` on the 6.66 M beams of the Multiline cloud (4.3 vs
    12.7 s), the same points to 1e-14 m.

    Parameters
    ----------
    stamps_s : (N,) strictly increasing times, seconds.
    T : (N, 4, 4) poses at those times.
    """

    def __init__(self, stamps_s: np.ndarray, T: np.ndarray):
        self.stamps_s = np.asarray(stamps_s, dtype=float)
        T = np.asarray(T, dtype=float)
        self._p = np.ascontiguousarray(T[:, :3, 3])
        R = T[:, :3, :3]
        # contiguous (N,9) / (N,3): np.take gathers ~3x faster than fancy indexing into (N,4,4)
        self._R9 = np.ascontiguousarray(R.reshape(-1, 9))
        if len(T) > 1:
            self._w = np.ascontiguousarray(rotvec_from_R(np.einsum("kji,kjl->kil", R[:-1], R[1:])))
        else:
            self._w = np.zeros((1, 3))
        dt = np.diff(self.stamps_s)
        self._uniform = len(dt) > 0 and np.allclose(dt, dt[0], rtol=0, atol=1e-9 * max(1.0, abs(dt[0])))

    def index(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval index k (M,) and fraction a (M,) in [0, 1] of times t_s (clamped to the span)."""
        t = np.asarray(t_s, dtype=float)
        n = len(self.stamps_s)
        if n == 1:
            return np.zeros(len(t), np.int64), np.zeros(len(t))
        if self._uniform:
            x = (t - self.stamps_s[0]) / (self.stamps_s[1] - self.stamps_s[0])
            k = np.clip(np.floor(x).astype(np.int64), 0, n - 2)
            return k, np.clip(x - k, 0.0, 1.0)
        k = np.clip(np.searchsorted(self.stamps_s, t, side="right") - 1, 0, n - 2)
        t0 = self.stamps_s[k]
        a = (t - t0) / (self.stamps_s[k + 1] - t0)
        return k, np.clip(a, 0.0, 1.0)

    def rays(self, k: np.ndarray, a: np.ndarray, d_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins (M,3) and world directions (M,3) of local vectors d_local (M,3) at (k, a).

        exp([v]x) d = d + s1 v x d + s2 v x (v x d), with s1 = sin(th)/th, s2 = (1 - cos th)/th^2
        from their series (exact to < 1e-11 for th < 0.1 rad), the closed form above that.
        """
        p = np.take(self._p, k, axis=0)
        nxt = np.take(self._p, np.minimum(k + 1, len(self._p) - 1), axis=0)
        p += (nxt - p) * a[:, None]
        v = np.take(self._w, np.minimum(k, len(self._w) - 1), axis=0)
        v *= a[:, None]
        vx, vy, vz = v[:, 0], v[:, 1], v[:, 2]
        th2 = vx * vx + vy * vy + vz * vz
        s1 = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0)
        s2 = 0.5 - th2 / 24.0 * (1.0 - th2 / 30.0)
        big = th2 > 1e-2
        if np.any(big):
            th = np.sqrt(th2[big])
            s1[big] = np.sin(th) / th
            s2[big] = (1.0 - np.cos(th)) / th2[big]
        dx, dy, dz = d_local[:, 0], d_local[:, 1], d_local[:, 2]
        cx = vy * dz - vz * dy
        cy = vz * dx - vx * dz
        cz = vx * dy - vy * dx
        ex = dx + s1 * cx + s2 * (vy * cz - vz * cy)
        ey = dy + s1 * cy + s2 * (vz * cx - vx * cz)
        ez = dz + s1 * cz + s2 * (vx * cy - vy * cx)
        return p, _rotate_rows(np.take(self._R9, k, axis=0), ex, ey, ez)

    def poses(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 4, 4) interpolated poses at t_s (clamped to the span)."""
        k, a = self.index(t_s)
        R = np.take(self._R9, k, axis=0).reshape(-1, 3, 3)
        w = np.take(self._w, np.minimum(k, len(self._w) - 1), axis=0) * a[:, None]
        p = np.take(self._p, k, axis=0)
        p = p + (np.take(self._p, np.minimum(k + 1, len(self._p) - 1), axis=0) - p) * a[:, None]
        return make_T(np.einsum("pij,pjk->pik", R, R_from_rotvec(w)), p)


def _quat_rotation(qx, qy, qz, qw, R) -> None:
    """Rotation matrix entries R[0..8] (row-major, arrays of the shape of qx) of the quaternions
    (qx, qy, qz, qw), normalised on the way."""
    s = 2.0 / (qx * qx + qy * qy + qz * qz + qw * qw)
    R[0] = 1 - s * (qy * qy + qz * qz)
    R[1] = s * (qx * qy - qz * qw)
    R[2] = s * (qx * qz + qy * qw)
    R[3] = s * (qx * qy + qz * qw)
    R[4] = 1 - s * (qx * qx + qz * qz)
    R[5] = s * (qy * qz - qx * qw)
    R[6] = s * (qx * qz - qy * qw)
    R[7] = s * (qy * qz + qx * qw)
    R[8] = 1 - s * (qx * qx + qy * qy)


class SplinePoseInterpolator:
    """C2 interpolation of a pose sequence: cubic splines through the positions and through the
    unit quaternions (signs made continuous), the quaternion renormalised after evaluation.

    Linear interpolation (:class:`PoseInterpolator`) has a kink at every knot, so between poses
    20 ms apart it misses the curvature of a fast, accelerating motion by up to a few millimetres
    (a scanner 2 m from the wall on a wrist that accelerates). The splines are exact at the knots,
    C2 everywhere, and follow a smooth motion to O(h^4). Used for per-beam poses
    (:meth:`slam.types.Survey.points_world` and its inverse in :func:`slam.io.survey_io.read_survey`).
    scipy's ``RotationSpline`` (C2 in rotation vectors, with a ``CubicSpline`` of the positions) is
    another such interpolant, 6.0 times slower on the 6.66 M beams of the Multiline cloud (13.5 vs
    2.3 s for :meth:`rays`); the two clouds differ by at most 0.006 mm.

    Parameters
    ----------
    stamps_s : (N,) strictly increasing times, seconds.
    T : (N, 4, 4) poses at those times. Times outside [stamps_s[0], stamps_s[-1]] are clamped.
    """

    def __init__(self, stamps_s: np.ndarray, T: np.ndarray):
        from scipy.interpolate import CubicSpline

        self.stamps_s = np.asarray(stamps_s, dtype=float)
        T = np.asarray(T, dtype=float)
        n = len(self.stamps_s)
        if n < 1 or T.shape != (n, 4, 4):
            raise ValueError(
                f"SplinePoseInterpolator: need (N,) stamps and (N,4,4) poses, got {self.stamps_s.shape}, {T.shape}"
            )
        q = quat_xyzw_from_R(T[:, :3, :3])
        if n > 1:  # q and -q are the same rotation: keep neighbours on the same side
            flip = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
            sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
            q = q * sign[:, None]
        self._T0 = T[0]
        self._t0 = self.stamps_s[0]
        self._pos = None  # the position part of the spline, built on first use
        # one spline of (x y z qx qy qz qw): the same coefficients as one spline per quantity, one
        # interval search per time
        self._spline = (
            None if n == 1 else CubicSpline(self.stamps_s - self._t0, np.concatenate([T[:, :3, 3], q], 1), axis=0)
        )

    def _local(self, t: np.ndarray) -> np.ndarray:
        """Times (s) as the spline's abscissa: since the first stamp, clamped to the span."""
        return np.clip(t - self._t0, 0.0, self.stamps_s[-1] - self._t0)

    def _eval(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M,3) and flat rotation matrices (M,9) at t_s."""
        t = np.asarray(t_s, dtype=float)
        if self._spline is None:
            return (
                np.broadcast_to(self._T0[:3, 3], (len(t), 3)).copy(),
                np.broadcast_to(self._T0[:3, :3].reshape(9), (len(t), 9)).copy(),
            )
        x = self._local(t)
        v = self._spline(x)
        q = np.ascontiguousarray(v[:, 3:].T)
        R = np.empty((9, len(t)))  # entry-major: each entry written and read contiguously
        _quat_rotation(q[0], q[1], q[2], q[3], R)
        return v[:, :3], R.T

    def rays(self, t_s: np.ndarray, d_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins (M,3) and world directions (M,3) of local vectors d_local (M,3) at times t_s (M,)."""
        d = np.asarray(d_local, dtype=float)
        t = np.asarray(t_s, dtype=float)
        if self._spline is None or np.any(d[:, 2]):
            p, R = self._eval(t)
            return p, _rotate_rows(R, d[:, 0], d[:, 1], d[:, 2])
        # vectors in the sensor's x-y plane (a laser profile): the rotation's third column is not needed
        v = self._spline(self._local(t))
        qx, qy, qz, qw = np.ascontiguousarray(v[:, 3:].T)
        s = 2.0 / (qx * qx + qy * qy + qz * qz + qw * qw)
        out = np.empty((len(t), 3))
        x, y = d[:, 0], d[:, 1]
        out[:, 0] = (1 - s * (qy * qy + qz * qz)) * x + s * (qx * qy - qz * qw) * y
        out[:, 1] = s * (qx * qy + qz * qw) * x + (1 - s * (qx * qx + qz * qz)) * y
        out[:, 2] = s * (qx * qz - qy * qw) * x + s * (qy * qz + qx * qw) * y
        return v[:, :3], out

    def knot_rays(self, knots: np.ndarray, offsets_s: np.ndarray, d_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins and world directions, component first (3, n, B) each, of the local vectors
        d_local (B, 3) at the times ``stamps_s[knots] + offsets_s`` (knots (n,), offsets (B,) >= 0):
        every offset must lie inside its knot's interval (before the next knot), so that one cubic
        per knot serves all offsets.

        The profile-and-beam layout of a laser stream: the cubics are evaluated as one matrix
        product of their coefficients with the powers of the offsets; the cloud of the 6.66 M
        beams of Multiline takes 0.69 s of CPU this way, 0.92 s with :meth:`rays` at every beam
        time (load 6). The offsets are exact where beam stamps at epoch magnitudes round at 0.24 µs:
        the points agree to 1.2e-7 m.
        """
        k = np.asarray(knots, dtype=np.int64)
        u = np.asarray(offsets_s, dtype=float)
        d = np.asarray(d_local, dtype=float)
        shape = (3, len(k), len(u))
        if self._spline is None:
            R = self._T0[:3, :3]
            return (
                np.broadcast_to(self._T0[:3, 3, None, None], shape).copy(),
                np.broadcast_to((d @ R.T).T[:, None, :], shape).copy(),
            )
        if len(k) and (
            k.min() < 0
            or k.max() > len(self.stamps_s) - 2
            or u.min() < 0
            or u.max() >= float(np.diff(self.stamps_s)[k].min())
        ):
            raise ValueError("SplinePoseInterpolator.knot_rays: an offset lies beyond its knot's interval")
        U = u[None, :] ** np.arange(3, -1, -1)[:, None]  # (4, B): u^3, u^2, u, 1 (the PPoly order)
        C = np.ascontiguousarray(self._spline.c[:, k, :].transpose(2, 1, 0))  # (7, n, 4)
        V = C @ U  # (7, n, B)
        qx, qy, qz, qw = V[3], V[4], V[5], V[6]
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz, xw, yw, zw = qx * qy, qx * qz, qy * qz, qx * qw, qy * qw, qz * qw
        s = 2.0 / (xx + yy + zz + qw * qw)
        cols = [  # the rotation's columns, each (3, n, B), only those d_local uses
            (1 - s * (yy + zz), s * (xy + zw), s * (xz - yw)),
            (s * (xy - zw), 1 - s * (xx + zz), s * (yz + xw)),
        ]
        if np.any(d[:, 2]):
            cols.append((s * (xz + yw), s * (yz - xw), 1 - s * (xx + yy)))
        dw = np.zeros(shape)
        for j, col in enumerate(cols):
            for i in range(3):
                dw[i] += col[i] * d[:, j]
        return V[:3], dw

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) interpolated positions at t_s (clamped to the span): the translation of
        :meth:`poses`, the same numbers, without evaluating the rotation."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if self._spline is None:
            return np.broadcast_to(self._T0[:3, 3], (len(t), 3)).copy()
        if self._pos is None:
            from scipy.interpolate import PPoly

            self._pos = PPoly(self._spline.c[:, :, :3], self._spline.x, extrapolate=self._spline.extrapolate)
        return self._pos(self._local(t))

    def poses(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 4, 4) interpolated poses at t_s (clamped to the span)."""
        p, R = self._eval(np.atleast_1d(t_s))
        return make_T(R.reshape(-1, 3, 3), p)
