"""Bad bags through `ctbench cloud` (issue 7): one clear line naming the file / topic / message
and nothing written, or, for what can be repaired, a warning with a count and a cloud.

The bags are built from one small simulated recording (X program at 5 % speed: 454 profiles of
541 beams), rewritten the way `rosbag record` writes (record time = arrival, header stamps as
given) so that stamps can repeat or go backwards."""

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from slam.io.bag import read_recording, write_ros1_bag
from slam.io.ply import read_cloud
from slam.types import JointStream, Profiles

from _hardening_common import ROOT, assert_nothing_written, cli, dataset_with_bag, one_line_error, raw_bag

SCAN_TYPES = (
    "/rsi/joint_states (sensor_msgs/msg/JointState), /rsi/tool_pose (geometry_msgs/msg/PoseStamped), "
    "/scan (sensor_msgs/msg/LaserScan)"
)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    ds = tmp_path_factory.mktemp("hb") / "ds"
    res = cli("simulate", "--program", "x", "--time-scale", "0.05", "--seed", "7", "--out", ds)
    assert res.rc == 0, res.err
    rec = read_recording(ds)
    assert len(rec.profiles) == 454 and rec.profiles.n_beams == 541
    return ds, rec


def _cloud(inp, out, *extra):
    return cli("cloud", inp, "--out", out, *extra)


def _bad_dataset(sim, tmp_path, writer):
    ds, _ = sim
    return dataset_with_bag(tmp_path / "bad", ds / "dataset.json", writer)


# ---------------------------------------------------------------------------------------------
# refused


def test_a_truncated_bag_is_named_with_the_likely_repair(sim, tmp_path):
    data = (sim[0] / "recording.bag").read_bytes()
    bad = _bad_dataset(sim, tmp_path, lambda p: p.write_bytes(data[: int(0.6 * len(data))]))
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        f"{bad}/recording.bag: cannot open the bag: truncated or not closed properly",
        "rosbag reindex",
    )
    assert_nothing_written(out)


def test_a_file_that_is_not_a_bag(sim, tmp_path):
    p = tmp_path / "notes.bag"
    p.write_text("ply\nformat ascii 1.0\nend_header\n")
    out = tmp_path / "c"
    one_line_error(_cloud(p, out), f"{p}: not a bag (expected a ROS1 .bag, a ROS2 .db3 or .mcap file")
    assert_nothing_written(out)


def test_not_a_bag_as_a_subprocess_is_one_line_and_debug_shows_the_traceback(tmp_path):
    p = tmp_path / "notes.bag"
    p.write_bytes(b"\x00\x01garbage" * 10)
    r = subprocess.run(
        [sys.executable, "-m", "eval", "cloud", str(p), "--out", str(tmp_path / "c")],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert (
        r.stderr.strip().splitlines()[-1] == f"ctbench: error: {p}: not a bag (expected a ROS1 .bag, a ROS2 "
        ".db3 or .mcap file, a ROS2 bag folder or a dataset folder)"
    )
    r = subprocess.run(
        [sys.executable, "-m", "eval", "--debug", "cloud", str(p), "--out", str(tmp_path / "c")],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode != 0
    assert "Traceback (most recent call last)" in r.stderr and "slam.errors.InputError" in r.stderr
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("kind", ["zero bytes", "no messages"])
def test_an_empty_bag(sim, tmp_path, kind):
    if kind == "zero bytes":
        bad = _bad_dataset(sim, tmp_path, lambda p: p.write_bytes(b""))
        msg = f"{bad}/recording.bag: empty file, not a bag"
    else:
        bad = _bad_dataset(sim, tmp_path, lambda p: write_ros1_bag(p, None, None, None))
        msg = f"{bad}/recording.bag: the bag holds no messages (topics: none)"
    out = tmp_path / "c"
    one_line_error(_cloud(bad, out), msg)
    assert_nothing_written(out)


def test_a_bag_without_the_laser_topic_lists_the_topics_it_has(sim, tmp_path):
    rec = sim[1]
    bad = _bad_dataset(sim, tmp_path, lambda p: write_ros1_bag(p, rec.profiles, rec.joints, None, scan_topic="/lms"))
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        "recording.bag: no topic '/scan' (laser); the bag has: "
        "/lms (sensor_msgs/msg/LaserScan), /rsi/joint_states (sensor_msgs/msg/JointState)",
    )
    assert_nothing_written(out)


def test_a_bag_without_the_arm_topic_lists_the_topics_and_suggests_the_pose_topic(sim, tmp_path):
    ds, rec = sim
    out = tmp_path / "c"
    one_line_error(
        _cloud(ds, out, "--joint-topic", "/joint_states"),
        f"{ds}/recording.bag: no topic '/joint_states' (arm); the bag has: {SCAN_TYPES}; "
        "for poses use the pose topic option (e.g. /rsi/tool_pose)",
    )
    assert_nothing_written(out)


def test_wrong_message_types(sim, tmp_path):
    ds, rec = sim
    # a PoseStamped stream recorded under the joint topic's name
    from slam.types import PoseStream

    poses = PoseStream(rec.joints.stamps_s, np.broadcast_to(np.eye(4), (len(rec.joints), 4, 4)).copy())
    bad = _bad_dataset(
        sim, tmp_path, lambda p: write_ros1_bag(p, rec.profiles, None, poses, pose_topic="/rsi/joint_states")
    )
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        "topic '/rsi/joint_states' has type geometry_msgs/msg/PoseStamped, expected sensor_msgs/msg/JointState",
    )
    # and the laser topic pointed at a pose stream
    one_line_error(
        _cloud(ds, out, "--scan-topic", "/rsi/tool_pose"),
        "topic '/rsi/tool_pose' has type geometry_msgs/msg/PoseStamped, expected sensor_msgs/msg/LaserScan",
    )
    assert_nothing_written(out)


