"""Combination of the end and stop estimates into one offset (random-effects mean)."""

from __future__ import annotations

import numpy as np

from slam.sync.options import CombineOptions
from slam.sync.response import OffsetFit
from slam.sync.result import Estimate


def combine_fits(fits: list[OffsetFit], options: CombineOptions) -> Estimate:
    """:func:`combine` of the fits' offsets with their sigmas (at least 1 µs each); method "fit"."""
    d = np.array([f.delta_s for f in fits])
    s = np.array([max(f.sigma_s, 1e-6) for f in fits])
    est, se = combine(d, s, options)
    return Estimate(est, se, "fit")


def combine(d: np.ndarray, s: np.ndarray, options: CombineOptions | None = None) -> tuple[float, float]:
    """One offset from several estimates ``d`` with formal sigmas ``s`` (seconds), and its standard error.

    With three estimates or more, outliers (beyond ``outlier_mads`` robust sigmas of the median and
    ``outlier_sigmas`` of their own sigma) are dropped; then a random-effects mean
    (DerSimonian-Laird: the formal sigmas plus the scatter between the estimates beyond them). With
    two estimates the inverse-variance mean, its uncertainty at least half their difference.
    """
    o = options or CombineOptions()
    d = np.asarray(d, dtype=float)
    s = np.asarray(s, dtype=float)
    if len(d) >= 3:
        m = float(np.median(d))
        mad = 1.4826 * float(np.median(np.abs(d - m)))
        keep = np.abs(d - m) <= np.maximum(o.outlier_mads * mad, o.outlier_sigmas * s)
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
