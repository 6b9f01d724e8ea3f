"""Bag -> cloud on the paper's full programs: sync error, cloud and trajectory against the truth, time.

    .venv/bin/python benchmarks/bench_cloud.py                  # full programs (~6 min on 2 cores)
    .venv/bin/python benchmarks/bench_cloud.py --time-scale 0.1 # quick
    .venv/bin/python benchmarks/bench_cloud.py --work /tmp/bc   # keep / reuse the simulated datasets
    .venv/bin/python benchmarks/bench_cloud.py --sync-only --no-whole-motion  # the sync without the whole motion
    .venv/bin/python benchmarks/bench_cloud.py --speed /work/bench/multiline   # the time of `ctbench cloud`

For every program one dataset per noise setting is simulated with no delay; the RSI delays are then
applied to the recorded joint stamps, which is what the simulator does (sim/clocks.py: RSI stamp =
true sample time + rsi_delay), so one simulation serves every delay.

Printed figures:
- sync: |estimated - injected| rsi_delay per program, delay and noise, with the reported uncertainty;
- cloud vs truth (noise none, --no-sync --per-beam-poses): point error mean / p99 / max matched by
  (profile, beam), trajectory position / rotation error max; the same cloud with scipy's
  RotationSpline through the per-profile poses instead of Survey.points_world's quaternion spline;
- after sync (noise none, delay 36 ms, --per-beam-poses): mean point error;
- Circle: per-beam poses vs one pose per profile (difference between the two clouds, and each to truth);
- wall time of reading, assembling (kinematics, sync, poses) and building the cloud.

``--speed DATASET`` times ``ctbench cloud DATASET --per-beam-poses`` (with the sync): the whole
command in a fresh process (imports included; wall and CPU time, user + system), then its stages in
this one, each as a share of the command, in units of a kd-tree baseline measured in the same run
(the queries per second of a scipy cKDTree, all cores, on 1 M points of the dataset's own cloud
queried with 1 M others: a stage of S seconds costs S x (queries per second) kd-tree queries) and
in CPU seconds (every thread). On a shared machine the CPU time moves least with the others' load. ``--interpolators`` compares slam.se3's interpolators with scipy's.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eval.stages.simulate import build_sim_config  # noqa: E402
from sim.simulate import simulate  # noqa: E402
from slam import se3  # noqa: E402
from slam.assemble import AssembleOptions, assemble  # noqa: E402
from slam.io.bag import read_recording  # noqa: E402
from slam.io.ply import read_truth_points  # noqa: E402
from slam.io.tum import read_tum  # noqa: E402
from slam.sync import SyncOptions, WholeMotionOptions  # noqa: E402
from slam.types import JointStream, PointCloud  # noqa: E402


def match(cloud: PointCloud, truth) -> np.ndarray:
    xyz_t, prof_t, beam_t = truth
    kt = prof_t.astype(np.int64) * 100000 + beam_t
    kc = cloud.profile.astype(np.int64) * 100000 + cloud.beam
    order = np.argsort(kt)
    pos = np.clip(np.searchsorted(kt[order], kc), 0, len(kt) - 1)
    ok = kt[order][pos] == kc
    return np.linalg.norm(cloud.xyz_m[ok] - xyz_t[order][pos[ok]], axis=1)


def cubic_cloud(survey) -> PointCloud:
    """Per-beam poses from a C2 spline (RotationSpline + CubicSpline) through the profile poses."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    P, tr = survey.profiles, survey.trajectory
    t0 = tr.stamps_s[0]
    rs = RotationSpline(tr.stamps_s - t0, Rotation.from_matrix(tr.T_world_sensor[:, :3, :3]))
    ps = CubicSpline(tr.stamps_s - t0, tr.positions_m, axis=0)
    n, b = np.nonzero(np.isfinite(P.ranges_m))
    tb = np.minimum(P.stamps_s[n] + b * P.beam_dt_s - t0, tr.stamps_s[-1] - t0)
    r = P.ranges_m[n, b].astype(float)
    loc = np.stack([r * np.cos(P.angles_rad[b]), r * np.sin(P.angles_rad[b]), np.zeros_like(r)], axis=1)
    xyz = np.einsum("pij,pj->pi", rs(tb).as_matrix(), loc) + ps(tb)
    return PointCloud(xyz, P.intensities[n, b], P.profile_id[n], b, P.stamps_s[n] + b * P.beam_dt_s)


