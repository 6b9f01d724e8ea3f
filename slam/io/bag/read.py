"""Reading a recording: a ROS1 ``.bag``, a ROS2 bag folder, a ROS2 ``.db3`` or ``.mcap`` file, or a
dataset folder (``recording.bag`` + ``dataset.json``).

Messages are streamed: only the arrays of the result are kept, never the message objects. The
repairs of :mod:`slam.io.bag.repair` are applied and counted. Errors are :class:`InputError`
naming the file, the topic and the message index.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robots.errors import CtbenchError
from slam import se3
from slam.errors import InputError
from slam.io.bag.accumulate import JointAcc, PoseAcc, ScanAcc, frame
from slam.io.bag.batch import JOINT_MD5, LASER_MD5, decode_joints, decode_scans
from slam.io.bag.messages import JOINT_TYPE, LASER_TYPE, POSE_TYPES, TF_TYPE, typestore
from slam.io.bag.repair import repair_order, repair_ranges
from slam.io.bag.source import Source, resolve, size_bytes
from slam.io.bag.stamps import sec_nsec_to_stamps
from slam.types import JointStream, PoseStream, Profiles, Recording

log = logging.getLogger(__name__)

KR16_JOINTS = tuple(f"joint_a{i}" for i in range(1, 7))

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Topics:
    """The topics that make the recording: the LaserScan topic and the arm topic (joints, or poses
    with ``use_poses``; ``tf_frames`` = (parent, child) selects the transforms of a pose topic)."""

    scan_topic: str
    arm_topic: str
    use_poses: bool
    tf_frames: tuple[str, str] | None = None


@dataclass(frozen=True)
class Arm:
    """The arm and its mount, with where each came from (option, calibration, dataset.json, default)."""

    robot: str
    robot_source: str
    T_flange_sensor: np.ndarray
    mount_source: str


def read_recording(
    path: Path | str,
    *,
    scan_topic: str = "/scan",
    joint_topic: str | None = "/rsi/joint_states",
    pose_topic: str | None = None,
    tf_frames: tuple[str, str] | None = None,
    robot: str | None = None,
    T_flange_sensor: np.ndarray | None = None,
    calibration: Path | str | None = None,
    progress: Progress | None = None,
) -> Recording:
    """Read a recording into a :class:`Recording`.

    Parameters
    ----------
    path : a ROS1 ``.bag``, a ROS2 bag folder or ``.db3`` / ``.mcap`` file, or a dataset folder
        (``recording.bag`` + ``dataset.json``, which gives the robot and the nominal mount).
    scan_topic : the ``sensor_msgs/LaserScan`` topic.
    joint_topic : the ``sensor_msgs/JointState`` topic (used unless a pose topic or tf frames
        are given). Names are mapped to the arm's joints and reordered.
    pose_topic : a ``geometry_msgs/PoseStamped`` or ``TransformStamped`` topic, or a
        ``tf2_msgs/TFMessage`` topic; its poses are T_base_flange.
    tf_frames : (parent, child) frame ids selecting the transforms (required for ``/tf``-like
        topics; optional filter otherwise); the default pose topic with frames is ``/tf``.
    robot, T_flange_sensor : the arm name and the nominal mount (4, 4); they take precedence
        over ``calibration``, which takes precedence over dataset.json. Without any, the robot
        is kr16 and the mount :func:`robots.mount.default_T_flange_sensor` (with a warning).
    calibration : a calibration file (see :mod:`slam.io.calib`).
    progress : called as ``progress(messages_done, messages_total)`` every few hundred messages.

    Returns
    -------
    Recording with profiles (profile_id = index of the /scan message in the bag), joints or
    poses, robot, T_flange_sensor and meta (bag, format, topics, counts, warnings, ...).
    """
    p = Path(path)
    src = resolve(p)
    warnings: list[str] = []
    arm = _choose_arm(src, p, robot, T_flange_sensor, calibration, warnings)
    topics = _choose_topics(scan_topic, joint_topic, pose_topic, tf_frames)
    with _open(src) as reader:
        return _read_open(reader, src, topics, arm, warnings, progress)


# --------------------------------------------------------------------------------------------
# what to read


def _choose_arm(
    src: Source,
    p: Path,
    robot: str | None,
    T_flange_sensor: np.ndarray | None,
    calibration: Path | str | None,
    warnings: list[str],
) -> Arm:
    """The robot and the mount: option, else calibration file, else dataset.json, else the default."""
    cal_robot = cal_T = None
    if calibration is not None:
        from slam.io.calib import read_calibration

        cal_robot, cal_T = read_calibration(calibration)
    ds = src.dataset or {}
    ds_robot = ds.get("robot")
    if ds_robot is not None and not isinstance(ds_robot, str):
        raise InputError(f"{src.dataset_json}: 'robot' must be a string")
    ds_T = _check_T(ds["T_flange_sensor"], str(src.dataset_json)) if "T_flange_sensor" in ds else None
    if robot is not None:
        robot_name, robot_src = robot, "option"
    elif cal_robot is not None:
        robot_name, robot_src = cal_robot, "calibration"
    elif ds_robot is not None:
        robot_name, robot_src = ds_robot, "dataset.json"
    else:
        robot_name, robot_src = "kr16", "default"
        warnings.append("no robot given (option, calibration file or dataset.json); assuming kr16")
    if T_flange_sensor is not None:
        T_mount, mount_src = _check_T(T_flange_sensor, "T_flange_sensor option"), "option"
    elif cal_T is not None:
        T_mount, mount_src = cal_T, "calibration"
    elif ds_T is not None:
        T_mount, mount_src = ds_T, "dataset.json"
    else:
        T_mount, mount_src = _default_mount(), "default"
        if T_mount is None:
            raise InputError(f"{p}: no T_flange_sensor (pass it, a calibration file, or read a dataset folder)")
        warnings.append(
            "no T_flange_sensor given (option, calibration file or dataset.json); using the default LMS141 mount"
        )
    return Arm(robot_name, robot_src, T_mount, mount_src)


def _choose_topics(
    scan_topic: str, joint_topic: str | None, pose_topic: str | None, tf_frames: tuple[str, str] | None
) -> Topics:
    if tf_frames is not None:
        if len(tf_frames) != 2 or not all(isinstance(f, str) and f for f in tf_frames):
            raise InputError(f"tf_frames must be (parent, child) frame ids, got {tf_frames!r}")
        tf_frames = (frame(tf_frames[0]), frame(tf_frames[1]))
        if pose_topic is None:
            pose_topic = "/tf"
    use_poses = pose_topic is not None
    if not use_poses and not joint_topic:
        raise InputError("no arm stream selected: give a joint topic, a pose topic or tf frames")
    return Topics(scan_topic, pose_topic if use_poses else joint_topic, use_poses, tf_frames)


def _arm_joint_names(robot: str) -> tuple[tuple[str, ...] | None, str | None]:
    """The arm's joint names from robots.load_arm (imported lazily), or a fallback."""
    try:
        import robots

        load_arm = robots.load_arm
    except (ImportError, AttributeError):
        load_arm = None
    if load_arm is not None:
        return tuple(load_arm(robot).joint_names), None
    if robot == "kr16":
        return KR16_JOINTS, None
    return None, f"robots.load_arm is not available; joint names of arm {robot!r} unknown, keeping the bag's order"


