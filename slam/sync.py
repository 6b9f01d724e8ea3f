"""Time synchronisation of the laser and arm streams (paper section 2.2.4, and better).

The paper (Koch et al. 2017, 2.2.4) records a standstill before and after the motion, finds it in
the joint data (derivative zero) and in the laser data (consecutive profiles unchanged), and takes
the offset between the two clocks from the start and end of the motion in each stream. That is
limited to the sample spacing (12 ms RSI, 20 ms laser) and biased by how late each detector sees
a slowly starting motion. This module does it in stages:

1. **Standstills** (:func:`detect_arm_activity`, :func:`detect_laser_activity`). The per-sample
   change of the stream (joint differences, or pose differences; for the laser the capped mean
   over beams of the range change against a profile ``lag`` back, :func:`laser_change`) against a
   threshold derived from the stream's own noise in its quietest window (a multiple of the RMS
   change, never below the quantisation step or a floor relative to the program's motion). Short
   blips are ignored, a "standstill" that drifts is rejected, laser standstills must lie near the
   arm's. The first and last standstill bound the moving interval; the difference between the
   streams gives a coarse offset (the mean of start and end cancels a symmetric detection lag).
2. **Fit at both ends** (default, ``method="fit"``). Around the start and the end of the motion, the
   range change of every beam against the standstill profile is, for small motions, a smooth
   function (linear, or quadratic on noise-free data) of the sensor's displacement from its
   standstill pose: ``r_nb - r_b = a_b . xi(t_nb + delta)``, where ``xi`` is that displacement
   (from the arm stream by direct kinematics, main components only), ``t_nb`` the beam's
   laser-clock time and ``a_b`` an unknown per-beam sensitivity (scene geometry). For each trial
   offset ``delta`` the sensitivities are solved by linear least squares; the offset minimising the
   residual is found by a grid and bounded Brent refinement (golden section + parabolic), its
   uncertainty from the residual's curvature. Beams that jump to another surface leave the fit from
   their first jump on; gross misfits and systematically misfitting beams are dropped and the
   offset refined. A wide first window brackets the offset, tight windows (three sizes, median)
   refine it.
3. **Fit at the stops inside the motion** (with range noise): every instant where the sensor
   (nearly) stops (:func:`arm_events`: segment changes, roll reversals) gives one more estimate
   with the same model plus a per-beam constant. All estimates are combined with outlier rejection
   and a random-effects mean, whose standard error is the reported uncertainty.
4. **Whole motion** (:func:`fit_whole_motion`, ``whole_motion``): the end and stop fits see a
   few hundred profiles each, so with range noise they are good to a few ms at best. Over the
   whole motion, with the right offset, the points measured at different times lie on the same
   surfaces; with a wrong one every point moves by its own velocity times the error. The points of
   a query subset (profiles chosen where the sensor moves fastest) are matched to local planes
   (PCA of voxel means) of reference points from other times (blocks of the motion two blocks
   away), and the offset is refined by robust (Cauchy) Gauss-Newton over the point-to-plane
   residuals, ICP-like (re-matched at each offset, secant-accelerated). Its uncertainty is a
   jackknife over the time blocks plus a systematic floor. Noise averages down over the whole
   recording.

Accuracy (benchmarks/bench_cloud.py, delays 0 .. 100 ms): stages 1-3 alone give about 0.1 ms
without range noise and, with the LMS141's default noise, 0.1 .. 0.7 ms on Circle and Multiline
but 5.8 ms on the full X program (its start and end are slow translations; on other seeds they are
off by 100 ms and more). With stage 4: noise-free < 0.001 ms everywhere; with noise (seed 0, full
length) 0.16 / 0.30 / 0.16 ms on Circle / Multiline / X (reported uncertainty 0.36 / 0.28 / 0.36
ms), full X seeds 1 and 2: 0.05 / 0.83 ms (0.36 / 0.59), <= 0.34 ms at --time-scale 0.1. Stage 4
costs about 5 .. 15 s on a full program (2 busy cores).

Convention: ``rsi_delay_s`` is the delay of the arm stream behind the laser stream, i.e. arm stamp
minus laser stamp for the same physical instant; a laser-clock time is ``arm stamp - rsi_delay_s``.
On a simulated dataset it equals ``truth.arm_behind_laser_s`` (= ``--rsi-delay-ms`` / 1000 when
the laser clock offset is zero).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from slam import se3
from slam.errors import SyncError
from slam.types import Profiles

log = logging.getLogger(__name__)

_SUGGEST = "pass --offset-ms F to force an offset or --no-sync to use the stamps as they are"


class SyncOptions(BaseModel):
    """Parameters of the time synchronisation (seconds, metres)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Literal["fit", "onset"] = Field(
        "fit", description="'fit': align the laser range changes with the arm motion (sub-sample); "
                           "'onset': interpolated motion start/end crossings only")
    min_standstill_s: float = Field(0.2, gt=0, description="shortest quiet run that counts as a standstill")
    noise_sigmas: float = Field(6.0, gt=0, description="motion threshold in multiples of the quiet RMS change")
    min_motion_s: float = Field(0.04, ge=0, description="motion shorter than this inside a standstill is a blip")
    max_drift_rad_s: float = Field(2e-3, gt=0, description="a standstill's joints may drift at most this fast")
    max_drift_m_s: float = Field(2e-3, gt=0, description="a standstill's pose may drift at most this fast")
    arm_floor: float = Field(1e-6, gt=0, description="smallest arm change per sample that is motion (rad or m)")
    arm_floor_rel: float = Field(1e-3, ge=0, description="... and as a fraction of the 99th percentile change")
    laser_cap_m: float = Field(0.05, gt=0, description="per-beam range change cap of the laser change signal")
    max_offset_s: float = Field(2.0, gt=0, description="largest |offset| between the streams' standstills")
    laser_lag_max: int = Field(25, ge=1, description="largest profile lag of the laser change signal")
    fit_displacement_m: float | None = Field(
        None, gt=0, description="fit window: until the sensor moved this far (rotation times the median range); "
                                "default: 3 cm for noise-free ranges, growing with the range noise to 10 cm")
    fit_degree: int | None = Field(
        None, ge=1, le=3, description="polynomial degree of a beam's response to the motion; default 1 with "
                                     "range noise, 2 for noise-free ranges when the window has enough motion")
    fit_degree2_profiles: int = Field(10, ge=3, description="noise-free: a second-order fit needs this many "
                                                            "profiles of motion in the window")
    fit_pre_s: float = Field(0.3, gt=0, description="standstill time included before the motion in the fit")
    fit_max_window_s: float = Field(2.0, gt=0, description="longest motion part used by the fit at each end")
    fit_refine_s: float = Field(0.01, gt=0, description="offset bracket of the second, tight-window fit")
    fit_rank_tol: float = Field(0.02, gt=0, lt=1, description="motion components below this fraction of the "
                                                          "main one are left out of the fit")
    fit_min_profiles: int = Field(3, ge=1, description="the fit window covers at least this many profiles of motion")
    fit_events: bool | None = Field(
        None, description="also fit at every instant inside the motion where the sensor stops; default: with "
                          "range noise (noise-free, the two ends alone are more accurate)")
    event_speed_frac: float = Field(0.2, gt=0, lt=1, description="a stop: spot speed below this fraction of its median")
    fit_step_s: float = Field(0.002, gt=0, description="grid step of the offset search")
    whole_motion: bool = Field(
        True, description="refine the offset over the whole motion: the consistency (point-to-plane) of the "
                          "points measured at different times, built with the trial offset")
    whole_max_shift_s: float = Field(0.03, gt=0, description="the whole-motion refinement may move the estimate "
                                                             "this far; farther only if the point-to-plane scale "
                                                             "fell by 10 % (else it is discarded)")
    whole_ref_profiles: int = Field(2500, ge=50, description="whole motion: profiles in the reference clouds")
    whole_query_profiles: int = Field(1500, ge=20, description="whole motion: query profiles (chosen where the "
                                                               "sensor moves fastest)")
    whole_query_beam_stride: int = Field(4, ge=1, description="whole motion: every n-th beam of a query profile")
    whole_voxel_m: float = Field(0.02, gt=0, description="whole motion: voxel of the reference clouds")
    whole_radius_m: float = Field(0.06, gt=0, description="whole motion: neighbourhood radius of the local planes")
    whole_floor_s: float = Field(2e-4, ge=0, description="whole motion: systematic floor added to the uncertainty "
                                                         "with range noise (a tenth of it without)")
    max_disagreement_s: float = Field(
        2.5, gt=0, description="largest start/end disagreement of the coarse offsets before giving up")


