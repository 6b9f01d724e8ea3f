"""ROS time: float seconds to and from (sec, nsec).

Float seconds become (sec, nsec) by splitting off the integer second first and rounding the
fraction to the nearest nanosecond (``t * 1e9`` in float64 would be off by up to 128 ns at epoch
magnitudes); reading computes ``sec + nsec * 1e-9``, which gives back the same float64 (its
resolution at 1.5e9 s is 0.24 µs, far coarser than 1 ns).
"""

from __future__ import annotations

import numpy as np


def stamps_to_sec_nsec(t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Split float seconds into (sec, nsec) int64 arrays, rounding to the nearest nanosecond.

    The integer second is split off first (exact in float64), then only the fraction is scaled,
    so epoch stamps keep their full float64 precision.
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    sec = np.floor(t)
    nsec = np.rint((t - sec) * 1e9).astype(np.int64)
    sec = sec.astype(np.int64)
    carry = nsec >= 1_000_000_000
    sec = sec + carry
    nsec = np.where(carry, nsec - 1_000_000_000, nsec)
    return sec, nsec


def stamps_to_ns(t_s: np.ndarray | float) -> np.ndarray:
    """Float seconds -> int64 nanoseconds (see :func:`stamps_to_sec_nsec`)."""
    sec, nsec = stamps_to_sec_nsec(t_s)
    return sec * 1_000_000_000 + nsec


def sec_nsec_to_stamps(sec: np.ndarray, nsec: np.ndarray) -> np.ndarray:
    """(sec, nsec) -> float64 seconds; inverse of :func:`stamps_to_sec_nsec` for float64 input."""
    return np.asarray(sec, dtype=np.float64) + np.asarray(nsec, dtype=np.float64) * 1e-9
