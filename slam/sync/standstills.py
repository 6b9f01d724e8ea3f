"""Stage 1: the start and end standstills of both streams, the motion between them, a coarse offset.

The per-sample change of a stream (joint differences, or pose differences; for the laser the capped
mean over beams of the range change against a profile ``lag`` back, :func:`laser_change`) is
compared with a threshold derived from the stream's own noise in its quietest window (a multiple
of the RMS change, never below the quantisation step or a floor relative to the program's motion).
Short blips are ignored, a "standstill" that drifts is rejected, laser standstills must lie near
the arm's. The first and last standstill bound the moving interval; the difference between the
streams gives a coarse offset (the mean of start and end cancels a symmetric detection lag).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from slam import se3
from slam.arrays import true_runs
from slam.errors import SyncError
from slam.sync.options import StandstillOptions
from slam.sync.result import SUGGEST, Record, StreamActivity
from slam.types import Profiles


@dataclass(frozen=True)
class Standstills:
    """Stage 1's result: the activity of both streams and the coarse offset (seconds).

    lag : the laser change compares profiles this many apart; dt_laser_s : the median profile
    period; shortest_s : the shorter of the arm's two standstills; coarse_start_s / coarse_end_s :
    arm minus laser time of the motion's start / end; coarse_s their mean, spread_s their difference;
    bracket_s : the half-width around coarse_s that the fits search (at most ``max_disagreement_s``).
    """

    arm: StreamActivity
    laser: StreamActivity
    lag: int
    dt_laser_s: float
    shortest_s: float
    coarse_start_s: float
    coarse_end_s: float
    bracket_s: float

    @property
    def coarse_s(self) -> float:
        return 0.5 * (self.coarse_start_s + self.coarse_end_s)

    @property
    def spread_s(self) -> float:
        return abs(self.coarse_start_s - self.coarse_end_s)

    @property
    def coarse_sigma_s(self) -> float:
        """Uncertainty of coarse_s: half the start/end difference and the profile quantisation."""
        return float(np.hypot(0.5 * self.spread_s, self.dt_laser_s / np.sqrt(12)))

    @property
    def noisy(self) -> bool:
        """Whether the ranges are noisy (the laser's standstill change level above 1 mm)."""
        return self.laser.noise[0] > 1e-3


def find_standstills(
    profiles: Profiles,
    arm_t: np.ndarray,
    T_bs: np.ndarray,
    q_rad: np.ndarray | None,
    options: StandstillOptions,
    record: Record,
    arm_label: str = "arm stream",
    laser_label: str = "laser stream",
) -> Standstills:
    """Standstills of the arm stream (on the joints if given, else the poses), then of the laser.

    Parameters
    ----------
    profiles : the laser stream; arm_t : (M,) arm stamps, seconds; T_bs : (M, 4, 4) sensor poses;
    q_rad : (M, J) joints or None; record : receives the coarse estimates and counts.

    Raises
    ------
    SyncError when a stream has no two standstills or the coarse offsets at the start and the end
    disagree by more than ``max_disagreement_s``.
    """
    o = options
    arm = detect_arm_activity(
        arm_t, q_rad=q_rad, T_base_flange=None if q_rad is not None else T_bs, options=o, label=arm_label
    )
    dt_l = float(np.median(np.diff(profiles.stamps_s))) if len(profiles) > 1 else 0.02
    shortest = min(
        arm.standstill_start_s[1] - arm.standstill_start_s[0], arm.standstill_end_s[1] - arm.standstill_end_s[0]
    )
    # compare profiles up to a quarter standstill apart: slow motion rises above the range noise
    lag = int(np.clip(round(0.25 * shortest / max(dt_l, 1e-6)), 1, o.laser_lag_max))
    laser = detect_laser_activity(
        profiles,
        options=o,
        lag=lag,
        min_standstill_s=min(o.min_standstill_s, 0.5 * shortest),
        label=laser_label,
        near=(arm.standstill_start_s, arm.standstill_end_s),
    )
    d_start = arm.moving_s[0] - laser.moving_s[0]
    d_end = arm.moving_s[1] - laser.moving_s[1]
    spread = abs(d_start - d_end)
    if spread > o.max_disagreement_s:
        raise SyncError(
            f"the motion lasts {arm.moving_s[1] - arm.moving_s[0]:.3f} s in the {arm_label} but "
            f"{laser.moving_s[1] - laser.moving_s[0]:.3f} s in the {laser_label}: the standstills found do not "
            f"correspond (something moved in front of the scanner?); {SUGGEST}"
        )
    st = Standstills(
        arm=arm,
        laser=laser,
        lag=lag,
        dt_laser_s=dt_l,
        shortest_s=shortest,
        coarse_start_s=d_start,
        coarse_end_s=d_end,
        bracket_s=float(min(0.5 * spread + 2 * dt_l + 0.02, o.max_disagreement_s)),
    )
    record.estimates.update(
        {"coarse_start_s": st.coarse_start_s, "coarse_end_s": st.coarse_end_s, "coarse_s": st.coarse_s}
    )
    record.counts.update({"profiles": len(profiles), "arm_samples": len(arm_t), "laser_lag": lag})
    return st


# --------------------------------------------------------------------------------------------
# the change signal and its runs


def _drop_blips(moving: np.ndarray, n_min: int) -> np.ndarray:
    """Clear runs of motion shorter than ``n_min`` samples (isolated noise / quantisation flicker)."""
    if n_min <= 1:
        return moving
    out = moving.copy()
    for a, b in true_runs(moving).tolist():
        if b - a < n_min:
            out[a:b] = False
    return out


def _rolling_mean(x: np.ndarray, w: int) -> np.ndarray:
    """Means of every window of ``w`` consecutive rows of x (n, ...) -> (n - w + 1, ...).

    A window holding a non-finite value has mean +inf (it is never the quietest).
    """
    bad = ~np.isfinite(x)
    z = np.zeros((1,) + x.shape[1:])
    c = np.cumsum(np.concatenate([z, np.where(bad, 0.0, x)], axis=0), axis=0)
    nb = np.cumsum(np.concatenate([z, bad.astype(float)], axis=0), axis=0)
    return np.where(nb[w:] - nb[:-w] > 0, np.inf, (c[w:] - c[:-w]) / w)


def _crossing(t0: float, s0: float, t1: float, s1: float) -> float:
    """Time where the normalised signal crosses 1 between (t0, s0) and (t1, s1), linearly."""
    if not (np.isfinite(s0) and np.isfinite(s1)) or s1 == s0:
        return 0.5 * (t0 + t1)
    a = float(np.clip((1.0 - s0) / (s1 - s0), 0.0, 1.0))
    return t0 + a * (t1 - t0)


def _window_len(stamps: np.ndarray, seconds: float, n_min: int = 3) -> int:
    dt = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1.0
    return max(n_min, int(round(seconds / max(dt, 1e-9))))


@dataclass(frozen=True)
class _Signal:
    """A stream's normalised change: ``s[k]`` compares samples k and k + lag; ``s > 1`` is motion.

    ``still(i0, i1)`` says whether the samples i0..i1 (a candidate standstill) are really still.
    """

    stream: str
    stamps: np.ndarray
    s: np.ndarray
    lag: int
    still: Callable[[int, int], bool]
    threshold: tuple
    noise: tuple


def _candidates(sig: _Signal, min_standstill_s: float, n_blip: int, label: str) -> list[tuple[int, int, int, int]]:
    """Quiet runs (first pair, last pair, first sample, last sample) long enough and still."""
    moving = ~(sig.s <= 1.0)  # NaN (no data) counts as motion: a standstill needs evidence
    if not moving.any():
        raise SyncError(f"the {label} never moves (no change above its noise threshold); {SUGGEST}")
    moving = _drop_blips(moving, n_blip)
    cand = []
    for a, stop in true_runs(~moving).tolist():
        b = stop - 1
        i0, i1 = a, b + sig.lag  # samples covered: pairs a..b compare samples a..b+lag
        if sig.stamps[i1] - sig.stamps[i0] >= min_standstill_s - 1e-9 and sig.still(i0, i1):
            cand.append((a, b, i0, i1))
    if not cand:
        raise SyncError(
            f"no standstill of at least {min_standstill_s:g} s found in the {label}: the motion sync needs "
            f"the arm to stand still before and after the motion; {SUGGEST}"
        )
    return cand


def _activity(
    sig: _Signal, min_standstill_s: float, n_blip: int, label: str, near: tuple | None = None, max_offset_s: float = 0.0
) -> StreamActivity:
    """Standstills and motion of a stream from its change signal.

    With ``near`` = (start, end) intervals of the other stream, only runs within ``max_offset_s``
    of them count (a run in the middle of the motion, where the profiles happen not to change, is
    not the end standstill).
    """
    stamps, s, lag = sig.stamps, sig.s, sig.lag
    cand = _candidates(sig, min_standstill_s, n_blip, label)
    if near is not None and len(cand) >= 2:
        M_ = max_offset_s
        c0 = [c for c in cand if stamps[c[2]] <= near[0][1] + M_ and stamps[c[3]] >= near[0][0] - M_]
        c1 = [c for c in cand if stamps[c[2]] <= near[1][1] + M_ and stamps[c[3]] >= near[1][0] - M_]
        if c0 and c1 and c0[0] is not c1[-1]:
            cand = [c0[0], c1[-1]]
    if len(cand) < 2:
        a, b, i0, i1 = cand[0]
        raise SyncError(
            f"only one standstill found in the {label} ({stamps[i0]:.3f} .. {stamps[i1]:.3f} s); the sync needs "
            f"one before and one after the motion; {SUGGEST}"
        )
    (_a0, b0, i00, i01), (a1, _b1, i10, i11) = cand[0], cand[-1]
    # first motion: between pair b0 (still, sample b0+lag) and pair b0+1 (moving)
    k0, k1 = b0, b0 + 1
    t_on = _crossing(stamps[k0 + lag], s[k0], stamps[k1 + lag], s[k1]) if k1 < len(s) else stamps[k0 + lag]
    # last motion: pair a1 is still (samples a1..a1+lag equal), pair a1-1 moving (sample a1-1 differs)
    j0, j1 = a1 - 1, a1
    t_off = _crossing(stamps[j0], s[j0], stamps[j1], s[j1]) if j0 >= 0 else stamps[j1]
    return StreamActivity(
        stream=sig.stream,
        standstill_start_s=(float(stamps[i00]), float(stamps[i01])),
        standstill_end_s=(float(stamps[i10]), float(stamps[i11])),
        moving_s=(float(t_on), float(t_off)),
        n_standstill_start=int(i01 - i00 + 1),
        n_standstill_end=int(i11 - i10 + 1),
        n_samples=int(len(stamps)),
        threshold=tuple(float(x) for x in sig.threshold),
        noise=tuple(float(x) for x in sig.noise),
        lag=int(lag),
    )


# --------------------------------------------------------------------------------------------
# the arm


def _pose_features(T: np.ndarray) -> np.ndarray:
    """(M-1, 6) per-sample pose change: translation (m) and rotation vector (rad) between samples."""
    dp = np.diff(T[:, :3, 3], axis=0)
    R = T[:, :3, :3]
    dw = se3.rotvec_from_R(np.einsum("mji,mjk->mik", R[:-1], R[1:]))
    return np.concatenate([dp, dw], axis=1)


@dataclass(frozen=True)
class _ArmChange:
    """Per-sample change of the arm stream: |change| (M-1, D), the column groups that share a unit,
    the cumulative change (M, D) and the drift a standstill may have (per second)."""

    d: np.ndarray
    groups: list[np.ndarray]
    cum: np.ndarray
    drift_lim: float


def _arm_change(
    q_rad: np.ndarray | None, T_base_flange: np.ndarray | None, options: StandstillOptions, label: str
) -> _ArmChange:
    if q_rad is not None:
        X = np.asarray(q_rad, dtype=float)
        return _ArmChange(
            d=np.abs(np.diff(X, axis=0)),
            groups=[np.arange(X.shape[1])],
            cum=np.concatenate([np.zeros((1, X.shape[1])), np.cumsum(np.diff(X, axis=0), axis=0)]),
            drift_lim=options.max_drift_rad_s,
        )
    if T_base_flange is not None:
        dX = _pose_features(np.asarray(T_base_flange, dtype=float))
        return _ArmChange(
            d=np.abs(dX),
            groups=[np.arange(3), np.arange(3, 6)],  # metres, radians
            cum=np.concatenate([np.zeros((1, 6)), np.cumsum(dX, axis=0)]),
            drift_lim=options.max_drift_m_s,
        )
    raise SyncError(f"the {label} has neither joints nor poses")


def _arm_threshold(
    t: np.ndarray, ch: _ArmChange, options: StandstillOptions, label: str
) -> tuple[np.ndarray, np.ndarray]:
    """Motion threshold (D,) per column and the noise (D,) of the quietest window.

    Raises SyncError when even the quietest window drifts (there is no standstill at all).
    """
    o, d = options, ch.d
    bad = ~np.isfinite(d)
    # floors: an absolute one (1e-6 rad or m per sample, below encoder resolution) and one relative
    # to the program's own motion (a simulated or servoed arm creeps and twitches by micro-radians
    # while it "stands"; what matters is the motion against the program's)
    floors = np.full(d.shape[1], o.arm_floor)
    for g in ch.groups:
        with np.errstate(all="ignore"):
            big = np.nanpercentile(np.where(bad[:, g], np.nan, d[:, g]), 99, axis=0)
        if np.isfinite(big).any():
            floors[g] = np.maximum(floors[g], o.arm_floor_rel * float(np.nanmax(big)))
    d2 = np.where(bad, np.inf, d * d)
    w = min(_window_len(t, 0.5 * o.min_standstill_s), len(d))
    rms = np.sqrt(_rolling_mean(d2, w))  # (n_windows, D); windows with NaN are inf
    k_quiet = np.argmin(rms, axis=0)
    sigma = rms[k_quiet, np.arange(d.shape[1])]
    # quantisation: the smallest non-zero change inside the quiet window (0 if continuous / none)
    quantum = np.zeros(d.shape[1])
    for c in range(d.shape[1]):
        seg = d[k_quiet[c] : k_quiet[c] + w, c]
        pos = seg[seg > 0]
        quantum[c] = pos.min() if pos.size else 0.0
    sigma = np.where(np.isfinite(sigma), sigma, np.inf)
    # even the quietest window moves steadily: there is no standstill at all
    a_q = k_quiet
    dur_q = np.maximum(t[np.minimum(a_q + w, len(t) - 1)] - t[a_q], 1e-9)
    cols = np.arange(d.shape[1])
    net_q = np.abs(ch.cum[np.minimum(a_q + w, len(t) - 1), cols] - ch.cum[a_q, cols])
    speed_q = net_q / dur_q
    if np.any(speed_q > ch.drift_lim):
        c = int(np.argmax(speed_q / ch.drift_lim))
        raise SyncError(
            f"no standstill found in the {label}: even its quietest {w * np.median(np.diff(t)):.2f} s keep moving "
            f"(column {c}: {speed_q[c]:.3g} per s); the motion sync needs the arm to stand still before and after "
            f"the motion; {SUGGEST}"
        )
    return np.maximum.reduce([o.noise_sigmas * sigma, 1.5 * quantum, floors]), sigma


def detect_arm_activity(
    stamps_s: np.ndarray,
    *,
    q_rad: np.ndarray | None = None,
    T_base_flange: np.ndarray | None = None,
    options: StandstillOptions | None = None,
    label: str = "arm stream",
) -> StreamActivity:
    """Start and end standstill of the arm stream and the motion between them.

    Parameters
    ----------
    stamps_s : (M,) arm stamps, seconds, increasing.
    q_rad : (M, J) joint angles (the paper's "derivative zero" test), or
    T_base_flange : (M, 4, 4) poses when the stream is a pose topic.
    options : thresholds; label : names the stream in error messages.

    Raises
    ------
    SyncError when there is no motion or fewer than two standstills.
    """
    o = options or StandstillOptions()
    t = np.asarray(stamps_s, dtype=float)
    if len(t) < 4:
        raise SyncError(f"the {label} has {len(t)} samples, too few to find standstills; {SUGGEST}")
    ch = _arm_change(q_rad, T_base_flange, o, label)
    thr, sigma = _arm_threshold(t, ch, o, label)
    bad = ~np.isfinite(ch.d)
    s = np.max(np.where(bad, np.inf, ch.d / thr), axis=1)

    def still(i0: int, i1: int) -> bool:
        dur = max(t[i1] - t[i0], 1e-9)
        net = np.abs(ch.cum[i1] - ch.cum[i0])
        return bool(np.all(net <= np.maximum(ch.drift_lim * dur, 3 * thr)))

    n_blip = _window_len(t, o.min_motion_s, n_min=2)
    sig = _Signal("arm", t, s, 1, still, tuple(thr), tuple(sigma))
    return _activity(sig, o.min_standstill_s, n_blip, label)


# --------------------------------------------------------------------------------------------
# the laser


def laser_change(profiles: Profiles, lag: int = 1, min_common: int | None = None, cap_m: float = 0.05) -> np.ndarray:
    """(N - lag,) mean over beams of min(|r_n - r_(n-lag)|, cap_m), metres, for n = lag..N-1.

    Only beams valid (finite) in both profiles count (dropouts and NaN are skipped); the cap bounds
    the influence of flickering mixed pixels and of beams jumping between surfaces. A mean, not a
    median: on a push-broom pass through a room, most beams (floor, walls along the motion) do not
    change at all. NaN where fewer than ``min_common`` (default max(10, 5 % of the beams)) beams
    are common.
    """
    r = profiles.ranges_m
    B = r.shape[1]
    if min_common is None:
        min_common = max(10, B // 20)
    if len(r) <= lag:
        return np.empty(0)
    out = np.empty(len(r) - lag)
    step = 2048  # chunks keep the temporary (chunk, B) arrays small on long recordings
    for a in range(0, len(r) - lag, step):
        b = min(a + step, len(r) - lag)
        dr = np.abs(r[a + lag : b + lag] - r[a:b])
        ok = np.isfinite(dr)
        n_ok = ok.sum(axis=1)
        tot = np.sum(np.where(ok, np.minimum(dr, cap_m), 0.0), axis=1, dtype=np.float64)
        out[a:b] = np.where(n_ok >= min_common, tot / np.maximum(n_ok, 1), np.nan)
    return out


def _laser_threshold(profiles: Profiles, m: np.ndarray, w: int, noise_sigmas: float, label: str) -> tuple[float, float]:
    """Motion threshold and standstill level (m) of the laser change ``m`` from its quietest window."""
    mm = np.where(np.isfinite(m), m, np.inf)
    mean = _rolling_mean(mm, w)
    mean2 = _rolling_mean(np.where(np.isfinite(m), m * m, np.inf), w)
    k = int(np.argmin(mean))
    level = float(mean[k])
    if not np.isfinite(level):
        raise SyncError(f"the {label} has no window of {w} profiles with valid ranges; {SUGGEST}")
    spread = float(np.sqrt(max(mean2[k] - level * level, 0.0)))
    # the spread of a few samples is itself noisy: never below the spread of the mean of n Gaussian
    # |dr| values (dr ~ N(0, s^2): mean |dr| = 0.798 s, std 0.603 s, i.e. 0.756 level / sqrt(n))
    n_common = float(np.median(np.sum(np.isfinite(profiles.ranges_m), axis=1)))
    spread = max(spread, 0.756 * level / np.sqrt(max(n_common, 1.0)))
    return level + noise_sigmas * spread + 1e-4, level  # +0.1 mm: noise-free data


def detect_laser_activity(
    profiles: Profiles,
    *,
    options: StandstillOptions | None = None,
    lag: int = 1,
    min_standstill_s: float | None = None,
    label: str = "laser stream",
    near: tuple | None = None,
) -> StreamActivity:
    """Start and end standstill of the laser stream: profiles unchanged against ``lag`` profiles back.

    The change signal (:func:`laser_change`) is the capped mean over the beams valid in both
    profiles of the range change (robust to dropouts, NaN and flickering mixed pixels); its
    threshold is derived from the signal's level and spread in its quietest window (the range noise
    sets the standstill level: about 1.13 sigma for Gaussian noise of sigma per beam). A lag > 1
    makes slow motions visible above the noise (the change grows with the lag, the noise does not).
    ``near`` = the arm's (start, end) standstills: only laser standstills within
    ``options.max_offset_s`` of them count.
    """
    o = options or StandstillOptions()
    t = profiles.stamps_s
    if len(t) < lag + 4:
        raise SyncError(f"the {label} has {len(t)} profiles, too few to find standstills; {SUGGEST}")
    m = laser_change(profiles, lag, cap_m=o.laser_cap_m)
    mss = o.min_standstill_s if min_standstill_s is None else min_standstill_s
    w = min(_window_len(t, 0.5 * mss), len(m))
    thr, level = _laser_threshold(profiles, m, w, o.noise_sigmas, label)
    r = profiles.ranges_m

    def still(i0: int, i1: int) -> bool:
        # a standstill must not creep: the profiles a quarter into the run and a quarter before its
        # end agree like neighbours do (the run's own ends may touch a slowly starting motion)
        q = (i1 - i0) // 4
        dr = np.abs(r[i1 - q].astype(float) - r[i0 + q].astype(float))
        dr = dr[np.isfinite(dr)]
        return bool(dr.size >= 10 and np.mean(np.minimum(dr, o.laser_cap_m)) <= thr)

    n_blip = _window_len(t, o.min_motion_s, n_min=2)
    sig = _Signal("laser", t, m / thr, lag, still, (thr,), (level,))
    return _activity(sig, mss, n_blip, label, near=near, max_offset_s=o.max_offset_s)
