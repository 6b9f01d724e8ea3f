"""ct-SLAM benchmark: the default configuration (and, with --presets, the tuned presets) on the
full simulated programs, against the simulated truth, in one table.

For every row: simulate the program once (``ctbench simulate``, default noise, the row's
simulation seed), build its cloud (``ctbench cloud --per-beam-poses --no-sync``), distort it
(``eval.distort``), correct it (``slam.ctslam.correct``) and measure:

- trajectory: max / p95 position error (m) and max orientation error (deg) of every profile;
- cloud: distance of the corrected points to the truth surface (the scene mesh; mean, p95, on a
  deterministic subsample) and to the truth point of the same (profile, beam);
- wall time, peak memory (each correction runs in its own process).

Rows: the paper's Table 1 shapes (none, linear, sinusoidal, on Circle, Multiline and X), random
walks on all six axes at once on every program and simulation seed, and mixtures no issue names
(several kinds and axes at once, errors that change character along the run). Each row carries
its acceptance bounds (``ok`` / ``MISSED`` in the table); ``p95_ratio`` bounds the cloud p95
against the same program's undistorted row on the same seed. The two X rows of Table 1 also run
with the paper's method (``x-a:paper``, ``x-b:paper``), whose failure there the paper reports:
``fails`` asks for a final position error of at least that share of the input's.

Usage:
    .venv/bin/python benchmarks/bench_ctslam.py [--work DIR] [--rows ROW,...|GROUP] [--presets] [--lanes N]
    .venv/bin/python benchmarks/bench_ctslam.py --list
    .venv/bin/python benchmarks/bench_ctslam.py --scaling
Groups for --rows: all (default), table, random-walk, mixtures, quick (one row per kind).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CTBENCH = str(ROOT / ".venv" / "bin" / "ctbench")


@dataclass(frozen=True)
class Row:
    """One benchmark row: a program and simulation seed, distortions, the tuned preset of its
    shape (None: no preset was tuned for it), acceptance bounds of the default configuration."""

    program: str
    distortions: tuple[str, ...]
    preset: str | None
    bounds: dict = field(default_factory=dict)
    seed: int = 0
    params: str | None = None  # a preset the row runs instead of the default (x-a:paper)
    expect_warning: str | None = None  # a warning the correction must give


def _rw6(seed: int, metres: float = 0.5, degrees: float = 2.0) -> tuple[str, ...]:
    return tuple(
        f"random-walk:{a}:{metres if a in 'xyz' else degrees}:{seed}" for a in ("x", "y", "z", "roll", "pitch", "yaw")
    )


NONE_B = {"pos_max_m": 0.002}
LIN_B = {"pos_max_m": 0.003, "rot_max_deg": 0.1}
SINE_B = {"surf_p95_m": 0.028, "pos_max_m": 0.06}


def _rows() -> dict[str, Row]:
    rows: dict[str, Row] = {}
    for prog, lin_preset in (("multiline", "multiline"), ("circle", "circle")):
        rows[f"{prog}/none"] = Row(prog, (), lin_preset, NONE_B)
        for d, name in (
            ("linear:x:1.0", "linear-x-1m"),
            ("linear:z:1.0", "linear-z-1m"),
            ("linear:yaw:5", "linear-yaw-5deg"),
        ):
            rows[f"{prog}/{name}"] = Row(prog, (d,), lin_preset, LIN_B)
    for prog, wns in (("multiline", (20, 40)), ("circle", (12.5,))):
        for wn in wns:
            preset = {20: "multiline-sine", 40: "multiline-sine40", 12.5: "circle-sine"}[wn]
            for axis, amp, unit in (("x", 0.2, "m"), ("z", 0.2, "m"), ("yaw", 2, "deg")):
                rows[f"{prog}/sine-{axis}-{amp:g}{unit}-{wn:g}"] = Row(
                    prog, (f"sine:{axis}:{amp}:{wn}",), preset, SINE_B
                )
    rows["x/none"] = Row("x", (), "x-b", {})
    rows["x/linear-x-0.5m-b"] = Row("x", ("linear:x:0.5",), "x-b", {"pos_max_m": 0.01})
    # the paper's failure: two metascans that hardly overlap, almost no improvement, and the warning
    rows["x/linear-x-0.5m-a-paper"] = Row(
        "x", ("linear:x:0.5",), None, {"fails": 0.5}, params="x-a:paper", expect_warning="linking them to the first"
    )
    # and the paper's row b: metascans of 250 profiles that do not overlap, the cloud breaks
    rows["x/linear-x-0.5m-b-paper"] = Row("x", ("linear:x:0.5",), None, {"fails": 0.5}, params="x-b:paper")
    for seed in (0, 1, 2):
        for prog in ("multiline", "circle", "x"):
            if seed:
                rows[f"{prog}/none-seed{seed}"] = Row(prog, (), None, NONE_B if prog != "x" else {}, seed)
            rw_b = {"pos_max_m": 0.03 if prog == "x" else 0.015, "rot_max_deg": 0.1, "p95_ratio": 1.05}
            rows[f"{prog}/random-walk-seed{seed}"] = Row(prog, _rw6(seed), None, rw_b, seed)
    # shapes no issue names: several kinds and axes at once; a slow walk under fast waves; rotations
    # about the axes the table leaves out; a drift that turns round (a wave of one period)
    mix = {
        "mix-linear-sine-walk": ("linear:y:0.6", "sine:z:0.1:30", "random-walk:yaw:1:7"),
        "mix-roll-pitch": ("sine:roll:1.5:25", "linear:pitch:3"),
        "mix-slow-fast": ("random-walk:x:0.3:4", "sine:y:0.05:80", "sine:x:0.1:15"),
        "turning-drift": ("sine:x:0.5:1", "sine:z:0.3:0.5"),
    }
    for prog in ("multiline", "circle", "x"):
        for name, dists in mix.items():
            rows[f"{prog}/{name}"] = Row(prog, dists, None, {})
    return rows


ROWS = _rows()
GROUPS = {
    "all": list(ROWS),
    "table": [
        n
        for n, r in ROWS.items()
        if r.seed == 0 and "random-walk" not in n and not n.split("/")[1].startswith(("mix", "turning"))
    ],
    "random-walk": [n for n, r in ROWS.items() if "random-walk" in n or "none-seed" in n],
    "mixtures": [n for n in ROWS if n.split("/")[1].startswith(("mix", "turning"))],
    "quick": [
        "multiline/none",
        "multiline/linear-x-1m",
        "multiline/sine-z-0.2m-40",
        "multiline/random-walk-seed0",
        "circle/sine-x-0.2m-12.5",
        "x/linear-x-0.5m-b",
    ],
}


def _run(*args: str) -> None:
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{r.stderr}")


def prepare(work: Path, program: str, seed: int = 0) -> tuple[Path, Path]:
    """The dataset and cloud folders of a program (simulated once, then reused); ``seed`` > 0: another
    realisation of the scene, clocks and noise, in folders of its own."""
    name = program if seed == 0 else f"{program}-seed{seed}"
    ds, cl = work / name, work / f"{name}-cloud"
    if not (ds / "dataset.json").exists():
        _run(CTBENCH, "simulate", "--program", program, "--seed", str(seed), "--out", str(ds), "--force")
    found = json.loads((ds / "dataset.json").read_text()).get("config", {}).get("seed")
    if found != seed:
        raise SystemExit(f"{ds}/dataset.json was simulated with seed {found}, not {seed}: remove the folder")
    if not (cl / "cloud.ply").exists():
        _run(CTBENCH, "cloud", str(ds), "--out", str(cl), "--per-beam-poses", "--no-sync", "--force")
    return ds, cl


def _traj_errors(T: np.ndarray, Tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from slam import se3

    pos = np.linalg.norm(T[:, :3, 3] - Tt[:, :3, 3], axis=1)
    R = np.einsum("nji,njk->nik", Tt[:, :3, :3], T[:, :3, :3])
    return pos, np.rad2deg(se3.rotation_angle(R))


def _cloud_errors(survey, truth, max_points: int = 300_000) -> dict[str, float]:
    from eval import metrics as M

    pc = survey.points_world()
    out: dict[str, float] = {}
    if truth.scene is not None:
        sd = M.surface_distances(pc.xyz_m, truth.scene.mesh, max_points=max_points)
        out.update(surf_mean_m=sd.stats.mean, surf_p95_m=sd.stats.p95, surf_max_m=sd.stats.max)
    tp = M.truth_point_errors(pc.xyz_m, pc.profile, pc.beam, truth.xyz_m, truth.profile, truth.beam)
    out.update(point_mean_m=tp.stats.mean, point_p95_m=tp.stats.p95)
    return out


def _params(config: str | None):
    from slam.ctslam import SlamParams, load_preset

    return SlamParams() if config in (None, "default") else load_preset(config)


def run_row(name: str, work: Path, config: str | None = None) -> dict:
    """One row in this process: distort, correct with ``config`` (None: the row's own, i.e. the
    default or its ``params``), measure. Returns a JSON-able dict."""
    from eval.distort import distort, parse_distortion
    from eval.evaluation import load_truth
    from slam.ctslam import correct
    from slam.io.survey_io import read_survey

    row = ROWS[name]
    config = config or row.params or "default"
    ds, cl = prepare(work, row.program, row.seed)
    survey = read_survey(cl)
    truth, _ = load_truth(ds, with_scene=True)
    Tt = truth.trajectory.T_world_sensor[survey.profiles.profile_id]
    specs = [parse_distortion(d) for d in row.distortions]
    inp = distort(survey, specs) if specs else survey
    params = _params(config)
    t0 = time.perf_counter()
    res = correct(inp, params)
    wall = time.perf_counter() - t0
    pos, rot = _traj_errors(res.survey.trajectory.T_world_sensor, Tt)
    pos0, rot0 = _traj_errors(inp.trajectory.T_world_sensor, Tt)
    rep = res.report
    out = {
        "row": name,
        "config": config,
        "program": row.program,
        "seed": row.seed,
        "profiles": len(survey),
        "wall_s": wall,
        "input_pos_max_m": float(pos0.max()),
        "input_rot_max_deg": float(rot0.max()),
        "pos_max_m": float(pos.max()),
        "pos_p95_m": float(np.percentile(pos, 95)),
        "rot_max_deg": float(rot.max()),
        "stages_s": {k: round(v, 2) for k, v in rep.wall_s.items()},
        "iterations": len(rep.iterations),
        "converged": rep.converged,
        "range_bias_m": rep.range_bias_m,
        "warnings": rep.warnings,
        # what the data decided: LUM skipped or checked, where the normals were estimated again
        "metascan_check": rep.metascan_check,
        "normals_renewed_at": [st.iteration for st in rep.iterations if st.normals_renewed],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    out.update(_cloud_errors(res.survey, truth))
    out.update({f"input_{k}": v for k, v in _cloud_errors(inp, truth).items()})
    return out


def _child(name: str, work: Path, config: str | None) -> dict:
    args = [sys.executable, __file__, "--one", name, "--work", str(work)]
    if config:
        args += ["--config", config]
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        return {
            "row": name,
            "config": config,
            "error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed",
        }
    return json.loads(r.stdout.strip().splitlines()[-1])


def _undistorted(name: str) -> str | None:
    row = ROWS[name]
    ref = f"{row.program}/none" + (f"-seed{row.seed}" if row.seed else "")
    return ref if ref in ROWS else None


def check(name: str, res: dict, results: dict[tuple[str, str], dict]) -> list[str]:
    """The row's bounds against a result: ['pos_max_m<=0.003:ok', ...]."""
    row = ROWS[name]
    marks = []
    for key, bound in row.bounds.items():
        if key == "fails":
            ratio = res["pos_max_m"] / res["input_pos_max_m"]
            marks.append(f"fails (out/in={ratio:.2f}>={bound:g}):{'ok' if ratio >= bound else 'MISSED'}")
        elif key == "p95_ratio":
            ref = results.get((_undistorted(name) or "", res.get("config", "")))
            if ref is None or "surf_p95_m" not in ref:
                marks.append("p95_ratio:no undistorted row")
                continue
            ratio = res["surf_p95_m"] / ref["surf_p95_m"]
            marks.append(f"p95/none={ratio:.3f}<={bound:g}:{'ok' if ratio <= bound else 'MISSED'}")
        elif key in res:
            marks.append(f"{key}<={bound:g}:{'ok' if res[key] <= bound else 'MISSED'}")
    if row.expect_warning:
        hit = any(row.expect_warning in w for w in res.get("warnings", []))
        marks.append(f"warning '{row.expect_warning}':{'ok' if hit else 'MISSED'}")
    return marks


