"""Speed of the evaluation on a full run, as ratios to a kd-tree baseline measured in the same run.

Takes a run folder of ``ctbench run`` (``dataset/``, ``distorted/``, ``corrected/``; by default
``demo-output`` as ``make demo`` writes it, else it is made there first with ``ctbench run
--program multiline --distortion linear:x:1.0``) and prints:

1. the kd-tree baseline: a scipy ``cKDTree`` with its defaults built on the truth points and one
   exact nearest-neighbour query of every corrected point (``workers=-1``, the points in Morton
   order, sorted before the clock starts, as a kd-tree is best queried), build and query timed
   apart; the machine is shared, so every figure below is also given as a multiple of this
   baseline (build + query), measured within minutes of it;
2. the demo's evaluation stage: ``evaluate_dirs`` with the input survey, the truth, figures and
   the rerun recording, as ``ctbench run`` calls it: wall time, CPU time and every stage;
3. the C2C of the badly distorted estimate (the distorted cloud itself, every point, as
   ``ctbench evaluate --estimate distorted`` measures it; exact: no point is farther than
   ``c2c_exact_within_m``), and of a failed correction, an 8 m drift of every 4th corrected point, with the default (points
   beyond 2 m within ``c2c_far_tolerance`` at a bounded cost) and exact everywhere, with the
   approximation actually made (points, largest and mean overestimate against the exact ones).

Usage: .venv/bin/python benchmarks/bench_eval_metrics.py [--run DIR] [--no-distorted]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _load() -> str:
    la = os.getloadavg()
    return f"{la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} cores"


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=ROOT / "demo-output")
    ap.add_argument("--no-distorted", action="store_true", help="skip part 3 (two C2C of ~6.6 M far-off points)")
    args = ap.parse_args()
    run = args.run
    if not (run / "corrected" / "cloud.ply").is_file():
        print(f"{run} holds no finished run; making it (ctbench run, several minutes)")
        subprocess.run(
            [
                sys.executable,
                "-m",
                "eval",
                "run",
                "--program",
                "multiline",
                "--distortion",
                "linear:x:1.0",
                "--out",
                str(run),
            ],
            check=True,
            cwd=ROOT,
        )
    print(f"load average before: {_load()}")

    from scipy.spatial import cKDTree

    from eval import metrics as M
    from eval.evaluation import evaluate_dirs, load_truth, read_survey_cloud

    est = read_survey_cloud(run / "corrected")
    truth, _ = load_truth(run / "dataset", with_scene=False)
    tree, b_wall, _ = _timed(lambda: cKDTree(truth.xyz_m))
    q = est.cloud.xyz_m[M.spatial_order(est.cloud.xyz_m)]
    _, q_wall, _ = _timed(lambda: tree.query(q, k=1, workers=-1))
    del q
    del tree
    base = b_wall + q_wall
    n_q = len(est.cloud)
    print(
        f"1. kd-tree baseline: cKDTree of {len(truth.xyz_m) / 1e6:.2f} M truth points {b_wall:.2f} s, "
        f"{n_q / 1e6:.2f} M nearest-neighbour queries {q_wall:.2f} s ({n_q / q_wall / 1e6:.2f} M queries/s); "
        f"baseline {base:.2f} s"
    )

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval"
        res, wall, cpu = _timed(
            lambda: evaluate_dirs(
                run / "corrected",
                out,
                truth_dir=run / "dataset",
                input_dir=run / "distorted",
                rrd=out / "recording.rrd",
            )
        )
        stages = json.loads(res.metrics_path.read_text())["wall_time_s"]
    print(
        f"2. evaluation stage (metrics, figures, rerun recording): wall {wall:.2f} s = {wall / base:.2f}x the "
        f"baseline, cpu {cpu:.2f} s"
    )
    print(
        "   stages (s; map and surface ran in a second thread, the reflectance figures in a third): "
        + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
    )

    if not args.no_distorted:
        dist = read_survey_cloud(run / "distorted").cloud.xyz_m
        tree = M.build_reference_tree(truth.xyz_m)
        c, w, c_cpu = _timed(lambda: M.cloud_to_cloud(dist, truth.xyz_m, reference_tree=tree))
        print(
            f"3. C2C of the distorted cloud ({len(dist) / 1e6:.2f} M points, {c.n_far} beyond 5 cm, "
            f"{int(np.sum(c.distances_m > 0.5))} beyond 0.5 m, max {c.stats.max:.2f} m): wall {w:.2f} s = "
            f"{w / base:.2f}x the baseline (cpu {c_cpu:.2f} s), {c.n_approximate} points approximate"
        )
        # a failed correction, metres off: every 4th corrected point with a drift growing to 8 m
        q = est.cloud.xyz_m[::4] + np.linspace(0.0, 8.0, len(est.cloud.xyz_m[::4]))[:, None] * [1.0, 0.0, 0.0]
        bounded, w_b, c_b = _timed(lambda: M.cloud_to_cloud(q, truth.xyz_m, reference_tree=tree))
        exact, w_e, c_e = _timed(lambda: M.cloud_to_cloud(q, truth.xyz_m, reference_tree=tree, far_tolerance=None))
        over = (bounded.distances_m - exact.distances_m) / np.maximum(exact.distances_m, 1e-12)
        appr = over[over > 0]
        tol = f"within {100 * bounded.far_tolerance:g} %" if bounded.n_approximate else "(none: all exact)"
        print(
            f"   an 8 m drift ({len(q) / 1e6:.2f} M points, {int(np.sum(exact.distances_m > 2.0))} beyond 2 m): default "
            f"wall {w_b:.2f} s = {w_b / base:.2f}x (cpu {c_b:.2f} s), {bounded.n_approximate} points {tol}, observed "
            f"overestimate max {100 * (appr.max() if appr.size else 0):.2f} %, mean "
            f"{100 * (appr.mean() if appr.size else 0):.3f} %; exact everywhere wall {w_e:.2f} s = {w_e / base:.2f}x "
            f"(cpu {c_e:.2f} s)"
        )
    print(f"load average after: {_load()}")


if __name__ == "__main__":
    main()
