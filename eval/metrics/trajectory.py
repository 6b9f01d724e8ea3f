"""Trajectory metrics: per-pose errors, APE and RPE as evo computes them, Umeyama alignment.

Conventions: poses ``T_world_sensor`` (N, 4, 4); errors of an estimate against a reference are
``t_est - t_ref`` (world = robot base frame) and ``R_ref^T R_est`` (expressed in the reference
sensor frame). Angles are radians inside.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from eval.metrics.stats import Stats
from slam import se3
from slam.errors import InputError
from slam.types import Trajectory


def match_poses(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    interpolate: bool = False,
    tol_s: float = 1e-6,
    estimate_ids: np.ndarray | None = None,
    reference_ids: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, str]:
    """Pair every estimated pose with a reference pose.

    By stamp (default): each estimate stamp must equal a reference stamp within ``tol_s``;
    otherwise :class:`InputError`, unless ``interpolate``, which interpolates the reference at
    the estimate stamps (SLERP + linear; stamps outside the reference are an error). By id: with
    ``estimate_ids`` (N,) the estimate poses are matched to the reference rows of the same id
    (``reference_ids`` defaults to ``0..len(reference)-1``, i.e. a truth trajectory with one line
    per ``/scan`` message whose profile ids are message indices).

    Returns
    -------
    idx_est : (K,) int64, indices of the matched estimate poses (all of them unless by id).
    T_ref : (K, 4, 4) the reference poses paired with ``estimate.T_world_sensor[idx_est]``.
    matched_by : "stamp", "interpolated" or "id".
    """
    if estimate_ids is not None:
        eid = np.asarray(estimate_ids, dtype=np.int64)
        if eid.shape != (len(estimate),):
            raise InputError(f"match_poses: estimate_ids has shape {eid.shape}, need ({len(estimate)},)")
        rid = (
            np.arange(len(reference), dtype=np.int64)
            if reference_ids is None
            else np.asarray(reference_ids, dtype=np.int64)
        )
        order = np.argsort(rid, kind="stable")
        pos = np.clip(np.searchsorted(rid[order], eid), 0, len(rid) - 1)
        ok = rid[order][pos] == eid
        if not np.all(ok):
            raise InputError(
                f"match_poses: {int((~ok).sum())} of {len(eid)} estimate poses have no reference pose "
                f"with the same profile id (first: id {int(eid[~ok][0])})"
            )
        return np.arange(len(estimate)), reference.T_world_sensor[order[pos]], "id"
    ts, rs = estimate.stamps_s, reference.stamps_s
    if len(rs) == 0 or len(ts) == 0:
        raise InputError(f"match_poses: empty trajectory (estimate {len(ts)}, reference {len(rs)} poses)")
    j = np.clip(np.searchsorted(rs, ts), 1, max(1, len(rs) - 1)) if len(rs) > 1 else np.zeros(len(ts), dtype=int)
    if len(rs) > 1:
        j = np.where(np.abs(rs[j - 1] - ts) <= np.abs(rs[j] - ts), j - 1, j)
    ok = np.abs(rs[j] - ts) <= tol_s
    if np.all(ok):
        return np.arange(len(ts)), reference.T_world_sensor[j], "stamp"
    if not interpolate:
        k = int(np.argmax(~ok))
        raise InputError(
            f"match_poses: {int((~ok).sum())} of {len(ts)} estimate stamps have no reference pose within "
            f"{tol_s:g} s (first: {ts[k]:.6f} s, nearest reference {rs[j[k]]:.6f} s); "
            "pass interpolate=True to interpolate the reference"
        )
    return np.arange(len(ts)), reference.at(ts), "interpolated"


@dataclass(frozen=True)
class TrajectoryErrors:
    """Per-pose errors of an estimated trajectory against a reference, and their statistics.

    Attributes
    ----------
    stamps_s : (K,) estimate stamps of the matched poses, seconds.
    index : (K,) indices of the matched poses in the estimate.
    position_error_m : (K,) ||t_est - t_ref||, metres (the paper's "point to point distance").
    orientation_error_rad : (K,) rotation angle of R_ref^T R_est, radians.
    viewing_angle_rad : (K,) angle between the sensor x axes (viewing directions), radians (the
        paper's "change of orientation vector").
    translation_error_m : (K, 3) t_est - t_ref in the base frame (x, y, z), metres, signed.
    rpy_error_rad : (K, 3) roll, pitch, yaw of R_ref^T R_est about the reference sensor's x, y, z
        axes (R = Rz(yaw) Ry(pitch) Rx(roll)), radians, signed.
    position, orientation, viewing : Stats of the three series (m, rad, rad).
    axes : Stats of |error| per axis, keys x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad.
    matched_by : how poses were paired ("stamp", "interpolated", "id").
    """

    stamps_s: np.ndarray
    index: np.ndarray
    position_error_m: np.ndarray
    orientation_error_rad: np.ndarray
    viewing_angle_rad: np.ndarray
    translation_error_m: np.ndarray
    rpy_error_rad: np.ndarray
    position: Stats
    orientation: Stats
    viewing: Stats
    axes: Mapping[str, Stats]
    matched_by: str


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between vectors a, b (K, 3); atan2 form, accurate near 0 and pi."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("ij,ij->i", a, b))


def trajectory_errors(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    interpolate: bool = False,
    tol_s: float = 1e-6,
    estimate_ids: np.ndarray | None = None,
    reference_ids: np.ndarray | None = None,
) -> TrajectoryErrors:
    """Per-profile errors of ``estimate`` against ``reference`` (pairing as :func:`match_poses`).

    No alignment: both trajectories live in the robot base frame, and the first pose fixing the
    frame is part of the benchmark.
    """
    idx, T_ref, how = match_poses(
        estimate,
        reference,
        interpolate=interpolate,
        tol_s=tol_s,
        estimate_ids=estimate_ids,
        reference_ids=reference_ids,
    )
    T_est = estimate.T_world_sensor[idx]
    dt = T_est[:, :3, 3] - T_ref[:, :3, 3]
    R_ref, R_est = T_ref[:, :3, :3], T_est[:, :3, :3]
    dR = np.einsum("nji,njk->nik", R_ref, R_est)  # R_ref^T R_est
    ang = se3.rotation_angle(dR) if len(dR) else np.zeros(0)
    view = _angle_between(R_ref[:, :, 0], R_est[:, :, 0]) if len(dR) else np.zeros(0)
    # extrinsic x-y-z = R = Rz(yaw) Ry(pitch) Rx(roll): roll, pitch, yaw about the sensor axes
    rpy = Rotation.from_matrix(dR).as_euler("xyz") if len(dR) else np.zeros((0, 3))
    pos = np.linalg.norm(dt, axis=1)
    axes = {
        "x_m": Stats.of(np.abs(dt[:, 0])),
        "y_m": Stats.of(np.abs(dt[:, 1])),
        "z_m": Stats.of(np.abs(dt[:, 2])),
        "roll_rad": Stats.of(np.abs(rpy[:, 0])),
        "pitch_rad": Stats.of(np.abs(rpy[:, 1])),
        "yaw_rad": Stats.of(np.abs(rpy[:, 2])),
    }
    return TrajectoryErrors(
        stamps_s=estimate.stamps_s[idx],
        index=idx,
        position_error_m=pos,
        orientation_error_rad=ang,
        viewing_angle_rad=view,
        translation_error_m=dt,
        rpy_error_rad=rpy,
        position=Stats.of(pos),
        orientation=Stats.of(ang),
        viewing=Stats.of(view),
        axes=MappingProxyType(axes),
        matched_by=how,
    )


def umeyama_alignment(
    src_m: np.ndarray, dst_m: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity dst ≈ s R src + t (Umeyama 1991), points (N, 3).

    Returns R (3, 3), t (3,), s (1.0 unless ``with_scale``). Raises :class:`InputError` when the
    points are degenerate (fewer than two independent directions).
    """
    x = np.asarray(src_m, dtype=float)
    y = np.asarray(dst_m, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"umeyama_alignment: need two (N, 3) point sets, got {x.shape} and {y.shape}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    n = len(x)
    var_x = float(np.sum(xc * xc)) / n
    cov = yc.T @ xc / n
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise InputError("umeyama_alignment: degenerate point set (all poses on a line or a point); cannot align")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale else 1.0
    t = my - s * R @ mx
    return R, t, s


@dataclass(frozen=True)
class ApeResult:
    """Absolute pose error with evo's definition: E_i = T_ref_i^-1 T_est_i (after alignment).

    translation_m : (K,) ||trans(E_i)|| = ||t_est - t_ref||, metres (evo "translation_part").
    rotation_rad : (K,) rotation angle of E_i, radians (evo "rotation_angle_rad").
    T_align : (4, 4) the alignment applied to the estimate (identity unless ``align``).
    """

    stamps_s: np.ndarray
    translation_m: np.ndarray
    rotation_rad: np.ndarray
    translation: Stats
    rotation: Stats
    T_align: np.ndarray
    aligned: bool


def ape(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    align: bool = False,
    interpolate: bool = False,
    tol_s: float = 1e-6,
    estimate_ids: np.ndarray | None = None,
) -> ApeResult:
    """APE as ``evo_ape`` computes it; ``align`` applies Umeyama SE(3) (``evo_ape --align``).

    Off by default: the first pose fixes the frame of every trajectory of the benchmark.
    """
    idx, T_ref, _ = match_poses(estimate, reference, interpolate=interpolate, tol_s=tol_s, estimate_ids=estimate_ids)
    T_est = estimate.T_world_sensor[idx]
    T_al = np.eye(4)
    if align:
        R, t, _ = umeyama_alignment(T_est[:, :3, 3], T_ref[:, :3, 3])
        T_al = se3.make_T(R, t)
        T_est = T_al[None] @ T_est
    E = se3.inv_T(T_ref) @ T_est
    tr = np.linalg.norm(T_est[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    rot = se3.rotation_angle(E[:, :3, :3]) if len(E) else np.zeros(0)
    return ApeResult(
        stamps_s=estimate.stamps_s[idx],
        translation_m=tr,
        rotation_rad=rot,
        translation=Stats.of(tr),
        rotation=Stats.of(rot),
        T_align=T_al,
        aligned=align,
    )


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error with evo's definition over pose pairs (i, j).

    E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), Q reference, P estimate. ``pairs`` (K, 2) indices into the
    matched poses; translation_m (K,) ||trans(E)||; rotation_rad (K,) angle of E.
    """

    pairs: np.ndarray
    translation_m: np.ndarray
    rotation_rad: np.ndarray
    translation: Stats
    rotation: Stats
    delta: float
    delta_unit: str
    all_pairs: bool


def _pairs_by_index(n: int, delta: int, all_pairs: bool) -> np.ndarray:
    if all_pairs:
        i = np.arange(max(0, n - delta))
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def _pairs_by_path(pos: np.ndarray, delta: float, tol: float, all_pairs: bool) -> np.ndarray:
    """evo's filters.filter_pairs_by_path, vectorised over poses (the loop runs over pairs)."""
    n = len(pos)
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    if all_pairs:
        i = np.arange(n - 1)
        x = cum[i] + delta
        hi = np.clip(np.searchsorted(cum, x, side="left"), 1, n - 1)
        hi = np.maximum(hi, i + 1)
        lo_val = cum[np.maximum(hi - 1, 0)]
        lo = np.searchsorted(cum, lo_val, side="left")  # first index with that value (argmin ties)
        lo = np.maximum(lo, i + 1)
        err_hi = np.abs((cum[hi] - cum[i]) - delta)
        err_lo = np.abs((cum[lo] - cum[i]) - delta)
        j = np.where(err_lo <= err_hi, lo, hi)
        err = np.minimum(err_lo, err_hi)
        keep = err <= tol
        return np.stack([i[keep], j[keep]], axis=1)
    ids = [0]
    last = 0
    while True:
        # first index k > last whose path length since `last` reaches delta
        k = int(np.searchsorted(cum, cum[last] + delta, side="left"))
        k = max(k, last + 1)
        while k < n and cum[k] - cum[last] < delta:  # guard rounding of the cumulative sum
            k += 1
        if k >= n:
            break
        ids.append(k)
        last = k
    ids_a = np.asarray(ids, dtype=np.int64)
    return np.stack([ids_a[:-1], ids_a[1:]], axis=1)


def rpe(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    delta: float = 1,
    delta_unit: Literal["profiles", "m"] = "profiles",
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
    interpolate: bool = False,
    tol_s: float = 1e-6,
    estimate_ids: np.ndarray | None = None,
) -> RpeResult:
    """RPE as ``evo_rpe`` computes it, pairs chosen on the estimate (evo's default).

    delta_unit "profiles" = evo's frames (pairs (i, i+delta); without ``all_pairs`` consecutive
    non-overlapping pairs 0-delta, delta-2delta, ...); "m" = evo's meters (travelled path length;
    with ``all_pairs`` the tolerance is ``delta * rel_delta_tol``). Alignment is not offered: a
    rigid transform of the whole estimate does not change relative poses.
    """
    if delta <= 0:
        raise InputError(f"rpe: delta must be positive, got {delta}")
    idx, T_ref, _ = match_poses(estimate, reference, interpolate=interpolate, tol_s=tol_s, estimate_ids=estimate_ids)
    P = estimate.T_world_sensor[idx]
    Q = T_ref
    if delta_unit == "profiles":
        if float(delta) != int(delta):
            raise InputError(f"rpe: delta in profiles must be an integer, got {delta}")
        pairs = _pairs_by_index(len(P), int(delta), all_pairs)
    elif delta_unit == "m":
        pairs = _pairs_by_path(P[:, :3, 3], float(delta), float(delta) * rel_delta_tol, all_pairs)
    else:
        raise InputError(f"rpe: delta_unit must be 'profiles' or 'm', got {delta_unit!r}")
    i, j = pairs[:, 0], pairs[:, 1]
    Q_rel = se3.inv_T(Q[i]) @ Q[j]
    P_rel = se3.inv_T(P[i]) @ P[j]
    E = se3.inv_T(Q_rel) @ P_rel
    tr = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = se3.rotation_angle(E[:, :3, :3]) if len(E) else np.zeros(0)
    return RpeResult(
        pairs=pairs,
        translation_m=tr,
        rotation_rad=rot,
        translation=Stats.of(tr),
        rotation=Stats.of(rot),
        delta=float(delta),
        delta_unit=delta_unit,
        all_pairs=all_pairs,
    )
