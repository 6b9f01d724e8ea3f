"""slam.arrays, slam.timing and the vector helpers of slam.se3 against plain loops and hand cases."""

import numpy as np
import pytest

from slam import se3
from slam.arrays import strictly_increasing, true_runs


def _runs_loop(mask):
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if not m and start is not None:
            out.append([start, i])
            start = None
    if start is not None:
        out.append([start, len(mask)])
    return out


@pytest.mark.parametrize("seed", range(20))
def test_true_runs_against_a_loop(seed):
    rng = np.random.default_rng(seed)
    mask = rng.random(rng.integers(0, 60)) < rng.uniform(0.1, 0.9)
    r = true_runs(mask)
    assert r.shape == (len(_runs_loop(mask)), 2) and r.tolist() == _runs_loop(mask)


def test_true_runs_edges():
    assert true_runs(np.zeros(0, bool)).shape == (0, 2)
    assert true_runs(np.ones(4, bool)).tolist() == [[0, 4]]
    assert true_runs(np.array([1, 0, 0, 1, 1, 0, 1], bool)).tolist() == [[0, 1], [3, 5], [6, 7]]


@pytest.mark.parametrize("seed", range(20))
def test_strictly_increasing_against_a_loop(seed):
    rng = np.random.default_rng(seed)
    t = np.round(rng.normal(size=rng.integers(0, 50)).cumsum(), 1)  # repeats and steps back
    keep, top = [], -np.inf
    for v in t:
        keep.append(bool(v > top))
        top = max(top, v)
    got = strictly_increasing(t)
    assert got.tolist() == keep
    assert np.all(np.diff(t[got]) > 0)


@pytest.mark.parametrize("seed", range(5))
def test_cross_and_skew(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    assert np.array_equal(se3.cross(a, b), np.cross(a, b))
    assert np.allclose(se3.skew(a) @ b[..., None], np.cross(a, b)[..., None], rtol=0, atol=1e-14)
    assert np.array_equal(se3.cross(a[0], b), np.cross(a[0], b))  # broadcast


def test_stopwatch_laps_and_progress():
    import time

    from slam.timing import Stopwatch

    calls = []
    clock = Stopwatch(lambda stage, frac: calls.append((stage, frac)), digits=4)
    time.sleep(0.02)
    clock.lap("a")
    clock.report("a", 1.0)
    clock.lap("b")
    assert list(clock.timings_s) == ["a", "b"] and calls == [("a", 1.0)]
    assert 0.015 <= clock.timings_s["a"] < 1.0 and clock.timings_s["b"] < clock.timings_s["a"]
    assert round(clock.timings_s["a"], 4) == clock.timings_s["a"]
    Stopwatch().report("x", 0.5)  # no callback: nothing to call


def test_stopwatch_cpu_time_counts_work_not_waiting():
    import time

    from slam.timing import Stopwatch

    clock = Stopwatch(digits=4)
    time.sleep(0.05)  # waiting: wall time only
    clock.lap("sleep")
    t_end = time.process_time() + 0.05
    while time.process_time() < t_end:  # work: CPU time too
        pass
    clock.lap("work")
    assert list(clock.cpu_s) == ["sleep", "work"]
    assert clock.cpu_s["sleep"] < 0.02 <= 0.045 <= clock.timings_s["sleep"]
    assert clock.cpu_s["work"] >= 0.045
