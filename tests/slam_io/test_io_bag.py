"""ROS bags: write -> read round trips (ROS1, ROS2 sqlite3 / mcap), an independent hand-made
ROS1 bag, determinism, stamps, repairs, and the bad inputs of issue 7."""

import json
import struct
from fractions import Fraction

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from slam import se3
from slam.errors import InputError
from slam.io.bag import (
    match_joint_names,
    read_recording,
    sec_nsec_to_stamps,
    stamps_to_sec_nsec,
    write_ros1_bag,
    write_ros2_bag,
)
from slam.types import JointStream, Profiles

from _slam_io_data import EPOCH, KR16, joints, poses, profiles

I4 = np.eye(4)


@pytest.fixture(scope="module")
def streams():
    return profiles(40), joints(70), poses(70)


@pytest.fixture(scope="module")
def bag1(tmp_path_factory, streams):
    p = tmp_path_factory.mktemp("b1") / "rec.bag"
    write_ros1_bag(p, *streams)
    return p


def _same_recording(a, b, joints_too=True):
    for f in ("stamps_s", "ranges_m", "intensities", "angles_rad", "profile_id"):
        assert np.array_equal(getattr(a.profiles, f), getattr(b.profiles, f), equal_nan=True), f
    assert a.profiles.beam_dt_s == b.profiles.beam_dt_s
    if joints_too:
        assert np.array_equal(a.joints.stamps_s, b.joints.stamps_s)
        assert np.array_equal(a.joints.q_rad, b.joints.q_rad)
        assert a.joints.names == b.joints.names


def test_ros1_round_trip(bag1, streams):
    P, J, _ = streams
    rec = read_recording(bag1, robot="kr16", T_flange_sensor=I4)
    assert np.array_equal(rec.profiles.stamps_s, P.stamps_s)
    assert np.array_equal(rec.profiles.ranges_m, P.ranges_m, equal_nan=True)
    assert np.array_equal(rec.profiles.intensities, P.intensities)
    assert np.array_equal(rec.profiles.profile_id, np.arange(len(P)))
    # angles and beam time travel as float32 (LaserScan fields)
    assert np.abs(rec.profiles.angles_rad - P.angles_rad).max() < 1e-6
    assert abs(rec.profiles.beam_dt_s - P.beam_dt_s) < 1e-12
    assert (rec.profiles.range_min_m, rec.profiles.range_max_m) == (P.range_min_m, P.range_max_m)
    assert np.array_equal(rec.joints.stamps_s, J.stamps_s) and np.array_equal(rec.joints.q_rad, J.q_rad)
    assert rec.joints.names == KR16 and rec.poses is None
    m = rec.meta
    assert m["format"] == "ros1" and m["warnings"] == [] and m["laser_frame_id"] == "laser"
    assert m["topics"]["/scan"] == {"type": "sensor_msgs/msg/LaserScan", "count": 40}
    assert m["topics"]["/rsi/tool_pose"]["type"] == "geometry_msgs/msg/PoseStamped"
    assert m["counts"] == {"scan_messages": 40, "profiles": 40, "arm_messages": 70, "arm_samples": 70}


def test_pose_stream(bag1, streams):
    _, _, PS = streams
    rec = read_recording(bag1, pose_topic="/rsi/tool_pose", robot="kr16", T_flange_sensor=I4)
    assert rec.joints is None and np.array_equal(rec.poses.stamps_s, PS.stamps_s)
    assert np.abs(rec.poses.T_base_flange - PS.T_base_flange).max() < 1e-12


def test_record_time_and_header_frames(bag1):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag1]) as r:
        seen = {}
        prev = -1
        for c, t, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            assert t == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # record time = header stamp
            assert t >= prev
            prev = t
            seen.setdefault(c.topic, m)
    assert seen["/scan"].header.frame_id == "laser" and seen["/scan"].scan_time == np.float32(0.02)
    assert seen["/rsi/tool_pose"].header.frame_id == "base_link"
    assert len(seen["/rsi/joint_states"].velocity) == 0 and len(seen["/rsi/joint_states"].effort) == 0


def test_deterministic_bytes(tmp_path, streams):
    write_ros1_bag(tmp_path / "a.bag", *streams)
    write_ros1_bag(tmp_path / "b.bag", *streams)
    a, b = (tmp_path / "a.bag").read_bytes(), (tmp_path / "b.bag").read_bytes()
    assert a == b and len(a) > 40 * 541 * 8


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_deterministic_bytes_under_the_final_name(tmp_path, streams, storage):
    """rosbag2 records the storage file's name inside the storage: it must be the final one,
    not the temporary folder's (which holds the process id)."""
    files = []
    for parent in ("one", "two"):
        write_ros2_bag(tmp_path / parent / "rec", *streams, storage=storage)
        files.append(sorted((tmp_path / parent / "rec").iterdir()))
    ext = ".db3" if storage == "sqlite3" else ".mcap"
    assert [f.name for f in files[0]] == ["metadata.yaml", "rec" + ext]
    for a, b in zip(*files):
        assert a.read_bytes() == b.read_bytes(), a.name
    data = files[0][1].read_bytes()
    assert b".tmp-" not in data and ("rec" + ext).encode() in data
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == ["rec"]  # no temporary left behind