@dataclass(frozen=True)
class StreamActivity:
    """Standstills and motion found in one stream (times on that stream's clock, seconds).

    standstill_start_s, standstill_end_s : (first, last) stamp of the two standstills.
    moving_s : (first motion, last motion), interpolated between samples.
    threshold, noise : motion threshold and quiet-window noise (per column for the arm,
        metres of capped mean range change for the laser).
    lag : the laser signal compares profile n with profile n - lag (1 for the arm).
    """

    stream: str
    standstill_start_s: tuple[float, float]
    standstill_end_s: tuple[float, float]
    moving_s: tuple[float, float]
    n_standstill_start: int
    n_standstill_end: int
    n_samples: int
    threshold: tuple[float, ...]
    noise: tuple[float, ...]
    lag: int = 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("standstill_start_s", "standstill_end_s", "moving_s", "threshold", "noise"):
            d[k] = [float(x) for x in d[k]]
        return d


@dataclass(frozen=True)
class SyncResult:
    """The clock offset between the arm and the laser stream and how it was found.

    rsi_delay_s : arm stamp minus laser stamp for the same instant, seconds.
    uncertainty_s : one-sigma uncertainty of ``rsi_delay_s`` (0 when forced).
    method : "fit", "onset", "forced" (--offset-ms) or "none" (--no-sync).
    arm, laser : the standstill / motion detection of each stream (None when not run).
    moving_interval_s : the motion between the standstills on the laser clock (the arm's, shifted
        by the offset: the arm sees the motion start and end more sharply than the laser), or None.
    estimates : the partial estimates (coarse start / end, fit start / end with their sigmas).
    counts : sample counts and fit sizes.
    """

    rsi_delay_s: float
    uncertainty_s: float
    method: str
    arm: StreamActivity | None = None
    laser: StreamActivity | None = None
    moving_interval_s: tuple[float, float] | None = None
    estimates: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the content of sync.json)."""
        return {
            "rsi_delay_s": float(self.rsi_delay_s),
            "rsi_delay_ms": float(self.rsi_delay_s * 1e3),
            "uncertainty_s": float(self.uncertainty_s),
            "method": self.method,
            "moving_interval_s": None if self.moving_interval_s is None else [float(x) for x in self.moving_interval_s],
            "arm": None if self.arm is None else self.arm.to_dict(),
            "laser": None if self.laser is None else self.laser.to_dict(),
            "standstills_arm_s": None if self.arm is None else
            [list(map(float, self.arm.standstill_start_s)), list(map(float, self.arm.standstill_end_s))],
            "standstills_laser_s": None if self.laser is None else
            [list(map(float, self.laser.standstill_start_s)), list(map(float, self.laser.standstill_end_s))],
            "estimates": _plain(self.estimates),
            "counts": {k: int(v) for k, v in self.counts.items()},
        }


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    return o


# --------------------------------------------------------------------------------------------
# standstill detection
# --------------------------------------------------------------------------------------------


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) indices (inclusive) of the runs of True in a 1-D boolean array."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.diff(m.astype(np.int8))
    starts = np.nonzero(d == 1)[0]
    ends = np.nonzero(d == -1)[0] - 1
    return list(zip(starts.tolist(), ends.tolist()))


def _drop_blips(moving: np.ndarray, n_min: int) -> np.ndarray:
    """Clear runs of motion shorter than ``n_min`` samples (isolated noise / quantisation flicker)."""
    if n_min <= 1:
        return moving
    out = moving.copy()
    for a, b in _runs(moving):
        if b - a + 1 < n_min:
            out[a:b + 1] = False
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


def _activity_from_signal(stream: str, stamps: np.ndarray, s: np.ndarray, lag: int, min_standstill_s: float,
                          n_blip: int, drift_ok, threshold: tuple, noise: tuple, label: str,
                          near: tuple | None = None, max_offset_s: float = 0.0) -> StreamActivity:
    """Standstills from the normalised change signal ``s`` (pairs n = lag..M-1 compare n-lag, n).

    ``s[k]`` belongs to pair n = k + lag; ``s > 1`` is motion. ``drift_ok(i0, i1)`` says whether the
    samples i0..i1 (a candidate standstill) are really still. With ``near`` = (start, end) intervals
    of the other stream, only runs within ``max_offset_s`` of them count (a run in the middle of
    the motion, where the profiles happen not to change, is not the end standstill).
    """
    M = len(stamps)
    moving = ~(s <= 1.0)  # NaN (no data) counts as motion: a standstill needs evidence
    if not moving.any():
        raise SyncError(f"the {label} never moves (no change above its noise threshold); {_SUGGEST}")
    moving = _drop_blips(moving, n_blip)
    cand = []
    for a, b in _runs(~moving):
        i0, i1 = a, b + lag  # samples covered: pairs a..b compare samples a..b+lag
        if stamps[i1] - stamps[i0] >= min_standstill_s - 1e-9 and drift_ok(i0, i1):
            cand.append((a, b, i0, i1))
    if not cand:
        raise SyncError(
            f"no standstill of at least {min_standstill_s:g} s found in the {label}: the motion sync needs "
            f"the arm to stand still before and after the motion; {_SUGGEST}")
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
            f"one before and one after the motion; {_SUGGEST}")
    (a0, b0, i00, i01), (a1, b1, i10, i11) = cand[0], cand[-1]
    # first motion: between pair b0 (still, sample b0+lag) and pair b0+1 (moving)
    k0, k1 = b0, b0 + 1
    t_on = _crossing(stamps[k0 + lag], s[k0], stamps[k1 + lag], s[k1]) if k1 < len(s) else stamps[k0 + lag]
    # last motion: pair a1 is still (samples a1..a1+lag equal), pair a1-1 moving (sample a1-1 differs)
    j0, j1 = a1 - 1, a1
    t_off = _crossing(stamps[j0], s[j0], stamps[j1], s[j1]) if j0 >= 0 else stamps[j1]
    return StreamActivity(
        stream=stream,
        standstill_start_s=(float(stamps[i00]), float(stamps[i01])),
        standstill_end_s=(float(stamps[i10]), float(stamps[i11])),
        moving_s=(float(t_on), float(t_off)),
        n_standstill_start=int(i01 - i00 + 1),
        n_standstill_end=int(i11 - i10 + 1),
        n_samples=int(M),
        threshold=tuple(float(x) for x in threshold),
        noise=tuple(float(x) for x in noise),
        lag=int(lag),
    )


def _window_len(stamps: np.ndarray, seconds: float, n_min: int = 3) -> int:
    dt = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1.0
    return max(n_min, int(round(seconds / max(dt, 1e-9))))


def _pose_features(T: np.ndarray) -> np.ndarray:
    """(M-1, 6) per-sample pose change: translation (m) and rotation vector (rad) between samples."""
    dp = np.diff(T[:, :3, 3], axis=0)
    R = T[:, :3, :3]
    dw = se3.rotvec_from_R(np.einsum("mji,mjk->mik", R[:-1], R[1:]))
    return np.concatenate([dp, dw], axis=1)


def detect_arm_activity(stamps_s: np.ndarray, *, q_rad: np.ndarray | None = None,
                        T_base_flange: np.ndarray | None = None, options: SyncOptions | None = None,
                        label: str = "arm stream") -> StreamActivity:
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
    o = options or SyncOptions()
    t = np.asarray(stamps_s, dtype=float)
    if len(t) < 4:
        raise SyncError(f"the {label} has {len(t)} samples, too few to find standstills; {_SUGGEST}")
    if q_rad is not None:
        X = np.asarray(q_rad, dtype=float)
        d = np.abs(np.diff(X, axis=0))
        groups = [np.arange(X.shape[1])]
        cum = np.concatenate([np.zeros((1, X.shape[1])), np.cumsum(np.diff(X, axis=0), axis=0)])
        drift_lim = o.max_drift_rad_s
    elif T_base_flange is not None:
        dX = _pose_features(np.asarray(T_base_flange, dtype=float))
        d = np.abs(dX)
        groups = [np.arange(3), np.arange(3, 6)]  # metres, radians
        cum = np.concatenate([np.zeros((1, 6)), np.cumsum(dX, axis=0)])
        drift_lim = o.max_drift_m_s
    else:
        raise SyncError(f"the {label} has neither joints nor poses")
    bad = ~np.isfinite(d)
    # floors: an absolute one (1e-6 rad or m per sample, below encoder resolution) and one relative
    # to the program's own motion (a simulated or servoed arm creeps and twitches by micro-radians
    # while it "stands"; what matters is the motion against the program's)
    floors = np.full(d.shape[1], o.arm_floor)
    for g in groups:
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
        seg = d[k_quiet[c]:k_quiet[c] + w, c]
        pos = seg[seg > 0]
        quantum[c] = pos.min() if pos.size else 0.0
    sigma = np.where(np.isfinite(sigma), sigma, np.inf)
    # even the quietest window moves steadily: there is no standstill at all
    a_q = k_quiet
    dur_q = np.maximum(t[np.minimum(a_q + w, len(t) - 1)] - t[a_q], 1e-9)
    net_q = np.abs(cum[np.minimum(a_q + w, len(t) - 1), np.arange(d.shape[1])] - cum[a_q, np.arange(d.shape[1])])
    speed_q = net_q / dur_q
    if np.any(speed_q > drift_lim):
        c = int(np.argmax(speed_q / drift_lim))
        raise SyncError(
            f"no standstill found in the {label}: even its quietest {w * np.median(np.diff(t)):.2f} s keep moving "
            f"(column {c}: {speed_q[c]:.3g} per s); the motion sync needs the arm to stand still before and after "
            f"the motion; {_SUGGEST}")
    thr = np.maximum.reduce([o.noise_sigmas * sigma, 1.5 * quantum, floors])
    s = np.max(np.where(bad, np.inf, d / thr), axis=1)

    def drift_ok(i0: int, i1: int) -> bool:
        dur = max(t[i1] - t[i0], 1e-9)
        net = np.abs(cum[i1] - cum[i0])
        return bool(np.all(net <= np.maximum(drift_lim * dur, 3 * thr)))

    n_blip = _window_len(t, o.min_motion_s, n_min=2)
    return _activity_from_signal("arm", t, s, 1, o.min_standstill_s, n_blip, drift_ok, tuple(thr), tuple(sigma),
                                 label)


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
        dr = np.abs(r[a + lag:b + lag] - r[a:b])
        ok = np.isfinite(dr)
        n_ok = ok.sum(axis=1)
        tot = np.sum(np.where(ok, np.minimum(dr, cap_m), 0.0), axis=1, dtype=np.float64)
        out[a:b] = np.where(n_ok >= min_common, tot / np.maximum(n_ok, 1), np.nan)
    return out


def detect_laser_activity(profiles: Profiles, *, options: SyncOptions | None = None, lag: int = 1,
                          min_standstill_s: float | None = None, label: str = "laser stream",
                          near: tuple | None = None) -> StreamActivity:
    """Start and end standstill of the laser stream: profiles unchanged against ``lag`` profiles back.

    The change signal (:func:`laser_change`) is the capped mean over the beams valid in both
    profiles of the range change (robust to dropouts, NaN and flickering mixed pixels); its
    threshold is derived from the signal's level and spread in its quietest window (the range noise
    sets the standstill level: about 1.13 sigma for Gaussian noise of sigma per beam). A lag > 1
    makes slow motions visible above the noise (the change grows with the lag, the noise does not).
    ``near`` = the arm's (start, end) standstills: only laser standstills within
    ``options.max_offset_s`` of them count.
    """
    o = options or SyncOptions()
    t = profiles.stamps_s
    if len(t) < lag + 4:
        raise SyncError(f"the {label} has {len(t)} profiles, too few to find standstills; {_SUGGEST}")
    m = laser_change(profiles, lag, cap_m=o.laser_cap_m)
    mss = o.min_standstill_s if min_standstill_s is None else min_standstill_s
    w = min(_window_len(t, 0.5 * mss), len(m))
    mm = np.where(np.isfinite(m), m, np.inf)
    mean = _rolling_mean(mm, w)
    mean2 = _rolling_mean(np.where(np.isfinite(m), m * m, np.inf), w)
    k = int(np.argmin(mean))
    level = float(mean[k])
    if not np.isfinite(level):
        raise SyncError(f"the {label} has no window of {w} profiles with valid ranges; {_SUGGEST}")
    spread = float(np.sqrt(max(mean2[k] - level * level, 0.0)))
    # the spread of a few samples is itself noisy: never below the spread of the mean of n Gaussian
    # |dr| values (dr ~ N(0, s^2): mean |dr| = 0.798 s, std 0.603 s, i.e. 0.756 level / sqrt(n))
    n_common = float(np.median(np.sum(np.isfinite(profiles.ranges_m), axis=1)))
    spread = max(spread, 0.756 * level / np.sqrt(max(n_common, 1.0)))
    thr = level + o.noise_sigmas * spread + 1e-4  # +0.1 mm: noise-free data
    s = m / thr

    r = profiles.ranges_m

    def drift_ok(i0: int, i1: int) -> bool:
        # a standstill must not creep: the profiles a quarter into the run and a quarter before its
        # end agree like neighbours do (the run's own ends may touch a slowly starting motion)
        q = (i1 - i0) // 4
        dr = np.abs(r[i1 - q].astype(float) - r[i0 + q].astype(float))
        dr = dr[np.isfinite(dr)]
        return bool(dr.size >= 10 and np.mean(np.minimum(dr, o.laser_cap_m)) <= thr)

    n_blip = _window_len(t, o.min_motion_s, n_min=2)
    return _activity_from_signal("laser", t, s, lag, mss, n_blip, drift_ok, (thr,), (level,), label,
                                 near=near, max_offset_s=o.max_offset_s)


# --------------------------------------------------------------------------------------------
# the offset
# --------------------------------------------------------------------------------------------


def _displacement(T_ref: np.ndarray, T: np.ndarray, lever_m: float) -> np.ndarray:
    """(M, 6) sensor displacement from T_ref in the reference sensor frame: translation (m), rotation
    vector times ``lever_m`` (m: the spot displacement at that range)."""
    R0 = T_ref[:3, :3]
    dp = (T[:, :3, 3] - T_ref[:3, 3]) @ R0
    dw = se3.rotvec_from_R(np.einsum("ji,mjk->mik", R0, T[:, :3, :3]))
    return np.concatenate([dp, lever_m * dw], axis=1)


@dataclass(frozen=True)
class _EndFit:
    delta_s: float
    sigma_s: float
    n_profiles: int
    n_beams: int
    n_entries: int
    rank: int
    rms_m: float
    degree: int = 1


def _strict(t: np.ndarray, *arrays: np.ndarray):
    """Drop samples whose stamp does not increase (duplicates from a clamped / repeated stream)."""
    keep = np.concatenate([[True], np.diff(t) > 0])
    if not keep.all():
        keep = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
    return (t[keep],) + tuple(a[keep] for a in arrays)


def _max_steps(spline, tb: np.ndarray, lo: float, hi: float, k: int, delta0: float, h: float) -> np.ndarray:
    """(Nw-1, B) largest motion between consecutive profiles (per beam) over offsets delta0 +- h."""
    dx = np.zeros((tb.shape[0] - 1, tb.shape[1]))
    for dd in (delta0 - h, delta0, delta0 + h):
        Xd = spline(np.clip(tb + dd, lo, hi).ravel()).reshape(tb.shape + (k,))
        dx = np.maximum(dx, np.linalg.norm(np.diff(Xd, axis=0), axis=-1))
    return dx


def _fit_end(profiles: Profiles, arm_t: np.ndarray, T_bs: np.ndarray, arm: StreamActivity, side: str,
             delta0: float, h: float, o: SyncOptions, disp_m: float | None = None, degree: int = 1,
             truncate: bool = False, liberal: bool = False, trace: list | None = None) -> _EndFit | None:
    """Offset estimate from one end of the motion (``side`` = "start" or "end"); None if unusable.

    ``delta0`` +- ``h`` brackets the offset; the laser window covers the motion until the sensor
    moved ``disp_m`` (default ``o.fit_displacement_m``) for every offset of the bracket. Each beam's
    range change is a polynomial of ``degree`` in the main motion coordinate (plus linear terms in
    the others); with ``truncate`` a beam's entries after its first misfit (the beam left its
    surface) are dropped.
    """
    D = (o.fit_displacement_m or 0.03) if disp_m is None else disp_m
    B = profiles.n_beams
    sweep = (B - 1) * profiles.beam_dt_s
    lt = profiles.stamps_s
    if side == "start":
        still = arm.standstill_start_s
        onset = arm.moving_s[0]
        i_ref = int(np.clip(np.searchsorted(arm_t, onset, side="right") - 1, 0, len(arm_t) - 1))
    else:
        still = arm.standstill_end_s
        onset = arm.moving_s[1]
        i_ref = int(np.clip(np.searchsorted(arm_t, onset, side="left"), 0, len(arm_t) - 1))
    sgn = 1.0 if side == "start" else -1.0  # direction from the standstill into the motion
    # reference laser profile: surely still for every offset of the bracket
    if side == "start":
        ref = (lt >= still[0] - delta0 + h) & (lt + sweep <= onset - delta0 - h - 1e-3)
    else:
        ref = (lt >= onset - delta0 + h + 1e-3) & (lt + sweep <= still[1] - delta0 - h)
    if not ref.any():
        log.info("sync fit (%s): no laser profile surely inside the standstill", side)
        return None
    n_ref = int(ref.sum())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r_ref = np.nanmedian(profiles.ranges_m[ref].astype(float), axis=0)
    lever = float(np.clip(np.nanmedian(r_ref) if np.isfinite(r_ref).any() else 1.0, 0.5, 10.0))
    # sensor displacement from the standstill pose over the arm samples around the onset
    pre = min(o.fit_pre_s, 0.5 * (still[1] - still[0]))
    if side == "start":
        sel = (arm_t >= onset - pre - h - 0.1) & (arm_t <= onset + o.fit_max_window_s + h + 0.1)
    else:
        sel = (arm_t >= onset - o.fit_max_window_s - h - 0.1) & (arm_t <= onset + pre + h + 0.1)
    idx = np.nonzero(sel)[0]
    if len(idx) < 6:
        return None
    at = arm_t[idx]
    xi = _displacement(T_bs[i_ref], T_bs[idx], lever)
    still_part = (at - onset) * sgn < 0
    if still_part.any():
        xi = xi - np.median(xi[still_part], axis=0)  # the standstill's own mean pose is the zero
    dist = np.linalg.norm(xi, axis=1)
    moving_part = (at - onset) * sgn >= 0
    if not moving_part.any():
        return None
    far = moving_part & (dist > D)
    if far.any():
        t_lim = at[far][0] if side == "start" else at[far][-1]
    else:
        t_lim = at[moving_part][-1] if side == "start" else at[moving_part][0]
    min_span = o.fit_min_profiles * float(np.median(np.diff(lt)))
    if side == "start":
        t_lim = min(max(t_lim, onset + min_span), onset + o.fit_max_window_s)
        win_arm = (onset - pre, t_lim)
    else:
        t_lim = max(min(t_lim, onset - min_span), onset - o.fit_max_window_s)
        win_arm = (t_lim, onset + pre)
    # principal directions of the motion in the window (near the onset it is nearly 1-D)
    in_win = (at >= win_arm[0]) & (at <= win_arm[1])
    _, sv, Vt = np.linalg.svd(xi[in_win], full_matrices=False)
    if sv.size == 0 or sv[0] <= 0:
        return None
    k = int(np.sum(sv > o.fit_rank_tol * sv[0]))
    E = Vt[:k].T  # (6, k)
    xe = xi @ E
    if np.median(xe[in_win & moving_part, 0]) < 0:
        xe[:, 0] = -xe[:, 0]  # main coordinate positive into the motion (polynomial terms)
    at_s, xiE = _strict(at, xe)
    spline = CubicSpline(at_s, xiE, axis=0, extrapolate=False)
    # laser window (fixed for every trial offset): the arm window seen through every offset
    if liberal:  # every offset of the bracket sees the motion (some see more than the linear part)
        win = (lt >= win_arm[0] - delta0 - h) & (lt + sweep <= win_arm[1] - delta0 + h)
    elif side == "start":
        win = (lt >= win_arm[0] - delta0 - h) & (lt + sweep <= win_arm[1] - delta0 - h)
    else:
        win = (lt >= win_arm[0] - delta0 + h) & (lt + sweep <= win_arm[1] - delta0 + h)
    n_idx = np.nonzero(win)[0]
    if len(n_idx) < 4:
        return None
    tb = lt[n_idx, None] + np.arange(B)[None, :] * profiles.beam_dt_s  # (Nw, B) laser-clock beam times
    y = profiles.ranges_m[n_idx].astype(float) - r_ref[None, :]
    w = np.isfinite(y) & (np.abs(np.nan_to_num(y, nan=0.0)) < 0.5)  # a jump to another surface is not smooth
    y = np.where(w, y, 0.0)
    lo, hi = at_s[0], at_s[-1]
    # beams that cross an edge leave the fit from their first jump on (going away from the standstill)
    if n_ref >= 3:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            sig_r = float(np.nanmedian(np.nanstd(profiles.ranges_m[ref].astype(float), axis=0)))
    else:
        sig_r = 0.0
    dx = _max_steps(spline, tb, lo, hi, k, delta0, h)
    yr = profiles.ranges_m[n_idx].astype(float)
    w &= ~_jump_mask(yr, dx, sig_r, 0 if side == "start" else len(n_idx) - 1)
    y = np.where(w, y, 0.0)
    if degree <= 0:  # auto: a second-order response needs enough profiles of motion to be told apart
        n_moving = int(np.sum((lt[n_idx] + 0.5 * sweep + delta0 - onset) * sgn > 0))
        degree = 2 if n_moving >= o.fit_degree2_profiles else 1
    return _solve_offset(tb, y, w, spline, lo, hi, k, degree, D, delta0, h, o, len(n_idx), trace=trace,
                         truncate=("forward" if side == "start" else "backward") if truncate else None)


def _jump_mask(yr: np.ndarray, dx: np.ndarray, sig_r: float, anchor: int) -> np.ndarray:
    """Entries (Nw, B) off their surface: beyond a beam's first jump, going out from row ``anchor``.

    A beam that crosses an edge jumps to another surface: its range changes between two profiles by
    far more than the sensor moved (``dx`` (Nw-1, B), the largest displacement between the two
    profiles over the offsets tried). The test does not depend on the trial offset, so every offset
    sees the same data.
    """
    Nw, B = yr.shape
    jump = np.abs(np.diff(yr, axis=0)) > 10.0 * dx + 6.0 * np.sqrt(2.0) * sig_r + 2e-3
    jump = np.nan_to_num(jump, nan=False).astype(bool)  # (Nw-1, B): between rows i and i+1
    off = np.zeros((Nw, B), bool)
    if anchor < Nw - 1:  # rows after the anchor: off from the first jump on
        off[anchor + 1:] = np.maximum.accumulate(jump[anchor:], axis=0)
    if anchor > 0:  # rows before the anchor, going backwards
        off[:anchor] = np.maximum.accumulate(jump[:anchor][::-1], axis=0)[::-1]
    return off


def _solve_offset(tb: np.ndarray, y: np.ndarray, w: np.ndarray, spline, lo: float, hi: float, k: int,
                  degree: int, D: float, delta0: float, h: float, o: SyncOptions, n_profiles: int,
                  trace: list | None = None, intercept: bool = False, truncate: str | None = None) -> _EndFit:
    """The offset minimising the per-beam fit of range changes ``y`` (Nw, B) to the motion.

    tb : (Nw, B) laser-clock beam times; w : valid entries; spline(t) -> (.., k) motion coordinates at
    arm times, defined on [lo, hi]; the model of a beam is a polynomial of ``degree`` in the first
    coordinate plus linear terms in the others (plus a constant with ``intercept``). The offset is
    searched in ``delta0`` +- ``h`` (grid, then bounded Brent), refined after robust passes.
    """
    n_par = degree + k - 1 + (1 if intercept else 0)

    def design(delta: float) -> np.ndarray:
        ta = np.clip(tb + delta, lo, hi)
        X = spline(ta.ravel()).reshape(tb.shape + (k,))
        cols = [X[..., :1]]
        if degree > 1:
            x1 = X[..., :1]
            cols += [x1 * (x1 / D) ** (j - 1) for j in range(2, degree + 1)]
        cols.append(X[..., 1:])
        if intercept:
            cols.append(np.ones(tb.shape + (1,)))
        return np.concatenate(cols, axis=-1)

    def solve(delta: float, wm: np.ndarray, every: bool = False):
        """Residuals of the per-beam fit on the entries of ``wm`` (of every valid entry with ``every``)."""
        X0 = design(delta)
        X = X0 * wm[..., None]
        A = np.einsum("nbi,nbj->bij", X, X)
        g = np.einsum("nbi,nb->bi", X, y * wm)
        ridge = 1e-12 + 1e-9 * np.trace(A, axis1=1, axis2=2)
        A = A + ridge[:, None, None] * np.eye(n_par)
        a = np.linalg.solve(A, g[..., None])[..., 0]
        r = y - np.einsum("nbi,bi->nb", X0, a)
        return r * (w if every else wm)

    def cost(delta: float, wm: np.ndarray) -> float:
        r = solve(delta, wm)
        return float(np.sum(r * r))

    def search(center: float, half: float, wm: np.ndarray) -> float:
        step = max(o.fit_step_s, 2 * half / 400)
        grid = center + np.arange(-half, half + 0.5 * step, step)
        c = np.array([cost(d, wm) for d in grid])
        if trace is not None:
            trace.append((grid, c))
        i = int(np.argmin(c))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        if b - a <= 0:
            return float(grid[i])
        r = minimize_scalar(lambda d: cost(d, wm), bounds=(a, b), method="bounded", options={"xatol": 1e-6})
        return float(r.x) if r.fun <= c[i] else float(grid[i])

    wm = w.astype(float)
    d1 = search(delta0, h, wm)
    # robust passes: drop gross misfits (a beam jumping to another surface, mixed pixels) and beams
    # whose misfit is large against their own signal (a corner or silhouette inside the window);
    # the thresholds stay far above the misfit a small offset error causes, which carries the
    # information. The scale comes from the entries that carry motion (the standstill ones fit
    # exactly).
    d2 = d1
    for _ in range(2):
        res = solve(d2, wm, every=True)
        moving_entries = w & (np.abs(y) > 1e-3)
        rv = np.abs(res[moving_entries]) if moving_entries.any() else np.abs(res[w])
        if not rv.size:
            break
        scale = 1.4826 * float(np.median(rv))
        bad = w & (np.abs(res) > max(4.0 * scale, 0.01))
        if truncate:  # a beam that left its surface stays off it: drop the rest of its motion
            bad = np.maximum.accumulate(bad, axis=0) if truncate == "forward" else \
                np.maximum.accumulate(bad[::-1], axis=0)[::-1]
        keep = w & ~bad
        frac = keep.sum(axis=0) / np.maximum(w.sum(axis=0), 1)
        keep &= (frac >= (0.3 if truncate else 0.7))[None, :]
        cnt = np.maximum(keep.sum(axis=0), 1)
        rb = np.sqrt(np.sum(np.where(keep, res * res, 0.0), axis=0) / cnt)
        ry = np.sqrt(np.sum(np.where(keep, y * y, 0.0), axis=0) / cnt)
        ratio = rb / (ry + scale + 1e-9)
        has = keep.any(axis=0)
        if has.any():
            keep &= (ratio <= max(5.0 * float(np.median(ratio[has])), 0.05))[None, :]
        if keep.sum() <= 0.3 * w.sum():
            break
        wm = keep.astype(float)
        d2 = search(d2, max(5 * o.fit_step_s, 0.01), wm)
    n_used = int(wm.sum())
    beams_used = int(np.sum(wm.sum(axis=0) > 0))
    c0 = cost(d2, wm)
    e = 5e-4
    curv = (cost(d2 + e, wm) + cost(d2 - e, wm) - 2 * c0) / (e * e)
    dof = max(n_used - beams_used * n_par - 1, 1)
    var_res = c0 / dof
    sigma = float(np.sqrt(2 * var_res / curv)) if curv > 0 else float("inf")
    return _EndFit(delta_s=d2, sigma_s=sigma, n_profiles=int(n_profiles), n_beams=beams_used,
                   n_entries=n_used, rank=k, rms_m=float(np.sqrt(var_res)), degree=degree)


def arm_events(arm_t: np.ndarray, T_bs: np.ndarray, moving_s: tuple[float, float], *, lever_m: float = 2.0,
               speed_frac: float = 0.2, margin_s: float = 0.3, min_gap_s: float = 0.6,
               max_events: int = 12) -> np.ndarray:
    """Arm-clock times (E,) inside the motion where the sensor (nearly) stops: a segment ends and
    the next begins, or the wrist roll reverses.

    The spot speed (translation speed plus ``lever_m`` times the angular speed) has a local minimum
    there below ``speed_frac`` of its median over the motion. Like the start and the end of the
    motion, each such instant is a sharp feature that the laser sees; the sync fits the offset there
    too. At most ``max_events``, evenly spread, at least ``min_gap_s`` apart.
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
    from scipy.ndimage import minimum_filter1d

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