def _table(names: list[str], configs: list[str], results: dict[tuple[str, str], dict]) -> str:
    head = (
        f"{'row':34s} {'config':18s} {'pos max m':>10s} {'rot max':>8s} {'surf p95':>9s} {'p95 in':>8s} "
        f"{'wall s':>7s} {'RSS GB':>6s}  checks"
    )
    lines = [head, "-" * len(head)]
    for name in names:
        for config in configs:
            res = results.get((name, config))
            if res is None:
                continue
            if "error" in res:
                lines.append(f"{name:34s} {config:18s} ERROR {res['error']}")
                continue
            marks = check(name, res, results) if config in ("default", ROWS[name].params) else []
            lines.append(
                f"{name:34s} {config:18s} {res['pos_max_m']:10.4f} {res['rot_max_deg']:8.3f} "
                f"{res['surf_p95_m']:9.4f} {res['input_surf_p95_m']:8.4f} {res['wall_s']:7.1f} "
                f"{res['peak_rss_mb'] / 1024:6.2f}  {' '.join(marks)}"
            )
    return "\n".join(lines)


def _speed_lines(names: list[str], results: dict[tuple[str, str], dict]) -> list[str]:
    out = []
    for name in names:
        d = results.get((name, ROWS[name].params or "default"))
        p = results.get((name, ROWS[name].preset or ""))
        if d and p and "error" not in d and "error" not in p:
            r = d["wall_s"] / p["wall_s"]
            out.append(
                f"{name:34s} default {d['wall_s']:6.1f} s / preset {p['wall_s']:6.1f} s = {r:4.2f} "
                f"{'ok' if r <= 2.0 else 'MISSED'} (<= 2)"
            )
    return out


