"""Shared helpers of the hardening tests (issue 7): running the CLI, checking its one-line
errors and what it leaves on disk, writing deliberately bad bags."""

from __future__ import annotations

import contextlib
import io
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
EPOCH = 1496275200.0
#: lines other libraries print on import (not ours to judge)
NOISE = ("pybullet build time",)


@dataclass(frozen=True)
class Res:
    rc: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        return [ln for ln in self.err.splitlines() if ln.strip() and not ln.startswith(NOISE)]


def cli(*args: str | Path) -> Res:
    """``ctbench ARGS`` in this process (eval.cli.main), capturing stdout and stderr."""
    from eval.cli import main

    o, e = io.StringIO(), io.StringIO()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
            rc = main([str(a) for a in args])
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return Res(rc, o.getvalue(), e.getvalue())


def sub(*args: str | Path, cwd: Path | None = None, timeout: float = 300) -> Res:
    """``python -m eval ARGS`` as a subprocess."""
    r = subprocess.run(
        [sys.executable, "-m", "eval", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        timeout=timeout,
    )
    return Res(r.returncode, r.stdout, r.stderr)


def _default_sigint() -> None:
    # A command started from a background job of a non-interactive shell (as CI may run the
    # suite) inherits SIGINT as ignored; the tests act as a user pressing Ctrl-C on a
    # foreground command, so the child starts with SIGINT's default disposition.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def popen(*args: str | Path, cwd: Path | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "eval", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd or ROOT,
        preexec_fn=_default_sigint,
    )


def one_line_error(res: Res, *fragments: str, rc: int = 2) -> str:
    """The command failed with exactly one ``ctbench: error:`` line holding every fragment."""
    lines = res.err_lines
    assert res.rc == rc, (res.rc, res.err)
    assert "Traceback" not in res.err, res.err
    assert len(lines) == 1, res.err
    line = lines[0]
    assert line.startswith("ctbench: error: "), line
    for f in fragments:
        assert f in line, f"{f!r} not in {line!r}"
    return line


def leftovers(parent: Path) -> list[str]:
    """Temporary folders / files (``.tmp-*``, ``*.tmp``) anywhere below ``parent``."""
    return sorted(
        str(p.relative_to(parent))
        for p in Path(parent).rglob("*")
        if p.name.startswith(".tmp-") or p.name.endswith(".tmp")
    )


def assert_nothing_written(out: Path) -> None:
    assert not out.exists(), f"{out} was written"
    assert leftovers(out.parent) == [], leftovers(out.parent)


# ---------------------------------------------------------------------------------------------
# bags


def raw_bag(
    path: Path,
    *,
    scans=None,
    joints=None,
    poses=None,
    scan_topic="/scan",
    joint_topic="/rsi/joint_states",
    pose_topic="/rsi/tool_pose",
    scan_type="sensor_msgs/msg/LaserScan",
    scan_stamps_s=None,
    joint_stamps_s=None,
) -> Path:
    """A ROS1 bag written the way ``rosbag record`` does: record time = arrival (increasing), header
    stamps as given (they may go backwards or repeat, unlike :func:`slam.io.bag.write_ros1_bag`).

    scans : Profiles (ranges may hold any float, rows may be given as a list of differently sized arrays
        through ``scans.ranges_m`` being a list); joints : JointStream; poses : PoseStream.
    """
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from slam import se3
    from slam.io.bag import stamps_to_sec_nsec

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    events = []  # (record ns, rank, index)
    if scans is not None:
        st = np.asarray(scans.stamps_s if scan_stamps_s is None else scan_stamps_s, float)
        events += [(t, 0, i) for i, t in enumerate(np.maximum.accumulate(st))]
    if joints is not None:
        sj = np.asarray(joints.stamps_s if joint_stamps_s is None else joint_stamps_s, float)
        events += [(t, 1, i) for i, t in enumerate(np.maximum.accumulate(sj))]
    if poses is not None:
        events += [(t, 2, i) for i, t in enumerate(np.maximum.accumulate(poses.stamps_s))]
    events.sort()

    def header(i, t, frame):
        s, n = stamps_to_sec_nsec(t)
        return T["std_msgs/msg/Header"](
            seq=i, stamp=T["builtin_interfaces/msg/Time"](sec=int(s[0]), nanosec=int(n[0])), frame_id=frame
        )

    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as w:
        conns = {}
        if scans is not None:
            conns[0] = w.add_connection(scan_topic, scan_type, typestore=ts)
        if joints is not None:
            conns[1] = w.add_connection(joint_topic, "sensor_msgs/msg/JointState", typestore=ts)
        if poses is not None:
            conns[2] = w.add_connection(pose_topic, "geometry_msgs/msg/PoseStamped", typestore=ts)
        a = None if scans is None else np.asarray(scans.angles_rad)
        for t_rec, rank, i in events:
            rec_ns = int(round(t_rec * 1e6)) * 1000
            if rank == 0:
                r = np.asarray(scans.ranges_m[i], np.float32)
                inten = np.asarray(scans.intensities[i], np.float32)[: len(r)]
                m = T["sensor_msgs/msg/LaserScan"](
                    header=header(i, st[i], "laser"),
                    angle_min=float(a[0]),
                    angle_max=float(a[-1]),
                    angle_increment=float(a[1] - a[0]),
                    time_increment=float(scans.beam_dt_s),
                    scan_time=0.02,
                    range_min=float(scans.range_min_m),
                    range_max=float(scans.range_max_m),
                    ranges=r,
                    intensities=inten,
                )
                w.write(conns[0], rec_ns, ts.serialize_ros1(m, "sensor_msgs/msg/LaserScan"))
            elif rank == 1:
                m = T["sensor_msgs/msg/JointState"](
                    header=header(i, sj[i], ""),
                    name=list(joints.names),
                    position=np.asarray(joints.q_rad[i], float),
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                )
                w.write(conns[1], rec_ns, ts.serialize_ros1(m, "sensor_msgs/msg/JointState"))
            else:
                Tp = poses.T_base_flange[i]
                q = se3.quat_xyzw_from_R(Tp[None, :3, :3])[0]
                m = T["geometry_msgs/msg/PoseStamped"](
                    header=header(i, poses.stamps_s[i], "base_link"),
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=float(Tp[0, 3]), y=float(Tp[1, 3]), z=float(Tp[2, 3])),
                        orientation=T["geometry_msgs/msg/Quaternion"](
                            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                        ),
                    ),
                )
                w.write(conns[2], rec_ns, ts.serialize_ros1(m, "geometry_msgs/msg/PoseStamped"))
    return path