def _default_mount() -> np.ndarray | None:
    try:
        from robots.mount import default_T_flange_sensor
    except ImportError:
        return None
    return np.asarray(default_T_flange_sensor(), dtype=float)


def _check_T(T: Any, where: str) -> np.ndarray:
    from slam.io.calib import parse_calibration

    try:
        M = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: T_flange_sensor is not a 4x4 matrix of numbers") from None
    if M.shape != (4, 4):
        raise InputError(f"{where}: T_flange_sensor has shape {M.shape}, need (4, 4)")
    return parse_calibration({"robot": "x", "T_flange_sensor": M.tolist()}, where)[1]


# --------------------------------------------------------------------------------------------
# the bag


def _short(e: BaseException) -> str:
    s = " ".join(str(x) for x in e.args) if e.args else ""
    s = s.replace("\n", " ").strip() or type(e).__name__
    return s[:200]


def _explain_reader_error(e: BaseException) -> str:
    s = _short(e)
    if "not indexed" in s or "index looks damaged" in s or "Got only" in s or "could not be read" in s:
        return f"truncated or not closed properly ({s}); `rosbag reindex` may repair it"
    if "seems to be empty" in s:
        return "empty file, not a bag"
    if "magic is invalid" in s:
        return "not a ROS1 bag (the file does not start with '#ROSBAG V2.0')"
    return s


