"""The two streams as every stage of the sync sees them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.types import Profiles


@dataclass(frozen=True)
class Streams:
    """The laser stream and the arm stream with the sensor pose at every arm sample.

    profiles : the laser stream (laser clock); arm_t : (M,) arm stamps (arm clock), seconds;
    T_bs : (M, 4, 4) sensor pose in the robot base frame at every arm sample.
    """

    profiles: Profiles
    arm_t: np.ndarray
    T_bs: np.ndarray

    @property
    def lt(self) -> np.ndarray:
        """(N,) profile stamps (laser clock), seconds."""
        return self.profiles.stamps_s

    @property
    def sweep_s(self) -> float:
        """Time from the first to the last beam of a profile, seconds."""
        return (self.profiles.n_beams - 1) * self.profiles.beam_dt_s

    def beam_times(self, n_idx: np.ndarray) -> np.ndarray:
        """(len(n_idx), B) laser-clock times of every beam of the profiles ``n_idx``."""
        P = self.profiles
        return self.lt[n_idx, None] + np.arange(P.n_beams)[None, :] * P.beam_dt_s
