"""Per-topic accumulators of the streamed messages: only the arrays of the result are kept."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from slam.errors import InputError
from slam.io.bag.batch import Joints, Scans
from slam.io.bag.messages import POSE_TYPE, TRANSFORM_TYPE


class _Grow:
    """Per-message values collected while streaming.

    Rows of many values (ranges, intensities) go into an array preallocated from the message
    count (grown if the count was an underestimate); scalars and short tuples go into a list,
    which appends far faster than item assignment into numpy.
    """

    def __init__(self, cap: int, tail: tuple[int, ...], dtype) -> None:
        self.dtype = dtype
        self.tail = tail
        self.small = int(np.prod(tail)) <= 8
        self.list: list = []
        self.a = None if self.small else np.empty((max(cap, 1),) + tail, dtype=dtype)
        self.n = 0
        self.whole: np.ndarray | None = None

    def put(self, values: np.ndarray) -> None:
        """All the values at once (rows (n,) + tail), into an empty collector."""
        if self.n:
            raise ValueError("_Grow.put: the collector is not empty")
        self.whole = np.asarray(values, dtype=self.dtype).reshape((len(values),) + self.tail)
        self.n = len(self.whole)

    def append(self, v) -> None:
        if self.small:
            self.list.append(v)
        else:
            if self.n == len(self.a):
                self.a = np.concatenate([self.a, np.empty_like(self.a)])
            self.a[self.n] = v
        self.n += 1

    def get(self) -> np.ndarray:
        if self.whole is not None:
            return self.whole
        if self.small:
            return np.array(self.list, dtype=self.dtype).reshape((self.n,) + self.tail)
        return self.a[: self.n]


def frame(f: str) -> str:
    """A frame id without its leading slash (ROS1 tf frames may carry one)."""
    return str(f).lstrip("/")


def _token_key(name: str) -> str:
    name = name.rsplit("/", 1)[-1].lower()
    toks = [t for t in re.split(r"[^0-9a-z]+", name) if t and t not in ("joint", "jnt")]
    return "_".join(toks)


def match_joint_names(bag_names: tuple[str, ...] | list[str], arm_names: tuple[str, ...]) -> np.ndarray | None:
    """Column indices into ``bag_names`` for each of ``arm_names``, or None if they do not match.

    Exact names first; otherwise names are compared ignoring case, namespaces and the word
    "joint" ("joint_a1" = "a1" = "A1"), and a bag name may carry a prefix ("ur10_shoulder_pan_joint"
    matches "shoulder_pan_joint"). Every arm joint must match exactly one bag name.
    """
    bag = list(bag_names)
    if all(a in bag for a in arm_names):
        return np.array([bag.index(a) for a in arm_names], dtype=np.int64)
    bk = [_token_key(n) for n in bag]
    out = []
    for a in arm_names:
        ak = _token_key(a)
        hits = [i for i, k in enumerate(bk) if k == ak]
        if not hits:
            hits = [i for i, k in enumerate(bk) if k.endswith("_" + ak) or ak.endswith("_" + k)]
        if len(hits) != 1:
            return None
        out.append(hits[0])
    if len(set(out)) != len(out):
        return None
    return np.array(out, dtype=np.int64)


def _stamp_columns(cap: int) -> tuple[_Grow, _Grow, _Grow]:
    return _Grow(cap, (), np.int64), _Grow(cap, (), np.int64), _Grow(cap, (), np.int64)


@dataclass
class ScanAcc:
    """The LaserScan topic: stamps, ranges and intensities (N, B) float32, and per message
    (angle_min, angle_increment, time_increment, range_min, range_max) float64."""

    topic: str
    cap: int
    max_bytes: int
    n_msgs: int = 0
    B: int | None = None
    sec: _Grow = None  # type: ignore[assignment]
    nsec: _Grow = None  # type: ignore[assignment]
    ranges: _Grow | None = None
    inten: _Grow | None = None
    params: _Grow = None  # type: ignore[assignment]
    frame_id: str = ""

    def __post_init__(self) -> None:
        self.sec, self.nsec, _ = _stamp_columns(self.cap)
        self.params = _Grow(self.cap, (5,), np.float64)

    def add(self, msg, where: str, msgtype: str | None = None) -> None:
        r = np.asarray(msg.ranges, dtype=np.float32)
        it = np.asarray(msg.intensities, dtype=np.float32)
        if r.ndim != 1:
            raise InputError(f"{where}: ranges is not a list")
        if self.B is None:
            self.B = len(r)
            if self.B == 0:
                raise InputError(f"{where}: LaserScan with no ranges")
            # the index's message count is a hint; a damaged index must not allocate gigabytes
            cap = min(self.cap, self.max_bytes // (4 * self.B) + 1)
            self.ranges = _Grow(cap, (self.B,), np.float32)
            self.inten = _Grow(cap, (self.B,), np.float32)
            self.frame_id = str(msg.header.frame_id)
        elif len(r) != self.B:
            raise InputError(
                f"{where}: {len(r)} ranges but the earlier profiles have {self.B} (profiles of varying length)"
            )
        if len(it) == 0:
            it = np.zeros(self.B, np.float32)
        elif len(it) != self.B:
            raise InputError(f"{where}: {len(it)} intensities for {self.B} ranges")
        self.sec.append(int(msg.header.stamp.sec))
        self.nsec.append(int(msg.header.stamp.nanosec))
        self.ranges.append(r)
        self.inten.append(it)
        self.params.append((msg.angle_min, msg.angle_increment, msg.time_increment, msg.range_min, msg.range_max))
        self.n_msgs += 1

    def add_all(self, scans: Scans) -> None:
        """A whole topic decoded at once (:func:`slam.io.bag.batch.decode_scans`), into an empty
        accumulator: the same arrays as :meth:`add` of every message."""
        n, self.B = scans.ranges.shape
        self.ranges = _Grow(1, (self.B,), np.float32)
        self.inten = _Grow(1, (self.B,), np.float32)
        self.frame_id = scans.frame_id
        self.sec.put(scans.sec)
        self.nsec.put(scans.nsec)
        self.ranges.put(scans.ranges)
        self.inten.put(np.zeros((n, self.B), np.float32) if scans.intensities is None else scans.intensities)
        self.params.put(scans.params)
        self.n_msgs = n


@dataclass
class JointAcc:
    """A JointState topic: stamps and the arm's joints (M, J) in the arm's order (``arm_names``;
    None: the first message's names and order). Messages with none of the arm's joints (another
    publisher's, e.g. a gripper) are skipped and counted."""

    topic: str
    cap: int
    arm_names: tuple[str, ...] | None
    robot: str
    n_msgs: int = 0
    cache: dict = field(default_factory=dict)
    sec: _Grow = None  # type: ignore[assignment]
    nsec: _Grow = None  # type: ignore[assignment]
    msg_index: _Grow = None  # type: ignore[assignment]
    q: _Grow | None = None
    names: tuple[str, ...] | None = None
    skipped: int = 0
    seen_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self.sec, self.nsec, self.msg_index = _stamp_columns(self.cap)

    def _columns(self, names: tuple[str, ...], where: str) -> np.ndarray | None:
        """Column of each arm joint in a message with these names (None: not the arm's message)."""
        if self.arm_names is None:
            # arm unknown: take the first message's names and order
            if self.names is None:
                self.names = names
            cols = np.arange(len(names)) if names == self.names else None
            if cols is None:
                cols = match_joint_names(names, self.names)
                if cols is None:
                    raise InputError(
                        f"{where}: joint names {list(names)} differ from earlier messages {list(self.names)}"
                    )
            return cols
        self.names = self.arm_names
        cols = match_joint_names(names, self.arm_names)
        if cols is None:
            keys = {_token_key(a) for a in self.arm_names}
            if any(_token_key(n) in keys or any(_token_key(n).endswith("_" + k) for k in keys) for n in names):
                raise InputError(
                    f"{where}: JointState names {list(names)} do not match the joints of arm "
                    f"{self.robot!r} {list(self.arm_names)}"
                )
        return cols

    def add(self, msg, where: str, msgtype: str | None = None) -> None:
        i = self.n_msgs
        self.n_msgs += 1
        names = tuple(str(n) for n in msg.name)
        pos = np.asarray(msg.position, dtype=float)
        if len(pos) != len(names):
            raise InputError(f"{where}: {len(names)} joint names but {len(pos)} positions")
        cols = self.cache.get(names, False)
        if cols is False:
            cols = self.cache[names] = self._columns(names, where)
        if cols is None:
            self.skipped += 1
            self.seen_names = names
            return
        if self.q is None:
            self.q = _Grow(self.cap, (len(cols),), np.float64)
        self.sec.append(int(msg.header.stamp.sec))
        self.nsec.append(int(msg.header.stamp.nanosec))
        self.msg_index.append(i)
        self.q.append(pos[cols])

    def add_all(self, joints: Joints, where: str) -> None:
        """A whole topic decoded at once (:func:`slam.io.bag.batch.decode_joints`: one set of
        names), into an empty accumulator: the same arrays as :meth:`add` of every message;
        ``where`` names the first message in errors."""
        m = len(joints.sec)
        names = joints.names
        cols = self.cache.get(names, False)
        if cols is False:
            cols = self.cache[names] = self._columns(names, where)
        self.n_msgs = m
        if cols is None:
            self.skipped += m
            self.seen_names = names
            return
        self.q = _Grow(1, (len(cols),), np.float64)
        self.q.put(joints.position[:, cols])
        self.sec.put(joints.sec)
        self.nsec.put(joints.nsec)
        self.msg_index.put(np.arange(m))


@dataclass
class PoseAcc:
    """A pose topic (PoseStamped, TransformStamped or TFMessage, mixed): stamps and x y z qx qy qz
    qw (M, 7) of the transforms from ``frames`` = (parent, child) (None: every pose)."""

    topic: str
    cap: int
    msgtype: str
    frames: tuple[str, str] | None
    n_msgs: int = 0
    sec: _Grow = None  # type: ignore[assignment]
    nsec: _Grow = None  # type: ignore[assignment]
    pq: _Grow = None  # type: ignore[assignment]
    msg_index: _Grow = None  # type: ignore[assignment]
    pairs_seen: set = field(default_factory=set)

    def __post_init__(self) -> None:
        self.sec, self.nsec, self.msg_index = _stamp_columns(self.cap)
        self.pq = _Grow(self.cap, (7,), np.float64)

    def _push(self, header, p, q, i: int, where: str) -> None:
        v = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        if not all(math.isfinite(x) for x in v):
            raise InputError(f"{where}: NaN or infinite pose")
        if math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w) < 1e-9:
            raise InputError(f"{where}: zero quaternion")
        self.sec.append(int(header.stamp.sec))
        self.nsec.append(int(header.stamp.nanosec))
        self.pq.append(v)
        self.msg_index.append(i)

    def add(self, msg, where: str, msgtype: str | None = None) -> None:
        i = self.n_msgs
        self.n_msgs += 1
        msgtype = msgtype or self.msgtype
        if msgtype == POSE_TYPE:
            if self.frames is not None and frame(msg.header.frame_id) != self.frames[0]:
                self.pairs_seen.add((frame(msg.header.frame_id), "?"))
                return
            self._push(msg.header, msg.pose.position, msg.pose.orientation, i, where)
        elif msgtype == TRANSFORM_TYPE:
            self._tf(msg, i, where)
        else:
            for t in msg.transforms:
                self._tf(t, i, where)

    def _tf(self, t, i: int, where: str) -> None:
        pair = (frame(t.header.frame_id), frame(t.child_frame_id))
        if self.frames is not None and pair != self.frames:
            if len(self.pairs_seen) < 50:
                self.pairs_seen.add(pair)
            return
        self._push(t.header, t.transform.translation, t.transform.rotation, i, where)