def _fit_event(profiles: Profiles, arm_t: np.ndarray, T_bs: np.ndarray, t_e: float, delta0: float, h: float,
               o: SyncOptions, D: float, degree: int, sig_r: float) -> _EndFit | None:
    """Offset estimate at an instant ``t_e`` (arm clock) where the sensor (nearly) stops inside the
    motion: the range of every beam around it, up to a constant, follows the sensor's displacement
    from its pose at ``t_e`` on both sides (conservative window for every offset of the bracket)."""
    B = profiles.n_beams
    sweep = (B - 1) * profiles.beam_dt_s
    lt = profiles.stamps_s
    W = o.fit_max_window_s
    sel = (arm_t >= t_e - W - h - 0.1) & (arm_t <= t_e + W + h + 0.1)
    idx = np.nonzero(sel)[0]
    if len(idx) < 8:
        return None
    at = arm_t[idx]
    n_c = int(np.clip(np.searchsorted(lt, t_e - delta0), 0, len(lt) - 1))
    rc = profiles.ranges_m[n_c].astype(float)
    lever = float(np.clip(np.nanmedian(rc) if np.isfinite(rc).any() else 1.0, 0.5, 10.0))
    i_e = int(idx[np.argmin(np.abs(at - t_e))])
    xi = _displacement(T_bs[i_e], T_bs[idx], lever)
    dist = np.linalg.norm(xi, axis=1)
    min_span = o.fit_min_profiles * float(np.median(np.diff(lt)))
    before, after = at < t_e, at >= t_e
    far_b, far_a = before & (dist > D), after & (dist > D)
    t_lo = at[far_b][-1] if far_b.any() else at[0]
    t_hi = at[far_a][0] if far_a.any() else at[-1]
    t_lo = max(min(t_lo, t_e - min_span - h), t_e - W)
    t_hi = min(max(t_hi, t_e + min_span + h), t_e + W)
    in_win = (at >= t_lo) & (at <= t_hi)
    _, sv, Vt = np.linalg.svd(xi[in_win] - xi[in_win].mean(axis=0), full_matrices=False)
    if sv.size == 0 or sv[0] <= 0:
        return None
    k = int(min(np.sum(sv > o.fit_rank_tol * sv[0]), 3))
    xe = xi @ Vt[:k].T
    at_s, xiE = _strict(at, xe)
    spline = CubicSpline(at_s, xiE, axis=0, extrapolate=False)
    lo, hi = at_s[0], at_s[-1]
    win = (lt >= t_lo - delta0 + h) & (lt + sweep <= t_hi - delta0 - h)
    n_idx = np.nonzero(win)[0]
    if len(n_idx) < 5:
        return None
    tb = lt[n_idx, None] + np.arange(B)[None, :] * profiles.beam_dt_s
    yr = profiles.ranges_m[n_idx].astype(float)
    anchor = int(np.argmin(np.abs(lt[n_idx] + 0.5 * sweep + delta0 - t_e)))
    y = yr - yr[anchor][None, :]
    w = np.isfinite(y) & (np.abs(np.nan_to_num(y, nan=0.0)) < 0.5)
    w &= ~_jump_mask(yr, _max_steps(spline, tb, lo, hi, k, delta0, h), sig_r, anchor)
    y = np.where(w, y, 0.0)
    return _solve_offset(tb, y, w, spline, lo, hi, k, max(1, degree), D, delta0, h, o, len(n_idx),
                         intercept=True)


