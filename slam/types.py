"""Core types: frozen dataclasses over numpy arrays, one per stage boundary.

Shapes and units are in the field names. Operations return new objects (``dataclasses.replace``)
instead of mutating; arrays are made read-only on construction so that an accidental in-place
edit fails loudly.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from slam import se3
from slam.errors import InputError


def _frozen(a: np.ndarray, dtype=None) -> np.ndarray:
    """A read-only array of ``a``: ``a`` itself when it is already a read-only array that owns its
    data (another frozen field, a freshly read column), else a read-only copy. Sharing is safe
    because neither side can write; it saves copying millions of points at every ``replace``."""
    if (
        isinstance(a, np.ndarray)
        and type(a) is np.ndarray
        and a.base is None
        and not a.flags.writeable
        and (dtype is None or a.dtype == np.dtype(dtype))
    ):
        return a
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Trajectory:
    """Sensor poses over time.

    Attributes
    ----------
    stamps_s : (N,) float64, strictly increasing, seconds.
    T_world_sensor : (N, 4, 4) float64, maps sensor-frame points into the world (robot base) frame.
    """

    stamps_s: np.ndarray
    T_world_sensor: np.ndarray

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=float)
        T = np.asarray(self.T_world_sensor, dtype=float)
        if s.ndim != 1 or T.shape != (len(s), 4, 4):
            raise InputError(f"Trajectory: stamps {s.shape} and poses {T.shape} do not match (need (N,) and (N,4,4))")
        if not np.all(np.isfinite(s)) or not np.all(np.isfinite(T)):
            raise InputError("Trajectory: stamps or poses contain NaN or infinite values")
        if len(s) > 1 and np.any(np.diff(s) <= 0):
            k = int(np.argmax(np.diff(s) <= 0))
            raise InputError(f"Trajectory: stamps not strictly increasing at index {k + 1}")
        object.__setattr__(self, "stamps_s", _frozen(s))
        object.__setattr__(self, "T_world_sensor", _frozen(T))

    def __len__(self) -> int:
        return len(self.stamps_s)

    @property
    def positions_m(self) -> np.ndarray:
        """(N, 3) sensor positions in the world frame, metres."""
        return self.T_world_sensor[:, :3, 3]

    def at(self, t_s: np.ndarray | float, clamp: bool = False) -> np.ndarray:
        """Interpolated poses (M, 4, 4) at times ``t_s`` (SLERP for rotation, linear for position).

        Raises :class:`InputError` for times outside [first, last] stamp unless ``clamp``.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        lo, hi = self.stamps_s[0], self.stamps_s[-1]
        if clamp:
            t = np.clip(t, lo, hi)
        elif t.size and (t.min() < lo - 1e-12 or t.max() > hi + 1e-12):
            raise InputError(f"Trajectory.at: times [{t.min():.6f}, {t.max():.6f}] s outside [{lo:.6f}, {hi:.6f}] s")
        return se3.interpolate_poses(self.stamps_s, self.T_world_sensor, t)

    def select(self, idx: np.ndarray) -> Trajectory:
        return Trajectory(self.stamps_s[idx], self.T_world_sensor[idx])


@dataclass(frozen=True)
class Profiles:
    """The LaserScan stream.

    Beam i of profile n was measured at ``stamps_s[n] + i * beam_dt_s``; NaN marks no return.

    Attributes
    ----------
    stamps_s : (N,) float64, seconds, time of the first beam of each profile.
    ranges_m : (N, B) float32, metres, NaN where there is no valid return.
    intensities : (N, B) float32, the scanner's remission value (0 where no return).
    angles_rad : (B,) float64, beam angles in the sensor frame, counter-clockwise about +z from +x.
    beam_dt_s : float, time between consecutive beams, seconds.
    profile_id : (N,) int64, index of each profile's message in its recording (counted from 0 over
        the whole bag), kept through selection so that (profile, beam) match the truth.
    range_min_m, range_max_m : float, the valid range interval.
    """

    stamps_s: np.ndarray
    ranges_m: np.ndarray
    intensities: np.ndarray
    angles_rad: np.ndarray
    beam_dt_s: float
    profile_id: np.ndarray | None = None
    range_min_m: float = 0.5
    range_max_m: float = 40.0

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=float)
        r = np.asarray(self.ranges_m, dtype=np.float32)
        it = np.asarray(self.intensities, dtype=np.float32)
        a = np.asarray(self.angles_rad, dtype=float)
        if s.ndim != 1 or r.ndim != 2 or r.shape[0] != len(s) or r.shape[1] != len(a):
            raise InputError(f"Profiles: stamps {s.shape}, ranges {r.shape}, angles {a.shape} do not match")
        if it.shape != r.shape:
            raise InputError(f"Profiles: intensities {it.shape} differ from ranges {r.shape}")
        pid = (
            np.arange(len(s), dtype=np.int64)
            if self.profile_id is None
            else np.asarray(self.profile_id, dtype=np.int64)
        )
        if pid.shape != s.shape:
            raise InputError(f"Profiles: profile_id {pid.shape} differs from stamps {s.shape}")
        object.__setattr__(self, "stamps_s", _frozen(s))
        object.__setattr__(self, "ranges_m", _frozen(r))
        object.__setattr__(self, "intensities", _frozen(it))
        object.__setattr__(self, "angles_rad", _frozen(a))
        object.__setattr__(self, "profile_id", _frozen(pid))
        object.__setattr__(self, "beam_dt_s", float(self.beam_dt_s))

    def __len__(self) -> int:
        return len(self.stamps_s)

    @property
    def n_beams(self) -> int:
        return len(self.angles_rad)

    def beam_stamps_s(self) -> np.ndarray:
        """(N, B) measurement time of every beam, seconds."""
        return self.stamps_s[:, None] + np.arange(self.n_beams)[None, :] * self.beam_dt_s

    def points_sensor(self) -> np.ndarray:
        """(N, B, 3) float64 points in the sensor frame (NaN where no return)."""
        r = self.ranges_m.astype(float)
        c, s = np.cos(self.angles_rad), np.sin(self.angles_rad)
        return np.stack([r * c[None, :], r * s[None, :], np.zeros_like(r)], axis=-1)

    def select(self, idx: np.ndarray) -> Profiles:
        """The profiles at ``idx`` (indices or boolean mask), keeping their profile ids."""
        return replace(
            self,
            stamps_s=self.stamps_s[idx],
            ranges_m=self.ranges_m[idx],
            intensities=self.intensities[idx],
            profile_id=self.profile_id[idx],
        )


