"""ct-SLAM benchmark (issue 4): accuracy and speed on the full simulated programs.

For every row: simulate the program once (``ctbench simulate``, default noise), build its cloud
(``ctbench cloud --per-beam-poses --no-sync``), distort it (``eval.distort``), correct it
(``slam.ctslam.correct`` with the row's preset) and measure against the simulated truth:

- trajectory: max / p95 position error (m) and max orientation error (deg) of every profile;
- cloud: distance of the corrected points to the truth surface (the scene mesh; mean, p95, max,
  on a deterministic subsample) and to the truth point of the same (profile, beam);
- wall time per stage (reduce, normals, metascans, semi-rigid; per semi-rigid iteration: pairs,
  assembly, solve), peak memory (each row runs in its own process).

``--scaling`` corrects the first 2k / 4k / 8k / all profiles of Multiline (linear 1 m on x, the
amplitude scaled with the prefix so that the drift rate stays the same) and prints how the time
of each stage grows.

Usage:
    .venv/bin/python benchmarks/bench_ctslam.py [--work DIR] [--rows ROW,...] [--scaling] [--seed N]
    .venv/bin/python benchmarks/bench_ctslam.py --list
The targets of the issue are printed next to each figure (ok / MISSED).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CTBENCH = str(ROOT / ".venv" / "bin" / "ctbench")

# name: (program, distortions, preset, targets) -- targets: metric -> upper bound (issue 4)
ROWS: dict[str, tuple[str, list[str], str, dict[str, float]]] = {
    "multiline/none": ("multiline", [], "multiline", {"pos_max_m": 0.005}),
    "multiline/linear-x-1m": ("multiline", ["linear:x:1.0"], "multiline",
                              {"pos_max_m": 0.045, "rot_max_deg": 0.45, "surf_mean_m": 0.02}),
    "multiline/linear-z-1m": ("multiline", ["linear:z:1.0"], "multiline",
                              {"pos_max_m": 0.045, "rot_max_deg": 0.45, "surf_mean_m": 0.02}),
    "multiline/linear-yaw-5deg": ("multiline", ["linear:yaw:5"], "multiline",
                                  {"pos_max_m": 0.045, "rot_max_deg": 0.45, "surf_mean_m": 0.02}),
    "multiline/sine-x-0.2m-20": ("multiline", ["sine:x:0.2:20"], "multiline-sine", {"surf_p95_m": 0.03}),
    "multiline/sine-x-0.2m-40": ("multiline", ["sine:x:0.2:40"], "multiline-sine40", {"surf_p95_m": 0.03}),
    "multiline/sine-z-0.2m-20": ("multiline", ["sine:z:0.2:20"], "multiline-sine", {"surf_p95_m": 0.03}),
    "multiline/sine-yaw-2deg-20": ("multiline", ["sine:yaw:2:20"], "multiline-sine", {"surf_p95_m": 0.03}),
    "multiline/sine-z-0.2m-40": ("multiline", ["sine:z:0.2:40"], "multiline-sine40", {"surf_p95_m": 0.03}),
    "multiline/sine-yaw-2deg-40": ("multiline", ["sine:yaw:2:40"], "multiline-sine40", {"surf_p95_m": 0.03}),
    "circle/none": ("circle", [], "circle", {"pos_max_m": 0.005}),
    "circle/linear-x-1m": ("circle", ["linear:x:1.0"], "circle", {"pos_max_m": 0.14, "rot_max_deg": 4.5}),
    "circle/linear-z-1m": ("circle", ["linear:z:1.0"], "circle", {"pos_max_m": 0.14, "rot_max_deg": 4.5}),
    "circle/linear-yaw-5deg": ("circle", ["linear:yaw:5"], "circle", {"pos_max_m": 0.14, "rot_max_deg": 4.5}),
    "circle/sine-x-0.2m-12.5": ("circle", ["sine:x:0.2:12.5"], "circle-sine", {"surf_p95_m": 0.03}),
    "circle/sine-z-0.2m-12.5": ("circle", ["sine:z:0.2:12.5"], "circle-sine", {"surf_p95_m": 0.03}),
    "circle/sine-yaw-2deg-12.5": ("circle", ["sine:yaw:2:12.5"], "circle-sine", {"surf_p95_m": 0.03}),
    "x/linear-x-0.5m-a": ("x", ["linear:x:0.5"], "x-a", {}),
    "x/linear-x-0.5m-b": ("x", ["linear:x:0.5"], "x-b", {}),
}
DEFAULT_ROWS = [r for r in ROWS if not r.startswith("x/")] + ["x/linear-x-0.5m-a", "x/linear-x-0.5m-b"]
AIMS = {"multiline/linear-x-1m": {"pos_max_m": 0.01}, "circle/linear-x-1m": {"pos_max_m": 0.02}}
TIME_TARGET_S = {"multiline/linear-x-1m": 600.0}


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


def run_row(name: str, work: Path, prefix: int | None = None, overrides: dict | None = None, seed: int = 0) -> dict:
    """One row in this process: distort, correct, measure. Returns a JSON-able dict."""
    from eval.distort import distort, parse_spec
    from eval.evaluation import load_truth
    from slam.ctslam import SlamParams, correct, preset_params
    from slam.io.survey_io import read_survey
    from slam.types import Survey

    program, dists, preset, _ = ROWS[name]
    ds, cl = prepare(work, program, seed)
    survey = read_survey(cl)
    scale = 1.0
    if prefix is not None and prefix < len(survey):
        idx = np.arange(prefix)
        scale = (survey.profiles.stamps_s[prefix - 1] - survey.profiles.stamps_s[0]) / (
            survey.profiles.stamps_s[-1] - survey.profiles.stamps_s[0])
        survey = Survey(survey.profiles.select(idx), survey.trajectory.select(idx), survey.per_beam_poses)
    specs = []
    for d in dists:
        kind, rest = d.split(":", 1)
        s = parse_spec(kind, rest)
        specs.append(s.model_copy(update={"amplitude": s.amplitude * scale}) if kind == "linear" else s)
    truth, _ = load_truth(ds, with_scene=prefix is None)
    Tt = truth.trajectory.T_world_sensor[survey.profiles.profile_id]
    inp = distort(survey, specs) if specs else survey
    params = preset_params(preset)
    if overrides:
        params = SlamParams(**{**params.model_dump(), **overrides})
    t0 = time.perf_counter()
    res = correct(inp, params)
    wall = time.perf_counter() - t0
    pos, rot = _traj_errors(res.survey.trajectory.T_world_sensor, Tt)
    pos0, rot0 = _traj_errors(inp.trajectory.T_world_sensor, Tt)
    rep = res.report
    its = rep.iterations
    out = {
        "row": name, "seed": seed, "profiles": len(survey), "preset": preset, "wall_s": wall,
        "input_pos_max_m": float(pos0.max()), "input_rot_max_deg": float(rot0.max()),
        "pos_max_m": float(pos.max()), "pos_p95_m": float(np.percentile(pos, 95)), "pos_mean_m": float(pos.mean()),
        "rot_max_deg": float(rot.max()), "stages_s": {k: round(v, 2) for k, v in rep.wall_s.items()},
        "iterations": len(its), "converged": rep.converged,
        "per_iteration_s": {k: float(np.mean([getattr(i, k) for i in its])) if its else 0.0
                            for k in ("t_pairs_s", "t_assembly_s", "t_solve_s")},
        "pairs": int(its[-1].pairs) if its else 0, "cg_iterations": [i.solver.get("iterations") for i in its],
        "metascans": rep.n_metascans, "range_bias_m": rep.range_bias_m, "targets": rep.n_targets, "queries": rep.n_queries,
        "unconstrained": rep.unconstrained, "warnings": rep.warnings,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    if prefix is None:
        out.update(_cloud_errors(res.survey, truth))
        out.update({f"input_{k}": v for k, v in _cloud_errors(inp, truth).items()})
    return out


def _child(name: str, work: Path, prefix: int | None = None, seed: int = 0) -> dict:
    args = [sys.executable, __file__, "--one", name, "--work", str(work), "--seed", str(seed)]
    if prefix is not None:
        args += ["--prefix", str(prefix)]
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        return {"row": name, "error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def _check(name: str, res: dict) -> str:
    marks = []
    for key, bound in ROWS[name][3].items():
        if key in res:
            marks.append(f"{key}<={bound:g}:{'ok' if res[key] <= bound else 'MISSED'}")
    for key, bound in AIMS.get(name, {}).items():
        if key in res:
            marks.append(f"aim {key}<={bound:g}:{'ok' if res[key] <= bound else 'not yet'}")
    if name in TIME_TARGET_S:
        marks.append(f"wall<={TIME_TARGET_S[name]:g}s:{'ok' if res['wall_s'] <= TIME_TARGET_S[name] else 'MISSED'}"
                     f" (aim 60 s: {'ok' if res['wall_s'] <= 60 else 'not yet'})")
    return "  ".join(marks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(os.environ.get("CTBENCH_BENCH_WORK", "/tmp/ctbench-bench-ctslam")))
    ap.add_argument("--rows", default=",".join(DEFAULT_ROWS), help="comma-separated row names (see --list)")
    ap.add_argument("--scaling", action="store_true", help="only the 2k/4k/8k/all-profile scaling of Multiline")
    ap.add_argument("--seed", type=int, default=0,
                    help="simulation seed of the rows' datasets (scene, clocks, noise); 0 is the table's")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--prefix", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.list:
        for n, (p, d, pre, t) in ROWS.items():
            print(f"{n:32s} {p:10s} {' '.join(d) or '-':24s} preset {pre:15s} targets {t}")
        return
    a.work.mkdir(parents=True, exist_ok=True)
    if a.one:
        print(json.dumps(run_row(a.one, a.work, a.prefix, seed=a.seed), default=float))
        return
    results = []
    if a.scaling:
        prepare(a.work, "multiline", a.seed)
        print(f"{'profiles':>9} {'wall s':>7} {'reduce':>7} {'normals':>8} {'metasc.':>8} {'semi':>7} "
              f"{'its':>4} {'pairs/it':>9} {'asm/it':>7} {'solve/it':>9} {'RSS MB':>7} {'pos max m':>10}")
        for n in (2000, 4000, 8000, None):
            r = _child("multiline/linear-x-1m", a.work, n, a.seed)
            results.append(r)
            if "error" in r:
                print(n, r["error"])
                continue
            s, it = r["stages_s"], r["per_iteration_s"]
            print(f"{r['profiles']:9d} {r['wall_s']:7.1f} {s.get('reduce', 0):7.1f} {s.get('normals', 0):8.1f} "
                  f"{s.get('metascans', 0):8.1f} {s.get('semi_rigid', 0):7.1f} {r['iterations']:4d} "
                  f"{it['t_pairs_s']:9.2f} {it['t_assembly_s']:7.2f} {it['t_solve_s']:9.2f} {r['peak_rss_mb']:7.0f} "
                  f"{r['pos_max_m']:10.4f}")
    else:
        for name in a.rows.split(","):
            if name not in ROWS:
                raise SystemExit(f"unknown row {name!r}; see --list")
            r = _child(name, a.work, seed=a.seed)
            results.append(r)
            if "error" in r:
                print(f"{name}: ERROR {r['error']}")
                continue
            print(f"{name}: {r['profiles']} profiles, preset {r['preset']}, {r['wall_s']:.1f} s "
                  f"({', '.join(f'{k} {v:.1f}' for k, v in r['stages_s'].items() if k != 'total')}), "
                  f"{r['iterations']} it, peak {r['peak_rss_mb']:.0f} MB")
            print(f"    trajectory: pos max {r['pos_max_m']:.4f} m (p95 {r['pos_p95_m']:.4f}; input {r['input_pos_max_m']:.3f})"
                  f", rot max {r['rot_max_deg']:.3f} deg (input {r['input_rot_max_deg']:.2f})")
            if "surf_mean_m" in r:
                print(f"    cloud to truth surface: mean {r['surf_mean_m']:.4f} p95 {r['surf_p95_m']:.4f} "
                      f"max {r['surf_max_m']:.3f} m (input mean {r['input_surf_mean_m']:.4f} p95 "
                      f"{r['input_surf_p95_m']:.4f}); to truth points mean {r['point_mean_m']:.4f} m")
            it = r["per_iteration_s"]
            print(f"    per iteration: pairs {it['t_pairs_s']:.2f} s, assembly {it['t_assembly_s']:.2f} s, "
                  f"solve {it['t_solve_s']:.2f} s (CG {r['cg_iterations']}); {r['pairs']} pairs")
            if r["unconstrained"]:
                print(f"    unconstrained: {len(r['unconstrained'])} stretch(es), e.g. {r['unconstrained'][0]}")
            print(f"    {_check(name, r)}")
    stem = ("bench_ctslam_scaling" if a.scaling else "bench_ctslam") + (f"_seed{a.seed}" if a.seed else "")
    (a.work / f"{stem}.json").write_text(
        json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