@contextmanager
def _open(src: Source) -> Iterator[Any]:
    """The rosbags reader of the bag, open (closed on leaving, errors on closing ignored)."""
    from rosbags.highlevel import AnyReader

    default_ts = typestore(1 if src.kind == "ros1" else 2)
    try:
        reader = AnyReader([src.bag], default_typestore=default_ts)
        reader.open()
    except CtbenchError:
        raise
    except Exception as e:  # rosbags raises many types on damaged files
        raise InputError(f"{src.bag}: cannot open the bag: {_explain_reader_error(e)}") from None
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception:
            pass


@dataclass(frozen=True)
class _Index:
    """The bag's topics {name: (type, count)} and connections."""

    topics: dict[str, tuple[str, int]]
    conns: list

    @classmethod
    def of(cls, reader, bagname: str) -> _Index:
        try:
            topics = {name: (info.msgtype, int(info.msgcount)) for name, info in reader.topics.items()}
            conns = list(reader.connections)
        except Exception as e:
            raise InputError(f"{bagname}: cannot read the bag's index: {_explain_reader_error(e)}") from None
        return cls(topics, conns)

    @property
    def listing(self) -> str:
        return ", ".join(f"{t} ({ty})" for t, (ty, _) in sorted(self.topics.items())) or "none"

    def types(self, topic: str) -> set[str]:
        return {c.msgtype for c in self.conns if c.topic == topic}

    def need(self, topic: str, allowed: tuple[str, ...], role: str, bagname: str, use_poses: bool) -> str:
        """The type of ``topic``, which must exist with messages of an ``allowed`` type."""
        if topic not in self.topics:
            hint = ""
            if role == "arm" and not use_poses:
                poses = [t for t, (ty, _) in self.topics.items() if ty in POSE_TYPES]
                if poses:
                    hint = f"; for poses use the pose topic option (e.g. {poses[0]})"
            raise InputError(f"{bagname}: no topic {topic!r} ({role}); the bag has: {self.listing}{hint}")
        types = self.types(topic)
        bad = sorted(t for t in types if t not in allowed)
        if bad:
            raise InputError(f"{bagname}: topic {topic!r} has type {', '.join(bad)}, expected {' or '.join(allowed)}")
        if self.topics[topic][1] == 0:
            raise InputError(f"{bagname}: topic {topic!r} has no messages")
        return sorted(types)[0]


def _check_topics(index: _Index, sel: Topics, bagname: str) -> str:
    """The arm topic's type after checking that both topics exist, differ and hold messages."""
    if not index.topics or sum(c for _, c in index.topics.values()) == 0:
        raise InputError(f"{bagname}: the bag holds no messages (topics: {index.listing})")
    index.need(sel.scan_topic, (LASER_TYPE,), "laser", bagname, sel.use_poses)
    arm_type = index.need(sel.arm_topic, POSE_TYPES if sel.use_poses else (JOINT_TYPE,), "arm", bagname, sel.use_poses)
    if TF_TYPE in index.types(sel.arm_topic) and sel.tf_frames is None:
        raise InputError(f"{bagname}: topic {sel.arm_topic!r} is {TF_TYPE}; give the (parent, child) frames to use")
    if sel.arm_topic == sel.scan_topic:
        raise InputError(f"{bagname}: the laser and arm topics are both {sel.scan_topic!r}")
    return arm_type


def _accumulators(
    index: _Index, sel: Topics, arm_type: str, robot: str, bag: Path, warnings: list[str]
) -> tuple[ScanAcc, JointAcc | PoseAcc]:
    """Accumulators preallocated from the message counts, bounded by what the file can hold (every
    message takes at least ~32 bytes) so that a damaged index cannot ask for gigabytes."""
    size = size_bytes(bag)
    bound = size // 32 + 1
    scan = ScanAcc(sel.scan_topic, min(index.topics[sel.scan_topic][1], bound), size)
    n_arm = min(index.topics[sel.arm_topic][1], bound)
    if sel.use_poses:
        return scan, PoseAcc(sel.arm_topic, n_arm, arm_type, sel.tf_frames)
    arm_names, w = _arm_joint_names(robot)
    if w:
        warnings.append(w)
    return scan, JointAcc(sel.arm_topic, n_arm, arm_names, robot)


