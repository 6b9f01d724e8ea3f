"""Stage 2: the offset from the start and the end of the motion (the per-beam response model).

Around the start and the end of the motion, the range change of every beam against the standstill
profile follows the sensor's displacement from its standstill pose (:mod:`slam.sync.response`).
Beams that jump to another surface leave the fit from their first jump on. A wide first window
brackets the offset, tight windows (three sizes, median) refine it.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, replace

import numpy as np

from slam.parallel import thread_map
from slam.sync.options import EndFitOptions
from slam.sync.response import Model, OffsetFit, displacement, motion, solve_offset, window
from slam.sync.result import Record, StreamActivity
from slam.sync.standstills import Standstills
from slam.sync.streams import Streams

log = logging.getLogger(__name__)

SIDES = ("start", "end")


def displacement_m(options: EndFitOptions, ss: Standstills) -> float:
    """The fit window's displacement: the option, or 3 cm growing with the range noise to 10 cm.

    The linear model's bias grows with the displacement, the noise's effect falls with it; the
    standstill level of the laser change signal is ~1.13 sigma of the range noise.
    """
    return options.displacement_m or float(np.clip(0.03 + 3.5 * ss.laser.noise[0], 0.03, 0.1))


def fit_ends(streams: Streams, ss: Standstills, options: EndFitOptions, record: Record) -> list[OffsetFit]:
    """The offset estimates at the start and at the end of the motion (those that could be fitted).

    Each end: a first window that contains the motion for every offset of the coarse bracket, then
    a tight bracket around its estimate and a window cut to the near-linear start of the motion for
    every offset in it (repeated while it moves), with three window sizes (D, 2D/3, D/3) whose
    median is kept: one window may catch a bad feature, three rarely do.
    """
    D = displacement_m(options, ss)
    degree = options.degree or (1 if ss.noisy else 0)  # 0: per end, by the profiles of motion in the window
    record.estimates["fit_displacement_m"] = D
    record.estimates["fit_degree"] = degree
    sizes = (D, 2 * D / 3, D / 3) if options.displacement_m is None else (D,)
    firsts = thread_map(
        lambda side: fit_end(streams, ss.arm, side, ss.coarse_s, ss.bracket_s, options, D, degree=1, liberal=True),
        SIDES,
    )
    tasks = [(i, Dk) for i in range(len(SIDES)) for Dk in sizes]
    refined = thread_map(lambda t: _refine(streams, ss.arm, SIDES[t[0]], firsts[t[0]], t[1], degree, options), tasks)
    fits = []
    for i, side in enumerate(SIDES):
        runs = [f for (j, _), f in zip(tasks, refined) if j == i and f is not None]
        f = _median(runs) if runs else firsts[i]
        if f is not None and np.isfinite(f.sigma_s):
            fits.append(f)
            _record(record, side, f)
    return fits


def _refine(
    streams: Streams,
    arm: StreamActivity,
    side: str,
    first: OffsetFit | None,
    disp_m: float,
    degree: int,
    options: EndFitOptions,
) -> OffsetFit | None:
    """Tight-bracket fits from ``first`` (at most three, while the estimate moves); None if none worked."""
    f = first
    for _ in range(3 if f is not None else 0):
        f2 = fit_end(streams, arm, side, f.delta_s, options.refine_s, options, disp_m, degree=degree, refine=True)
        if f2 is None or not np.isfinite(f2.sigma_s):
            break
        moved = abs(f2.delta_s - f.delta_s)
        f = f2
        if moved < 0.8 * options.refine_s:
            break
    return f if f is not None and f is not first and np.isfinite(f.sigma_s) else None


def _median(fits: list[OffsetFit]) -> OffsetFit:
    """The median estimate, its sigma at least the scatter of the others."""
    order = np.argsort([r.delta_s for r in fits])
    med = fits[int(order[len(fits) // 2])]
    spread = float(np.ptp([r.delta_s for r in fits])) if len(fits) > 1 else 0.0
    return replace(med, sigma_s=float(max(med.sigma_s, 0.5 * spread / max(np.sqrt(len(fits) - 1), 1.0))))


def _record(record: Record, side: str, f: OffsetFit) -> None:
    record.estimates[f"fit_{side}_s"] = f.delta_s
    record.estimates[f"fit_{side}_sigma_s"] = f.sigma_s
    record.estimates[f"fit_{side}_rms_m"] = f.rms_m
    record.counts[f"fit_{side}_profiles"] = f.n_profiles
    record.counts[f"fit_{side}_beams"] = f.n_beams
    record.counts[f"fit_{side}_rank"] = f.rank
    record.counts[f"fit_{side}_degree"] = f.degree


@dataclass(frozen=True)
class _End:
    """One end of the motion on the arm clock: its standstill, the onset (first / last motion), the
    arm sample of the standstill pose, and the direction from the standstill into the motion."""

    still: tuple[float, float]
    onset: float
    i_ref: int
    sgn: float

    @classmethod
    def of(cls, arm_t: np.ndarray, arm: StreamActivity, side: str) -> _End:
        if side == "start":
            onset = arm.moving_s[0]
            i_ref = int(np.clip(np.searchsorted(arm_t, onset, side="right") - 1, 0, len(arm_t) - 1))
            return cls(arm.standstill_start_s, onset, i_ref, 1.0)
        onset = arm.moving_s[1]
        i_ref = int(np.clip(np.searchsorted(arm_t, onset, side="left"), 0, len(arm_t) - 1))
        return cls(arm.standstill_end_s, onset, i_ref, -1.0)


def _reference(streams: Streams, end: _End, delta0: float, h: float) -> tuple[np.ndarray, float, float] | None:
    """The standstill profile: the median ranges (B,) of the laser profiles surely inside the
    standstill for every offset of the bracket, their median (the lever, m) and their noise (m)."""
    lt, sweep, P = streams.lt, streams.sweep_s, streams.profiles
    if end.sgn > 0:
        ref = (lt >= end.still[0] - delta0 + h) & (lt + sweep <= end.onset - delta0 - h - 1e-3)
    else:
        ref = (lt >= end.onset - delta0 + h + 1e-3) & (lt + sweep <= end.still[1] - delta0 - h)
    if not ref.any():
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r_ref = np.nanmedian(P.ranges_m[ref].astype(float), axis=0)
    lever = float(np.clip(np.nanmedian(r_ref) if np.isfinite(r_ref).any() else 1.0, 0.5, 10.0))
    # beams that cross an edge leave the fit from their first jump on (going away from the standstill)
    if int(ref.sum()) >= 3:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            sig_r = float(np.nanmedian(np.nanstd(P.ranges_m[ref].astype(float), axis=0)))
    else:
        sig_r = 0.0
    return r_ref, lever, sig_r


@dataclass(frozen=True)
class _ArmWindow:
    """Arm samples around the onset: their times, the displacement (M, 6) from the standstill pose
    (the standstill's own median pose is the zero), which of them move, and the fit window."""

    at: np.ndarray
    xi: np.ndarray
    moving: np.ndarray
    lo_s: float
    hi_s: float


def _arm_window(
    streams: Streams, end: _End, h: float, lever: float, disp_m: float, options: EndFitOptions
) -> _ArmWindow | None:
    """The arm window of the fit: from ``pre_s`` of standstill until the sensor moved ``disp_m``
    (at least ``min_profiles`` profiles of motion, at most ``max_window_s``)."""
    arm_t, o, sgn, onset = streams.arm_t, options, end.sgn, end.onset
    pre = min(o.pre_s, 0.5 * (end.still[1] - end.still[0]))
    if sgn > 0:
        sel = (arm_t >= onset - pre - h - 0.1) & (arm_t <= onset + o.max_window_s + h + 0.1)
    else:
        sel = (arm_t >= onset - o.max_window_s - h - 0.1) & (arm_t <= onset + pre + h + 0.1)
    idx = np.nonzero(sel)[0]
    if len(idx) < 6:
        return None
    at = arm_t[idx]
    xi = displacement(streams.T_bs[end.i_ref], streams.T_bs[idx], lever)
    still_part = (at - onset) * sgn < 0
    if still_part.any():
        xi = xi - np.median(xi[still_part], axis=0)  # the standstill's own mean pose is the zero
    dist = np.linalg.norm(xi, axis=1)
    moving_part = (at - onset) * sgn >= 0
    if not moving_part.any():
        return None
    far = moving_part & (dist > disp_m)
    if far.any():
        t_lim = at[far][0] if sgn > 0 else at[far][-1]
    else:
        t_lim = at[moving_part][-1] if sgn > 0 else at[moving_part][0]
    min_span = o.min_profiles * float(np.median(np.diff(streams.lt)))
    if sgn > 0:
        t_lim = min(max(t_lim, onset + min_span), onset + o.max_window_s)
        return _ArmWindow(at, xi, moving_part, onset - pre, t_lim)
    t_lim = max(min(t_lim, onset - min_span), onset - o.max_window_s)
    return _ArmWindow(at, xi, moving_part, t_lim, onset + pre)


def _main_coordinates(aw: _ArmWindow, rank_tol: float) -> np.ndarray | None:
    """(M, k) the displacement in the principal directions of the motion in the window (near the
    onset it is nearly 1-D), the main coordinate positive into the motion (polynomial terms)."""
    in_win = (aw.at >= aw.lo_s) & (aw.at <= aw.hi_s)
    _, sv, Vt = np.linalg.svd(aw.xi[in_win], full_matrices=False)
    if sv.size == 0 or sv[0] <= 0:
        return None
    k = int(np.sum(sv > rank_tol * sv[0]))
    xe = aw.xi @ Vt[:k].T
    if np.median(xe[in_win & aw.moving, 0]) < 0:
        xe[:, 0] = -xe[:, 0]
    return xe


def _laser_window(streams: Streams, aw: _ArmWindow, sgn: float, delta0: float, h: float, liberal: bool) -> np.ndarray:
    """Indices of the laser profiles of the fit (fixed for every trial offset): the arm window seen
    through every offset of the bracket; ``liberal``: every offset sees the motion (some see more
    than its linear part), else every offset sees no more than the window."""
    lt, sweep = streams.lt, streams.sweep_s
    if liberal:
        win = (lt >= aw.lo_s - delta0 - h) & (lt + sweep <= aw.hi_s - delta0 + h)
    elif sgn > 0:
        win = (lt >= aw.lo_s - delta0 - h) & (lt + sweep <= aw.hi_s - delta0 - h)
    else:
        win = (lt >= aw.lo_s - delta0 + h) & (lt + sweep <= aw.hi_s - delta0 + h)
    return np.nonzero(win)[0]


def fit_end(
    streams: Streams,
    arm: StreamActivity,
    side: str,
    delta0: float,
    h: float,
    options: EndFitOptions,
    disp_m: float,
    degree: int = 1,
    liberal: bool = False,
    refine: bool = False,
) -> OffsetFit | None:
    """Offset estimate from one end of the motion (``side`` = "start" or "end"); None if unusable.

    ``delta0`` +- ``h`` brackets the offset; the laser window covers the motion until the sensor
    moved ``disp_m`` for every offset of the bracket. Each beam's range change is a polynomial of
    ``degree`` in the main motion coordinate (plus linear terms in the others); ``degree`` 0 picks
    2 when the window holds ``degree2_profiles`` profiles of motion, else 1. ``refine``: ``delta0``
    is an estimate already (:func:`slam.sync.response.solve_offset`).
    """
    end = _End.of(streams.arm_t, arm, side)
    ref = _reference(streams, end, delta0, h)
    if ref is None:
        log.info("sync fit (%s): no laser profile surely inside the standstill", side)
        return None
    r_ref, lever, sig_r = ref
    aw = _arm_window(streams, end, h, lever, disp_m, options)
    xe = None if aw is None else _main_coordinates(aw, options.rank_tol)
    if xe is None:
        return None
    mo = motion(aw.at, xe)
    n_idx = _laser_window(streams, aw, end.sgn, delta0, h, liberal)
    if len(n_idx) < 4:
        return None
    win = window(streams, n_idx, r_ref, mo, delta0, h, sig_r, 0 if end.sgn > 0 else len(n_idx) - 1)
    if degree <= 0:  # a second-order response needs enough profiles of motion to be told apart
        n_moving = int(np.sum((streams.lt[n_idx] + 0.5 * streams.sweep_s + delta0 - end.onset) * end.sgn > 0))
        degree = 2 if n_moving >= options.degree2_profiles else 1
    return solve_offset(win, Model(degree, disp_m), delta0, h, options, refine=refine)