def best_of(fn, n: int = 3):
    best, out = float("inf"), None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def interpolator_figures(survey) -> None:
    """slam.se3's interpolators against scipy.spatial.transform on a survey's trajectory and beams:
    the times (best of 3) and the largest difference of the results."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline, Slerp

    st, T = survey.trajectory.stamps_s, survey.trajectory.T_world_sensor
    P = survey.profiles
    n, b = np.nonzero(np.isfinite(P.ranges_m))
    tb = np.minimum(P.stamps_s[n] + b * P.beam_dt_s, st[-1])
    loc = (
        np.stack([np.cos(P.angles_rad[b]), np.sin(P.angles_rad[b]), np.zeros(len(b))], 1)
        * P.ranges_m[n, b].astype(float)[:, None]
    )
    rot = Rotation.from_matrix(T[:, :3, :3])

    def slerp_poses(t):
        R = Slerp(st, rot)(t).as_matrix()
        return se3.make_T(R, np.stack([np.interp(t, st, T[:, i, 3]) for i in range(3)], 1))

    print(f"  interpolators on {len(st)} poses, {len(tb)} beams (best of 3):")
    for m in (len(st), 50):
        t = np.linspace(st[0], st[-1], m + 2)[1:-1]
        a, A = best_of(lambda t=t: se3.interpolate_poses(st, T, t))
        c, C = best_of(lambda t=t: slerp_poses(t))
        print(
            f"    interpolate_poses at {m:6d} times: own {a * 1e3:8.2f} ms  Slerp {c * 1e3:8.2f} ms  "
            f"ratio {c / a:5.2f}  max difference {np.abs(A - C).max():.1e}"
        )
    ip = se3.PoseInterpolator(st, T)

    def own_rays():
        k, f = ip.index(tb)
        o, d = ip.rays(k, f, loc)
        return o + d

    a, A = best_of(own_rays)
    c, C = best_of(
        lambda: Slerp(st, rot)(tb).apply(loc) + np.stack([np.interp(tb, st, T[:, i, 3]) for i in range(3)], 1)
    )
    print(
        f"    PoseInterpolator.rays, every beam: own {a:6.2f} s  Slerp {c:6.2f} s  ratio {c / a:5.2f}  "
        f"max point difference {np.abs(A - C).max() * 1e3:.1e} mm"
    )
    sp = se3.SplinePoseInterpolator(st, T)

    def own_spline():
        o, d = sp.rays(tb, loc)
        return o + d

    def scipy_spline():
        rs = RotationSpline(st - st[0], rot)
        return rs(tb - st[0]).apply(loc) + CubicSpline(st - st[0], T[:, :3, 3], axis=0)(tb - st[0])

    a, A = best_of(own_spline)
    c, C = best_of(scipy_spline)
    print(
        f"    SplinePoseInterpolator, every beam: own {a:6.2f} s  RotationSpline {c:6.2f} s  ratio {c / a:5.2f}  "
        f"point difference max {np.linalg.norm(A - C, axis=1).max() * 1e3:.3f} mm, mean "
        f"{np.linalg.norm(A - C, axis=1).mean() * 1e3:.4f} mm"
    )


def kd_tree_rate(xyz: np.ndarray, n: int = 1_000_000) -> float:
    """Queries per second of a cKDTree (all cores, k=1) built on n points of ``xyz``, queried with n others."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    idx = rng.permutation(len(xyz))
    ref, q = xyz[idx[:n]], xyz[idx[n : 2 * n]] + rng.normal(scale=0.005, size=(min(n, len(xyz) - n), 3))
    tree = cKDTree(ref)
    t, _ = best_of(lambda: tree.query(q, k=1, workers=-1), 3)
    return len(q) / t


