"""Summary statistics, histograms, deterministic subsamples and the spatial order of points."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Stats:
    """Summary statistics of a series of non-negative errors (unit of the series).

    ``std`` is the population standard deviation (ddof = 0, as evo reports it); percentiles use
    linear interpolation. All NaN when ``n == 0``.
    """

    n: int
    min: float
    max: float
    mean: float
    median: float
    rmse: float
    p95: float
    p99: float
    std: float

    @staticmethod
    def of(values: np.ndarray) -> Stats:
        v = np.asarray(values, dtype=float).ravel()
        v = v[np.isfinite(v)]
        if v.size == 0:
            nan = float("nan")
            return Stats(0, nan, nan, nan, nan, nan, nan, nan, nan)
        p95, p99, med = np.percentile(v, [95.0, 99.0, 50.0])
        return Stats(
            n=int(v.size),
            min=float(v.min()),
            max=float(v.max()),
            mean=float(v.mean()),
            median=float(med),
            rmse=float(math.sqrt(np.mean(v * v))),
            p95=float(p95),
            p99=float(p99),
            std=float(v.std()),
        )

    def scaled(self, factor: float) -> Stats:
        """The same statistics in another unit (e.g. rad -> deg)."""
        return Stats(
            self.n, *(getattr(self, k) * factor for k in ("min", "max", "mean", "median", "rmse", "p95", "p99", "std"))
        )


@dataclass(frozen=True)
class Histogram:
    """Counts of values in bins: ``edges`` (K+1,) in the unit of the values, ``counts`` (K,) int64."""

    edges: np.ndarray
    counts: np.ndarray

    @staticmethod
    def of(values: np.ndarray, bins: int = 64, upper: float | None = None) -> Histogram:
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        hi = float(upper) if upper is not None else (float(v.max()) if v.size else 1.0)
        if not hi > 0:
            hi = 1e-9
        counts, edges = np.histogram(v, bins=int(bins), range=(0.0, hi))
        return Histogram(edges=edges, counts=counts.astype(np.int64))


def subsample_indices(n: int, max_points: int | None) -> np.ndarray:
    """Deterministic subsample of ``range(n)``: every k-th index, k = ceil(n / max_points)."""
    if max_points is None or n <= max_points:
        return np.arange(n)
    step = int(math.ceil(n / max(1, int(max_points))))
    return np.arange(0, n, step)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of v (uint64) to every third bit (for 3D Morton codes)."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def spatial_order(xyz_m: np.ndarray, bits: int = 10) -> np.ndarray:
    """Permutation (P,) putting points in Morton (Z-curve) order on a 2^bits grid.

    KD-tree queries in this order touch neighbouring tree nodes one after the other, which is
    about three times faster than querying randomly ordered points (cache misses).
    """
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    if len(xyz) < 2:
        return np.arange(len(xyz))
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    scale = (2**bits - 1) / np.maximum(hi - lo, 1e-12)
    v = ((xyz - lo) * scale).astype(np.uint64)
    code = _spread_bits(v[:, 0]) | (_spread_bits(v[:, 1]) << np.uint64(1)) | (_spread_bits(v[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")
