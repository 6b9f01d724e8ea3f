"""Peak memory of the full pipeline (issue 7's resource limit: 8 GB).

Runs the FULL Circle program (time scale 1: ~15.9 k profiles, ~8.6 M beams) through
``simulate -> cloud -> distort (linear x 1 m, the paper's Circle case) -> correct -> evaluate``,
each stage as its own ``python -m eval ...`` subprocess, and prints per stage the wall time and
the peak resident memory:

- ``peak RSS``: the stage process's own high-water mark, from ``os.wait4`` (the rusage of exactly
  that child, including any grandchildren it waited for), in MiB;
- ``polled``: the largest summed RSS of the stage process and its descendants seen by psutil
  every 0.1 s (a cross-check; it can only be lower than the true peak).

Usage: .venv/bin/python benchmarks/bench_memory.py [--program circle] [--time-scale 1.0]
       [--preset circle] [--iterations N] [--keep DIR] [--skip-correct]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
LIMIT_MIB = 8 * 1024


def run_stage(name: str, args: list[str], cwd: Path) -> dict:
    """Run ``python -m eval ARGS``; return wall time, exit code, peak RSS (wait4) and polled RSS."""
    t0 = time.perf_counter()
    p = subprocess.Popen(
        [sys.executable, "-m", "eval", *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    polled = [0]
    done = threading.Event()

    def poll() -> None:
        try:
            proc = psutil.Process(p.pid)
        except psutil.Error:
            return
        while not done.is_set():
            try:
                rss = proc.memory_info().rss + sum(c.memory_info().rss for c in proc.children(recursive=True))
                polled[0] = max(polled[0], rss)
            except psutil.Error:
                pass
            done.wait(0.1)

    th = threading.Thread(target=poll, daemon=True)
    th.start()
    # read the pipes in threads so that a chatty stage cannot block on a full pipe before wait4
    chunks: dict[str, str] = {}
    readers = [
        threading.Thread(target=lambda n=n, f=f: chunks.__setitem__(n, f.read()), daemon=True)
        for n, f in (("out", p.stdout), ("err", p.stderr))
    ]
    for r in readers:
        r.start()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    done.set()
    for r in readers:
        r.join()
    th.join()
    wall = time.perf_counter() - t0
    return {
        "stage": name,
        "rc": p.returncode,
        "wall_s": wall,
        "peak_mib": ru.ru_maxrss / 1024.0,
        "polled_mib": polled[0] / 2**20,
        "out": chunks.get("out", ""),
        "err": chunks.get("err", ""),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--program", default="circle")
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--preset", default=None, help="SLAM preset (default: the program's)")
    ap.add_argument("--iterations", type=int, default=None, help="cap the semi-rigid iterations")
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    ap.add_argument("--skip-correct", action="store_true", help="evaluate the distorted cloud instead")
    args = ap.parse_args()
    preset = args.preset or {"circle": "circle", "multiline": "multiline", "x": "x-b"}[args.program]

    commands = {p.stem for p in (ROOT / "eval" / "commands").glob("*.py")}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        stages = [
            (
                "simulate",
                ["simulate", "--program", args.program, "--time-scale", str(args.time_scale), "--out", "ds", "--force"],
            ),
            ("cloud", ["cloud", "ds", "--out", "cloud", "--force"]),
            ("distort", ["distort", "cloud", "--out", "distorted", "--linear", "x:1.0", "--force"]),
        ]
        estimate = "distorted"
        if "correct" in commands and not args.skip_correct:
            corr = ["correct", "distorted", "--out", "corrected", "--preset", preset, "--force"]
            if args.iterations is not None:
                corr += ["--iterations", str(args.iterations)]
            stages.append(("correct", corr))
            estimate = "corrected"
        else:
            print("note: no correct stage (command missing or --skip-correct); evaluating the distorted survey")
        stages.append(
            (
                "evaluate",
                [
                    "evaluate",
                    "--estimate",
                    estimate,
                    "--input",
                    "distorted",
                    "--truth",
                    "ds",
                    "--out",
                    "eval",
                    "--force",
                ],
            )
        )

        print(
            f"full pipeline, program {args.program}, time scale {args.time_scale}, preset {preset}; "
            f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
            f"{psutil.virtual_memory().total / 2**30:.1f} GiB RAM"
        )
        print(f"{'stage':<10} {'wall s':>8} {'peak RSS MiB':>13} {'polled MiB':>11} {'of 8 GB':>8}  summary")
        results = []
        for name, cmd in stages:
            r = run_stage(name, cmd, work)
            results.append(r)
            first = (r["out"].strip().splitlines() or [""])[0]
            print(
                f"{name:<10} {r['wall_s']:8.1f} {r['peak_mib']:13.0f} {r['polled_mib']:11.0f} "
                f"{100 * r['peak_mib'] / LIMIT_MIB:7.1f}%  {first[:110]}",
                flush=True,
            )
            if r["rc"] != 0:
                print(f"  {name} failed (exit {r['rc']}): {r['err'].strip().splitlines()[-1:]}")
                break
        peak = max(r["peak_mib"] for r in results)
        worst = max(results, key=lambda r: r["peak_mib"])["stage"]
        ok = all(r["rc"] == 0 for r in results) and peak < LIMIT_MIB
        print(
            f"largest peak: {peak:.0f} MiB ({worst}) = {100 * peak / LIMIT_MIB:.1f}% of the 8 GB limit; "
            f"total wall {sum(r['wall_s'] for r in results):.0f} s -> {'OK' if ok else 'NOT OK'}"
        )
        sizes = {
            p.name: sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) / 2**20
            for p in sorted(work.iterdir())
            if p.is_dir()
        }
        print("output sizes: " + ", ".join(f"{k} {v:.0f} MiB" for k, v in sizes.items()))


if __name__ == "__main__":
    main()
