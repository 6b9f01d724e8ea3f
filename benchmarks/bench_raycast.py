"""Ray-casting speed: the LMS141 measurement stage against a bare embreex cast of the same rays.

Builds the laboratory, generates the rays of a full Circle program (15,194 profiles x 541 beams =
8.2 M rays: the sensor on a horizontal arc of radius 1.2 m at 1 m height, its x (roll) axis
pointing radially out, the wrist rolling 480 deg four times, reversing each time, every beam at
its own time), then prints:

- rays/s of the bare embreex cast of exactly these rays (embreex's ``EmbreeScene.run`` on
  prepared float32 arrays, the scene trimesh built; no trimesh or ctbench code in the timing),
  Wall and process CPU time are both printed: the machine is shared, CPU time is less disturbed.
- rays/s of ``Lms141Model.measure`` (default noise, ``NoiseConfig.none()``, and default noise
  without the second thread) on the same rays, float64 input to ScanBatch output, and the ratio
  to the bare cast (target < 1.5). "cpu" counts both threads of this process.

Run: ``.venv/bin/python benchmarks/bench_raycast.py [--profiles N] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import laboratory
from sim.lms141 import BEAM_DT_S, N_BEAMS, SCAN_PERIOD_S, Lms141Model, NoiseConfig, RayCaster, beam_angles_rad

CIRCLE_PROFILES = 15_194


def circle_rays(n_profiles: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 541, 3) origins and unit directions of a Circle-like program, per-beam times."""
    t = np.arange(n_profiles)[:, None] * SCAN_PERIOD_S + np.arange(N_BEAMS)[None, :] * BEAM_DT_S
    T = n_profiles * SCAN_PERIOD_S
    phi = math.radians(-60.0) + math.radians(120.0) * t / T  # arc around the base
    seg = T / 4.0  # four roll segments of 480 deg, alternating direction
    k = np.floor(t / seg)
    frac = t / seg - k
    roll = math.radians(480.0) * np.where(k % 2 == 0, frac, 1.0 - frac)
    x_s = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=-1)  # radial roll axis
    tang = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=-1)
    z = np.array([0.0, 0.0, 1.0])
    y_s = np.cos(roll)[..., None] * tang + np.sin(roll)[..., None] * z
    a = beam_angles_rad()[None, :, None]
    dirs = np.cos(a) * x_s + np.sin(a) * y_s
    origins = 1.2 * x_s + np.array([0.0, 0.0, 1.0]) + 0.05 * x_s
    return origins, dirs


def load_note() -> str:
    la = os.getloadavg()
    return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", type=int, default=CIRCLE_PROFILES)
    ap.add_argument("--repeat", type=int, default=3, help="rounds; best of them is printed")
    args = ap.parse_args()

    print(f"before: {load_note()}")
    scene = laboratory(0)
    caster = RayCaster(scene)
    t0 = time.perf_counter()
    origins, dirs = circle_rays(args.profiles)
    n_rays = origins.shape[0] * origins.shape[1]
    print(
        f"scene {scene.name}: {scene.n_faces} triangles; {args.profiles} profiles = {n_rays / 1e6:.2f} M rays "
        f"(generated in {time.perf_counter() - t0:.1f} s)"
    )

    # the bare cast: the embreex scene trimesh built, float32 arrays prepared outside the timing
    o32 = np.ascontiguousarray((origins.reshape(-1, 3) - caster.embree_shift_m).astype(np.float32))
    d32 = np.ascontiguousarray(dirs.reshape(-1, 3).astype(np.float32))
    serial = RayCaster(scene, overlap=False)
    rng = np.random.default_rng(0)
    runs = {
        "bare embreex cast": lambda: caster.embree_scene.run(o32, d32),
        "measure, default noise": (lambda m: lambda: m.measure(caster, origins, dirs, np.random.default_rng(1)))(
            Lms141Model.from_rng(NoiseConfig(), rng)
        ),
        "measure, NoiseConfig.none()": (lambda m: lambda: m.measure(caster, origins, dirs, np.random.default_rng(1)))(
            Lms141Model(NoiseConfig.none())
        ),
        "measure, default, no overlap": (lambda m: lambda: m.measure(serial, origins, dirs, np.random.default_rng(1)))(
            Lms141Model.from_rng(NoiseConfig(), np.random.default_rng(0))
        ),
    }
    # rounds interleave the runs so that a change of the machine's load hits all of them alike
    wall = {k: [] for k in runs}
    cpu = {k: [] for k in runs}
    out = {}
    for _ in range(args.repeat):
        for k, fn in runs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            out[k] = fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    bare = "bare embreex cast"
    for k in runs:
        w, c = min(wall[k]), min(cpu[k])
        ratio = np.median(np.array(wall[k]) / np.array(wall[bare]))
        line = (
            f"{k:30s} wall {w:6.2f} s {n_rays / w / 1e6:5.2f} M rays/s, ratio {w / min(wall[bare]):.2f}x "
            f"(per round median {ratio:.2f}x) | cpu {c:6.2f} s, ratio {c / min(cpu[bare]):.2f}x"
        )
        if k == bare:
            line += f" | misses {np.mean(out[k] < 0) * 100:.3f} %"
        else:
            bt = out[k]
            line += (
                f" | valid {bt.valid.mean() * 100:.1f} %, mixed {bt.mixed.mean() * 100:.2f} %, "
                f"dropped {bt.dropped.mean() * 100:.2f} %"
            )
        print(line)
    print(f"after: {load_note()}")


if __name__ == "__main__":
    main()
