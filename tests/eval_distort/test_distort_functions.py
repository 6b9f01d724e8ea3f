"""eval.distort: offsets against hand-computed values, axes, frames, parsing, the command."""

from __future__ import annotations

import numpy as np
import pytest

from eval.distort import DistortionSpec, distort, distort_trajectory, normalised_time, offsets, parse_spec
from slam import se3
from slam.errors import InputError
from slam.types import Profiles, Survey, Trajectory


def _traj(n: int = 5, t0: float = 100.0, dt: float = 0.5, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    R = se3.R_from_rotvec(rng.normal(0, 0.5, (n, 3)))
    return Trajectory(t0 + dt * np.arange(n), se3.make_T(R, rng.normal(0, 1, (n, 3))))


def test_linear_offset_hand_values():
    # 5 profiles 0.5 s apart: tau = 0, .25, .5, .75, 1
    tr = _traj()
    out = distort_trajectory(tr, [DistortionSpec(kind="linear", axis="x", amplitude=0.4)])
    d = out.positions_m - tr.positions_m
    np.testing.assert_allclose(d[:, 0], [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-12)
    np.testing.assert_allclose(d[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(out.T_world_sensor[:, :3, :3], tr.T_world_sensor[:, :3, :3], atol=1e-12)


def test_sine_offset_hand_values():
    tr = _traj()
    out = distort_trajectory(tr, [DistortionSpec(kind="sine", axis="z", amplitude=0.2, wavenumber=1.0)])
    d = (out.positions_m - tr.positions_m)[:, 2]
    # sin(2 pi tau) at tau = 0, 1/4, 1/2, 3/4, 1 -> 0, 1, 0, -1, 0
    np.testing.assert_allclose(d, [0.0, 0.2, 0.0, -0.2, 0.0], atol=1e-12)


def test_time_not_index():
    # uneven stamps: the offset follows time
    stamps = np.array([0.0, 1.0, 3.0, 4.0])
    tr = Trajectory(stamps, np.repeat(np.eye(4)[None], 4, axis=0))
    out = distort_trajectory(tr, [DistortionSpec(kind="linear", axis="y", amplitude=1.0)])
    np.testing.assert_allclose(out.positions_m[:, 1], [0.0, 0.25, 0.75, 1.0], atol=1e-12)
    np.testing.assert_allclose(normalised_time(stamps), [0, 0.25, 0.75, 1])


def test_rotation_about_sensor_axes():
    tr = _traj(seed=3)
    ang = np.deg2rad(10.0)
    out = distort_trajectory(tr, [DistortionSpec(kind="linear", axis="roll", amplitude=ang)])
    tau = normalised_time(tr.stamps_s)
    for n in range(len(tr)):
        want = tr.T_world_sensor[n, :3, :3] @ se3.rot_x(ang * tau[n])
        np.testing.assert_allclose(out.T_world_sensor[n, :3, :3], want, atol=1e-12)
    np.testing.assert_allclose(out.positions_m, tr.positions_m, atol=1e-12)  # about the sensor origin
    # pitch and yaw: the sensor's y and z axes, composed as Rz(yaw) Ry(pitch) Rx(roll)
    specs = [
        DistortionSpec(kind="linear", axis="pitch", amplitude=0.1),
        DistortionSpec(kind="sine", axis="yaw", amplitude=0.05, wavenumber=0.5),
        DistortionSpec(kind="linear", axis="roll", amplitude=-0.2),
    ]
    out = distort_trajectory(tr, specs)
    off = offsets(tr.stamps_s, specs)
    for n in range(len(tr)):
        want = (
            tr.T_world_sensor[n, :3, :3]
            @ se3.rot_z(off["yaw"][n])
            @ se3.rot_y(off["pitch"][n])
            @ se3.rot_x(off["roll"][n])
        )
        np.testing.assert_allclose(out.T_world_sensor[n, :3, :3], want, atol=1e-12)


def test_combined_offsets_add():
    tr = _traj()
    a = DistortionSpec(kind="linear", axis="x", amplitude=0.3)
    b = DistortionSpec(kind="sine", axis="x", amplitude=0.1, wavenumber=2.0)
    both = distort_trajectory(tr, [a, b]).positions_m - tr.positions_m
    sep = (distort_trajectory(tr, [a]).positions_m - tr.positions_m) + (
        distort_trajectory(tr, [b]).positions_m - tr.positions_m
    )
    np.testing.assert_allclose(both, sep, atol=1e-12)


def test_points_follow_the_poses():
    ang = np.linspace(-1, 1, 7)
    prof = Profiles(np.arange(3) * 0.02, np.full((3, 7), 2.0, np.float32), np.ones((3, 7), np.float32), ang, 1e-4)
    tr = Trajectory(prof.stamps_s, np.repeat(np.eye(4)[None], 3, axis=0))
    s = Survey(prof, tr)
    d = distort(s, [DistortionSpec(kind="linear", axis="z", amplitude=0.5)])
    dz = d.points_world().xyz_m[:, 2] - s.points_world().xyz_m[:, 2]
    np.testing.assert_allclose(dz, np.repeat([0.0, 0.25, 0.5], 7), atol=1e-12)


def test_parse_spec():
    s = parse_spec("linear", "x:1.0")
    assert (s.kind, s.axis, s.amplitude) == ("linear", "x", 1.0)
    s = parse_spec("sine", "yaw:2:40")
    assert s.axis == "yaw" and s.wavenumber == 40 and s.amplitude == pytest.approx(np.deg2rad(2))
    for kind, text, what in [
        ("linear", "w:1", "unknown axis"),
        ("linear", "x", "AXIS:AMP"),
        ("sine", "x:0.2", "AXIS:AMP:WAVENUMBER"),
        ("sine", "x:0.2:0", "positive"),
        ("linear", "x:abc", "numbers"),
        ("linear", "x:nan", "finite"),
    ]:
        with pytest.raises(InputError, match=what):
            parse_spec(kind, text)


def test_random_walk_scaled_exactly_and_seeded():
    stamps = 1000.0 + np.sort(np.random.default_rng(5).uniform(0, 240, 3000))
    tr = Trajectory(stamps, np.repeat(np.eye(4)[None], len(stamps), axis=0))
    spec = DistortionSpec(kind="random-walk", axis="y", amplitude=0.5, seed=3)
    d = distort_trajectory(tr, [spec]).positions_m - tr.positions_m
    assert np.abs(d[:, 1]).max() == pytest.approx(0.5, abs=1e-12)  # the largest excursion is the amplitude
    np.testing.assert_allclose(d[:, [0, 2]], 0.0, atol=1e-15)
    assert d[0, 1] == pytest.approx(0.0, abs=1e-12)  # starts at rest
    # the same seed gives the same walk; another seed or another axis another one
    again = distort_trajectory(tr, [spec]).positions_m - tr.positions_m
    np.testing.assert_array_equal(d, again)
    other = offsets(stamps, [DistortionSpec(kind="random-walk", axis="y", amplitude=0.5, seed=4)])["y"]
    other_axis = offsets(stamps, [DistortionSpec(kind="random-walk", axis="x", amplitude=0.5, seed=3)])["x"]
    assert np.abs(other - d[:, 1]).max() > 0.1 and np.abs(other_axis - d[:, 1]).max() > 0.1
    # rotations in radians, about the sensor's own axes like the other kinds
    rot = distort_trajectory(tr, [DistortionSpec(kind="random-walk", axis="yaw", amplitude=np.deg2rad(2.0))])
    ang = np.rad2deg(se3.rotation_angle(rot.T_world_sensor[:, :3, :3]))
    assert ang.max() == pytest.approx(2.0, abs=1e-9)


def test_random_walk_is_a_velocity_random_walk():
    # white noise on the acceleration, constant over each interval of the walk's grid: the
    # second difference at knot k is h^2 (a_{k-1} + a_k) / 2, so neighbouring ones correlate
    # by 1/2 (they share one interval) and those two knots apart not at all
    from eval.distort import RANDOM_WALK_STEPS, random_walk

    K = RANDOM_WALK_STEPS
    tau = np.arange(K + 1) / K
    x = random_walk(tau, seed=11)
    a = np.diff(x, 2)
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1] - 0.5) < 0.1
    assert abs(np.corrcoef(a[:-2], a[2:])[0, 1]) < 0.1
    v = np.diff(x)
    assert np.corrcoef(v[:-1], v[1:])[0, 1] > 0.9  # the velocity wanders smoothly
    # C1: no step in the velocity between the intervals (finite differences at a knot)
    h = 1e-7
    t = 0.5
    v_left = (random_walk(np.array([t, t - h, 0.9]), seed=11)[:2] @ [1, -1]) / h
    v_right = (random_walk(np.array([t + h, t, 0.9]), seed=11)[:2] @ [1, -1]) / h
    assert abs(v_left - v_right) < 1e-3 * max(1.0, abs(v_left))


def test_random_walk_parsing():
    s = parse_spec("random-walk", "pitch:2")
    assert (s.kind, s.axis, s.seed) == ("random-walk", "pitch", 0)
    assert s.amplitude == pytest.approx(np.deg2rad(2.0))
    assert parse_spec("random-walk", "z:0.5:7").seed == 7
    for bad, msg in (
        ("z", "expected AXIS:AMP or AXIS:AMP:SEED"),
        ("z:0.5:1.5", "the seed must be a whole number"),
        ("z:0.5:-1", "the seed must be a whole number"),
        ("w:0.5", "unknown axis 'w'"),
        ("z:0.5:1:2", "expected AXIS:AMP or AXIS:AMP:SEED"),
    ):
        with pytest.raises(InputError, match=msg):
            parse_spec("random-walk", bad)
    with pytest.raises(ValueError, match="has no seed"):
        DistortionSpec(kind="linear", axis="x", amplitude=1.0, seed=2)