def _stream(
    reader, index: _Index, sel: Topics, scan: ScanAcc, arm: JointAcc | PoseAcc, bagname: str, progress: Progress | None
) -> None:
    """Every message of the two topics into its accumulator, in record order.

    A ROS1 bag whose two topics hold the standard LaserScan and JointState definitions is read raw
    and each topic decoded at once (:mod:`slam.io.bag.batch`) when its messages share one layout;
    otherwise (or to find the message an error is in) every message is decoded on its own.
    """
    conns = [c for c in index.conns if c.topic in (sel.scan_topic, sel.arm_topic)]
    total = index.topics[sel.scan_topic][1] + index.topics[sel.arm_topic][1]
    if _batchable(reader, conns, sel):
        raws: list[tuple[Any, bytes]] = []
        try:
            _iterate(reader, conns, bagname, total, progress, lambda conn, raw: raws.append((conn, raw)))
        except InputError:
            _replay(reader, raws, sel, scan, arm, bagname)  # a message before the damage may be the error
            raise
        scans = decode_scans([raw for conn, raw in raws if conn.topic == sel.scan_topic])
        joints = decode_joints([raw for conn, raw in raws if conn.topic == sel.arm_topic])
        if scans is not None and joints is not None:
            scan.add_all(scans)
            arm.add_all(joints, f"{bagname}: topic {sel.arm_topic!r} message 0")  # type: ignore[union-attr]
        else:
            _replay(reader, raws, sel, scan, arm, bagname)
    else:
        _iterate(
            reader, conns, bagname, total, progress, lambda conn, raw: _add(reader, conn, raw, sel, scan, arm, bagname)
        )
    for acc in (scan, arm):
        if acc.n_msgs == 0:
            raise InputError(f"{bagname}: topic {acc.topic!r} has no messages")


def _batchable(reader, conns: list, sel: Topics) -> bool:
    """Whether the topics may be decoded at once: a ROS1 bag, a joint stream, standard definitions."""
    if getattr(reader, "is2", True) or sel.use_poses:
        return False
    want = {sel.scan_topic: LASER_MD5, sel.arm_topic: JOINT_MD5}
    return all(getattr(c, "digest", None) == want[c.topic] for c in conns)


def _iterate(reader, conns: list, bagname: str, total: int, progress: Progress | None, sink) -> None:
    """``sink(connection, raw bytes)`` for every message of ``conns`` in record order."""
    done = 0
    it = reader.messages(connections=conns)
    while True:
        try:
            item = next(it)
        except StopIteration:
            break
        except Exception as e:
            raise InputError(
                f"{bagname}: message {done} of the selected topics: cannot read it: {_explain_reader_error(e)}"
            ) from None
        conn, _t, raw = item
        sink(conn, raw)
        done += 1
        if progress is not None and (done % 500 == 0 or done == total):
            progress(done, total)


def _add(reader, conn, raw: bytes, sel: Topics, scan: ScanAcc, arm: JointAcc | PoseAcc, bagname: str) -> None:
    """One message decoded (rosbags) into its accumulator."""
    acc = scan if conn.topic == sel.scan_topic else arm
    where = f"{bagname}: topic {conn.topic!r} message {acc.n_msgs}"
    try:
        # (a pose topic may mix PoseStamped / TransformStamped)
        acc.add(reader.deserialize(raw, conn.msgtype), where, conn.msgtype)
    except CtbenchError:
        raise
    except Exception as e:  # damaged message bytes or definitions
        raise InputError(f"{where}: cannot decode {conn.msgtype}: {_short(e)}") from None


def _replay(reader, raws: list, sel: Topics, scan: ScanAcc, arm: JointAcc | PoseAcc, bagname: str) -> None:
    """The per-message path over messages read raw, in their record order."""
    for conn, raw in raws:
        _add(reader, conn, raw, sel, scan, arm, bagname)


