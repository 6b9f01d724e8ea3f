"""Sweep cells in parallel (issue 6): 8 quick cells with 2 local workers vs the same in series.

Prints both wall times and their ratio (target < 0.65 on the 2-core machine) and checks that
both give the same results.csv (apart from wall times).

Usage: .venv/bin/python benchmarks/bench_sweep.py
"""

from __future__ import annotations

import csv
import os
import tempfile
import time
from pathlib import Path

SWEEP = """
name = "bench-8"
[base]
program = "x"
time_scale = 0.05
noise = "default"
correct = false
rrd = false
evaluation = "metrics"
[grid]
rsi_delay_ms = [0, 20, 40, 80]
sync = ["none", "standstill"]
"""


def rows(p: Path) -> list[dict]:
    with open(p, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def main() -> None:
    from eval.sweep import load_sweep, run_sweep

    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "s.toml"
        f.write_text(SWEEP)
        sweep = load_sweep(f)
        t0 = time.perf_counter()
        run_sweep(sweep, Path(tmp) / "serial", workers=1)
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_sweep(sweep, Path(tmp) / "parallel", workers=2)
        parallel = time.perf_counter() - t0
        same = rows(Path(tmp) / "serial" / "results.csv") == rows(Path(tmp) / "parallel" / "results.csv")
    print(
        f"{len(sweep.cells)} cells: serial {serial:.1f} s, 2 workers {parallel:.1f} s, "
        f"ratio {parallel / serial:.2f} (target < 0.65); identical results: {same}"
    )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
