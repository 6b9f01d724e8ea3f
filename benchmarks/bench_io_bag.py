"""Bag and survey I/O at full Circle size: 15,194 profiles x 541 beams, RSI every 12 ms.

Prints write / read wall times and the peak memory the reader allocates beyond its result
arrays (tracemalloc sees numpy's buffers). Run: .venv/bin/python benchmarks/bench_io_bag.py

    .venv/bin/python benchmarks/bench_io_bag.py --ply   # only slam.io.ply against plyfile

``--ply`` (also part of the full run) times slam.io.ply's writer and reader against plyfile
(a test dependency) on the survey cloud of that size (binary little-endian) and on an ascii file
of 200,000 vertices, checks that both give the same bytes / values, and prints the ratios.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from slam import se3
from slam.io.bag import read_recording, write_ros1_bag, write_ros2_bag
from slam.io.survey_io import read_survey, write_survey
from slam.types import JointStream, PoseStream, Profiles, Survey, Trajectory

N, B = 15194, 541
EPOCH = 1496275200.0


def streams():
    rng = np.random.default_rng(0)
    st = EPOCH + 0.02 * np.arange(N)
    r = rng.uniform(0.5, 40, (N, B)).astype(np.float32)
    r[rng.random((N, B)) < 0.1] = np.nan
    P = Profiles(
        st,
        r,
        rng.uniform(0, 255, (N, B)).astype(np.float32),
        -2.35619449019234492 + np.deg2rad(0.5) * np.arange(B),
        1 / 36000,
    )
    M = int(N * 0.02 / 0.012)
    js = EPOCH + 0.0031 + 0.012 * np.arange(M)
    J = JointStream(js, rng.normal(size=(M, 6)), tuple(f"joint_a{i}" for i in range(1, 7)))
    PS = PoseStream(js, se3.make_T(se3.R_from_rotvec(rng.normal(size=(M, 3))), rng.normal(size=(M, 3))))
    return P, J, PS


def timed(label, fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    # CPU time too: on a shared machine the wall time depends on the others' load
    print(f"{label:<44s} {time.perf_counter() - t:7.2f} s wall {time.process_time() - c:7.2f} s cpu")
    return out


def peak_beyond_result(label, fn, result_bytes):
    tracemalloc.start()
    t = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    res = result_bytes(out)
    print(
        f"{label:<44s} (traced run {dt:.1f} s)  peak {peak / 1e6:.0f} MB, result arrays {res / 1e6:5.0f} MB, "
        f"beyond {(peak - res) / 1e6:5.0f} MB"
    )
    return out


def rec_bytes(rec):
    P = rec.profiles
    n = P.ranges_m.nbytes + P.intensities.nbytes + P.stamps_s.nbytes + P.profile_id.nbytes
    arm = rec.joints if rec.joints is not None else rec.poses
    return n + sum(a.nbytes for a in vars(arm).values() if isinstance(a, np.ndarray))


def best_of(fn, n=3):
    best, out = float("inf"), None
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def ply_against_plyfile(P: Profiles, d: Path) -> None:
    """slam.io.ply against plyfile: the same bytes written, the same values read, and the times."""
    import plyfile

    from slam.io.ply import read_ply, write_cloud, write_ply

    T = se3.make_T(se3.R_from_rotvec(np.zeros((len(P), 3))), np.zeros((len(P), 3)))
    cloud = Survey(P, Trajectory(P.stamps_s, T)).points_world()
    t_own, _ = best_of(lambda: write_cloud(d / "own.ply", cloud))
    cols = read_ply(d / "own.ply")
    comments = [
        ln[len("comment ") :]
        for ln in (d / "own.ply").read_bytes()[:400].decode("ascii", "replace").split("\n")
        if ln.startswith("comment ")
    ]

    def plyfile_write(path, text=False):
        rec = np.empty(len(cols["x"]), dtype=[(k, v.dtype.newbyteorder("<")) for k, v in cols.items()])
        for k, v in cols.items():
            rec[k] = v
        plyfile.PlyData(
            [plyfile.PlyElement.describe(rec, "vertex")], text=text, byte_order="<", comments=comments
        ).write(str(path))

    t_pf, _ = best_of(lambda: plyfile_write(d / "pf.ply"))
    same = (d / "own.ply").read_bytes() == (d / "pf.ply").read_bytes()
    print(
        f"{'PLY write, ' + str(len(cloud)) + ' points':<44s} own {t_own:6.3f} s  plyfile {t_pf:6.3f} s  "
        f"ratio {t_pf / t_own:4.2f}  same bytes {same}"
    )

    def plyfile_read(path):
        v = plyfile.PlyData.read(str(path))["vertex"]
        return {k: np.array(v[k]) for k in v.data.dtype.names}

    t_own, a = best_of(lambda: read_ply(d / "own.ply"))
    t_pf, b = best_of(lambda: plyfile_read(d / "own.ply"))
    same = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    print(
        f"{'PLY read binary (plyfile: mmap + copies)':<44s} own {t_own:6.3f} s  plyfile {t_pf:6.3f} s  "
        f"ratio {t_pf / t_own:4.2f}  same values {same}"
    )
    n = 200_000
    write_ply(d / "small.ply", {k: v[:n] for k, v in cols.items()})
    cols = read_ply(d / "small.ply")
    plyfile_write(d / "ascii.ply", text=True)
    t_own, a = best_of(lambda: read_ply(d / "ascii.ply"))
    t_pf, b = best_of(lambda: plyfile_read(d / "ascii.ply"))
    same = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    print(
        f"{'PLY read ascii, ' + str(n) + ' points':<44s} own {t_own:6.3f} s  plyfile {t_pf:6.3f} s  "
        f"ratio {t_pf / t_own:4.2f}  same values {same}"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ply", action="store_true", help="only the PLY comparison with plyfile")
    a = ap.parse_args()
    P, J, PS = streams()
    if a.ply:
        d = Path(tempfile.mkdtemp(prefix="bench-io-"))
        try:
            ply_against_plyfile(P, d)
        finally:
            shutil.rmtree(d, ignore_errors=True)
        return
    print(f"{N} profiles x {B} beams, {len(J)} joint + {len(PS)} pose messages")
    d = Path(tempfile.mkdtemp(prefix="bench-io-"))
    try:
        timed("write_ros1_bag", lambda: write_ros1_bag(d / "rec.bag", P, J, PS))
        print(f"{'  bag size':<44s} {(d / 'rec.bag').stat().st_size / 1e6:7.1f} MB")
        kw = dict(robot="kr16", T_flange_sensor=np.eye(4))
        rec = timed("read_recording ROS1 (joints)", lambda: read_recording(d / "rec.bag", **kw))
        assert np.array_equal(rec.profiles.ranges_m, P.ranges_m, equal_nan=True)
        del rec
        timed("read_recording ROS1 (poses)", lambda: read_recording(d / "rec.bag", pose_topic="/rsi/tool_pose", **kw))
        # memory in a separate pass: tracemalloc slows the reader down several times
        peak_beyond_result(
            "  memory: read_recording ROS1 (joints)", lambda: read_recording(d / "rec.bag", **kw), rec_bytes
        )
        for storage in ("mcap", "sqlite3"):
            timed(
                f"write_ros2_bag {storage}",
                lambda storage=storage: write_ros2_bag(d / f"r2{storage}", P, J, PS, storage=storage),
            )
            timed(
                f"read_recording ROS2 {storage} (joints)",
                lambda storage=storage: read_recording(d / f"r2{storage}", **kw),
            )
        T = se3.make_T(se3.R_from_rotvec(np.zeros((N, 3))), np.zeros((N, 3)))
        s = Survey(P, Trajectory(P.stamps_s, T))
        timed("write_survey (TUM + PLY + JSON)", lambda: write_survey(d / "survey", s))
        timed("read_survey", lambda: read_survey(d / "survey"))
        from slam.io.uos import write_uos

        timed("write_uos (3DTK, one scan per profile)", lambda: write_uos(d / "uos", s))
        ply_against_plyfile(P, d)
    finally:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
