"""Stage 3: the offset at every instant inside the motion where the sensor (nearly) stops.

Segment changes and wrist-roll reversals are sharp features that the laser sees, like the start
and the end of the motion: around each, the range of every beam follows, up to a constant, the
sensor's displacement from its pose at that instant on both sides (:mod:`slam.sync.response`).
With range noise each stop is one more estimate for the combination.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import minimum_filter1d

from slam import se3
from slam.parallel import thread_map
from slam.sync.options import EndFitOptions, EventOptions
from slam.sync.response import Model, OffsetFit, displacement, motion, solve_offset, window
from slam.sync.result import Estimate, Record
from slam.sync.standstills import Standstills
from slam.sync.streams import Streams


def events_enabled(options: EventOptions, ss: Standstills) -> bool:
    """The option, or by default: with range noise (noise-free, the two ends alone are more accurate)."""
    return bool(options.enabled or (options.enabled is None and ss.noisy))


def arm_events(
    arm_t: np.ndarray,
    T_bs: np.ndarray,
    moving_s: tuple[float, float],
    *,
    lever_m: float = 2.0,
    speed_frac: float = 0.2,
    margin_s: float = 0.3,
    min_gap_s: float = 0.6,
    max_events: int = 12,
) -> np.ndarray:
    """Arm-clock times (E,) inside the motion where the sensor (nearly) stops: a segment ends and
    the next begins, or the wrist roll reverses.

    The spot speed (translation speed plus ``lever_m`` times the angular speed) has a local minimum
    there below ``speed_frac`` of its median over the motion. At most ``max_events``, evenly spread,
    at least ``min_gap_s`` apart, none within ``margin_s`` of the start or end of the motion.
    """
    t = np.asarray(arm_t, dtype=float)
    if len(t) < 8:
        return np.empty(0)
    step = np.linalg.norm(np.diff(T_bs[:, :3, 3], axis=0), axis=1) + lever_m * se3.step_angles(T_bs[:, :3, :3])
    dt = np.diff(t)
    v = step / np.where(dt > 0, dt, np.inf)
    v = np.convolve(v, np.ones(3) / 3, mode="same")  # quantised joints: a little smoothing
    mid = 0.5 * (t[1:] + t[:-1])
    inside = (mid > moving_s[0] + margin_s) & (mid < moving_s[1] - margin_s)
    if inside.sum() < 5:
        return np.empty(0)
    v_typ = float(np.median(v[inside]))
    half = max(1, int(round(0.2 / max(float(np.median(dt)), 1e-6))))
    vmin = minimum_filter1d(v, size=2 * half + 1, mode="nearest")
    cand = np.nonzero(inside & (v <= vmin) & (v < speed_frac * v_typ))[0]
    events: list[float] = []
    for i in cand[np.argsort(v[cand])]:  # slowest first
        te = mid[i]
        if 0 < i < len(v) - 1:  # parabola through the minimum and its neighbours
            den = v[i - 1] - 2 * v[i] + v[i + 1]
            if den > 0:
                te = mid[i] + 0.5 * (v[i - 1] - v[i + 1]) / den * (mid[i + 1] - mid[i])
        if all(abs(te - e) >= min_gap_s for e in events):
            events.append(float(te))
    events.sort()
    if len(events) > max_events:
        events = [events[j] for j in np.linspace(0, len(events) - 1, max_events).round().astype(int)]
    return np.asarray(events)


def fit_events(
    streams: Streams,
    ss: Standstills,
    start: Estimate,
    disp_m: float,
    options: EndFitOptions,
    events: EventOptions,
    record: Record,
) -> list[OffsetFit]:
    """The offset estimates at the stops inside the motion (those that could be fitted).

    Each stop is fitted in a bracket of three times the uncertainty of ``start`` (the combined end
    estimates) around it, then again in the tight bracket ``refine_s`` around its own estimate.
    """
    ev = arm_events(
        streams.arm_t,
        streams.T_bs,
        ss.arm.moving_s,
        lever_m=events.lever_m,
        speed_frac=events.speed_frac,
        margin_s=events.margin_s,
        min_gap_s=events.min_gap_s,
        max_events=events.max_events,
    )
    sig_r = ss.laser.noise[0] / 1.128  # capped mean |r_n - r_(n-lag)| at standstill ~ 1.128 sigma
    D = disp_m if ss.noisy else min(disp_m, 0.01)
    h = float(np.clip(3 * start.uncertainty_s, options.refine_s, 0.05))

    def at(te: float) -> OffsetFit | None:
        f = fit_event(streams, te, start.delay_s, h, options, D, sig_r)
        if f is not None and np.isfinite(f.sigma_s):
            f2 = fit_event(streams, te, f.delta_s, options.refine_s, options, D, sig_r, refine=True)
            f = f2 if f2 is not None and np.isfinite(f2.sigma_s) else f
        return f if f is not None and np.isfinite(f.sigma_s) else None

    found = thread_map(at, [float(te) for te in ev])
    fits = [f for f in found if f is not None]
    times = [float(te) for te, f in zip(ev, found) if f is not None]
    record.estimates["event_times_s"] = times
    record.estimates["fit_events_s"] = [f.delta_s for f in fits]
    record.estimates["fit_events_sigma_s"] = [max(f.sigma_s, 1e-6) for f in fits]
    record.counts["fit_events"] = len(fits)
    return fits


def fit_event(
    streams: Streams,
    t_e: float,
    delta0: float,
    h: float,
    options: EndFitOptions,
    disp_m: float,
    sig_r: float,
    refine: bool = False,
) -> OffsetFit | None:
    """Offset estimate at an instant ``t_e`` (arm clock) where the sensor (nearly) stops inside the
    motion: the range of every beam around it, up to a constant, follows the sensor's displacement
    from its pose at ``t_e`` on both sides (conservative window for every offset of the bracket
    ``delta0`` +- ``h``; the window until the sensor moved ``disp_m``; ``refine``: ``delta0`` is an
    estimate already); None if unusable."""
    arm_t, lt, sweep, P = streams.arm_t, streams.lt, streams.sweep_s, streams.profiles
    W = options.max_window_s
    idx = np.nonzero((arm_t >= t_e - W - h - 0.1) & (arm_t <= t_e + W + h + 0.1))[0]
    if len(idx) < 8:
        return None
    at = arm_t[idx]
    rc = P.ranges_m[int(np.clip(np.searchsorted(lt, t_e - delta0), 0, len(lt) - 1))].astype(float)
    lever = float(np.clip(np.nanmedian(rc) if np.isfinite(rc).any() else 1.0, 0.5, 10.0))
    xi = displacement(streams.T_bs[int(idx[np.argmin(np.abs(at - t_e))])], streams.T_bs[idx], lever)
    t_lo, t_hi = _event_window(at, xi, t_e, h, disp_m, options.min_profiles * float(np.median(np.diff(lt))), W)
    in_win = (at >= t_lo) & (at <= t_hi)
    _, sv, Vt = np.linalg.svd(xi[in_win] - xi[in_win].mean(axis=0), full_matrices=False)
    if sv.size == 0 or sv[0] <= 0:
        return None
    k = int(min(np.sum(sv > options.rank_tol * sv[0]), 3))
    mo = motion(at, xi @ Vt[:k].T)
    n_idx = np.nonzero((lt >= t_lo - delta0 + h) & (lt + sweep <= t_hi - delta0 - h))[0]
    if len(n_idx) < 5:
        return None
    anchor = int(np.argmin(np.abs(lt[n_idx] + 0.5 * sweep + delta0 - t_e)))
    win = window(streams, n_idx, P.ranges_m[n_idx[anchor]].astype(float), mo, delta0, h, sig_r, anchor)
    return solve_offset(win, Model(1, disp_m, intercept=True), delta0, h, options, refine=refine)


def _event_window(
    at: np.ndarray, xi: np.ndarray, t_e: float, h: float, disp_m: float, min_span: float, max_window_s: float
) -> tuple[float, float]:
    """Arm-clock window around the stop: until the sensor is ``disp_m`` away on either side, at
    least ``min_span`` (plus the bracket) and at most ``max_window_s`` each way."""
    dist = np.linalg.norm(xi, axis=1)
    before, after = at < t_e, at >= t_e
    far_b, far_a = before & (dist > disp_m), after & (dist > disp_m)
    t_lo = at[far_b][-1] if far_b.any() else at[0]
    t_hi = at[far_a][0] if far_a.any() else at[-1]
    t_lo = max(min(t_lo, t_e - min_span - h), t_e - max_window_s)
    t_hi = min(max(t_hi, t_e + min_span + h), t_e + max_window_s)
    return t_lo, t_hi