def _voxel_means(p: np.ndarray, F: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Means of the points p (P, 3) and of their features F (P, m) per voxel of ``voxel_m``."""
    key = np.floor(p / voxel_m).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    _, inv, cnt = np.unique((key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2], return_inverse=True,
                            return_counts=True)
    inv = inv.ravel()
    P = np.stack([np.bincount(inv, p[:, i]) for i in range(3)], 1) / cnt[:, None]
    V = np.stack([np.bincount(inv, F[:, i]) for i in range(F.shape[1])], 1) / cnt[:, None]
    return P, V


@dataclass(frozen=True)
class WholeFit:
    """Result of :func:`fit_whole_motion` (seconds)."""

    delta_s: float
    sigma_s: float
    converged: bool
    n_iterations: int
    n_residuals: int
    n_blocks: int
    scale_m: float
    scale_start_m: float
    range_bias_m: float
    steps_s: tuple[float, ...]


def fit_whole_motion(profiles: Profiles, arm_t: np.ndarray, T_bs: np.ndarray, delta0: float,
                     span_s: tuple[float, float], options: SyncOptions | None = None,
                     max_iter: int = 8) -> WholeFit | None:
    """Offset (arm stamp - laser stamp) from the consistency of the points over the whole motion.

    Parameters
    ----------
    profiles : the laser stream.
    arm_t : (M,) arm stamps, seconds; T_bs : (M, 4, 4) sensor poses in the base frame at them.
    delta0 : starting offset, seconds.
    span_s : laser-clock interval of the profiles used (the motion plus a little standstill).

    Returns
    -------
    :class:`WholeFit`, or None when too few points match local planes.

    The points are built at their own beam time (C2 spline through the arm poses) with the trial
    offset. The span is cut into 100 blocks (0.1 .. 2 s); reference points (every 2nd beam of
    ``whole_ref_profiles`` evenly spread profiles) of the blocks of class c (block index mod 4)
    are voxel-averaged, and each query point of class c + 2 (every ``whole_query_beam_stride``-th
    beam of ``whole_query_profiles`` profiles, denser where the spot speed is high) is matched to
    its nearest voxel, i.e. against points measured at least one block earlier or later. The
    voxel's plane is the PCA of its reference neighbourhood (``whole_radius_m``; corners and
    lines are skipped). The residual is the query's distance to that plane; its derivatives are the
    normal components of the difference of the velocities (point by offset) and of the beam
    directions (point by a constant range bias, a nuisance parameter: a range bias moves points
    seen from different viewpoints differently and would otherwise bias the offset). Cauchy-
    weighted Gauss-Newton on the fixed matching, then re-matched at the new offset; where the
    matching partly follows the points, the step undershoots, and the secant slope of the step
    against the offset rescales it (only from moves far above the noise). Converged when the step
    is a quarter of the standard error (or the last three landings agree within two). The standard
    error is a delete-one-block jackknife (neighbouring residuals share their planes).
    """
    o = options or SyncOptions()
    ip = se3.SplinePoseInterpolator(arm_t, T_bs)
    lt = profiles.stamps_s
    B = profiles.n_beams
    sweep = (B - 1) * profiles.beam_dt_s
    sel = np.nonzero((lt >= span_s[0]) & (lt + sweep <= span_s[1]))[0]
    if len(sel) < 20:
        return None
    t0 = lt[sel[0]]
    Tb = float(np.clip((lt[sel[-1]] - t0) / 100.0, 0.1, 2.0))
    ref_n = sel[::max(1, len(sel) // o.whole_ref_profiles)]
    # queries where the sensor moves fastest (spot speed at 2 m): the offset moves the points most there
    if len(sel) <= o.whole_query_profiles:
        q_n = sel
    else:
        tm = lt[sel] + 0.5 * sweep + delta0
        Ta, Tc = ip.poses(tm - 0.01), ip.poses(tm + 0.01)
        spd = np.linalg.norm(Tc[:, :3, 3] - Ta[:, :3, 3], axis=1) + 2.0 * se3.rotation_angle(
            np.einsum("nji,njk->nik", Ta[:, :3, :3], Tc[:, :3, :3]))
        cw = np.cumsum(spd + 0.2 * np.median(spd) + 1e-12)
        cw /= cw[-1]
        q = (np.arange(o.whole_query_profiles) + 0.5) / o.whole_query_profiles
        q_n = sel[np.unique(np.minimum(np.searchsorted(cw, q), len(sel) - 1))]
    ca, sa = np.cos(profiles.angles_rad), np.sin(profiles.angles_rad)

    def local(nidx: np.ndarray, stride: int, first: int):
        b = np.arange(first, B, stride)
        r = profiles.ranges_m[np.ix_(nidx, b)].astype(float)
        nn, bb = np.nonzero(np.isfinite(r) & (r > 0.05))  # (a zero range has no direction)
        rr, n_, b_ = r[nn, bb], nidx[nn], b[bb]
        loc = np.stack([rr * ca[b_], rr * sa[b_], np.zeros_like(rr)], 1)
        return loc, lt[n_] + b_ * profiles.beam_dt_s, np.floor((lt[n_] - t0) / Tb).astype(np.int64)

    Lr, tr, br = local(ref_n, 2, 0)
    Lq, tq, bq = local(q_n, o.whole_query_beam_stride, 1)
    Ur = Lr / np.linalg.norm(Lr, axis=1, keepdims=True)  # beam directions (sensor frame)
    Uq = Lq / np.linalg.norm(Lq, axis=1, keepdims=True)
    eps = 1e-3

    def world(L: np.ndarray, U: np.ndarray, t: np.ndarray, d: float, beta: float):
        """Points (P, 3) with ranges + beta, their derivative by the offset (P, 3), world beam directions."""
        o_, v_ = ip.rays(t + d, L + beta * U)
        o1, v1 = ip.rays(t + d + eps, L + beta * U)  # forward difference: plenty for a derivative
        p = o_ + v_
        return p, (o1 + v1 - p) / eps, v_ / np.linalg.norm(v_, axis=1, keepdims=True)

    def residuals(d: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """Point-to-plane residuals (Q,) (NaN: no plane) and their derivatives (Q, 2) by offset, range bias."""
        Pr, Jr, Ur_w = world(Lr, Ur, tr, d, beta)
        Pq, Jq, Uq_w = world(Lq, Uq, tq, d, beta)
        res = np.full(len(Pq), np.nan)
        jac = np.zeros((len(Pq), 2))
        k = 20
        for c in range(4):
            mr = (br % 4) == c
            qi = np.nonzero((bq % 4) == (c + 2) % 4)[0]
            if mr.sum() < 50 or not qi.size:
                continue
            V, VF = _voxel_means(Pr[mr], np.concatenate([Jr[mr], Ur_w[mr]], axis=1), o.whole_voxel_m)
            tree = cKDTree(V)
            dq, iq = tree.query(Pq[qi], k=1, distance_upper_bound=0.5 * o.whole_radius_m, workers=-1)
            hit = np.isfinite(dq)
            qi, iq = qi[hit], iq[hit]
            if not qi.size:
                continue
            # local planes of the reference itself, around each voxel hit (not around the query: the
            # neighbours nearest to a noisy query lie on its side of the surface and would pull the
            # plane after it)
            uv, iu = np.unique(iq, return_inverse=True)
            dist, ii = tree.query(V[uv], k=k, distance_upper_bound=o.whole_radius_m, workers=-1)
            ok = np.isfinite(dist)
            nok = ok.sum(axis=1)
            ii = np.where(ok, ii, 0)
            wk = ok.astype(float)[..., None]
            den = np.maximum(nok, 1)[:, None]
            X = V[ii]
            m = np.sum(X * wk, axis=1) / den
            mF = np.sum(VF[ii] * wk, axis=1) / den
            D = (X - m[:, None]) * wk
            ev, evec = np.linalg.eigh(np.einsum("qki,qkj->qij", D, D) / den[..., None])
            good_v = (nok >= 6) & (ev[:, 0] < 0.3 * ev[:, 1])  # a plane, not a corner or a line
            good = good_v[iu]
            iu, qg = iu[good], qi[good]
            n_q = evec[iu, :, 0]
            res[qg] = np.einsum("qi,qi->q", n_q, Pq[qg] - m[iu])
            jac[qg, 0] = np.einsum("qi,qi->q", n_q, Jq[qg] - mF[iu, :3])
            jac[qg, 1] = np.einsum("qi,qi->q", n_q, Uq_w[qg] - mF[iu, 3:])
        return res, jac

    # state: offset and a range bias (a constant range error moves the points along their beams,
    # differently from different viewpoints; left out, it would bias the offset)
    d, beta = float(delta0), 0.0
    hist: list[tuple[float, float]] = []
    kap, converged, se = 1.0, False, float("inf")
    ends: list[float] = []  # where each step lands
    for _ in range(max_iter):
        r, J = residuals(d, beta)
        ok = np.isfinite(r)
        if ok.sum() < 200:
            return None
        r, J, blk = r[ok], J[ok], bq[ok]
        scale = 1.4826 * float(np.median(np.abs(r)))
        if not hist:
            scale0 = scale
        c = 3.0 * max(scale, 1e-5)
        x = np.zeros(2)
        for _ in range(5):  # IRLS on the fixed matching
            e = r + J @ x
            wts = 1.0 / (1.0 + (e / c) ** 2)
            A = np.einsum("q,qi,qj->ij", wts, J, J) + 1e-12 * np.eye(2)
            if A[0, 0] <= 0:
                return None
            x -= np.linalg.solve(A, J.T @ (wts * e))
        dd = float(x[0])
        hist.append((d, dd))
        # jackknife over the time blocks (neighbouring residuals share their reference planes)
        e = r + J @ x
        wts = 1.0 / (1.0 + (e / c) ** 2)
        ub, bi = np.unique(blk, return_inverse=True)
        nb = len(ub)
        if nb < 3:
            return None
        Ab = np.stack([np.bincount(bi, wts * J[:, i] * J[:, j], minlength=nb) for i in range(2) for j in range(2)],
                      1).reshape(nb, 2, 2)
        gb = np.stack([np.bincount(bi, wts * J[:, i] * e, minlength=nb) for i in range(2)], 1)
        Aj = Ab.sum(axis=0)[None] - Ab + 1e-12 * np.eye(2)[None]
        dj = -np.linalg.solve(Aj, (gb.sum(axis=0)[None] - gb)[..., None])[:, 0, 0]
        se_step = float(np.sqrt((nb - 1) / nb * np.sum((dj - dj.mean()) ** 2)))
        # secant slope of the step against the offset, only from moves far above the noise
        if len(hist) >= 2 and abs(hist[-1][0] - hist[-2][0]) > 4 * se_step:
            kap = float(np.clip(-(hist[-1][1] - hist[-2][1]) / (hist[-1][0] - hist[-2][0]), 0.3, 1.5))
        se = se_step / kap
        ends.append(d + dd / kap)
        if abs(dd / kap) < max(2e-5, 0.25 * se):  # converged: the step is well inside the noise
            converged = True
            break
        d += dd / kap
        beta += float(x[1])
    est = ends[-1]
    if not converged and len(ends) >= 3 and np.ptp(ends[-3:]) <= 2 * se:
        # the re-matching makes the last steps wander within the noise: their mean
        est, converged = float(np.mean(ends[-3:])), True
    return WholeFit(delta_s=float(est), sigma_s=se, converged=converged,
                    n_iterations=len(hist), n_residuals=int(len(r)), n_blocks=int(nb), scale_m=scale,
                    scale_start_m=scale0,
                    range_bias_m=float(beta + x[1]), steps_s=tuple(float(h[1]) for h in hist))


def _combine(d: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """One offset from several estimates ``d`` with formal sigmas ``s``: outliers (beyond 4 robust
    sigmas of the median) dropped, then a random-effects mean (DerSimonian-Laird: the formal sigmas
    plus the scatter between the estimates beyond them), and its standard error. With two estimates
    the uncertainty is at least half their difference."""
    d = np.asarray(d, dtype=float)
    s = np.asarray(s, dtype=float)
    if len(d) >= 3:
        m = float(np.median(d))
        mad = 1.4826 * float(np.median(np.abs(d - m)))
        keep = np.abs(d - m) <= np.maximum(4.0 * mad, 3.0 * s)
        if keep.sum() >= 2:
            d, s = d[keep], s[keep]
    w = 1.0 / s**2
    mean_w = float(np.sum(w * d) / np.sum(w))
    if len(d) > 1:
        Q = float(np.sum(w * (d - mean_w) ** 2))
        tau2 = max(0.0, (Q - (len(d) - 1)) / max(float(np.sum(w) - np.sum(w**2) / np.sum(w)), 1e-300))
    else:
        tau2 = 0.0
    ws = 1.0 / (s**2 + tau2)
    est = float(np.sum(ws * d) / np.sum(ws))
    se = float(np.sqrt(1.0 / np.sum(ws)))
    if len(d) == 2:  # too few to estimate a scatter: inverse-variance mean, at least half the difference
        est = mean_w
        se = max(float(np.sqrt(1.0 / np.sum(w))), 0.5 * float(abs(d[1] - d[0])))
    return est, se


def synchronise(profiles: Profiles, arm_stamps_s: np.ndarray, T_base_sensor: np.ndarray, *,
                q_rad: np.ndarray | None = None, options: SyncOptions | None = None,
                arm_label: str = "arm stream", laser_label: str = "laser stream") -> SyncResult:
    """Estimate the delay of the arm stream behind the laser stream.

    Parameters
    ----------
    profiles : the laser stream (stamps on the laser clock).
    arm_stamps_s : (M,) arm stamps (arm clock), seconds, increasing.
    T_base_sensor : (M, 4, 4) sensor pose at every arm sample (FK of the joints with the mount, or
        the pose stream with the mount); the fit predicts the laser change from it.
    q_rad : (M, J) joints, if the stream has them (standstills are found on the joints then, as the
        paper does; otherwise on the poses).
    options : :class:`SyncOptions`.

    Returns
    -------
    SyncResult with ``rsi_delay_s`` = arm stamp - laser stamp of the same instant.

    Raises
    ------
    SyncError if either stream has no start and end standstill, or they do not correspond.
    """
    o = options or SyncOptions()
    arm_t = np.asarray(arm_stamps_s, dtype=float)
    T_bs = np.asarray(T_base_sensor, dtype=float)
    arm = detect_arm_activity(arm_t, q_rad=q_rad, T_base_flange=None if q_rad is not None else T_bs,
                              options=o, label=arm_label)
    dt_l = float(np.median(np.diff(profiles.stamps_s))) if len(profiles) > 1 else 0.02
    shortest = min(arm.standstill_start_s[1] - arm.standstill_start_s[0],
                   arm.standstill_end_s[1] - arm.standstill_end_s[0])
    # compare profiles up to a quarter standstill apart: slow motion rises above the range noise
    lag = int(np.clip(round(0.25 * shortest / max(dt_l, 1e-6)), 1, o.laser_lag_max))
    laser = detect_laser_activity(profiles, options=o, lag=lag,
                                  min_standstill_s=min(o.min_standstill_s, 0.5 * shortest), label=laser_label,
                                  near=(arm.standstill_start_s, arm.standstill_end_s))
    d_start = arm.moving_s[0] - laser.moving_s[0]
    d_end = arm.moving_s[1] - laser.moving_s[1]
    spread = abs(d_start - d_end)
    if spread > o.max_disagreement_s:
        raise SyncError(
            f"the motion lasts {arm.moving_s[1] - arm.moving_s[0]:.3f} s in the {arm_label} but "
            f"{laser.moving_s[1] - laser.moving_s[0]:.3f} s in the {laser_label}: the standstills found do not "
            f"correspond (something moved in front of the scanner?); {_SUGGEST}")
    coarse = 0.5 * (d_start + d_end)
    estimates: dict[str, Any] = {"coarse_start_s": d_start, "coarse_end_s": d_end, "coarse_s": coarse}
    counts = {"profiles": len(profiles), "arm_samples": len(arm_t), "laser_lag": lag}
    method = o.method
    delay, unc = coarse, float(np.hypot(0.5 * spread, dt_l / np.sqrt(12)))
    if o.method == "fit":
        h = float(min(0.5 * spread + 2 * dt_l + 0.02, o.max_disagreement_s))
        # window size: the linear model's bias grows with the displacement, the noise's effect falls
        # with it; the standstill level of the laser change signal is ~1.13 sigma of the range noise
        noisy = laser.noise[0] > 1e-3
        D = o.fit_displacement_m or float(np.clip(0.03 + 3.5 * laser.noise[0], 0.03, 0.1))
        deg = o.fit_degree or (1 if noisy else 0)  # 0: per end, by the profiles of motion in the window
        estimates["fit_displacement_m"] = D
        estimates["fit_degree"] = deg
        fits = {}
        for side in ("start", "end"):
            # stage 1: a window that contains the motion for every offset of the coarse bracket
            f1 = _fit_end(profiles, arm_t, T_bs, arm, side, coarse, h, o, disp_m=D, degree=1, liberal=True)
            # stage 2: a tight bracket around the estimate and a window cut to the near-linear start
            # of the motion for every offset in it (repeated while it moves); with three window sizes
            # (D, 2D/3, D/3) whose median is kept: one window may catch a bad feature, three rarely do
            runs = []
            for Dk in (D, 2 * D / 3, D / 3) if o.fit_displacement_m is None else (D,):
                f = f1
                for _ in range(3 if f is not None else 0):
                    f2 = _fit_end(profiles, arm_t, T_bs, arm, side, f.delta_s, o.fit_refine_s, o, disp_m=Dk,
                                  degree=deg)
                    if f2 is None or not np.isfinite(f2.sigma_s):
                        break
                    moved = abs(f2.delta_s - f.delta_s)
                    f = f2
                    if moved < 0.8 * o.fit_refine_s:
                        break
                if f is not None and f is not f1 and np.isfinite(f.sigma_s):
                    runs.append(f)
            if runs:
                order = np.argsort([r.delta_s for r in runs])
                med = runs[int(order[len(runs) // 2])]
                spread = float(np.ptp([r.delta_s for r in runs])) if len(runs) > 1 else 0.0
                f = replace(med, sigma_s=float(max(med.sigma_s, 0.5 * spread / max(np.sqrt(len(runs) - 1), 1.0))))
            elif f1 is not None and np.isfinite(f1.sigma_s):
                f = f1
            else:
                f = None
            if f is not None and np.isfinite(f.sigma_s):
                fits[side] = f
                estimates[f"fit_{side}_s"] = f.delta_s
                estimates[f"fit_{side}_sigma_s"] = f.sigma_s
                estimates[f"fit_{side}_rms_m"] = f.rms_m
                counts[f"fit_{side}_profiles"] = f.n_profiles
                counts[f"fit_{side}_beams"] = f.n_beams
                counts[f"fit_{side}_rank"] = f.rank
                counts[f"fit_{side}_degree"] = f.degree
        if fits:
            d = np.array([f.delta_s for f in fits.values()])
            s = np.array([max(f.sigma_s, 1e-6) for f in fits.values()])
            delay, unc = _combine(d, s)
            if o.fit_events or (o.fit_events is None and noisy):
                # every instant inside the motion where the sensor (nearly) stops is one more estimate
                ev = arm_events(arm_t, T_bs, arm.moving_s, speed_frac=o.event_speed_frac)
                sig_r = laser.noise[0] / 1.128  # capped mean |r_n - r_(n-lag)| at standstill ~ 1.128 sigma
                D_ev = D if noisy else min(D, 0.01)
                ev_d, ev_s, ev_t = [], [], []
                for te in ev:
                    f = _fit_event(profiles, arm_t, T_bs, float(te), delay, float(np.clip(3 * unc, o.fit_refine_s, 0.05)),
                                   o, D_ev, 1, sig_r)
                    if f is not None and np.isfinite(f.sigma_s):
                        f2 = _fit_event(profiles, arm_t, T_bs, float(te), f.delta_s, o.fit_refine_s, o, D_ev, 1, sig_r)
                        f = f2 if f2 is not None and np.isfinite(f2.sigma_s) else f
                    if f is not None and np.isfinite(f.sigma_s):
                        ev_d.append(f.delta_s)
                        ev_s.append(max(f.sigma_s, 1e-6))
                        ev_t.append(float(te))
                estimates["event_times_s"] = ev_t
                estimates["fit_events_s"] = ev_d
                estimates["fit_events_sigma_s"] = ev_s
                counts["fit_events"] = len(ev_d)
                if ev_d:
                    delay, unc = _combine(np.concatenate([d, ev_d]), np.concatenate([s, ev_s]))
        else:
            log.warning("sync: the fit found no usable window; using the motion onset/end estimate")
            method = "onset"
    if o.method == "fit" and o.whole_motion:
        pad = min(1.0, 0.5 * shortest)
        span = (arm.moving_s[0] - pad - delay, arm.moving_s[1] + pad - delay)
        span = (max(span[0], arm_t[0] - delay + 0.1), min(span[1], arm_t[-1] - delay - 0.1))
        wf = fit_whole_motion(profiles, arm_t, T_bs, delay, span, o)
        if wf is not None:
            estimates["whole_s"] = wf.delta_s
            estimates["whole_sigma_s"] = wf.sigma_s
            estimates["whole_steps_s"] = list(wf.steps_s)
            estimates["whole_scale_m"] = wf.scale_m
            estimates["whole_scale_start_m"] = wf.scale_start_m
            estimates["whole_range_bias_m"] = wf.range_bias_m
            counts["whole_residuals"] = wf.n_residuals
            counts["whole_blocks"] = wf.n_blocks
            counts["whole_iterations"] = wf.n_iterations
            # a far move is kept only when the points clearly agree better there (the stages before
            # can be off by a hundred ms on a slowly starting program, the whole motion is not)
            near = abs(wf.delta_s - delay) <= o.whole_max_shift_s or wf.scale_m < 0.9 * wf.scale_start_m
            if wf.converged and np.isfinite(wf.sigma_s) and near:
                delay = wf.delta_s
                # the floor covers what the jackknife does not see (a bias of the matching with
                # range noise, ~0.5 ms on the full X); noise-free, the points agree to microseconds
                unc = float(np.hypot(wf.sigma_s, o.whole_floor_s if noisy else 0.1 * o.whole_floor_s))
                method = "fit"
            else:
                log.warning("sync: the whole-motion refinement did not converge near %.3f ms; kept", delay * 1e3)
    moving = (arm.moving_s[0] - delay, arm.moving_s[1] - delay)
    log.info("sync: rsi_delay %.3f ms +- %.3f ms (%s)", delay * 1e3, unc * 1e3, method)
    return SyncResult(rsi_delay_s=float(delay), uncertainty_s=float(unc), method=method, arm=arm, laser=laser,
                      moving_interval_s=(float(moving[0]), float(moving[1])), estimates=estimates, counts=counts)
