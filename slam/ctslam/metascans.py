"""Metascans: a representative every k profiles, fusing the l profiles around it.

Windows. Metascan a covers the profiles ``[a k + k/2 - l/2, a k + k/2 + l/2)`` (clipped to the
trajectory) and its representative is the profile at ``a k + k/2`` (clipped): centring the windows
on ``a k + k/2`` makes l = k tile the trajectory exactly (the paper's Multiline and X rows use
l = k), and ``ceil(N / k)`` metascans cover every profile. (The paper puts representatives at
multiples of k; with l = k that leaves the last half window uncovered.) Profiles before the first
representative take its correction, those after the last take the last one's.

A metascan is rigid: its points are the reduced points of its profiles at the current trajectory,
reduced once more to one point per ``voxel_m`` voxel in the world frame. Each point keeps its time
and profile, so that pairs between overlapping metascans can respect the time threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam import se3
from slam.ctslam.pairs import PointSet, voxel_keys


@dataclass(frozen=True)
class Windows:
    """start, stop (exclusive) and representative profile of each of the M metascans, (M,) int."""

    start: np.ndarray
    stop: np.ndarray
    rep: np.ndarray

    def __len__(self) -> int:
        return len(self.rep)


def metascan_windows(n_profiles: int, k: int, l: int) -> Windows:
    """The metascan windows for a trajectory of ``n_profiles`` profiles (see the module doc)."""
    m = int(np.ceil(n_profiles / k))
    centre = np.arange(m) * k + k // 2
    start = np.clip(centre - l // 2, 0, n_profiles)
    stop = np.clip(centre - l // 2 + l, 0, n_profiles)
    # the last window ends at the trajectory's end even if k does not divide N
    stop[-1] = n_profiles
    rep = np.clip(centre, start, stop - 1)
    return Windows(start.astype(np.int64), stop.astype(np.int64), rep.astype(np.int64))


@dataclass
class Metascan:
    """One rigid metascan: indices into the point set, their world points and times."""

    index: np.ndarray  # (Pa,) indices into the PointSet
    xyz: np.ndarray  # (Pa, 3) world points (current correction applied)
    t_s: np.ndarray  # (Pa,)
    t_rep_s: float
    normals: np.ndarray | None = None  # (Pa, 3) world unit normals (point-to-plane)
    planar: np.ndarray | None = None  # (Pa,) bool: normal reliable

    @property
    def lo(self) -> np.ndarray:
        return self.xyz.min(axis=0) if len(self.xyz) else np.full(3, np.inf)

    @property
    def hi(self) -> np.ndarray:
        return self.xyz.max(axis=0) if len(self.xyz) else np.full(3, -np.inf)


def build_metascans(
    world_xyz: np.ndarray,
    ps: PointSet,
    windows: Windows,
    stamps_rel_s: np.ndarray,
    voxel_m: float,
    world_normals: np.ndarray | None = None,
    members: np.ndarray | None = None,
) -> list[Metascan]:
    """The metascans at the current trajectory (world_xyz, world_normals: (P, 3) world points
    and normals of ``ps``; members (P,) bool: the points metascans may use, default all)."""
    out = []
    bounds = np.searchsorted(ps.profile, np.stack([windows.start, windows.stop], axis=1))
    for a in range(len(windows)):  # a loop over metascans, each vectorised over its points
        s, e = bounds[a]
        idx = np.arange(s, e)
        if members is not None:
            idx = idx[members[s:e]]
        if len(idx):
            keys = voxel_keys(np.zeros(len(idx), dtype=np.int64), world_xyz[idx], voxel_m)
            _, first = np.unique(keys, return_index=True)
            idx = idx[np.sort(first)]
        out.append(
            Metascan(
                idx,
                world_xyz[idx].copy(),
                ps.t_s[idx].copy(),
                float(stamps_rel_s[windows.rep[a]]),
                None if world_normals is None else world_normals[idx].copy(),
                None,
            )
        )
    return out


def spread_corrections(E_rep: np.ndarray, t_rep_s: np.ndarray, stamps_rel_s: np.ndarray) -> np.ndarray:
    """Per-profile corrections (N, 4, 4) interpolated in time between the representatives'
    corrections E_rep (M, 4, 4) (SLERP + linear), held constant beyond the first and last."""
    if len(E_rep) == 1:
        return np.repeat(E_rep, len(stamps_rel_s), axis=0)
    t = np.clip(stamps_rel_s, t_rep_s[0], t_rep_s[-1])
    return se3.interpolate_poses(t_rep_s, E_rep, t)
