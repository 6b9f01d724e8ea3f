"""What the synchronisation found: the standstills of each stream and the offset."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

#: the way out of a failed sync, appended to every SyncError
SUGGEST = "pass --offset-ms F to force an offset or --no-sync to use the stamps as they are"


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
    timings_s, cpu_s : wall and CPU time (seconds) of each stage that ran.
    """

    rsi_delay_s: float
    uncertainty_s: float
    method: str
    arm: StreamActivity | None = None
    laser: StreamActivity | None = None
    moving_interval_s: tuple[float, float] | None = None
    estimates: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the content of sync.json; without the wall and CPU times, so that the
        same input gives the same bytes)."""
        return {
            "rsi_delay_s": float(self.rsi_delay_s),
            "rsi_delay_ms": float(self.rsi_delay_s * 1e3),
            "uncertainty_s": float(self.uncertainty_s),
            "method": self.method,
            "moving_interval_s": None if self.moving_interval_s is None else [float(x) for x in self.moving_interval_s],
            "arm": None if self.arm is None else self.arm.to_dict(),
            "laser": None if self.laser is None else self.laser.to_dict(),
            "standstills_arm_s": None
            if self.arm is None
            else [list(map(float, self.arm.standstill_start_s)), list(map(float, self.arm.standstill_end_s))],
            "standstills_laser_s": None
            if self.laser is None
            else [list(map(float, self.laser.standstill_start_s)), list(map(float, self.laser.standstill_end_s))],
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


@dataclass
class Record:
    """The partial estimates and counts that the stages leave for sync.json (filled as they run)."""

    estimates: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Estimate:
    """The offset as a stage leaves it: arm stamp minus laser stamp (s), its one-sigma uncertainty
    (s), and the method that found it ("fit" or "onset")."""

    delay_s: float
    uncertainty_s: float
    method: str