def dataset_with_bag(folder: Path, dataset_json: Path, bag_writer) -> Path:
    """A dataset folder (recording.bag + the real dataset.json) whose bag ``bag_writer(path)`` writes."""
    folder.mkdir(parents=True)
    (folder / "dataset.json").write_bytes(Path(dataset_json).read_bytes())
    bag_writer(folder / "recording.bag")
    return folder


# ---------------------------------------------------------------------------------------------
# surveys (trajectory.tum + cloud.ply + survey.json) and how to break them


def synthetic_survey(n: int = 60, B: int = 541, seed: int = 0):
    """A small seeded Survey: the sensor moving 1 m along x and rolling, ranges of a 3 m room-ish."""
    from slam import se3
    from slam.types import Profiles, Survey, Trajectory

    rng = np.random.default_rng(seed)
    t = EPOCH + 0.02 * np.arange(n)
    a = -2.35619449019234492 + np.deg2rad(0.5) * np.arange(B)
    r = (3.0 + 0.5 * np.cos(a)[None, :] + rng.normal(0, 0.01, (n, B))).astype(np.float32)
    r[rng.random((n, B)) < 0.05] = np.nan
    inten = np.where(np.isnan(r), 0, 100).astype(np.float32)
    P = Profiles(t, r, inten, a, 1 / 36000)
    s = np.linspace(0, 1, n)
    T = se3.make_T(
        se3.R_from_rotvec(np.column_stack([0.5 * s, 0.1 * s, 0 * s])), np.column_stack([1 + s, 0.2 * s, 1.0 + 0 * s])
    )
    return Survey(P, Trajectory(t, T))


def write_good_survey(folder: Path, n: int = 60) -> Path:
    from slam.io.survey_io import write_survey

    write_survey(folder, synthetic_survey(n))
    return folder


def break_survey(good: Path, bad: Path, how: str) -> str:
    """Copy the survey ``good`` to ``bad`` and break it; return the message the reader must give."""
    import shutil

    from slam.io.ply import read_ply, write_ply

    shutil.copytree(good, bad)
    tum, ply = bad / "trajectory.tum", bad / "cloud.ply"
    n = len(tum.read_text().splitlines())
    if how == "truncated ply":
        count = len(read_ply(ply)["x"])
        data = ply.read_bytes()
        ply.write_bytes(data[: int(len(data) * 0.7)])
        return f"{ply}: truncated PLY: {count} vertices need"
    if how == "ply without profile/beam":
        cols = read_ply(ply)
        write_ply(ply, {k: cols[k] for k in ("x", "y", "z", "intensity", "time")})
        return f"{ply}: PLY vertex element has no property 'profile' (it has: x, y, z, intensity, time)"
    if how == "ply that is a TUM file":
        ply.write_bytes(tum.read_bytes())
        return f"{ply}: not a PLY file"
    if how == "truncated tum":
        text = tum.read_text()
        cut = text.rindex("\n", 0, len(text) - 1) + 30  # in the middle of the last line
        tum.write_text(text[:cut])
        return f"{tum}:{n}: truncated last line"
    if how == "tum with 7 columns":
        lines = tum.read_text().splitlines()
        tum.write_text("\n".join(" ".join(ln.split()[:7]) for ln in lines) + "\n")
        return f"{tum}:1: expected 8 columns 't tx ty tz qx qy qz qw', found 7"
    if how == "fewer poses than profiles":
        lines = tum.read_text().splitlines()
        tum.write_text("\n".join(lines[:-5]) + "\n")
        return f"{bad}: trajectory.tum has {n - 5} poses but survey.json says {n} profiles"
    if how == "fewer poses, no survey.json":
        lines = tum.read_text().splitlines()
        tum.write_text("\n".join(lines[:-5]) + "\n")
        (bad / "survey.json").unlink()
        return (
            f"{bad}: trajectory.tum has {n - 5} poses but cloud.ply has {n} profile ids (range 0..{n - 1}); "
            "cannot match them without survey.json"
        )
    raise ValueError(how)


def slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text)


SURVEY_BREAKS = (
    "truncated ply",
    "ply without profile/beam",
    "ply that is a TUM file",
    "truncated tum",
    "tum with 7 columns",
    "fewer poses than profiles",
    "fewer poses, no survey.json",
)
