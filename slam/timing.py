"""Wall and CPU time per stage of a long-running library function, and its progress callback."""

from __future__ import annotations

import time
from collections.abc import Callable

Progress = Callable[[str, float], None]


class Stopwatch:
    """Times the stages of one run: :meth:`lap` records the wall time since the previous lap (or
    the start) under a stage name, rounded to ``digits`` decimals of a second, in ``timings_s``,
    and the CPU time of the process over the same lap (every thread, user + system) in ``cpu_s``;
    :meth:`report` forwards ``(stage, fraction done)`` to the optional ``progress`` callback.

    CPU time is the figure that holds on a shared machine: the wall time of a stage grows with the
    other processes' load, its CPU time much less.
    """

    def __init__(self, progress: Progress | None = None, digits: int = 3) -> None:
        self.timings_s: dict[str, float] = {}
        self.cpu_s: dict[str, float] = {}
        self._progress = progress
        self._digits = digits
        self._tick = time.perf_counter()
        self._cpu = time.process_time()

    def lap(self, name: str) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        self.timings_s[name] = round(now - self._tick, self._digits)
        self.cpu_s[name] = round(cpu - self._cpu, self._digits)
        self._tick, self._cpu = now, cpu

    def report(self, stage: str, frac: float) -> None:
        if self._progress is not None:
            self._progress(stage, frac)
