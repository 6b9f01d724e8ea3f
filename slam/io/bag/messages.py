"""The message types of a recording and how they are built for ROS1 and ROS2 (rosbags typestores)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from slam import se3
from slam.errors import InputError
from slam.io.bag.stamps import stamps_to_sec_nsec
from slam.types import JointStream, PoseStream, Profiles

LASER_TYPE = "sensor_msgs/msg/LaserScan"
JOINT_TYPE = "sensor_msgs/msg/JointState"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TRANSFORM_TYPE = "geometry_msgs/msg/TransformStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (POSE_TYPE, TRANSFORM_TYPE, TF_TYPE)
#: the streams of a written recording, in the order that breaks ties of record time
STREAM_TYPES = (LASER_TYPE, JOINT_TYPE, POSE_TYPE)

SCAN_TIME_S = 0.02  # LMS141: 50 Hz (DESIGN.md reference facts)


def typestore(ros: int):
    """The rosbags typestore of ROS1 Noetic (``ros`` 1) or ROS2 Humble (2)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)


class MessageBuilder:
    """Builds the three message types for one ROS version (typestore classes) and serializes them
    (ROS1 wire format, or CDR for ROS2; ROS2 headers have no ``seq``)."""

    def __init__(self, ros: int) -> None:
        self.ros = ros
        self.ts = typestore(ros)
        T = self.ts.types
        self.Time = T["builtin_interfaces/msg/Time"]
        self.Header = T["std_msgs/msg/Header"]
        self.LaserScan = T[LASER_TYPE]
        self.JointState = T[JOINT_TYPE]
        self.PoseStamped = T[POSE_TYPE]
        self.Pose = T["geometry_msgs/msg/Pose"]
        self.Point = T["geometry_msgs/msg/Point"]
        self.Quaternion = T["geometry_msgs/msg/Quaternion"]
        self._ser = self.ts.serialize_ros1 if ros == 1 else self.ts.serialize_cdr

    def header(self, seq: int, sec: int, nsec: int, frame_id: str):
        stamp = self.Time(sec=int(sec), nanosec=int(nsec))
        if self.ros == 1:
            return self.Header(seq=int(seq), stamp=stamp, frame_id=frame_id)
        return self.Header(stamp=stamp, frame_id=frame_id)

    def serialize(self, msg, msgtype: str) -> bytes:
        return bytes(self._ser(msg, msgtype))


def _check_stamps(name: str, t: np.ndarray) -> None:
    if t.size and (not np.all(np.isfinite(t)) or t.min() < 0 or t.max() >= 2**32):
        raise InputError(f"{name}: stamps must be finite and within [0, 2^32) s to fit ROS time")


def _uniform_angles(angles: np.ndarray) -> tuple[float, float]:
    a = np.asarray(angles, dtype=float)
    if a.size == 0:
        return 0.0, 0.0
    if a.size == 1:
        return float(a[0]), 0.0
    inc = (a[-1] - a[0]) / (a.size - 1)
    dev = np.abs(a - (a[0] + inc * np.arange(a.size))).max()
    if dev > 1e-9:
        raise InputError(
            f"Profiles.angles_rad are not evenly spaced (deviation {dev:.3g} rad); a LaserScan cannot hold them"
        )
    return float(a[0]), float(inc)


def messages(
    profiles: Profiles | None,
    joints: JointStream | None,
    tool_poses: PoseStream | None,
    frame_id: str,
    pose_frame_id: str,
    b: MessageBuilder,
) -> Iterator[tuple[int, int, bytes]]:
    """Yield (stream index into :data:`STREAM_TYPES`, record time ns, serialized bytes) in
    record-time order; ties are broken by stream (scan, joints, pose), then message order."""
    streams = []  # (rank, sec, nsec)
    if profiles is not None:
        _check_stamps("Profiles", profiles.stamps_s)
        streams.append((0,) + stamps_to_sec_nsec(profiles.stamps_s))
        angle_min, inc = _uniform_angles(profiles.angles_rad)
        angle_max = float(profiles.angles_rad[-1]) if profiles.n_beams else 0.0
    if joints is not None:
        _check_stamps("JointStream", joints.stamps_s)
        streams.append((1,) + stamps_to_sec_nsec(joints.stamps_s))
    if tool_poses is not None:
        _check_stamps("PoseStream", tool_poses.stamps_s)
        streams.append((2,) + stamps_to_sec_nsec(tool_poses.stamps_s))
    rank = np.concatenate([np.full(len(s), r) for r, s, _ in streams]) if streams else np.zeros(0, int)
    idx = np.concatenate([np.arange(len(s)) for _, s, _ in streams]) if streams else np.zeros(0, int)
    sec = np.concatenate([s for _, s, _ in streams]) if streams else np.zeros(0, np.int64)
    nsec = np.concatenate([n for _, _, n in streams]) if streams else np.zeros(0, np.int64)
    ns = sec * 1_000_000_000 + nsec
    order = np.lexsort((idx, rank, ns))
    if b.ros == 1:
        # every message of a stream has the same length: all of them serialised at once
        parts = ros1_payloads(profiles, joints, tool_poses, frame_id, pose_frame_id)
        for r, i, t in zip(rank[order].tolist(), idx[order].tolist(), ns[order].tolist()):
            yield r, t, parts[r][i].tobytes()
        return
    if tool_poses is not None:
        pos = tool_poses.T_base_flange[:, :3, 3]
        quat = se3.quat_xyzw_from_R(tool_poses.T_base_flange[:, :3, :3]) if len(tool_poses) else np.zeros((0, 4))
    names = list(joints.names) if joints is not None else []
    empty = np.zeros(0, dtype=np.float64)
    for k in order.tolist():
        r, i = int(rank[k]), int(idx[k])
        h = b.header(i, sec[k], nsec[k], frame_id if r == 0 else pose_frame_id if r == 2 else "")
        if r == 0:
            msg = b.LaserScan(
                header=h,
                angle_min=angle_min,
                angle_max=angle_max,
                angle_increment=inc,
                time_increment=profiles.beam_dt_s,
                scan_time=SCAN_TIME_S,
                range_min=profiles.range_min_m,
                range_max=profiles.range_max_m,
                ranges=profiles.ranges_m[i],
                intensities=profiles.intensities[i],
            )
        elif r == 1:
            msg = b.JointState(header=h, name=names, position=joints.q_rad[i], velocity=empty, effort=empty)
        else:
            p, q = pos[i], quat[i]
            msg = b.PoseStamped(
                header=h,
                pose=b.Pose(
                    position=b.Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=b.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
                ),
            )
        yield r, int(ns[k]), b.serialize(msg, STREAM_TYPES[r])