def test_refuses_to_overwrite(tmp_path, streams):
    write_ros1_bag(tmp_path / "a.bag", *streams)
    with pytest.raises(InputError, match="exists"):
        write_ros1_bag(tmp_path / "a.bag", *streams)
    write_ros1_bag(tmp_path / "a.bag", *streams, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["a.bag"]  # no temporary left behind


def test_epoch_stamp_to_sec_nsec():
    t = 1496275200.123456789
    sec, nsec = stamps_to_sec_nsec(np.array([t]))
    exact = round(Fraction(t) * 10**9)  # the float's exact value, rounded to 1 ns
    assert int(sec[0]) * 10**9 + int(nsec[0]) == exact
    assert sec_nsec_to_stamps(sec, nsec)[0] == t
    # naive t*1e9 would be off by up to 128 ns at this magnitude; ours is exact on many floats
    rng = np.random.default_rng(0)
    ts = 1.4e9 + rng.uniform(0, 2e8, 2000)
    s, n = stamps_to_sec_nsec(ts)
    assert np.array_equal(sec_nsec_to_stamps(s, n), ts) and n.max() < 10**9
    assert [int(a) * 10**9 + int(b) for a, b in zip(s[:50], n[:50])] == [round(Fraction(x) * 10**9) for x in ts[:50]]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_gives_the_same_recording(tmp_path, bag1, streams, storage):
    ref = read_recording(bag1, robot="kr16", T_flange_sensor=I4)
    d = tmp_path / f"r2_{storage}"
    write_ros2_bag(d, *streams, storage=storage)
    rec = read_recording(d, robot="kr16", T_flange_sensor=I4)
    _same_recording(rec, ref)
    assert rec.meta["format"] == "ros2-dir"
    f = next(x for x in d.iterdir() if x.suffix in (".db3", ".mcap"))
    rec_f = read_recording(f, pose_topic="/rsi/tool_pose", robot="kr16", T_flange_sensor=I4)
    _same_recording(rec_f, ref, joints_too=False)
    assert rec_f.meta["format"] == f"ros2-{storage}"
    assert np.abs(rec_f.poses.T_base_flange - streams[2].T_base_flange).max() < 1e-12


def test_dataset_folder(tmp_path, streams):
    d = tmp_path / "ds"
    d.mkdir()
    write_ros1_bag(d / "recording.bag", *streams)
    T = I4.copy()
    T[0, 3] = 0.05
    (d / "dataset.json").write_text(json.dumps({"robot": "kr16", "T_flange_sensor": T.tolist(), "seed": 0}))
    rec = read_recording(d)
    assert rec.robot == "kr16" and np.array_equal(rec.T_flange_sensor, T)
    assert rec.meta["robot_source"] == "dataset.json" and rec.meta["warnings"] == []
    # options take precedence over dataset.json, a calibration file too
    rec2 = read_recording(d, T_flange_sensor=I4)
    assert np.array_equal(rec2.T_flange_sensor, I4) and rec2.meta["T_flange_sensor_source"] == "option"
    from slam.io.calib import write_calibration

    T3 = I4.copy()
    T3[2, 3] = 0.1
    write_calibration(tmp_path / "cal.yaml", "kr16", T3)
    rec3 = read_recording(d, calibration=tmp_path / "cal.yaml")
    assert np.array_equal(rec3.T_flange_sensor, T3) and rec3.meta["T_flange_sensor_source"] == "calibration"


def test_defaults_warn(bag1):
    rec = read_recording(bag1)
    assert rec.robot == "kr16" and rec.T_flange_sensor.shape == (4, 4)
    assert any("assuming kr16" in w for w in rec.meta["warnings"])
    assert any("default LMS141 mount" in w for w in rec.meta["warnings"])


def test_progress_callback(bag1):
    calls = []
    read_recording(bag1, robot="kr16", T_flange_sensor=I4, progress=lambda d, t: calls.append((d, t)))
    assert calls and calls[-1] == (110, 110)


# ---------------------------------------------------------------------------------------------
# an independent minimal ROS1 bag writer (struct packing only), different topic names, 50 Hz
# joint states with epoch-like stamps, names in another order and spelling than the arm's


LASER_DEF = """# Single scan from a planar laser range-finder
Header header
float32 angle_min
float32 angle_max
float32 angle_increment
float32 time_increment
float32 scan_time
float32 range_min
float32 range_max
float32[] ranges
float32[] intensities
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
"""
JOINT_DEF = """Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
"""
LASER_MD5 = "90c7ef2dc6895d81024acba2ac42f369"
JOINT_MD5 = "3066dcd76a6cfaef579bd0f34173e9fd"


def _field(name, value):
    kv = name.encode() + b"=" + value
    return struct.pack("<I", len(kv)) + kv


def _record(fields, data):
    h = b"".join(_field(k, v) for k, v in fields)
    return struct.pack("<I", len(h)) + h + struct.pack("<I", len(data)) + data


def _u32(v):
    return struct.pack("<I", v)


def _time(ns):
    return struct.pack("<II", ns // 10**9, ns % 10**9)


def _string(s):
    b = s.encode()
    return _u32(len(b)) + b


def _header(seq, ns, frame):
    return _u32(seq) + _time(ns) + _string(frame)


def _laser(seq, ns, r, it, a0, inc, dt):
    fl = struct.pack("<7f", a0, a0 + inc * (len(r) - 1), inc, dt, 0.02, 0.5, 40.0)
    return (
        _header(seq, ns, "laser_link")
        + fl
        + _u32(len(r))
        + r.astype("<f4").tobytes()
        + _u32(len(it))
        + it.astype("<f4").tobytes()
    )


def _jointstate(seq, ns, names, q):
    return (
        _header(seq, ns, "")
        + _u32(len(names))
        + b"".join(_string(n) for n in names)
        + _u32(len(q))
        + np.asarray(q, "<f8").tobytes()
        + _u32(0)
        + _u32(0)
    )


def _minimal_bag(path, msgs, conns):
    """msgs: list of (conn_id, ns, bytes) in time order; conns: list of (topic, type, md5, def)."""

    def conn_rec(cid):
        topic, typ, md5, d = conns[cid]
        data = b"".join(
            _field(k, v)
            for k, v in (
                ("topic", topic.encode()),
                ("type", typ.encode()),
                ("md5sum", md5.encode()),
                ("message_definition", d.encode()),
            )
        )
        return _record([("op", b"\x07"), ("conn", _u32(cid)), ("topic", topic.encode())], data)

    chunk = b"".join(conn_rec(c) for c in range(len(conns)))
    index = {c: [] for c in range(len(conns))}
    for cid, ns, data in msgs:
        index[cid].append((ns, len(chunk)))
        chunk += _record([("op", b"\x02"), ("conn", _u32(cid)), ("time", _time(ns))], data)
    magic = b"#ROSBAG V2.0\n"
    head_len = 4096  # the bag header record is padded to 4096 bytes in all
    chunk_pos = len(magic) + head_len
    body = _record([("op", b"\x05"), ("compression", b"none"), ("size", _u32(len(chunk)))], chunk)
    for cid, items in index.items():
        body += _record(
            [("op", b"\x04"), ("ver", _u32(1)), ("conn", _u32(cid)), ("count", _u32(len(items)))],
            b"".join(_time(ns) + _u32(off) for ns, off in items),
        )
    index_pos = chunk_pos + len(body)
    tail = b"".join(conn_rec(c) for c in range(len(conns)))
    times = [ns for _, ns, _ in msgs]
    tail += _record(
        [
            ("op", b"\x06"),
            ("ver", _u32(1)),
            ("chunk_pos", struct.pack("<Q", chunk_pos)),
            ("start_time", _time(min(times))),
            ("end_time", _time(max(times))),
            ("count", _u32(len(conns))),
        ],
        b"".join(_u32(c) + _u32(len(index[c])) for c in range(len(conns))),
    )
    hfields = [
        ("op", b"\x03"),
        ("index_pos", struct.pack("<Q", index_pos)),
        ("conn_count", _u32(len(conns))),
        ("chunk_count", _u32(1)),
    ]
    h = b"".join(_field(k, v) for k, v in hfields)
    pad = 4096 - 4 - len(h) - 4
    bag_header = struct.pack("<I", len(h)) + h + struct.pack("<I", pad) + b" " * pad
    assert len(bag_header) == head_len
    path.write_bytes(magic + bag_header + body + tail)


def test_independent_minimal_bag(tmp_path):
    rng = np.random.default_rng(11)
    B, n_scan, n_js = 181, 25, 30
    a0, inc, dt = -1.5707963, 0.017453292, 1 / 36000
    t0_ns = 1_700_000_000 * 10**9 + 987_654_321
    scans = []
    for k in range(n_scan):
        r = rng.uniform(0.5, 39, B).astype(np.float32)
        r[rng.random(B) < 0.2] = np.nan
        scans.append((t0_ns + k * 20_000_000, r, rng.uniform(0, 1e3, B).astype(np.float32)))
    bag_names = ["A3", "A1", "A2", "A6", "A5", "A4"]  # KUKA spelling, shuffled
    perm = [KR16.index(f"joint_a{n[1]}") for n in bag_names]
    qs = rng.normal(0, 1, (n_js, 6))  # in the arm's order
    js = [(t0_ns + 3_000_000 + k * 20_000_000, qs[k]) for k in range(n_js)]  # 50 Hz
    msgs = [(0, ns, _laser(k, ns, r, it, a0, inc, dt)) for k, (ns, r, it) in enumerate(scans)]
    msgs += [(1, ns, _jointstate(k, ns, bag_names, q[perm])) for k, (ns, q) in enumerate(js)]
    msgs.sort(key=lambda m: m[1])
    conns = [
        ("/laser/scan", "sensor_msgs/LaserScan", LASER_MD5, LASER_DEF),
        ("/joint_states", "sensor_msgs/JointState", JOINT_MD5, JOINT_DEF),
    ]
    _minimal_bag(tmp_path / "min.bag", msgs, conns)

    rec = read_recording(
        tmp_path / "min.bag", scan_topic="/laser/scan", joint_topic="/joint_states", robot="kr16", T_flange_sensor=I4
    )
    P = rec.profiles
    assert len(P) == n_scan and P.n_beams == B
    assert np.array_equal(P.stamps_s, np.array([ns // 10**9 + (ns % 10**9) * 1e-9 for ns, _, _ in scans]))
    assert abs(P.stamps_s[0] - 1_700_000_000.987654321) < 1e-6
    assert np.array_equal(P.ranges_m, np.stack([r for _, r, _ in scans]), equal_nan=True)
    assert np.array_equal(P.intensities, np.stack([i for _, _, i in scans]))
    assert np.allclose(P.angles_rad, np.float32(a0) + np.float32(inc) * np.arange(B), atol=1e-6)
    assert rec.joints.names == KR16
    assert np.array_equal(rec.joints.q_rad, qs)  # reordered into the arm's joint order
    assert np.allclose(np.diff(rec.joints.stamps_s), 0.02, atol=1e-6)
    assert rec.meta["joint_names_in_bag"] == bag_names and rec.meta["laser_frame_id"] == "laser_link"


def test_joint_name_matching():
    assert match_joint_names(["joint_a2", "joint_a1"], ("joint_a1", "joint_a2")).tolist() == [1, 0]
    assert match_joint_names(["A2", "a1"], ("joint_a1", "joint_a2")).tolist() == [1, 0]
    assert match_joint_names(["kr16/joint_a1", "kr16/joint_a2", "gripper"], ("joint_a1", "joint_a2")).tolist() == [0, 1]
    ur = ("shoulder_pan_joint", "elbow_joint")
    assert match_joint_names(["ur10_elbow_joint", "ur10_shoulder_pan_joint"], ur).tolist() == [1, 0]
    assert match_joint_names(["joint_1", "joint_2"], ("joint_a1", "joint_a2")) is None
    assert match_joint_names(["a1", "A1", "a2"], ("joint_a1", "joint_a2")) is None  # ambiguous


# ---------------------------------------------------------------------------------------------
# repairs


def _recorded_bag(path, P, J, record_offset_s=0.001):
    """A bag as `rosbag record` writes it: record time = receive time (increasing), which may
    differ from the header stamps."""
    from slam.io.bag.messages import MessageBuilder

    b = MessageBuilder(1)
    ev = [(k, 0, i) for k, i in enumerate(range(len(P)))]
    ev += [(len(P) + k, 1, i) for k, i in enumerate(range(len(J)))]
    rec_t = np.concatenate([np.maximum.accumulate(P.stamps_s), np.maximum.accumulate(J.stamps_s)]) + record_offset_s
    order = np.lexsort((np.arange(len(rec_t)), rec_t))
    with Writer1(path) as w:
        cs = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=b.ts)
        cj = w.add_connection("/rsi/joint_states", "sensor_msgs/msg/JointState", typestore=b.ts)
        for k in order.tolist():
            _, kind, i = ev[k]
            rt = int(round(rec_t[k] * 1e6)) * 1000
            if kind == 0:
                s, n = stamps_to_sec_nsec(P.stamps_s[i])
                m = b.LaserScan(
                    header=b.header(i, s[0], n[0], "laser"),
                    angle_min=float(P.angles_rad[0]),
                    angle_max=float(P.angles_rad[-1]),
                    angle_increment=float(P.angles_rad[1] - P.angles_rad[0]),
                    time_increment=P.beam_dt_s,
                    scan_time=0.02,
                    range_min=0.5,
                    range_max=40.0,
                    ranges=P.ranges_m[i],
                    intensities=P.intensities[i],
                )
                w.write(cs, rt, b.serialize(m, "sensor_msgs/msg/LaserScan"))
            else:
                s, n = stamps_to_sec_nsec(J.stamps_s[i])
                m = b.JointState(
                    header=b.header(i, s[0], n[0], ""),
                    name=list(J.names),
                    position=J.q_rad[i],
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                )
                w.write(cj, rt, b.serialize(m, "sensor_msgs/msg/JointState"))


def test_duplicates_and_backwards_stamps_are_dropped_with_warnings(tmp_path):
    P0 = profiles(30, B=50, seed=4)
    order = list(range(30))
    order.insert(10, 9)  # message 10 duplicates message 9 (same stamp, same content)
    st = P0.stamps_s[order].copy()
    st[20] = st[19] - 0.5  # message 20's header stamp goes backwards
    st[25] = st[25] + 3.0  # message 25's jumps forward
    P = Profiles(st, P0.ranges_m[order], P0.intensities[order], P0.angles_rad, P0.beam_dt_s)
    J0 = joints(40)
    jo = list(range(40))
    jo.insert(5, 4)
    J = JointStream(J0.stamps_s[jo], J0.q_rad[jo], J0.names)
    _recorded_bag(tmp_path / "d.bag", P, J)
    rec = read_recording(tmp_path / "d.bag", robot="kr16", T_flange_sensor=I4)
    assert len(rec.profiles) == 28 and len(rec.joints) == 40
    ids = rec.profiles.profile_id.tolist()
    assert ids == [i for i in range(31) if i not in (10, 20, 25)]
    assert np.array_equal(rec.profiles.ranges_m, P.ranges_m[ids], equal_nan=True)
    w = " | ".join(rec.meta["warnings"])
    assert "'/scan': dropped 1 duplicated message(s)" in w
    assert "'/scan': dropped 2 message(s) whose stamps go backwards or repeat (first at message 20)" in w
    assert "'/rsi/joint_states': dropped 1 duplicated" in w
    assert np.array_equal(rec.joints.q_rad, J0.q_rad)


def test_same_stamp_different_content_dropped_as_out_of_order(tmp_path):
    P0 = profiles(10, B=20, seed=5)
    st = P0.stamps_s.copy()
    st[4] = st[3]
    P = Profiles(st, P0.ranges_m, P0.intensities, P0.angles_rad, P0.beam_dt_s)
    write_ros1_bag(tmp_path / "s.bag", P, joints(20), None)
    rec = read_recording(tmp_path / "s.bag", robot="kr16", T_flange_sensor=I4)
    assert len(rec.profiles) == 9 and any("go backwards or repeat" in w for w in rec.meta["warnings"])


def test_invalid_ranges_become_nan(tmp_path):
    P0 = profiles(5, B=10, seed=6, nan_frac=0)
    r = P0.ranges_m.copy()
    r[0, 0], r[0, 1], r[1, 2], r[2, 3], r[3, 4], r[4, 5] = np.inf, -np.inf, -1.0, 0.0, 55.0, 0.2
    P = Profiles(P0.stamps_s, r, P0.intensities, P0.angles_rad, P0.beam_dt_s)
    write_ros1_bag(tmp_path / "r.bag", P, joints(10), None)
    rec = read_recording(tmp_path / "r.bag", robot="kr16", T_flange_sensor=I4)
    bad = np.zeros_like(r, bool)
    bad[0, 0] = bad[0, 1] = bad[1, 2] = bad[2, 3] = bad[3, 4] = bad[4, 5] = True
    assert np.array_equal(np.isnan(rec.profiles.ranges_m), bad)
    assert np.all(rec.profiles.intensities[bad] == 0)
    w = next(w for w in rec.meta["warnings"] if "set to NaN" in w)
    assert "2 infinite" in w and "3 below range_min 0.5 m" in w and "1 beyond range_max 40 m" in w


def test_extra_joints_in_message_are_ignored(tmp_path):
    J0 = joints(20)
    names = ("gripper_finger",) + J0.names[::-1]
    q = np.column_stack([np.zeros(20), J0.q_rad[:, ::-1]])
    write_ros1_bag(tmp_path / "g.bag", profiles(10, B=20), JointStream(J0.stamps_s, q, names), None)
    rec = read_recording(tmp_path / "g.bag", robot="kr16", T_flange_sensor=I4)
    assert np.array_equal(rec.joints.q_rad, J0.q_rad)


# ---------------------------------------------------------------------------------------------
# tf and TransformStamped


def _ros1_store_with_tf():
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def _tf_bag(path, P, T, stamps, kind):
    ts = _ros1_store_with_tf()
    Ty = ts.types
    Time, Header = Ty["builtin_interfaces/msg/Time"], Ty["std_msgs/msg/Header"]
    TrS, Tr = Ty["geometry_msgs/msg/TransformStamped"], Ty["geometry_msgs/msg/Transform"]
    V3, Q = Ty["geometry_msgs/msg/Vector3"], Ty["geometry_msgs/msg/Quaternion"]
    q = se3.quat_xyzw_from_R(T[:, :3, :3])
    from slam.io.bag import stamps_to_sec_nsec

    sec, nsec = stamps_to_sec_nsec(stamps)
    with Writer1(path) as w:
        cs = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        if kind == "tf":
            ca = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        else:
            ca = w.add_connection("/flange", "geometry_msgs/msg/TransformStamped", typestore=ts)
        LS = Ty["sensor_msgs/msg/LaserScan"]
        ps, pn = stamps_to_sec_nsec(P.stamps_s)
        for i in range(len(P)):
            m = LS(
                header=Header(seq=i, stamp=Time(sec=int(ps[i]), nanosec=int(pn[i])), frame_id="laser"),
                angle_min=-1.0,
                angle_max=1.0,
                angle_increment=2.0 / (P.n_beams - 1),
                time_increment=1e-5,
                scan_time=0.02,
                range_min=0.5,
                range_max=40.0,
                ranges=P.ranges_m[i],
                intensities=P.intensities[i],
            )
            w.write(cs, int(ps[i]) * 10**9 + int(pn[i]), ts.serialize_ros1(m, "sensor_msgs/msg/LaserScan"))
        for i in range(len(stamps)):

            def tr(parent, child, k=i):
                return TrS(
                    header=Header(seq=k, stamp=Time(sec=int(sec[k]), nanosec=int(nsec[k])), frame_id=parent),
                    child_frame_id=child,
                    transform=Tr(
                        translation=V3(x=T[k, 0, 3], y=T[k, 1, 3], z=T[k, 2, 3]),
                        rotation=Q(x=q[k, 0], y=q[k, 1], z=q[k, 2], w=q[k, 3]),
                    ),
                )

            ns = int(sec[i]) * 10**9 + int(nsec[i])
            if kind == "tf":
                msg = Ty["tf2_msgs/msg/TFMessage"](transforms=[tr("world", "base_link"), tr("/base_link", "flange")])
                w.write(ca, ns, ts.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
            else:
                w.write(ca, ns, ts.serialize_ros1(tr("base_link", "flange"), "geometry_msgs/msg/TransformStamped"))


@pytest.mark.parametrize("kind", ["tf", "transform"])
def test_tf_and_transform_stamped(tmp_path, kind):
    P = profiles(8, B=30)
    PS = poses(25)
    _tf_bag(tmp_path / "tf.bag", P, PS.T_base_flange, PS.stamps_s, kind)
    kw = {"tf_frames": ("base_link", "flange")} if kind == "tf" else {"pose_topic": "/flange"}
    rec = read_recording(tmp_path / "tf.bag", robot="kr16", T_flange_sensor=I4, **kw)
    assert np.array_equal(rec.poses.stamps_s, PS.stamps_s)
    assert np.abs(rec.poses.T_base_flange - PS.T_base_flange).max() < 1e-12
    if kind == "tf":
        with pytest.raises(
            InputError,
            match=r"no transform from 'base_link' to 'tool0' \(frame pairs seen: base_link->flange, world->base_link\)",
        ):
            read_recording(tmp_path / "tf.bag", tf_frames=("base_link", "tool0"), robot="kr16", T_flange_sensor=I4)
        with pytest.raises(InputError, match=r"'/tf' is tf2_msgs/msg/TFMessage; give the \(parent, child\) frames"):
            read_recording(tmp_path / "tf.bag", pose_topic="/tf", robot="kr16", T_flange_sensor=I4)


# ---------------------------------------------------------------------------------------------
# bad input (issue 7): one InputError each, message checked


def test_not_a_bag(tmp_path):
    (tmp_path / "x.bag").write_text("hello, I am a text file\n")
    with pytest.raises(InputError, match=r"x\.bag: not a bag \(expected a ROS1 \.bag"):
        read_recording(tmp_path / "x.bag")
    (tmp_path / "e.bag").write_bytes(b"")
    with pytest.raises(InputError, match=r"e\.bag: empty file, not a bag"):
        read_recording(tmp_path / "e.bag")
    (tmp_path / "v.bag").write_bytes(b"#ROSBAG V1.2\n" + b"\x00" * 100)
    with pytest.raises(InputError, match=r"v\.bag: cannot open the bag: Bag version 102 is not supported"):
        read_recording(tmp_path / "v.bag")
    with pytest.raises(InputError, match=r"no such file or folder"):
        read_recording(tmp_path / "missing.bag")
    with pytest.raises(InputError, match=r"neither a dataset .* nor a ROS2 bag"):
        read_recording(tmp_path)


def test_wrong_suffix(tmp_path, bag1):
    (tmp_path / "rec.dat").write_bytes(bag1.read_bytes())
    with pytest.raises(
        InputError, match=r"rec\.dat: the content is a ros1 bag but the name ends in '\.dat'; rename it to \*\.bag"
    ):
        read_recording(tmp_path / "rec.dat")


@pytest.mark.parametrize("keep", [0.5, 0.999])
def test_truncated_bag(tmp_path, bag1, keep):
    data = bag1.read_bytes()
    (tmp_path / "t.bag").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match=r"t\.bag: cannot open the bag: truncated or not closed properly"):
        read_recording(tmp_path / "t.bag", robot="kr16", T_flange_sensor=I4)


def test_unclosed_bag(tmp_path, bag1):
    data = bytearray(bag1.read_bytes())
    # a recorder killed before closing leaves index_pos = 0 in the bag header
    i = data.index(b"index_pos=") + len(b"index_pos=")
    data[i : i + 8] = b"\x00" * 8
    (tmp_path / "u.bag").write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"truncated or not closed properly \(Bag is not indexed"):
        read_recording(tmp_path / "u.bag", robot="kr16", T_flange_sensor=I4)


def test_empty_bag(tmp_path):
    write_ros1_bag(tmp_path / "empty.bag", None, None, None)
    with pytest.raises(InputError, match=r"empty\.bag: the bag holds no messages \(topics: none\)"):
        read_recording(tmp_path / "empty.bag")
    P = profiles(3, B=5)
    write_ros1_bag(tmp_path / "nojs.bag", P, JointStream(np.zeros(0), np.zeros((0, 6)), KR16), None)
    with pytest.raises(InputError, match=r"topic '/rsi/joint_states' has no messages"):
        read_recording(tmp_path / "nojs.bag", robot="kr16", T_flange_sensor=I4)


def test_missing_topic_lists_existing(bag1):
    with pytest.raises(
        InputError,
        match=(
            r"no topic '/laser' \(laser\); the bag has: /rsi/joint_states \(sensor_msgs/msg/JointState\), "
            r"/rsi/tool_pose \(geometry_msgs/msg/PoseStamped\), /scan \(sensor_msgs/msg/LaserScan\)"
        ),
    ):
        read_recording(bag1, scan_topic="/laser", robot="kr16", T_flange_sensor=I4)
    with pytest.raises(
        InputError,
        match=r"no topic '/joint_states' \(arm\); .*for poses use the pose topic option \(e.g. /rsi/tool_pose\)",
    ):
        read_recording(bag1, joint_topic="/joint_states", robot="kr16", T_flange_sensor=I4)


def test_wrong_message_type(bag1):
    with pytest.raises(
        InputError,
        match=r"topic '/rsi/joint_states' has type sensor_msgs/msg/JointState, expected sensor_msgs/msg/LaserScan",
    ):
        read_recording(bag1, scan_topic="/rsi/joint_states", robot="kr16", T_flange_sensor=I4)
    with pytest.raises(
        InputError,
        match=r"topic '/rsi/tool_pose' has type geometry_msgs/msg/PoseStamped, expected sensor_msgs/msg/JointState",
    ):
        read_recording(bag1, joint_topic="/rsi/tool_pose", robot="kr16", T_flange_sensor=I4)
    with pytest.raises(
        InputError, match=r"topic '/scan' has type sensor_msgs/msg/LaserScan, expected geometry_msgs/msg/PoseStamped or"
    ):
        read_recording(bag1, pose_topic="/scan", scan_topic="/scan", robot="kr16", T_flange_sensor=I4)


def test_joint_names_do_not_match(tmp_path):
    J0 = joints(10)
    J = JointStream(J0.stamps_s, J0.q_rad, ("j1", "j2", "j3", "j4", "j5", "j6"))
    write_ros1_bag(tmp_path / "n.bag", profiles(5, B=10), J, None)
    with pytest.raises(
        InputError,
        match=(
            r"'/rsi/joint_states': JointState names \['j1', 'j2', 'j3', 'j4', 'j5', 'j6'\] do not match the joints "
            r"of arm 'kr16' \['joint_a1', 'joint_a2', 'joint_a3', 'joint_a4', 'joint_a5', 'joint_a6'\]"
        ),
    ):
        read_recording(tmp_path / "n.bag", robot="kr16", T_flange_sensor=I4)
    # partly matching names: the message index is named
    J2 = JointStream(J0.stamps_s, J0.q_rad, ("joint_a1", "joint_a2", "joint_a3", "joint_a4", "joint_a5", "wrist"))
    write_ros1_bag(tmp_path / "p.bag", profiles(5, B=10), J2, None)
    with pytest.raises(InputError, match=r"topic '/rsi/joint_states' message 0: JointState names .* do not match"):
        read_recording(tmp_path / "p.bag", robot="kr16", T_flange_sensor=I4)


def test_profiles_of_varying_length(tmp_path):
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Writer1(tmp_path / "v.bag") as w:
        c = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        cj = w.add_connection("/rsi/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        for i, n in enumerate([10, 10, 11, 10]):
            h = T["std_msgs/msg/Header"](
                seq=i, stamp=T["builtin_interfaces/msg/Time"](sec=100 + i, nanosec=0), frame_id="laser"
            )
            m = T["sensor_msgs/msg/LaserScan"](
                header=h,
                angle_min=-1,
                angle_max=1,
                angle_increment=0.2,
                time_increment=1e-5,
                scan_time=0.02,
                range_min=0.5,
                range_max=40,
                ranges=np.ones(n, np.float32),
                intensities=np.ones(n, np.float32),
            )
            w.write(c, (100 + i) * 10**9, ts.serialize_ros1(m, "sensor_msgs/msg/LaserScan"))
            js = T["sensor_msgs/msg/JointState"](
                header=h, name=list(KR16), position=np.zeros(6), velocity=np.zeros(0), effort=np.zeros(0)
            )
            w.write(cj, (100 + i) * 10**9 + 1, ts.serialize_ros1(js, "sensor_msgs/msg/JointState"))
    with pytest.raises(
        InputError,
        match=r"v\.bag: topic '/scan' message 2: 11 ranges but the earlier profiles have 10 \(profiles of varying length\)",
    ):
        read_recording(tmp_path / "v.bag", robot="kr16", T_flange_sensor=I4)


def test_stamps_unusable(tmp_path):
    P0 = profiles(10, B=5)
    P = Profiles(np.full(10, EPOCH), P0.ranges_m, P0.intensities, P0.angles_rad, P0.beam_dt_s)
    write_ros1_bag(tmp_path / "z.bag", P, joints(10), None)
    with pytest.raises(
        InputError, match=r"'/scan': header stamps are not increasing \(9 of 10 messages out of order\)"
    ):
        read_recording(tmp_path / "z.bag", robot="kr16", T_flange_sensor=I4)


def test_bad_dataset_and_options(tmp_path, streams):
    d = tmp_path / "ds"
    d.mkdir()
    write_ros1_bag(d / "recording.bag", *streams)
    (d / "dataset.json").write_text('{"robot": "kr16", "T_flange_sensor": [[1, 0], [0, 1]]}')
    with pytest.raises(InputError, match=r"dataset\.json: T_flange_sensor has shape \(2, 2\), need \(4, 4\)"):
        read_recording(d)
    (d / "dataset.json").write_text("{broken")
    with pytest.raises(InputError, match=r"dataset\.json: not valid JSON"):
        read_recording(d)
    with pytest.raises(InputError, match=r"tf_frames must be \(parent, child\)"):
        read_recording(d / "recording.bag", tf_frames=("base",))
    with pytest.raises(InputError, match=r"no arm stream selected"):
        read_recording(d / "recording.bag", joint_topic=None, T_flange_sensor=I4)


# ---------------------------------------------------------------------------------------------
# whole topics decoded at once (slam.io.bag.batch) give what the per-message path gives


def _two_publisher_bag(path, P, J, *, frames=None, intensities=True):
    """LaserScan + JointState; every 7th joint message is another publisher's (a gripper); with
    ``frames`` each scan takes frames[k % len(frames)] as its frame id."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Writer1(path) as w:
        c = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        cj = w.add_connection("/rsi/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        ev = sorted([(t, 0, k) for k, t in enumerate(P.stamps_s)] + [(t, 1, k) for k, t in enumerate(J.stamps_s)])
        for t, kind, k in ev:
            s, n = stamps_to_sec_nsec(np.array([t]))
            frame = "laser" if frames is None or kind else frames[k % len(frames)]
            h = T["std_msgs/msg/Header"](
                seq=k, stamp=T["builtin_interfaces/msg/Time"](sec=int(s[0]), nanosec=int(n[0])), frame_id=frame
            )
            rt = int(round(t * 1e6)) * 1000
            if kind == 0:
                m = T["sensor_msgs/msg/LaserScan"](
                    header=h,
                    angle_min=float(P.angles_rad[0]),
                    angle_max=float(P.angles_rad[-1]),
                    angle_increment=float(P.angles_rad[1] - P.angles_rad[0]),
                    time_increment=P.beam_dt_s,
                    scan_time=0.02,
                    range_min=0.5,
                    range_max=40.0,
                    ranges=P.ranges_m[k],
                    intensities=P.intensities[k] if intensities else np.zeros(0, np.float32),
                )
                w.write(c, rt, ts.serialize_ros1(m, "sensor_msgs/msg/LaserScan"))
            else:
                gripper = k % 7 == 3
                m = T["sensor_msgs/msg/JointState"](
                    header=h,
                    name=["finger"] if gripper else list(J.names),
                    position=np.zeros(1) if gripper else J.q_rad[k],
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                )
                w.write(cj, rt, ts.serialize_ros1(m, "sensor_msgs/msg/JointState"))


@pytest.mark.parametrize(
    "case", ["written", "recorded_with_repairs", "no_intensities", "two_publishers", "varying_frame_id"]
)
def test_topic_decoding_equals_the_per_message_path(tmp_path, monkeypatch, streams, case):
    import slam.io.bag.read as rd

    P, J, T = streams
    path = tmp_path / "t.bag"
    if case == "written":
        write_ros1_bag(path, P, J, T)
    elif case == "recorded_with_repairs":
        order = list(range(len(P)))
        order.insert(10, 9)  # a duplicated message
        st = P.stamps_s[order].copy()
        st[20] = st[19] - 0.5  # a stamp going backwards
        _recorded_bag(path, Profiles(st, P.ranges_m[order], P.intensities[order], P.angles_rad, P.beam_dt_s), J)
    elif case == "no_intensities":
        _two_publisher_bag(path, P, J, intensities=False)
    elif case == "two_publishers":
        _two_publisher_bag(path, P, J)
    else:
        _two_publisher_bag(path, P, J, frames=("laser", "laser2"))
    decoded = []

    def spy(fn):
        def wrapped(raws):
            out = fn(raws)
            decoded.append(out is not None)
            return out

        return wrapped

    monkeypatch.setattr(rd, "decode_scans", spy(rd.decode_scans))
    monkeypatch.setattr(rd, "decode_joints", spy(rd.decode_joints))
    fast = read_recording(path, robot="kr16", T_flange_sensor=I4)
    # the topics that share one layout were decoded at once, the others message by message
    # (the joint topics of _two_publisher_bag hold a gripper's messages too: another layout)
    assert (
        decoded
        == {
            "written": [True, True],
            "recorded_with_repairs": [True, True],
            "no_intensities": [True, False],
            "two_publishers": [True, False],
            "varying_frame_id": [False, False],
        }[case]
    )
    monkeypatch.setattr(rd, "_batchable", lambda *a: False)
    slow = read_recording(path, robot="kr16", T_flange_sensor=I4)
    _same_recording(fast, slow)
    assert fast.meta == slow.meta
    if case == "no_intensities":
        assert not fast.profiles.intensities.any()
    if case == "two_publishers":
        assert len(fast.joints) == len(J) - len(range(3, len(J), 7))
        assert any("skipped" in w for w in fast.meta["warnings"])


def test_topic_decoding_of_raw_messages():
    from slam.io.bag.batch import decode_joints, decode_scans
    from slam.io.bag.messages import MessageBuilder

    b = MessageBuilder(1)
    r = np.array([[1.5, np.nan, 3.25], [2.0, 0.75, 39.5]], np.float32)
    raws = [
        b.serialize(
            b.LaserScan(
                header=b.header(k, 100 + k, 5 * k, "scanner"),
                angle_min=-0.5,
                angle_max=0.5,
                angle_increment=0.5,
                time_increment=1e-4,
                scan_time=0.02,
                range_min=0.1,
                range_max=30.0,
                ranges=r[k],
                intensities=np.array([7, 8, 9], np.float32) * k,
            ),
            "sensor_msgs/msg/LaserScan",
        )
        for k in range(2)
    ]
    s = decode_scans(raws)
    assert s.frame_id == "scanner" and s.sec.tolist() == [100, 101] and s.nsec.tolist() == [0, 5]
    assert np.array_equal(s.ranges, r, equal_nan=True) and s.intensities[1].tolist() == [7, 8, 9]
    assert np.array_equal(s.params, np.float32([[-0.5, 0.5, 1e-4, 0.1, 30.0]] * 2).astype(float))
    assert decode_scans(raws[:1] + [raws[1][:-4]]) is None  # a shorter message: another layout
    q = np.arange(12.0).reshape(2, 6)
    jr = [
        b.serialize(
            b.JointState(
                header=b.header(k, 7, k, ""), name=list(KR16), position=q[k], velocity=np.zeros(0), effort=np.ones(2)
            ),
            "sensor_msgs/msg/JointState",
        )
        for k in range(2)
    ]
    j = decode_joints(jr)
    assert j.names == KR16 and np.array_equal(j.position, q) and j.nsec.tolist() == [0, 1]
    other = b.serialize(
        b.JointState(
            header=b.header(2, 7, 2, ""), name=list(KR16[::-1]), position=q[0], velocity=np.zeros(0), effort=np.ones(2)
        ),
        "sensor_msgs/msg/JointState",
    )
    assert decode_joints(jr + [other]) is None  # same size, other names


def test_ros1_payloads_are_the_typestore_serialisation(streams):
    """The ROS1 bytes built for all messages at once equal rosbags' serialize_ros1 of each message
    (NaN ranges, a non-ASCII joint name, an empty frame id)."""
    from dataclasses import replace

    from slam.io.bag.messages import SCAN_TIME_S, MessageBuilder, ros1_payloads

    prof, js, ps = streams
    r = prof.ranges_m.copy()
    r[::3, ::7] = np.nan
    prof = replace(prof, ranges_m=r)
    js = JointStream(js.stamps_s, js.q_rad, ("é_1",) + tuple(js.names[1:]))
    got = ros1_payloads(prof, js, ps, "", "base_link")
    b = MessageBuilder(1)
    for i in (0, 1, len(prof.stamps_s) - 1):
        sec, nsec = stamps_to_sec_nsec(prof.stamps_s[i])
        msg = b.LaserScan(
            header=b.header(i, sec[0], nsec[0], ""),
            angle_min=float(prof.angles_rad[0]),
            angle_max=float(prof.angles_rad[-1]),
            angle_increment=float((prof.angles_rad[-1] - prof.angles_rad[0]) / (len(prof.angles_rad) - 1)),
            time_increment=prof.beam_dt_s,
            scan_time=SCAN_TIME_S,
            range_min=prof.range_min_m,
            range_max=prof.range_max_m,
            ranges=prof.ranges_m[i].astype(np.float32),
            intensities=prof.intensities[i].astype(np.float32),
        )
        assert got[0][i].tobytes() == b.serialize(msg, "sensor_msgs/msg/LaserScan")
    empty = np.zeros(0)
    for i in (0, len(js.stamps_s) // 2, len(js.stamps_s) - 1):
        sec, nsec = stamps_to_sec_nsec(js.stamps_s[i])
        msg = b.JointState(
            header=b.header(i, sec[0], nsec[0], ""),
            name=list(js.names),
            position=js.q_rad[i],
            velocity=empty,
            effort=empty,
        )
        assert got[1][i].tobytes() == b.serialize(msg, "sensor_msgs/msg/JointState")
    q = se3.quat_xyzw_from_R(ps.T_base_flange[:, :3, :3])
    for i in (0, len(ps.stamps_s) - 1):
        sec, nsec = stamps_to_sec_nsec(ps.stamps_s[i])
        p = ps.T_base_flange[i, :3, 3]
        msg = b.PoseStamped(
            header=b.header(i, sec[0], nsec[0], "base_link"),
            pose=b.Pose(
                position=b.Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=b.Quaternion(x=float(q[i, 0]), y=float(q[i, 1]), z=float(q[i, 2]), w=float(q[i, 3])),
            ),
        )
        assert got[2][i].tobytes() == b.serialize(msg, "geometry_msgs/msg/PoseStamped")