def test_joint_names_that_do_not_match_the_arm(sim, tmp_path):
    rec = sim[1]
    J = JointStream(rec.joints.stamps_s, rec.joints.q_rad, tuple(f"axis_{i}" for i in range(1, 7)))
    bad = _bad_dataset(sim, tmp_path, lambda p: write_ros1_bag(p, rec.profiles, J, None))
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        "topic '/rsi/joint_states': JointState names ['axis_1', 'axis_2', 'axis_3', "
        "'axis_4', 'axis_5', 'axis_6'] do not match the joints of arm 'kr16' ['joint_a1', 'joint_a2', "
        "'joint_a3', 'joint_a4', 'joint_a5', 'joint_a6']",
    )
    assert_nothing_written(out)


def test_a_joint_position_that_is_not_a_number_is_named_with_its_message(sim, tmp_path):
    rec = sim[1]
    q = rec.joints.q_rad.copy()
    q[50, 3] = np.nan
    J = JointStream(rec.joints.stamps_s, q, rec.joints.names)
    bad = _bad_dataset(sim, tmp_path, lambda p: write_ros1_bag(p, rec.profiles, J, None))
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out), "recording.bag: topic '/rsi/joint_states' message 50: NaN or infinite joint position"
    )
    assert_nothing_written(out)


def test_profiles_of_varying_length(sim, tmp_path):
    P = sim[1].profiles
    rows = [P.ranges_m[i] for i in range(len(P))]
    rows[37] = rows[37][:540]
    scans = SimpleNamespace(
        stamps_s=P.stamps_s,
        ranges_m=rows,
        intensities=P.intensities,
        angles_rad=P.angles_rad,
        beam_dt_s=P.beam_dt_s,
        range_min_m=0.5,
        range_max_m=40.0,
    )
    bad = _bad_dataset(sim, tmp_path, lambda p: raw_bag(p, scans=scans, joints=sim[1].joints))
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        "recording.bag: topic '/scan' message 37: 540 ranges but the earlier profiles "
        "have 541 (profiles of varying length)",
    )
    assert_nothing_written(out)


def test_stamps_going_backwards_everywhere_are_refused(sim, tmp_path):
    rec = sim[1]
    bad = _bad_dataset(
        sim,
        tmp_path,
        lambda p: raw_bag(p, scans=rec.profiles, joints=rec.joints, scan_stamps_s=rec.profiles.stamps_s[::-1]),
    )
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        "topic '/scan': header stamps are not increasing (453 of 454 messages out of order); the stamps look unusable",
    )
    assert_nothing_written(out)


