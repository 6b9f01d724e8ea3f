"""Self-calibration benchmark (issue 16): accuracy, honesty of sigma, wall time and memory.

For every row: simulate the program (``ctbench simulate``, default noise, the standstills
shortened to 0.3 s so that the standstill sync has nothing to work with) with an injected mount
error and an RSI delay, calibrate it from the nominal mount and zero offsets (``ctbench
calibrate``, in its own process: wall time and peak memory are the calibration's alone, map
quality included) and compare with the simulated truth (dataset.json): each mount component in
the sensor frame, the time offset (``truth.arm_behind_laser_s``) and the range offset
(``truth.range_bias_m``).

Rows: each mount component alone (20 mm; 2 deg) and three random combined errors (each
translation up to 30 mm, each angle up to 3 deg), each with a random RSI delay in 0 .. 50 ms
(seeded by program, simulation seed and row), on the full Circle and Multiline, simulation
seeds 0, 1, 2. The targets: translation within 1 mm, angle within 0.05 deg, time offset within
0.5 ms, range offset within 1 mm; errors within 3 sigma; full Multiline <= 120 s, <= 3 GB.

Usage:
    .venv/bin/python benchmarks/bench_calibrate.py [--work DIR] [--programs circle,multiline]
        [--seeds 0,1,2] [--rows dx,dy,dz,droll,dpitch,dyaw,comb1,comb2,comb3] [--time-scale S]
        [--param KEY=VALUE ...] [--keep] [--out FILE.json]
Datasets are simulated into --work and deleted after their row unless --keep (a kept dataset
with the same configuration is reused); finished rows in --out are reused (resumable).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CTBENCH = str(ROOT / ".venv" / "bin" / "ctbench")
PYTHON = str(ROOT / ".venv" / "bin" / "python")

COMPONENTS = ("x", "y", "z", "roll", "pitch", "yaw", "time", "range")
#: display unit factor from m / rad / s and the bound of the issue in that unit
SHOW = {
    "x": (1e3, 1.0),
    "y": (1e3, 1.0),
    "z": (1e3, 1.0),
    "roll": (180 / math.pi, 0.05),
    "pitch": (180 / math.pi, 0.05),
    "yaw": (180 / math.pi, 0.05),
    "time": (1e3, 0.5),
    "range": (1e3, 1.0),
}
SINGLE = {
    "dx": (0.02, 0, 0, 0, 0, 0),
    "dy": (0, 0.02, 0, 0, 0, 0),
    "dz": (0, 0, 0.02, 0, 0, 0),
    "droll": (0, 0, 0, 2, 0, 0),
    "dpitch": (0, 0, 0, 0, 2, 0),
    "dyaw": (0, 0, 0, 0, 0, 2),
}
ROWS = (*SINGLE, "comb1", "comb2", "comb3")
PROGRAM_ID = {"circle": 1, "multiline": 2, "x": 3}


def row_config(program: str, seed: int, row: str) -> dict:
    """The injected error (m, deg) and RSI delay (ms) of a row: seeded, the same on every machine."""
    rng = np.random.default_rng([PROGRAM_ID[program], seed, ROWS.index(row), 16])
    delay = float(np.round(rng.uniform(0.0, 50.0), 3))
    if row in SINGLE:
        err = SINGLE[row]
    else:
        err = tuple(
            float(v) for v in np.round(np.concatenate([rng.uniform(-0.03, 0.03, 3), rng.uniform(-3.0, 3.0, 3)]), 5)
        )
    return {"program": program, "seed": seed, "row": row, "calib_error": list(err), "rsi_delay_ms": delay}


def simulate(cfg: dict, folder: Path, time_scale: float) -> None:
    want = {
        "calib_error": cfg["calib_error"],
        "seed": cfg["seed"],
        "time_scale": time_scale,
        "delay_s": cfg["rsi_delay_ms"] / 1e3,
    }
    ds = folder / "dataset.json"
    if ds.exists():
        d = json.loads(ds.read_text())
        have = {
            "calib_error": d["config"]["calib_error"],
            "seed": d["seed"],
            "time_scale": d["config"]["time_scale"],
            "delay_s": d["config"]["clocks"]["rsi_delay_s"],
        }
        if have == want and d["config"]["program"]["standstill_s"] == 0.3:
            return
    cmd = [
        CTBENCH,
        "simulate",
        "--program",
        cfg["program"],
        "--seed",
        str(cfg["seed"]),
        "--out",
        str(folder),
        "--calib-error",
        ",".join(f"{v:g}" for v in cfg["calib_error"]),
        "--rsi-delay-ms",
        f"{cfg['rsi_delay_ms']:g}",
        "--param",
        "standstill_s=0.3",
        "--time-scale",
        f"{time_scale:g}",
        "--force",
    ]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def truth_of(folder: Path) -> np.ndarray:
    from slam.calibrate import mount_components

    d = json.loads((folder / "dataset.json").read_text())
    comp = mount_components(np.array(d["T_flange_sensor"]), np.array(d["truth"]["T_flange_sensor"]))
    return np.concatenate([comp, [d["truth"]["arm_behind_laser_s"], d["truth"]["range_bias_m"]]])


def one(folder: str, out: str, params: list[str]) -> None:
    """In a child process: calibrate and print wall time, peak memory and the result as JSON."""
    from eval.stages.calibrate import build_calibrate_options, run_calibrate

    t0 = time.perf_counter()
    run = run_calibrate(folder, out, options=build_calibrate_options(None, params), force=True)
    wall = time.perf_counter() - t0
    res = run.result
    est = np.concatenate([res.mount_error, [res.time_offset_s, res.range_offset_m]])
    print(
        json.dumps(
            {
                "wall_s": wall,
                "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
                "estimate": est.tolist(),
                "sigma": [res.sigma.get(c) for c in COMPONENTS],
                "determined": [res.determined.get(c, False) for c in COMPONENTS],
                "converged": res.converged,
                "timings_s": res.timings_s,
                "warnings": list(res.warnings),
                "map_before": run.quality_before,
                "map_after": run.quality_after,
            }
        )
    )


def fmt_row(r: dict) -> str:
    cells = []
    for i, c in enumerate(COMPONENTS):
        f, bound = SHOW[c]
        if not r["determined"][i]:
            cells.append("n.d.")
            continue
        e = (r["estimate"][i] - r["truth"][i]) * f
        z = abs(e) / max(r["sigma"][i] * f, 1e-12)
        flag = "" if abs(e) <= bound else " MISSED"
        cells.append(f"{e:+.3f} ({z:.1f}σ){flag}")
    inj = ",".join(f"{v:g}" for v in r["calib_error"])
    return (
        f"| {r['program']} | {r['seed']} | {r['row']} | {inj} | {r['rsi_delay_ms']:.1f} | "
        + " | ".join(cells)
        + f" | {r['wall_s']:.0f} | {r['peak_gb']:.2f} |"
    )


def summary(rows: list[dict]) -> list[str]:
    """The README's table: per program, the largest error of each component over the rows (its
    bound beside), how many errors lie within 3 sigma, wall time and peak memory."""
    head = (
        "| program | rows | x (mm) | y (mm) | z (mm) | roll (°) | pitch (°) | yaw (°) | time (ms) | range (mm) "
        "| within 3σ | RMS error/σ | wall (s) | peak (GB) |"
    )
    out = [head, "|" + "---|" * 14]
    bounds = "| bound | | " + " | ".join(f"{SHOW[c][1]:g}" for c in COMPONENTS) + " | | | 120 | 3 |"
    for prog in sorted({r["program"] for r in rows}):
        rs = [r for r in rows if r["program"] == prog]
        cells, zs = [], []
        for i, c in enumerate(COMPONENTS):
            f, bound = SHOW[c]
            errs = [abs(r["estimate"][i] - r["truth"][i]) * f for r in rs if r["determined"][i]]
            zs += [(r["estimate"][i] - r["truth"][i]) / r["sigma"][i] for r in rs if r["determined"][i]]
            nd = sum(1 for r in rs if not r["determined"][i])
            if not errs:
                cells.append(f"not determined ({nd} rows)")
                continue
            cell = f"{max(errs):.3f}" + ("" if max(errs) <= bound else " MISSED")
            cells.append(cell + (f" ({nd} rows n.d.)" if nd else ""))
        zs = np.abs(zs)
        walls = [r["wall_s"] for r in rs]
        out.append(
            f"| {prog} | {len(rs)} | "
            + " | ".join(cells)
            + f" | {int(np.sum(zs <= 3))} of {len(zs)} | {np.sqrt(np.mean(zs**2)):.2f}"
            + f" | {min(walls):.0f}-{max(walls):.0f} | {max(r['peak_gb'] for r in rs):.2f} |"
        )
    return out + [bounds]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/ctbench-bench-calibrate")
    ap.add_argument("--programs", default="circle,multiline")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--param", action="append", default=[], help="calibration parameter KEY=VALUE")
    ap.add_argument("--keep", action="store_true", help="keep the simulated datasets")
    ap.add_argument("--out", default=None, help="results JSON (default: WORK/calibrate_rows.json)")
    ap.add_argument("--one", nargs=2, metavar=("DATASET", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        one(a.one[0], a.one[1], a.param)
        return 0
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(a.out) if a.out else work / "calibrate_rows.json"
    done = json.loads(out.read_text()) if out.exists() else []
    rows: list[dict] = []
    print(
        "| program | seed | row | injected (m, deg) | delay (ms) | x (mm) | y (mm) | z (mm) | roll (°) | pitch (°) "
        "| yaw (°) | time (ms) | range (mm) | wall (s) | peak (GB) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for prog in a.programs.split(","):
        for seed in (int(s) for s in a.seeds.split(",")):
            for row in a.rows.split(","):
                cfg = row_config(prog, seed, row)
                key = {**cfg, "time_scale": a.time_scale, "params": a.param}
                prev = [r for r in done if r.get("key") == key]
                if prev:
                    rows.append(prev[0])
                    print(fmt_row(prev[0]), flush=True)
                    continue
                folder = work / f"{prog}-s{seed}-{row}"
                simulate(cfg, folder, a.time_scale)
                cal = work / f"{prog}-s{seed}-{row}-cal"
                p = subprocess.run(
                    [PYTHON, __file__, "--one", str(folder), str(cal), *sum((["--param", x] for x in a.param), [])],
                    check=True,
                    capture_output=True,
                    text=True,
                )
                r = {
                    **cfg,
                    "key": key,
                    **json.loads(p.stdout.strip().splitlines()[-1]),
                    "truth": truth_of(folder).tolist(),
                }
                rows.append(r)
                done = [d for d in done if d.get("key") != key] + [r]
                tmp = out.with_suffix(".tmp")
                tmp.write_text(json.dumps(done, indent=1))
                os.replace(tmp, out)
                print(fmt_row(r), flush=True)
                if not a.keep:
                    shutil.rmtree(folder, ignore_errors=True)
    print()
    print(
        "Error = estimate - truth in the unit of the column (sigma: the reported standard deviation; n.d.: not "
        "determined by the motion, left at the initial value)."
    )
    print()
    print(
        "Largest |error| over the rows (determined components), errors within 3 sigma, wall time and peak "
        "memory of each calibration (map quality included):"
    )
    print()
    for line in summary(rows):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