def _scaling(work: Path) -> None:
    """The default on the first 2k / 4k / 8k / all profiles of Multiline, linear x drift."""
    from eval.distort import distort, parse_distortion
    from slam.ctslam import correct
    from slam.io.survey_io import read_survey
    from slam.types import Survey

    _, cl = prepare(work, "multiline")
    full = read_survey(cl)
    print(f"{'profiles':>9} {'wall s':>7} {'stages'}")
    for n in (2000, 4000, 8000, len(full)):
        idx = np.arange(min(n, len(full)))
        s = Survey(full.profiles.select(idx), full.trajectory.select(idx), full.per_beam_poses)
        s = distort(s, [parse_distortion(f"linear:x:{len(idx) / len(full):.4f}")])
        t0 = time.perf_counter()
        res = correct(s, _params("default"))
        print(f"{len(idx):9d} {time.perf_counter() - t0:7.1f} {res.report.wall_s}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--work", type=Path, default=Path(os.environ.get("CTBENCH_BENCH_WORK", "/tmp/ctbench-bench-ctslam"))
    )
    ap.add_argument("--rows", default="all", help="comma-separated row names or a group (see --list)")
    ap.add_argument("--presets", action="store_true", help="also run each row's tuned preset (and compare wall times)")
    ap.add_argument("--config", help="run this preset instead of the default (NAME or NAME:paper)")
    ap.add_argument("--out", type=Path, help="JSON file for the results (default: WORK/bench_ctslam.json)")
    ap.add_argument("--scaling", action="store_true", help="only the wall time of the default on 2k..12k profiles")
    ap.add_argument(
        "--lanes",
        type=int,
        default=1,
        help="rows run at once, each in its own process (wall times are then those of a loaded machine)",
    )
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    a = ap.parse_args()
    from eval.allocator import keep_freed_memory

    keep_freed_memory()  # as ctbench's own processes run (eval.allocator)
    if a.list:
        for g, names in GROUPS.items():
            print(f"group {g}: {len(names)} rows")
        for n, r in ROWS.items():
            print(f"{n:34s} seed {r.seed} {' '.join(r.distortions) or '-':60s} preset {r.preset or '-':16s} {r.bounds}")
        return
    a.work.mkdir(parents=True, exist_ok=True)
    if a.one:
        print(json.dumps(run_row(a.one, a.work, a.config), default=float))
        return
    if a.scaling:
        _scaling(a.work)
        return
    names = GROUPS[a.rows] if a.rows in GROUPS else [n.strip() for n in a.rows.split(",") if n.strip()]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise SystemExit(f"unknown row(s) {', '.join(unknown)}; see --list")
    # a row with a p95 bound needs its undistorted row
    for n in list(names):
        ref = _undistorted(n)
        if "p95_ratio" in ROWS[n].bounds and ref and ref not in names:
            names.insert(0, ref)
    results: dict[tuple[str, str], dict] = {}
    configs: list[str] = []
    out = a.out or a.work / "bench_ctslam.json"
    jobs = []
    for name in names:
        row = ROWS[name]
        todo = [a.config or row.params or "default"]
        if a.presets and row.preset and not a.config:
            todo.append(row.preset)
        for config in todo:
            if config not in configs:
                configs.append(config)
            jobs.append((name, config))
    # the datasets first, one at a time: two rows of one program must not simulate it together
    for program, seed in dict.fromkeys((ROWS[n].program, ROWS[n].seed) for n, _ in jobs):
        prepare(a.work, program, seed)

    def run(job: tuple[str, str]) -> tuple[tuple[str, str], dict, float]:
        t0 = time.perf_counter()
        name, config = job
        return job, _child(name, a.work, None if config == "default" else config), time.perf_counter() - t0

    with ThreadPoolExecutor(max_workers=max(1, a.lanes)) as pool:
        # one lane finishes the jobs in their order; several, in the order they end
        for fut in as_completed([pool.submit(run, j) for j in jobs]):
            (name, config), r, wall = fut.result()
            results[(name, config)] = r
            _save(out, results)  # an interrupted run keeps its finished rows
            msg = r.get("error") or (
                f"pos max {r['pos_max_m']:.4f} m, rot max {r['rot_max_deg']:.3f} deg, "
                f"surf p95 {r['surf_p95_m']:.4f} m, {r['wall_s']:.0f} s"
            )
            print(f"[{wall:5.0f} s] {name} ({config}): {msg}", flush=True)
    print()
    print(_table(names, configs, results))
    if a.presets:
        print()
        print("\n".join(_speed_lines(names, results)))
    _save(out, results)
    print(f"\nresults: {out}")


def _save(out: Path, results: dict[tuple[str, str], dict]) -> None:
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps([{"key": list(k), **v} for k, v in results.items()], indent=1, default=float))
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