def test_a_damaged_message_is_named_with_its_topic_and_index(sim, tmp_path):
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)

    def damaged(path):  # the recorded bag, with the bytes of /scan message 100 cut in half
        with Reader(sim[0] / "recording.bag") as r, Writer(path) as w:
            conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in r.connections}
            k = 0
            for c, t, raw in r.messages():
                if c.topic == "/scan":
                    raw = raw[: len(raw) // 2] if k == 100 else raw
                    k += 1
                w.write(conns[c.id], t, raw)

    bad = _bad_dataset(sim, tmp_path, damaged)
    out = tmp_path / "c"
    one_line_error(
        _cloud(bad, out),
        f"{bad}/recording.bag: topic '/scan' message 100: cannot decode "
        "sensor_msgs/msg/LaserScan: Invalid sequence length 541",
    )
    assert_nothing_written(out)


# ---------------------------------------------------------------------------------------------
# repaired with a warning and a count: one dirty bag, one cloud


DUP_SCANS = (150, 151, 300)  # these scan messages are recorded twice
DUP_JOINTS = (400, 401)  # and these joint messages
BACK, JUMP = 250, 270  # scan 250's stamp goes 0.5 s back, scan 270's jumps 0.3 s ahead
BAD_BEAMS = {
    (220, 10): np.inf,
    (220, 11): -np.inf,
    (220, 12): -1.0,
    (220, 13): 0.0,
    (220, 14): 45.0,
    **{(230, b): 41.0 for b in range(100, 105)},
}
NAN_BEAMS = ((240, 50), (240, 51), (240, 52))  # no return: silently no point, not a repair


@pytest.fixture(scope="module")
def dirty(sim, tmp_path_factory):
    ds, rec = sim
    P, J = rec.profiles, rec.joints
    r = P.ranges_m.copy()
    for (n, b), v in BAD_BEAMS.items():
        r[n, b] = v
    for n, b in NAN_BEAMS:
        assert np.isfinite(r[n, b])
        r[n, b] = np.nan
    st = P.stamps_s.copy()
    st[BACK] -= 0.5
    st[JUMP] += 0.3
    order = sorted(list(range(len(P))) + list(DUP_SCANS))
    scans = Profiles(st[order], r[order], P.intensities[order], P.angles_rad, P.beam_dt_s)
    jorder = sorted(list(range(len(J))) + list(DUP_JOINTS))
    joints = JointStream(J.stamps_s[jorder], J.q_rad[jorder], J.names)
    d = tmp_path_factory.mktemp("dirty")
    bad = dataset_with_bag(d / "bad", ds / "dataset.json", lambda p: raw_bag(p, scans=scans, joints=joints))
    out = d / "cloud"
    res = _cloud(bad, out)
    # message index in the dirty bag of original profile n (duplicates come right after their original)
    msg_index = {n: n + sum(k < n for k in DUP_SCANS) for n in range(len(P))}
    return res, out, bad, msg_index


def _warnings(dirty):
    res, out, _, _ = dirty
    assert res.rc == 0, res.err
    return json.loads((out / "sync.json").read_text())["warnings"], res.out


def test_duplicated_messages_are_dropped_with_a_count_and_the_cloud_is_written(dirty):
    warnings, stdout = _warnings(dirty)
    bag = f"{dirty[2]}/recording.bag"
    for w in (
        f"{bag}: topic '/scan': dropped 3 duplicated message(s) (same stamp and content as an earlier one)",
        f"{bag}: topic '/rsi/joint_states': dropped 2 duplicated message(s)",
    ):
        assert any(x.startswith(w) for x in warnings), warnings
        assert f"warning: {w}" in stdout
    out = dirty[1]
    assert {p.name for p in out.iterdir()} >= {"trajectory.tum", "cloud.ply", "survey.json", "sync.json"}


def test_stamps_going_backwards_drop_the_fewest_messages_with_a_count(dirty):
    warnings, stdout = _warnings(dirty)
    _, out, bag, msg_index = dirty
    w = (
        f"{bag}/recording.bag: topic '/scan': dropped 2 message(s) whose stamps go backwards or repeat "
        f"(first at message {msg_index[BACK]})"
    )
    assert w in warnings and f"warning: {w}" in stdout
    ids = set(np.unique(read_cloud(out / "cloud.ply").profile).tolist())
    assert msg_index[BACK] not in ids and msg_index[JUMP] not in ids
    assert msg_index[BACK] - 1 in ids and msg_index[JUMP] + 1 in ids  # their neighbours are kept


def test_invalid_ranges_become_no_return_with_counts(dirty):
    warnings, stdout = _warnings(dirty)
    _, out, bag, msg_index = dirty
    w = (
        f"{bag}/recording.bag: topic '/scan': 2 infinite, 2 below range_min 0.5 m (incl. zero/negative), "
        "6 beyond range_max 40 m ranges set to NaN (no return)"
    )
    assert w in warnings and f"warning: {w}" in stdout
    c = read_cloud(out / "cloud.ply")
    have = set(zip(c.profile.tolist(), c.beam.tolist()))
    bad = {(msg_index[n], b) for n, b in BAD_BEAMS}
    assert bad.isdisjoint(have)
    assert (msg_index[220], 20) in have or (msg_index[220], 200) in have  # the rest of the profile is there
    # NaN (no return) beams give no point either, and are not counted as repairs
    assert not {(msg_index[n], b) for n, b in NAN_BEAMS} & have
    assert (msg_index[240], 53) in have
    assert not any("NaN" in x and "infinite" not in x for x in warnings)