def _read_open(reader, src: Source, sel: Topics, arm: Arm, warnings: list[str], progress: Progress | None) -> Recording:
    bagname = str(src.bag)
    index = _Index.of(reader, bagname)
    arm_type = _check_topics(index, sel, bagname)
    scan, arm_acc = _accumulators(index, sel, arm_type, arm.robot, src.bag, warnings)
    _stream(reader, index, sel, scan, arm_acc, bagname, progress)
    profiles, scan_meta = _build_profiles(scan, bagname, warnings)
    meta_arm: dict[str, Any] = {}
    joints = poses = None
    if sel.use_poses:
        poses = _build_poses(arm_acc, bagname, warnings)  # type: ignore[arg-type]
        n_arm = len(poses)
    else:
        joints, meta_arm = _build_joints(arm_acc, bagname, warnings)  # type: ignore[arg-type]
        n_arm = len(joints)
    for w in warnings:
        log.warning("%s", w)
    counts = {
        "scan_messages": scan.n_msgs,
        "profiles": len(profiles),
        "arm_messages": arm_acc.n_msgs,
        "arm_samples": n_arm,
    }
    meta = _meta(src, index, sel, arm, arm_type, counts, warnings) | scan_meta | meta_arm
    return Recording(
        profiles=profiles, joints=joints, poses=poses, robot=arm.robot, T_flange_sensor=arm.T_flange_sensor, meta=meta
    )


def _meta(
    src: Source, index: _Index, sel: Topics, arm: Arm, arm_type: str, counts: dict, warnings: list[str]
) -> dict[str, Any]:
    topics = index.topics
    return {
        "input": str(src.input),
        "bag": str(src.bag),
        "format": src.kind,
        "topics": {t: {"type": ty, "count": c} for t, (ty, c) in sorted(topics.items())},
        "message_types": {t: ty for t, (ty, _) in sorted(topics.items())},
        "scan_topic": sel.scan_topic,
        "arm_topic": sel.arm_topic,
        "arm_stream": "poses" if sel.use_poses else "joints",
        "arm_type": arm_type,
        "tf_frames": list(sel.tf_frames) if sel.tf_frames else None,
        "counts": counts,
        "robot_source": arm.robot_source,
        "T_flange_sensor_source": arm.mount_source,
        "dataset_json": str(src.dataset_json) if src.dataset_json else None,
        "warnings": list(warnings),
    }


# --------------------------------------------------------------------------------------------
# the streams from the accumulated arrays


def _scan_parameters(params: np.ndarray, what: str, warnings: list[str]) -> tuple[float, ...]:
    """(angle_min, increment, time_increment, range_min, range_max) of the first message, checked
    (the angles and the beam time must not change between messages)."""
    p32 = params.astype(np.float32)
    diff = np.nonzero(np.any(p32[:, :3] != p32[0, :3], axis=1))[0]
    if len(diff):
        k = int(diff[0])
        raise InputError(
            f"{what} message {k}: angle_min / angle_increment / time_increment "
            f"{p32[k, :3].tolist()} differ from the first message's {p32[0, :3].tolist()}"
        )
    angle_min, inc, dt, rmin, rmax = (float(v) for v in params[0])
    if not all(math.isfinite(v) for v in (angle_min, inc, dt, rmin, rmax)):
        raise InputError(f"{what} message 0: non-finite angle, time or range parameters")
    if dt < 0:
        raise InputError(f"{what} message 0: negative time_increment {dt}")
    if dt == 0:
        warnings.append(f"{what}: time_increment is 0; all beams of a profile get the profile stamp")
    if not (0 <= rmin < rmax):
        raise InputError(f"{what} message 0: invalid range limits range_min {rmin}, range_max {rmax}")
    return angle_min, inc, dt, rmin, rmax


