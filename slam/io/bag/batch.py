"""Decoding a whole topic of ROS1 LaserScan or JointState messages at once, as numpy arrays.

A recording's messages of one topic usually share one layout: the same frame id, the same number
of beams, the same joint names. The ROS1 wire format of such messages is then a fixed-size record
(little-endian, no padding), and the topic's raw messages joined are one structured numpy array:
every field of every message without a Python object per message. The decoding of the full
Multiline's 13,016 scans and 21,696 joint samples takes 0.05 s of CPU this way against 0.54 s with
the message classes of rosbags (and their accumulation a further 0.3 s).

Only messages of the standard definitions (their ROS1 MD5 sums) with one layout are decoded here;
anything else (another definition, varying lengths or names, a count the accumulators reject) is
left to the per-message path (:func:`decode_scans` / :func:`decode_joints` return None), which
reads every message as rosbags does and reports errors by message.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

#: ROS1 MD5 sums of the standard definitions (sensor_msgs, ROS Noetic)
LASER_MD5 = "90c7ef2dc6895d81024acba2ac42f369"
JOINT_MD5 = "3066dcd76a6cfaef579bd0f34173e9fd"

_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class Scans:
    """A LaserScan topic decoded: stamps sec, nsec (N,) int64, ranges and intensities (N, B)
    float32 (intensities None where the messages have none), per message (angle_min,
    angle_increment, time_increment, range_min, range_max) (N, 5) float64, the frame id."""

    sec: np.ndarray
    nsec: np.ndarray
    ranges: np.ndarray
    intensities: np.ndarray | None
    params: np.ndarray
    frame_id: str


@dataclass(frozen=True)
class Joints:
    """A JointState topic decoded: stamps sec, nsec (M,) int64, the names, positions (M, J) float64."""

    sec: np.ndarray
    nsec: np.ndarray
    names: tuple[str, ...]
    position: np.ndarray


def _u32(raw: bytes, off: int) -> tuple[int, int]:
    return _U32.unpack_from(raw, off)[0], off + 4


def _header_fields(n_frame: int) -> list[tuple]:
    """The fields of a ROS1 ``std_msgs/Header`` with a frame id of ``n_frame`` bytes."""
    return [("seq", "<u4"), ("sec", "<u4"), ("nsec", "<u4"), ("n_frame", "<u4"), ("frame", f"V{n_frame}")]


def _records(raws: list[bytes], fields: list[tuple], same: tuple[str, ...]) -> np.ndarray | None:
    """The raw messages as one structured array of ``fields`` (zero-size ones left out), or None
    unless every message has its size and the same bytes in the fields ``same``."""
    dtype = np.dtype([f for f in fields if np.dtype(f[1] if len(f) == 2 else (f[1], f[2])).itemsize > 0])
    if any(len(r) != dtype.itemsize for r in raws):
        return None
    buf = b"".join(raws)
    as_bytes = np.frombuffer(buf, dtype=np.uint8).reshape(len(raws), dtype.itemsize)
    for name in same:
        if name in dtype.fields:
            a = dtype.fields[name][1]
            col = as_bytes[:, a : a + dtype.fields[name][0].itemsize]
            if not np.array_equal(col, np.broadcast_to(col[0], col.shape)):
                return None
    return np.frombuffer(buf, dtype=dtype)


def decode_scans(raws: list[bytes]) -> Scans | None:
    """The LaserScan messages ``raws`` (ROS1 wire format, standard definition) as arrays, or None
    when they do not share one layout with at least one beam and no or as many intensities."""
    if not raws:
        return None
    try:
        r0 = raws[0]
        n_frame, off = _u32(r0, 12)
        frame_id = r0[off : off + n_frame].decode("utf-8")
        n_r, _ = _u32(r0, off + n_frame + 28)
        n_i, _ = _u32(r0, off + n_frame + 32 + 4 * n_r)
    except (struct.error, UnicodeDecodeError):
        return None
    if n_r == 0 or n_i not in (0, n_r):
        return None
    rec = _records(
        raws,
        [
            *_header_fields(n_frame),
            ("f", "<f4", (7,)),
            ("n_r", "<u4"),
            ("ranges", "<f4", (n_r,)),
            ("n_i", "<u4"),
            ("inten", "<f4", (n_i,)),
        ],
        ("n_frame", "frame", "n_r", "n_i"),
    )
    if rec is None:
        return None
    f = rec["f"].astype(np.float64)  # angle_min, angle_max, increment, time_increment, scan_time, rmin, rmax
    return Scans(
        sec=rec["sec"].astype(np.int64),
        nsec=rec["nsec"].astype(np.int64),
        ranges=np.ascontiguousarray(rec["ranges"]),
        intensities=np.ascontiguousarray(rec["inten"]) if n_i else None,
        params=np.ascontiguousarray(f[:, [0, 2, 3, 5, 6]]),
        frame_id=frame_id,
    )


def decode_joints(raws: list[bytes]) -> Joints | None:
    """The JointState messages ``raws`` (ROS1 wire format, standard definition) as arrays, or None
    when they do not share one layout (frame id, names, as many positions as names)."""
    if not raws:
        return None
    try:
        r0 = raws[0]
        n_frame, off = _u32(r0, 12)
        off += n_frame
        n_names, off = _u32(r0, off)
        names = []
        for _ in range(n_names):
            n, off = _u32(r0, off)
            names.append(r0[off : off + n].decode("utf-8"))
            off += n
        names_len = off - (16 + n_frame)
        n_pos, off = _u32(r0, off)
        n_vel, _ = _u32(r0, off + 8 * n_pos)
        n_eff, _ = _u32(r0, off + 8 * n_pos + 4 + 8 * n_vel)
    except (struct.error, UnicodeDecodeError):
        return None
    if n_names == 0 or n_pos != n_names:
        return None
    rec = _records(
        raws,
        [
            *_header_fields(n_frame),
            ("names", f"V{names_len}"),
            ("n_pos", "<u4"),
            ("pos", "<f8", (n_pos,)),
            ("n_vel", "<u4"),
            ("vel", "<f8", (n_vel,)),
            ("n_eff", "<u4"),
            ("eff", "<f8", (n_eff,)),
        ],
        ("n_frame", "frame", "names", "n_pos", "n_vel", "n_eff"),
    )
    if rec is None:
        return None
    return Joints(
        sec=rec["sec"].astype(np.int64),
        nsec=rec["nsec"].astype(np.int64),
        names=tuple(names),
        position=np.ascontiguousarray(rec["pos"]),
    )