def _ros1_string(text: str) -> tuple[int, bytes]:
    raw = text.encode()
    return len(raw), raw


def _ros1_header_fields(frame_id: str) -> list[tuple]:
    # std_msgs/Header: uint32 seq, time stamp (uint32 sec, uint32 nsec), string frame_id
    n, _ = _ros1_string(frame_id)
    fields = [("seq", "<u4"), ("sec", "<u4"), ("nsec", "<u4"), ("frame_len", "<u4")]
    return fields + ([("frame", f"S{n}")] if n else [])


def _fill_header(rec: np.ndarray, stamps_s: np.ndarray, frame_id: str) -> None:
    sec, nsec = stamps_to_sec_nsec(stamps_s)
    n, raw = _ros1_string(frame_id)
    rec["seq"] = np.arange(len(rec))
    rec["sec"], rec["nsec"], rec["frame_len"] = sec, nsec, n
    if n:
        rec["frame"] = raw


def ros1_payloads(
    profiles: Profiles | None,
    joints: JointStream | None,
    tool_poses: PoseStream | None,
    frame_id: str,
    pose_frame_id: str,
) -> dict[int, np.ndarray]:
    """The ROS1 wire bytes of every message, per stream index of :data:`STREAM_TYPES`: a (n, bytes)
    uint8 array whose row i is message i (header seq = i), the same bytes as rosbags'
    ``serialize_ros1`` of the typestore's message (tests/slam_io compares them)."""
    out: dict[int, np.ndarray] = {}
    if profiles is not None:
        B = profiles.n_beams
        dt = np.dtype(
            _ros1_header_fields(frame_id)
            + [("scalars", "<f4", (7,)), ("n_ranges", "<u4"), ("ranges", "<f4", (B,))]
            + [("n_intens", "<u4"), ("intens", "<f4", (B,))]
        )
        rec = np.zeros(len(profiles.stamps_s), dtype=dt)
        _fill_header(rec, profiles.stamps_s, frame_id)
        angle_min, inc = _uniform_angles(profiles.angles_rad)
        angle_max = float(profiles.angles_rad[-1]) if B else 0.0
        rec["scalars"] = np.array(
            [
                angle_min,
                angle_max,
                inc,
                profiles.beam_dt_s,
                SCAN_TIME_S,
                profiles.range_min_m,
                profiles.range_max_m,
            ]
        ).astype("<f4")
        rec["n_ranges"] = rec["n_intens"] = B
        rec["ranges"] = profiles.ranges_m
        rec["intens"] = profiles.intensities
        out[0] = rec.view(np.uint8).reshape(len(rec), dt.itemsize)
    if joints is not None:
        J = joints.q_rad.shape[1]
        names = [_ros1_string(nm) for nm in joints.names]
        fields = _ros1_header_fields("") + [("n_names", "<u4")]
        for j, (n, _) in enumerate(names):
            fields += [(f"len{j}", "<u4"), (f"name{j}", f"S{n}")] if n else [(f"len{j}", "<u4")]
        fields += [("n_pos", "<u4"), ("pos", "<f8", (J,)), ("n_vel", "<u4"), ("n_eff", "<u4")]
        dt = np.dtype(fields)
        rec = np.zeros(len(joints.stamps_s), dtype=dt)
        _fill_header(rec, joints.stamps_s, "")
        rec["n_names"] = len(names)
        for j, (n, raw) in enumerate(names):
            rec[f"len{j}"] = n
            if n:
                rec[f"name{j}"] = raw
        rec["n_pos"] = J
        rec["pos"] = joints.q_rad
        out[1] = rec.view(np.uint8).reshape(len(rec), dt.itemsize)
    if tool_poses is not None:
        dt = np.dtype(_ros1_header_fields(pose_frame_id) + [("position", "<f8", (3,)), ("orientation", "<f8", (4,))])
        rec = np.zeros(len(tool_poses.stamps_s), dtype=dt)
        _fill_header(rec, tool_poses.stamps_s, pose_frame_id)
        T = tool_poses.T_base_flange
        rec["position"] = T[:, :3, 3]
        if len(T):
            rec["orientation"] = se3.quat_xyzw_from_R(T[:, :3, :3])
        out[2] = rec.view(np.uint8).reshape(len(rec), dt.itemsize)
    return out
