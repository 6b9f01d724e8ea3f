"""Repairs of what a real recorder leaves in a bag (each counted in ``Recording.meta["warnings"]``).

- a message with the same header stamp and the same content as an earlier one on its topic is
  a duplicate and is dropped;
- stamps that do not increase: the fewest messages are dropped so that the remaining stamps
  increase strictly (the longest strictly increasing subsequence in record order), so one
  glitch costs one message whichever way it jumps; more than half dropped is an error;
- ranges that are infinite, below range_min (including negative and zero) or beyond range_max
  become NaN (intensity 0).
"""

from __future__ import annotations

import bisect

import numpy as np

from slam.errors import InputError

#: a topic whose stamps would need more than this fraction of its messages dropped is refused
MAX_DROP_FRACTION = 0.5


def _lis_keep(ns: np.ndarray) -> np.ndarray:
    """Mask of a longest strictly increasing subsequence of ``ns`` (earliest-ending choice)."""
    n = len(ns)
    tails: list[int] = []  # values
    tails_idx: list[int] = []
    prev = np.full(n, -1, dtype=np.int64)
    for i, v in enumerate(ns.tolist()):
        j = bisect.bisect_left(tails, v)
        if j == len(tails):
            tails.append(v)
            tails_idx.append(i)
        else:
            tails[j] = v
            tails_idx[j] = i
        prev[i] = tails_idx[j - 1] if j > 0 else -1
    keep = np.zeros(n, dtype=bool)
    k = tails_idx[-1] if tails_idx else -1
    while k >= 0:
        keep[k] = True
        k = int(prev[k])
    return keep


def _duplicates(ns: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Mask (n,) of the messages to keep: False for one with the stamp and the content of an earlier one."""
    keep = np.ones(len(ns), dtype=bool)
    order = np.argsort(ns, kind="stable")
    same = np.nonzero(np.diff(ns[order]) == 0)[0]
    for s in same.tolist():
        b = int(order[s + 1])
        # compare with the earlier members of the equal-stamp group that are kept
        # (at most 16 back: a long run of equal stamps is a broken stream, refused below)
        j = s
        while j >= max(0, s - 15) and ns[order[j]] == ns[b]:
            c = int(order[j])
            if keep[c] and np.array_equal(rows[c], rows[b], equal_nan=True):
                keep[b] = False
                break
            j -= 1
    return keep


def repair_order(ns: np.ndarray, rows: np.ndarray, what: str, warnings: list[str]) -> np.ndarray:
    """Indices (in record order) of the messages to keep: duplicates dropped, then the fewest
    messages dropped so that the stamps increase strictly.

    Parameters
    ----------
    ns : (n,) header stamps, int64 nanoseconds, in record order.
    rows : (n, ...) the messages' content (compared to find duplicates).
    what : names the file and topic in warnings and errors; warnings : receives what was dropped.

    Raises
    ------
    InputError when more than :data:`MAX_DROP_FRACTION` of the messages are out of order.
    """
    n = len(ns)
    if n < 2 or np.all(np.diff(ns) > 0):
        return np.arange(n)
    keep = _duplicates(ns, rows)
    n_dup = int((~keep).sum())
    if n_dup:
        warnings.append(f"{what}: dropped {n_dup} duplicated message(s) (same stamp and content as an earlier one)")
    idx = np.nonzero(keep)[0]
    sub = ns[idx]
    if len(sub) > 1 and np.any(np.diff(sub) <= 0):
        lis = _lis_keep(sub)
        n_bad = int((~lis).sum())
        if n_bad > MAX_DROP_FRACTION * len(sub):
            raise InputError(
                f"{what}: header stamps are not increasing ({n_bad} of {len(sub)} messages out of order); "
                "the stamps look unusable"
            )
        first = int(idx[np.nonzero(~lis)[0][0]])
        warnings.append(
            f"{what}: dropped {n_bad} message(s) whose stamps go backwards or repeat (first at message {first})"
        )
        idx = idx[lis]
    return idx


def repair_ranges(
    ranges: np.ndarray,
    inten: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    what: str,
    warnings: list[str],
    limits: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Ranges (N, B) float32 that are infinite, below ``lo`` or beyond ``hi`` (N, 1) set to NaN and
    their intensities to 0; ``limits`` = the first message's (range_min, range_max) for the warning."""
    inf = np.isinf(ranges)
    below = ranges < lo
    above = (ranges > hi) & ~inf
    bad = inf | below | above
    if not bad.any():
        return ranges, inten
    parts = []
    if inf.any():
        parts.append(f"{int(inf.sum())} infinite")
    if (below & ~inf).any():
        parts.append(f"{int((below & ~inf).sum())} below range_min {limits[0]:g} m (incl. zero/negative)")
    if above.any():
        parts.append(f"{int(above.sum())} beyond range_max {limits[1]:g} m")
    warnings.append(f"{what}: {', '.join(parts)} ranges set to NaN (no return)")
    return np.where(bad, np.float32(np.nan), ranges), np.where(bad, np.float32(0), inten)