def speed(dataset: Path, work: Path) -> None:
    """The wall and CPU time of `ctbench cloud DATASET --per-beam-poses` and its stages against the
    kd-tree baseline."""
    import os
    import resource
    import subprocess

    from eval.stages.cloud import run_cloud

    out = work / "speed-cloud"
    ctbench = Path(sys.executable).with_name("ctbench")
    cmd = [str(ctbench), "cloud", str(dataset), "--out", str(out), "--per-beam-poses", "--force"]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    t_cmd = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    user, system = ru1.ru_utime - ru0.ru_utime, ru1.ru_stime - ru0.ru_stime
    xyz = __import__("slam.io.ply", fromlist=["read_cloud"]).read_cloud(out / "cloud.ply").xyz_m
    qps = kd_tree_rate(xyz)
    marks: list[tuple[str, float, float, float]] = []
    t0, c0 = time.perf_counter(), time.process_time()
    run = run_cloud(
        dataset,
        out,
        per_beam_poses=True,
        force=True,
        progress=lambda stage, f: marks.append((stage, f, time.perf_counter(), time.process_time())),
    )
    t_lib, c_lib = time.perf_counter() - t0, time.process_time() - c0
    read_end = max(m for m in marks if m[0] == "read")
    w0 = min((m for m in marks if m[0] == "write"), key=lambda m: m[2])
    w1 = max((m for m in marks if m[0] == "write"), key=lambda m: m[2])
    tm = dict(run.result.meta["timings_s"])
    cpu = dict(run.result.cpu_s)
    survey = run.result.survey
    c1 = time.process_time()
    t_pts, _ = best_of(survey.points_world, 1)
    c_pts = time.process_time() - c1
    qps = 0.5 * (qps + kd_tree_rate(xyz))  # before and after: the load may change meanwhile
    load = os.getloadavg()
    rows = (
        [("read", read_end[2] - t0, read_end[3] - c0)]
        + [(k, v, cpu.get(k, float("nan"))) for k, v in tm.items()]
        + [
            ("write (cloud points, PLY, TUM, JSON)", w1[2] - w0[2], w1[3] - w0[3]),
            ("  of it: the cloud's points", t_pts, c_pts),
        ]
    )
    print(
        f"ctbench cloud {dataset} --per-beam-poses: {t_cmd:.2f} s wall, CPU {user + system:.2f} s "
        f"(user {user:.2f} + sys {system:.2f}; a fresh process, imports included; in this one {t_lib:.2f} s wall, "
        f"{c_lib:.2f} s CPU), load average {load[0]:.1f} / {load[1]:.1f}"
    )
    print(
        f"kd-tree baseline: {qps / 1e6:.2f} M queries/s (cKDTree, all cores, 1 M points of the cloud); "
        f"the command costs {t_cmd * qps / 1e6:.1f} M kd-tree queries "
        f"({t_cmd * qps / 0.75e6:.1f} s at the idle machine's 0.75 M queries/s)"
    )
    print(f"  {'stage':40s} {'wall':>7s}    share  {'kd-tree':>8s}   {'CPU':>6s}")
    for name, sec, cs in rows:
        print(f"  {name:40s} {sec:7.2f} s  {sec / t_lib * 100:5.1f} %  {sec * qps / 1e6:6.2f} M  {cs:6.2f} s")
    s = run.result.sync
    print(f"  sync: {s.rsi_delay_s * 1e3:.6f} ms +- {s.uncertainty_s * 1e3:.6f} ms ({s.method}), {run.n_points} points")


def stats_mm(d: np.ndarray) -> str:
    return f"mean {d.mean() * 1e3:7.3f}  p99 {np.percentile(d, 99) * 1e3:7.3f}  max {d.max() * 1e3:7.3f} mm"


