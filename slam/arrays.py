"""Small array helpers shared across slam (and the packages above it)."""

from __future__ import annotations

import numpy as np


def true_runs(mask: np.ndarray) -> np.ndarray:
    """(R, 2) [start, stop) indices of the runs of consecutive True in a 1-D boolean array, in order.

    ``mask[start:stop]`` is all True and bounded by False (or the array's ends) on both sides.
    """
    d = np.diff(np.concatenate([[0], np.asarray(mask, dtype=bool).astype(np.int8), [0]]))
    return np.stack([np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]], axis=1)


def strictly_increasing(t: np.ndarray) -> np.ndarray:
    """(N,) mask keeping the samples whose stamp exceeds every earlier one (the first is kept).

    Drops repeated stamps and those that go back in time (a clamped or repeated stream), keeping
    the order; the kept stamps increase strictly.
    """
    t = np.asarray(t)
    if len(t) < 2:
        return np.ones(len(t), bool)
    return np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
