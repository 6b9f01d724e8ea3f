"""The two computers' clocks: KUKA RSI sampling of the joints and the laser's profile stamps.

Reference facts (DESIGN.md, KUKA RSI and the LMS1xx ROS driver): RSI delivers the actual joint
angles every 12 ms (4 ms on a KR C4) with a constant, unknown delay; the laser computer and the
RSI computer are NTP-synchronised (a residual offset remains); the ROS1 LMS1xx driver stamps a
scan before reading it, so the stamp-to-first-beam offset is an unknown constant plus jitter.

Model: with t the true (simulation) time,
    RSI stamp   = epoch + t_sample + rsi_delay + N(0, rsi_jitter)
    laser stamp = epoch + t_first_beam + laser_clock_offset + N(0, laser_jitter)
so the arm stream lags the laser stream by rsi_delay - laser_clock_offset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

#: 2017-06-01 00:00:00 UTC, the paper's year: stamps look like a real recording's.
EPOCH_S = 1496275200.0


class ClockConfig(BaseModel):
    """Timing of the two streams (seconds inside; the CLI takes milliseconds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rsi_period_s: float = Field(0.012, gt=0, description="RSI cycle (12 ms; 4 ms on KR C4)")
    rsi_delay_s: float = Field(0.0, ge=0, le=5.0, description="constant delay of the RSI stamps")
    rsi_jitter_s: float = Field(0.0, ge=0, description="std of the RSI stamp jitter")
    rsi_quantum_deg: float = Field(0.0, ge=0, description="joint angle quantisation, deg (0: off)")
    laser_clock_offset_s: float = Field(0.0, ge=-5.0, le=5.0, description="laser stamp minus true first-beam time")
    laser_jitter_s: float = Field(0.0, ge=0, description="std of the laser stamp jitter")
    scan_period_s: float = Field(0.02, gt=0, description="LMS141 turn period (50 Hz)")
    epoch_s: float = Field(EPOCH_S, description="absolute time of simulation time 0")


@dataclass(frozen=True)
class RsiSamples:
    """What RSI delivered: true sample times, stamps on the RSI clock, joint angles.

    t_true_s : (M,) simulation time of each sample; stamps_s : (M,) absolute RSI stamps;
    q_rad : (M, J) actual joint angles at t_true_s, quantised if configured.
    """

    t_true_s: np.ndarray
    stamps_s: np.ndarray
    q_rad: np.ndarray


def sample_rsi(
    truth_stamps_s: np.ndarray, truth_q_rad: np.ndarray, cfg: ClockConfig, rng: np.random.Generator
) -> RsiSamples:
    """Sample the actual joint angles (K,J) at the RSI cycle and stamp them on the RSI clock."""
    t0, t1 = float(truth_stamps_s[0]), float(truth_stamps_s[-1])
    n = int(np.floor((t1 - t0) / cfg.rsi_period_s + 1e-9)) + 1
    t = t0 + np.arange(n) * cfg.rsi_period_s
    q = np.stack([np.interp(t, truth_stamps_s, truth_q_rad[:, j]) for j in range(truth_q_rad.shape[1])], axis=1)
    if cfg.rsi_quantum_deg > 0:
        qd = np.round(np.degrees(q) / cfg.rsi_quantum_deg) * cfg.rsi_quantum_deg
        q = np.radians(qd)
    stamps = cfg.epoch_s + t + cfg.rsi_delay_s
    if cfg.rsi_jitter_s > 0:
        stamps = stamps + rng.normal(0.0, cfg.rsi_jitter_s, n)
        stamps = np.maximum.accumulate(stamps)  # a stream never goes back in time
    return RsiSamples(t_true_s=t, stamps_s=stamps, q_rad=q)


def laser_times(
    t_end_s: float, sweep_s: float, cfg: ClockConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """True first-beam times (N,) and absolute laser stamps (N,) of every profile in [0, t_end_s].

    The scanner's phase against the RSI cycle is drawn from ``rng`` so that the two streams are
    not aligned; a profile is kept only if its whole sweep (``sweep_s``) ends before ``t_end_s``.
    """
    phase = float(rng.uniform(0.0, cfg.scan_period_s))
    n = int(np.floor((t_end_s - sweep_s - phase) / cfg.scan_period_s + 1e-9)) + 1
    t = phase + np.arange(max(n, 0)) * cfg.scan_period_s
    stamps = cfg.epoch_s + t + cfg.laser_clock_offset_s
    if cfg.laser_jitter_s > 0:
        stamps = stamps + rng.normal(0.0, cfg.laser_jitter_s, len(t))
        stamps = np.maximum.accumulate(stamps)
    return t, stamps