@dataclass(frozen=True)
class JointStream:
    """Joint angles as RSI or ``/joint_states`` delivered them.

    stamps_s : (M,) float64 seconds (the arm computer's stamps); q_rad : (M, J) radians;
    names : the J joint names in column order.
    """

    stamps_s: np.ndarray
    q_rad: np.ndarray
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=float)
        q = np.asarray(self.q_rad, dtype=float)
        if s.ndim != 1 or q.ndim != 2 or q.shape[0] != len(s) or q.shape[1] != len(self.names):
            raise InputError(f"JointStream: stamps {s.shape}, q {q.shape}, {len(self.names)} names do not match")
        object.__setattr__(self, "stamps_s", _frozen(s))
        object.__setattr__(self, "q_rad", _frozen(q))
        object.__setattr__(self, "names", tuple(self.names))

    def __len__(self) -> int:
        return len(self.stamps_s)


@dataclass(frozen=True)
class PoseStream:
    """Tool (flange) poses as a pose topic delivered them: stamps_s (M,), T_base_flange (M, 4, 4)."""

    stamps_s: np.ndarray
    T_base_flange: np.ndarray

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_s, dtype=float)
        T = np.asarray(self.T_base_flange, dtype=float)
        if s.ndim != 1 or T.shape != (len(s), 4, 4):
            raise InputError(f"PoseStream: stamps {s.shape} and poses {T.shape} do not match")
        object.__setattr__(self, "stamps_s", _frozen(s))
        object.__setattr__(self, "T_base_flange", _frozen(T))

    def __len__(self) -> int:
        return len(self.stamps_s)


@dataclass(frozen=True)
class Recording:
    """What a bag holds: the laser stream, the arm stream (joints or poses), the arm and the mount.

    T_flange_sensor : (4, 4) the nominal mount (maps sensor points into the flange frame).
    meta : free-form information (bag path, topics, counts, warnings).
    """

    profiles: Profiles
    joints: JointStream | None
    poses: PoseStream | None
    robot: str
    T_flange_sensor: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.joints is None) == (self.poses is None):
            raise InputError("Recording needs exactly one arm stream: joints or poses")
        T = np.asarray(self.T_flange_sensor, dtype=float)
        if T.shape != (4, 4):
            raise InputError(f"Recording: T_flange_sensor has shape {T.shape}, need (4, 4)")
        object.__setattr__(self, "T_flange_sensor", _frozen(T))


@dataclass(frozen=True)
class PointCloud:
    """Points with their origin.

    xyz_m : (P, 3) float64 metres in the world (robot base) frame; intensity : (P,) float32;
    profile, beam : (P,) int32 profile id and beam index; stamp_s : (P,) float64 measurement time.
    """

    xyz_m: np.ndarray
    intensity: np.ndarray
    profile: np.ndarray
    beam: np.ndarray
    stamp_s: np.ndarray

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz_m, dtype=float)
        if xyz.ndim != 2 or xyz.shape[1:] != (3,):
            xyz = xyz.reshape(-1, 3)
        n = len(xyz)
        for name in ("intensity", "profile", "beam", "stamp_s"):
            if np.asarray(getattr(self, name)).shape != (n,):
                raise InputError(f"PointCloud: {name} has shape {np.asarray(getattr(self, name)).shape}, need ({n},)")
        object.__setattr__(self, "xyz_m", _frozen(xyz))
        object.__setattr__(self, "intensity", _frozen(self.intensity, np.float32))
        object.__setattr__(self, "profile", _frozen(self.profile, np.int32))
        object.__setattr__(self, "beam", _frozen(self.beam, np.int32))
        object.__setattr__(self, "stamp_s", _frozen(self.stamp_s, np.float64))

    def __len__(self) -> int:
        return len(self.xyz_m)


