"""The simulated rig end to end, on short programs: truth, timing, bag contents, errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval.stages.simulate import build_sim_config
from sim import lms141
from sim.simulate import run_simulation, simulate, write_dataset

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def noise_free():
    """Circle at a twentieth of its duration (fast roll: per-beam timing matters), no noise."""
    return run_simulation(build_sim_config("circle", time_scale=0.05, noise="none"))


def _beam_rays(data, n_idx, b_idx):
    t = data.t_first_s[n_idx] + b_idx * lms141.BEAM_DT_S
    return data.track.rays(t, lms141.beam_directions_sensor()[b_idx])


def test_noise_free_hits_lie_on_the_mesh(noise_free):
    from scenes import load_scene

    from _sim_lms141_oracle import distance_to_mesh

    scene = load_scene("lab", seed=0)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(noise_free.truth_points_m), 400, replace=False)
    dist = distance_to_mesh(noise_free.truth_points_m[pick], scene.mesh.triangles)
    assert np.max(dist) < 1e-6


def test_truth_points_reproject_to_the_measured_ranges_at_each_beams_own_time(noise_free):
    n, b = noise_free.truth_profile, noise_free.truth_beam
    o, d = _beam_rays(noise_free, n, b)
    r = np.einsum("pi,pi->p", noise_free.truth_points_m - o, d)
    measured = noise_free.profiles.ranges_m[n, b].astype(float)
    assert np.max(np.abs(r - measured)) < 1e-5  # float32 ranges in the message
    off_ray = np.linalg.norm(noise_free.truth_points_m - o - d * r[:, None], axis=1)
    assert np.max(off_ray) < 1e-9
    # every valid measurement has its truth point and vice versa
    assert np.isfinite(noise_free.profiles.ranges_m).sum() == len(n)


def test_each_beam_is_cast_from_the_pose_at_its_own_time(noise_free):
    """The last beam of a profile sees the scene from where the sensor is 15 ms later."""
    data = noise_free
    n, b = data.truth_profile, data.truth_beam
    last = b == 540
    o_own, d_own = _beam_rays(data, n[last], b[last])
    T_first = data.track.poses(data.t_first_s[n[last]])
    d_first = np.einsum("pij,j->pi", T_first[:, :3, :3], lms141.beam_directions_sensor()[540])
    # the direction at the beam's own time is the one the truth point lies on ...
    v = data.truth_points_m[last] - o_own
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(v - d_own, axis=1)) < 1e-9
    # ... and not the first beam's pose: the wrist rolled in between (fast at time scale 0.05)
    ang = np.degrees(np.arccos(np.clip(np.einsum("pi,pi->p", d_own, d_first), -1, 1)))
    assert np.median(ang[len(ang) // 4 : 3 * len(ang) // 4]) > 0.5
    # the truth trajectory holds the pose of the first beam
    assert np.allclose(data.truth_trajectory.T_world_sensor, data.track.poses(data.t_first_s), atol=1e-12)


def test_the_truth_flags_every_beam_a_mixed_pixel_moved_beyond_the_noise_and_counts_dropouts(tmp_path):
    from slam.io.ply import read_ply, read_truth_points

    cfg = build_sim_config("circle", time_scale=0.05)
    data = run_simulation(cfg)
    n, b = data.truth_profile, data.truth_beam
    o, d = _beam_rays(data, n, b)
    r_true = np.einsum("pi,pi->p", data.truth_points_m - o, d)
    dev = np.abs(data.profiles.ranges_m[n, b].astype(float) - r_true - data.meta["truth"]["range_bias_m"])
    flagged = data.truth_mixed
    assert 0.01 < flagged.mean() < 0.2
    # noise alone (sigma <= 20 mm) never moves a range by 0.15 m: whatever did is a flagged mixed pixel
    assert np.all(flagged[dev > 0.15]) and np.count_nonzero(dev > 0.15) > 50
    assert np.median(dev[~flagged]) < 0.012 and np.max(dev[~flagged]) < 0.15
    c = data.meta["counts"]
    assert c["beams_mixed"] == int(flagged.sum())
    assert c["beams_hit"] >= c["points"] + c["beams_dropped"] and c["beams_dropped"] > 0
    write_dataset(data, tmp_path / "ds")
    cols = read_ply(tmp_path / "ds" / "truth" / "points.ply")
    assert cols["mixed"].dtype == np.uint8 and np.array_equal(cols["mixed"].astype(bool), flagged)
    xyz, prof, beam = read_truth_points(
        tmp_path / "ds" / "truth" / "points.ply"
    )  # the xyz/profile/beam reader reads it too
    assert np.array_equal(xyz, data.truth_points_m) and np.array_equal(prof, n) and np.array_equal(beam, b)
    # without noise nothing is mixed or dropped
    clean = run_simulation(build_sim_config("x", time_scale=0.05, noise="none"))
    assert not clean.truth_mixed.any() and clean.meta["counts"]["beams_dropped"] == 0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "x"
    res = simulate(build_sim_config("x", time_scale=0.1, rsi_delay_ms=36.0), out)
    return out, res


def test_the_bag_holds_the_documented_topics_types_and_counts(dataset):
    from rosbags.rosbag1 import Reader

    out, res = dataset
    meta = json.loads((out / "dataset.json").read_text())
    with Reader(out / "recording.bag") as r:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in r.connections}
        assert topics == {
            "/scan": ("sensor_msgs/msg/LaserScan", res.n_profiles),
            "/rsi/joint_states": ("sensor_msgs/msg/JointState", res.n_joint_samples),
            "/rsi/tool_pose": ("geometry_msgs/msg/PoseStamped", res.n_joint_samples),
        }
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS1_NOETIC)
        conn = [c for c in r.connections if c.topic == "/scan"]
        _, _, raw = next(r.messages(connections=conn))
        scan = ts.deserialize_ros1(raw, "sensor_msgs/msg/LaserScan")
        assert scan.header.frame_id == "laser" and len(scan.ranges) == 541
        assert scan.angle_min == pytest.approx(-2.35619, abs=1e-5)
        assert scan.angle_increment == pytest.approx(0.0087266, abs=1e-7)
        assert scan.time_increment == pytest.approx(1 / 36000, rel=1e-6)
        conn = [c for c in r.connections if c.topic == "/rsi/joint_states"]
        _, _, raw = next(r.messages(connections=conn))
        js = ts.deserialize_ros1(raw, "sensor_msgs/msg/JointState")
        assert list(js.name) == [f"joint_a{i}" for i in range(1, 7)]
    assert meta["counts"]["profiles"] == res.n_profiles
    assert (out / "truth" / "trajectory.tum").read_text().count("\n") == res.n_profiles
    assert meta["truth"]["rsi_delay_s"] == pytest.approx(0.036)


def test_rsi_delay_shifts_the_joint_stamps_by_exactly_the_delay(dataset):
    from slam.io.bag import read_recording

    out, _ = dataset
    cfg0 = build_sim_config("x", time_scale=0.1)
    data0 = run_simulation(cfg0)
    rec = read_recording(out)
    assert np.allclose(rec.joints.stamps_s - data0.joints.stamps_s, 0.036, rtol=0, atol=2e-6)
    assert np.allclose(rec.joints.q_rad, data0.joints.q_rad, rtol=0, atol=1e-12)
    assert np.allclose(rec.profiles.stamps_s, data0.profiles.stamps_s, rtol=0, atol=2e-6)


def test_same_seed_gives_the_same_bytes_and_another_seed_does_not(tmp_path):
    cfg = build_sim_config("x", time_scale=0.05, seed=3)
    a, b = tmp_path / "a", tmp_path / "b"
    simulate(cfg, a)
    simulate(cfg, b)
    for f in ("recording.bag", "truth/points.ply", "truth/trajectory.tum", "dataset.json"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    c = tmp_path / "c"
    simulate(build_sim_config("x", time_scale=0.05, seed=4), c)
    assert (a / "recording.bag").read_bytes() != (c / "recording.bag").read_bytes()


def test_the_arm_in_a_child_process_or_in_this_one_gives_the_same_bytes(tmp_path):
    cfg = build_sim_config("multiline", time_scale=0.1, seed=2, rsi_jitter_ms=0.2)
    a, b = tmp_path / "child", tmp_path / "here"
    ra = simulate(cfg, a, parallel=True)
    rb = simulate(cfg, b, parallel=False)
    assert "arm_wait" in ra.timings_s and rb.timings_s["arm_wait"] == 0.0
    for f in ("recording.bag", "truth/points.ply", "truth/trajectory.tum", "dataset.json"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_calibration_error_moves_the_true_mount_but_the_recording_keeps_the_nominal_one():
    from robots.mount import default_T_flange_sensor

    data = run_simulation(build_sim_config("x", time_scale=0.05, noise="none", calib_error="0.01,0,0,0,0,2"))
    nominal = np.asarray(data.meta["T_flange_sensor"])
    true = np.asarray(data.meta["truth"]["T_flange_sensor"])
    assert np.allclose(nominal, default_T_flange_sensor())
    assert np.allclose(
        np.linalg.inv(nominal) @ true,
        [
            [np.cos(np.radians(2)), -np.sin(np.radians(2)), 0, 0.01],
            [np.sin(np.radians(2)), np.cos(np.radians(2)), 0, 0],
            [0, 0, 1, 0],
            [0, 0, 0, 1],
        ],
        atol=1e-12,
    )


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "eval", *args], capture_output=True, text=True, cwd=cwd or ROOT)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--program", "spiral"], "unknown program 'spiral'"),
        (["--program", "x", "--scene", "/nonexistent/room.obj"], "room.obj"),
        (["--program", "circle", "--param", "radius_m=2.6"], "not reachable"),
        (["--program", "x", "--time-scale", "0"], "time-scale"),
        (["--program", "x", "--time-scale", "-1"], "time-scale"),
        (["--program", "x", "--calib-error", "1,2,3"], "--calib-error"),
        (["--program", "x", "--calib-error", "a,b,c,d,e,f"], "--calib-error"),
        (["--program", "x", "--param", "radius_m=1.0"], "radius_m"),
    ],
)
def test_bad_input_is_one_clear_line_and_nothing_is_left_behind(tmp_path, args, message):
    out = tmp_path / "ds"
    r = _cli(
        "simulate",
        *args,
        "--out",
        str(out),
        "--time-scale" if "--time-scale" not in args else "--seed",
        "0.05" if "--time-scale" not in args else "0",
    )
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "pybullet build time" not in ln]
    assert len(lines) == 1 and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_an_existing_output_needs_force(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    r = _cli("simulate", "--program", "x", "--time-scale", "0.05", "--out", str(out))
    assert r.returncode != 0 and "--force" in r.stderr
    assert (out / "keep.txt").read_text() == "precious"
    r = _cli("simulate", "--program", "x", "--time-scale", "0.05", "--out", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "keep.txt").exists() and (out / "recording.bag").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