def get_dataset(work: Path, prog: str, ts: float, noise: str, seed: int) -> tuple[Path, float]:
    d = work / f"{prog}_ts{ts:g}_{noise}_s{seed}"
    t = 0.0
    if not (d / "dataset.json").exists():
        t0 = time.perf_counter()
        simulate(build_sim_config(prog, seed=seed, time_scale=ts, noise=noise), d, force=True)
        t = time.perf_counter() - t0
    return d, t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--programs", nargs="+", default=["circle", "multiline", "x"])
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--delays-ms", nargs="+", type=float, default=[0.0, 12.0, 17.3, 36.0, 100.0])
    ap.add_argument("--noise", nargs="+", default=["none", "default"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=None, help="dataset cache folder (default: a temporary one)")
    ap.add_argument("--sync-only", action="store_true", help="only the sync figures (skip the cloud statistics)")
    ap.add_argument(
        "--speed",
        type=Path,
        default=None,
        metavar="DATASET",
        help="only the time of `ctbench cloud DATASET --per-beam-poses` and its stages",
    )
    ap.add_argument(
        "--interpolators",
        action="store_true",
        help="only slam.se3's interpolators against scipy's Slerp / RotationSpline (first program)",
    )
    ap.add_argument(
        "--no-whole-motion",
        action="store_true",
        help="sync without the whole-motion refinement (the standstills, end and stop fits only)",
    )
    a = ap.parse_args()
    from eval.allocator import keep_freed_memory

    keep_freed_memory()  # as ctbench's own processes run (eval.allocator)
    work = a.work or Path(tempfile.mkdtemp(prefix="bench_cloud_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"bench_cloud: programs {a.programs}, time scale {a.time_scale}, datasets in {work}")
    sync_rows = []
    if a.speed is not None:
        speed(a.speed, work)
        return
    if a.interpolators:
        ds, _ = get_dataset(work, a.programs[0], a.time_scale, a.noise[0], a.seed)
        print(f"{a.programs[0]} (noise {a.noise[0]}), --no-sync --per-beam-poses")
        interpolator_figures(assemble(read_recording(ds), AssembleOptions(no_sync=True, per_beam_poses=True)).survey)
        return
    opts = AssembleOptions(
        per_beam_poses=True, sync=SyncOptions(whole=WholeMotionOptions(enabled=not a.no_whole_motion))
    )
    for prog in a.programs:
        for noise in a.noise:
            ds, t_sim = get_dataset(work, prog, a.time_scale, noise, a.seed)
            t0 = time.perf_counter()
            rec = read_recording(ds)
            t_read = time.perf_counter() - t0
            print(
                f"\n== {prog} (noise {noise}): {len(rec.profiles)} profiles, {len(rec.joints)} RSI samples"
                + (f", simulated in {t_sim:.0f} s" if t_sim else "")
                + f", read in {t_read:.1f} s"
            )
            for dl in a.delays_ms:
                js = rec.joints
                r = replace(rec, joints=JointStream(js.stamps_s + dl / 1e3, js.q_rad, js.names))
                t0 = time.perf_counter()
                res = assemble(r, opts)
                t_asm = time.perf_counter() - t0
                s = res.sync
                err = (s.rsi_delay_s - dl / 1e3) * 1e3
                e = s.estimates
                sync_rows.append((prog, noise, dl, err, s.uncertainty_s * 1e3))
                print(
                    f"  delay {dl:6.1f} ms: estimate {s.rsi_delay_s * 1e3:8.3f} ms  error {err:+7.3f} ms  "
                    f"(+- {s.uncertainty_s * 1e3:.3f}; start {(e.get('fit_start_s', np.nan) * 1e3 - dl):+.3f}, "
                    f"end {(e.get('fit_end_s', np.nan) * 1e3 - dl):+.3f}, whole {(e.get('whole_s', np.nan) * 1e3 - dl):+.3f} "
                    f"+- {e.get('whole_sigma_s', np.nan) * 1e3:.3f})  assemble {t_asm:.1f} s "
                    f"[{', '.join(f'{k} {v:.2f}' for k, v in res.meta['timings_s'].items())}]"
                )
            if noise != "none" or a.sync_only:
                continue
            truth = read_truth_points(ds / "truth" / "points.ply")
            traj = read_tum(ds / "truth" / "trajectory.tum")
            res = assemble(rec, AssembleOptions(no_sync=True, per_beam_poses=True))
            sv = res.survey
            idx = sv.profiles.profile_id
            dp = np.linalg.norm(traj.positions_m[idx] - sv.trajectory.positions_m, axis=1)
            ang = np.degrees(
                se3.rotation_angle(
                    np.einsum("nji,njk->nik", traj.T_world_sensor[idx, :3, :3], sv.trajectory.T_world_sensor[:, :3, :3])
                )
            )
            t0 = time.perf_counter()
            cl = sv.points_world()
            t_pts = time.perf_counter() - t0
            print(
                f"  trajectory vs truth (no sync): position max {dp.max() * 1e3:.4f} mm, rotation max {ang.max():.5f} deg"
            )
            print(
                f"  cloud per-beam (quaternion spline) vs truth: {stats_mm(match(cl, truth))}  ({len(cl)} points, "
                f"points_world {t_pts:.1f} s)"
            )
            t0 = time.perf_counter()
            cc = cubic_cloud(sv)
            t_cub = time.perf_counter() - t0
            print(f"  cloud per-beam (RotationSpline) vs truth: {stats_mm(match(cc, truth))}  ({t_cub:.1f} s)")
            js = rec.joints
            r36 = replace(rec, joints=JointStream(js.stamps_s + 0.036, js.q_rad, js.names))
            d36 = match(assemble(r36, AssembleOptions(per_beam_poses=True)).survey.points_world(), truth)
            print(f"  after sync (delay 36 ms) per-beam vs truth: {stats_mm(d36)}")
            if prog == "circle":
                one = replace(sv, per_beam_poses=False).points_world()
                diff = np.linalg.norm(one.xyz_m - cl.xyz_m, axis=1)
                print(f"  Circle per-beam vs one pose per profile: difference {stats_mm(diff)}")
                print(f"  Circle one pose per profile vs truth: {stats_mm(match(one, truth))}")
    print("\nsummary |sync error| (ms) per program and noise over the delays:")
    for prog in a.programs:
        for noise in a.noise:
            rows = [r for r in sync_rows if r[0] == prog and r[1] == noise]
            if rows:
                errs = [abs(r[3]) for r in rows]
                z = max(abs(r[3]) / max(r[4], 1e-9) for r in rows)
                print(
                    f"  {prog:10s} {noise:8s} max {max(errs):7.3f}  mean {np.mean(errs):7.3f}  "
                    f"(uncertainty {min(r[4] for r in rows):.3f} .. {max(r[4] for r in rows):.3f}, "
                    f"max |error| / uncertainty {z:.2f})  " + "  ".join(f"{r[2]:g}: {r[3]:+.3f}" for r in rows)
                )


if __name__ == "__main__":
    main()
