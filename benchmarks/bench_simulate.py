"""Simulating a full program end to end, and where the time goes.

Prints, for the full Circle program by default (15,194 moving profiles, ~8.6 M beams):

1. the wall time of ``ctbench simulate`` end to end, bag included, in a clean subprocess
   (the default: the arm's pybullet loop in a child process, the laser simulated meanwhile),
   profiles/s, rays/s and the peak memory;
2. the same simulation in this process, the stages of its main thread and their shares of the
   wall time (``execute``, the child's pybullet run, overlaps ``scan`` and ``arm_wait``);
3. the simulation with the arm in this process (``parallel=False``): the stages one after the
   other, so that each stage's time is its own, with their shares;
4. a bare embreex cast of the very same rays (rebuilt from the truth afterwards, so that the
   timed runs carry no capture), best of two, and the ratio of the simulator's ray-casting
   stage (``scan`` of run 3: poses per beam, cast, float64 refinement, noise model, truth
   points) to it, in wall time and in CPU time (aim: <= 1.5x). The machine is shared: the load
   is printed before and after, and the ratio is taken within one run.

Usage: .venv/bin/python benchmarks/bench_simulate.py [--program circle] [--time-scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _shares(timings: dict[str, float], wall: float) -> str:
    return ", ".join(f"{k} {v:.2f} s ({100 * v / wall:.0f} %)" for k, v in timings.items())


def _load() -> str:
    la = os.getloadavg()
    return f"{la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--program", default="circle")
    ap.add_argument("--time-scale", type=float, default=1.0)
    args = ap.parse_args()
    from eval.allocator import keep_freed_memory

    keep_freed_memory()  # as ctbench's own processes run (eval.allocator)
    print(f"load average before: {_load()}")

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "eval",
                "simulate",
                "--program",
                args.program,
                "--time-scale",
                str(args.time_scale),
                "--out",
                str(out),
            ],
            check=True,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
        )
        wall = time.perf_counter() - t0
        peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024**2
        meta = json.loads((out / "dataset.json").read_text())
        n_prof = meta["counts"]["profiles"]
        n_rays = n_prof * meta["counts"]["beams"]
        bag_mb = (out / "recording.bag").stat().st_size / 1e6
    print(
        f"{args.program} x{args.time_scale}: {n_prof} profiles ({meta['counts']['profiles_moving']} moving), "
        f"{n_rays / 1e6:.2f} M rays, bag {bag_mb:.0f} MB"
    )
    print(
        f"1. ctbench simulate end to end (subprocess, start-up and bag included): wall {wall:.1f} s "
        f"-> {n_prof / wall:.0f} profiles/s, {n_rays / wall / 1e6:.2f} M rays/s; peak memory {peak_gb:.2f} GB"
    )

    from eval.stages.simulate import build_sim_config
    from sim import lms141
    from sim.simulate import simulate, write_dataset

    cfg = build_sim_config(args.program, time_scale=args.time_scale)
    with tempfile.TemporaryDirectory() as tmp:
        res = simulate(cfg, Path(tmp) / "ds", parallel=True)
    tm = dict(res.timings_s)
    arm = tm.pop("execute", 0.0)
    print(
        f"2. in this process, arm in a child: wall {res.wall_s:.2f} s; main thread: {_shares(tm, res.wall_s)}; "
        f"the arm's child ran {arm:.2f} s ({100 * arm / res.wall_s:.0f} %) beside it"
    )

    data, scan_cpu, cpu_total = _serial_run(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_dataset(data, Path(tmp) / "ds")
        tm = {**data.timings_s, "write": time.perf_counter() - t0}
    wall3 = sum(tm.values())
    print(
        f"3. arm in this process (stages in sequence): wall {wall3:.2f} s (cpu {cpu_total + tm['write']:.2f} s); "
        f"{_shares(tm, wall3)}"
    )
    scan_wall = tm["scan"]

    # the rays of run 3 again, from the truth, and a bare cast of them (float32, embree's own scene)
    B = lms141.N_BEAMS
    tb = (data.t_first_s[:, None] + np.arange(B)[None, :] * lms141.BEAM_DT_S).ravel()
    d_s = np.tile(lms141.beam_directions_sensor(), (len(data.t_first_s), 1))
    o, d = data.track.rays(tb, d_s)
    del tb, d_s
    caster = lms141.RayCaster(__import__("scenes").load_scene(cfg.scene, seed=cfg.seed))
    o32 = np.ascontiguousarray((o - caster.embree_shift_m).astype(np.float32))
    d32 = np.ascontiguousarray(d.astype(np.float32))
    del o, d
    best, best_cpu = np.inf, np.inf
    for _ in range(2):
        t0, c0 = time.perf_counter(), time.process_time()
        prim = caster.embree_scene.run(o32, d32)
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
    print(
        f"4. bare embreex cast of the same {len(o32) / 1e6:.2f} M rays: {best:.2f} s wall, {best_cpu:.2f} s cpu "
        f"({len(o32) / best / 1e6:.2f} M rays/s, misses {np.mean(prim < 0) * 100:.2f} %)"
    )
    print(
        f"   ray-casting stage (poses per beam + cast + refine + noise + truth points): {scan_wall:.2f} s wall "
        f"-> {scan_wall / best:.2f}x the bare cast; {scan_cpu:.2f} s cpu -> {scan_cpu / best_cpu:.2f}x (aim <= 1.5x)"
    )
    print(f"load average after: {_load()}")


def _serial_run(cfg):
    """run_simulation with the arm in this process; also the CPU time (both threads) of the
    scan stage and of the whole run."""
    import sim.simulate as S

    orig = S._scan
    spent = []

    def timed(*a, **k):
        c0 = time.process_time()
        try:
            return orig(*a, **k)
        finally:
            spent.append(time.process_time() - c0)

    S._scan = timed
    try:
        c0 = time.process_time()
        data = S.run_simulation(cfg, parallel=False)
        cpu = time.process_time() - c0
    finally:
        S._scan = orig
    return data, spent[0], cpu


if __name__ == "__main__":
    main()