@dataclass(frozen=True)
class Survey:
    """One sensor pose per profile; the unit that cloud, distort and correct exchange.

    ``trajectory`` has exactly one pose per profile, at the profile stamps. With ``per_beam_poses``
    every beam takes the pose interpolated from ``trajectory`` at its own time (clamped at the last
    profile); otherwise all beams of a profile share its pose.
    """

    profiles: Profiles
    trajectory: Trajectory
    per_beam_poses: bool = False

    def __post_init__(self) -> None:
        if len(self.profiles) != len(self.trajectory):
            raise InputError(f"Survey: {len(self.profiles)} profiles but {len(self.trajectory)} trajectory poses")
        if len(self.profiles) and not np.allclose(self.profiles.stamps_s, self.trajectory.stamps_s, rtol=0, atol=1e-6):
            raise InputError("Survey: trajectory stamps differ from profile stamps")

    def __len__(self) -> int:
        return len(self.profiles)

    def with_trajectory(self, trajectory: Trajectory) -> Survey:
        return replace(self, trajectory=trajectory)

    def points_world(self, chunk: int = 2000) -> PointCloud:
        """All valid points in the world frame as a :class:`PointCloud` (chunks of ``chunk`` profiles).

        With ``per_beam_poses`` each beam takes the pose interpolated at its own time by a C2
        spline through the profile poses (:class:`slam.se3.SplinePoseInterpolator`), clamped to
        the last profile; otherwise the pose of its profile.
        """
        P = self.profiles
        valid = np.isfinite(P.ranges_m)
        n_idx, b_idx = np.nonzero(valid)
        stamps = P.stamps_s[n_idx] + b_idx * P.beam_dt_s
        d_local = np.stack([np.cos(P.angles_rad), np.sin(P.angles_rad), np.zeros(P.n_beams)], axis=1)
        if self.per_beam_poses and len(self.trajectory) > 1:
            xyz = self._points_per_beam(valid, n_idx, b_idx, stamps, d_local, chunk)
        else:
            interp = se3.PoseInterpolator(self.trajectory.stamps_s, self.trajectory.T_world_sensor)
            xyz = np.empty((len(n_idx), 3))
            step = max(1, chunk) * max(1, P.n_beams)
            for start in range(0, len(n_idx), step):
                sl = slice(start, min(start + step, len(n_idx)))
                n, b = n_idx[sl], b_idx[sl]
                o, d = interp.rays(n, np.zeros(len(n)), d_local[b])
                xyz[sl] = o + d * P.ranges_m[n, b].astype(float)[:, None]
        return PointCloud(
            xyz_m=xyz,
            intensity=P.intensities[n_idx, b_idx],
            profile=P.profile_id[n_idx].astype(np.int32),
            beam=b_idx.astype(np.int32),
            stamp_s=stamps,
        )

    def _points_per_beam(
        self,
        valid: np.ndarray,
        n_idx: np.ndarray,
        b_idx: np.ndarray,
        stamps: np.ndarray,
        d_local: np.ndarray,
        chunk: int,
    ) -> np.ndarray:
        """(P, 3) points of the valid beams, each at the spline pose of its own time.

        A profile whose whole sweep ends before the next profile's stamp takes its beams from the
        cubic of its own interval (:meth:`SplinePoseInterpolator.knot_rays`); the others (the last,
        whose beams are clamped to its stamp, and any closer than a sweep to the next) take the
        spline at each beam time.
        """
        P = self.profiles
        spline = se3.SplinePoseInterpolator(self.trajectory.stamps_s, self.trajectory.T_world_sensor)
        offsets = np.arange(P.n_beams) * P.beam_dt_s
        inside = np.zeros(len(P), bool)
        inside[:-1] = offsets[-1] < np.diff(P.stamps_s)
        first = np.concatenate([[0], np.cumsum(valid.sum(axis=1))])  # where each profile's points start
        xyz = np.empty((len(n_idx), 3))
        rows = np.nonzero(inside)[0]
        r = P.ranges_m
        step = max(1, min(chunk, 128))  # 128 profiles: the temporaries stay in the cache (3 times faster than 2000)
        for start in range(0, len(rows), step):
            k = rows[start : start + step]
            o, d = spline.knot_rays(k, offsets, d_local)
            v = valid[k]
            rk = r[k].astype(float)
            pts = np.stack([(o[i] + d[i] * rk)[v] for i in range(3)], axis=1)
            # the rows' points are consecutive in the output when the rows are (else place each row)
            if k[-1] - k[0] == len(k) - 1:
                xyz[first[k[0]] : first[k[-1] + 1]] = pts
            else:
                counts = v.sum(axis=1)
                at = np.concatenate([np.arange(first[i], first[i] + c) for i, c in zip(k, counts)])
                xyz[at] = pts
        rest = np.nonzero(~inside[n_idx])[0]
        if rest.size:
            o, d = spline.rays(stamps[rest], d_local[b_idx[rest]])
            xyz[rest] = o + d * r[n_idx[rest], b_idx[rest]].astype(float)[:, None]
        return xyz