def _build_profiles(scan: ScanAcc, bagname: str, warnings: list[str]) -> tuple[Profiles, dict]:
    what = f"{bagname}: topic {scan.topic!r}"
    sec, nsec = scan.sec.get(), scan.nsec.get()
    ranges, inten, params = scan.ranges.get(), scan.inten.get(), scan.params.get()
    angle_min, inc, dt, rmin, rmax = _scan_parameters(params, what, warnings)
    ns = sec * 1_000_000_000 + nsec
    keep = repair_order(ns, np.concatenate([ranges, inten], axis=1), what, warnings)
    if len(keep) != len(ns):
        ranges, inten, params = ranges[keep], inten[keep], params[keep]
        sec, nsec = sec[keep], nsec[keep]
    n_nan_in = int(np.isnan(ranges).sum())
    # invalid ranges -> NaN; limits per message (they may differ, e.g. a driver reconfigured)
    ranges, inten = repair_ranges(
        ranges,
        inten,
        params[:, 3:4].astype(np.float32),
        params[:, 4:5].astype(np.float32),
        what,
        warnings,
        (rmin, rmax),
    )
    B = scan.B
    prof = Profiles(
        stamps_s=sec_nsec_to_stamps(sec, nsec),
        ranges_m=ranges,
        intensities=inten,
        angles_rad=angle_min + inc * np.arange(B, dtype=np.float64),
        beam_dt_s=dt,
        profile_id=keep.astype(np.int64),
        range_min_m=rmin,
        range_max_m=rmax,
    )
    meta = {
        "laser_frame_id": scan.frame_id,
        "n_beams": int(B),
        "angle_min_rad": angle_min,
        "angle_increment_rad": inc,
        "time_increment_s": dt,
        "range_min_m": rmin,
        "range_max_m": rmax,
        "ranges_nan_in_bag": n_nan_in,
    }
    return prof, meta


def _build_joints(acc: JointAcc, bagname: str, warnings: list[str]) -> tuple[JointStream, dict]:
    what = f"{bagname}: topic {acc.topic!r}"
    if acc.q is None or acc.sec.n == 0:
        raise InputError(
            f"{what}: JointState names {list(acc.seen_names or ())} do not match the joints of arm "
            f"{acc.robot!r} {list(acc.arm_names or ())}"
        )
    if acc.skipped:
        warnings.append(
            f"{what}: skipped {acc.skipped} JointState message(s) with none of the arm's joints "
            f"(e.g. {list(acc.seen_names or ())})"
        )
    sec, nsec, q = acc.sec.get(), acc.nsec.get(), acc.q.get()
    if not np.all(np.isfinite(q)):
        k = int(acc.msg_index.get()[np.nonzero(~np.all(np.isfinite(q), axis=1))[0][0]])
        raise InputError(f"{what} message {k}: NaN or infinite joint position")
    keep = repair_order(sec * 1_000_000_000 + nsec, q, what, warnings)
    js = JointStream(stamps_s=sec_nsec_to_stamps(sec[keep], nsec[keep]), q_rad=q[keep], names=acc.names)
    bag_names = [list(k) for k, v in acc.cache.items() if v is not None]
    return js, {
        "joint_names": list(acc.names),
        "joint_names_in_bag": bag_names[0] if len(bag_names) == 1 else bag_names,
    }


def _build_poses(acc: PoseAcc, bagname: str, warnings: list[str]) -> PoseStream:
    what = f"{bagname}: topic {acc.topic!r}"
    if acc.sec.n == 0:
        seen = ", ".join(f"{a}->{b}" for a, b in sorted(acc.pairs_seen)) or "none"
        raise InputError(
            f"{what}: no transform from {acc.frames[0]!r} to {acc.frames[1]!r} (frame pairs seen: {seen})"
            if acc.frames
            else f"{what}: no poses"
        )
    sec, nsec, pq = acc.sec.get(), acc.nsec.get(), acc.pq.get()
    keep = repair_order(sec * 1_000_000_000 + nsec, pq, what, warnings)
    sec, nsec, pq = sec[keep], nsec[keep], pq[keep]
    q = pq[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    off = np.abs(norm - 1) > 1e-2
    if off.any():
        warnings.append(f"{what}: {int(off.sum())} quaternion(s) with norm far from 1 normalised")
    T = se3.make_T(se3.R_from_quat_xyzw(q / norm[:, None]), pq[:, :3])
    return PoseStream(stamps_s=sec_nsec_to_stamps(sec, nsec), T_base_flange=T)
