"""pybullet loads every arm's URDF with the same kinematics; the scanner mount."""

import numpy as np
import pytest

from robots import RobotError, load_arm
from robots.mount import DEFAULT_OFFSET_M, default_T_flange_sensor, perturb_mount


@pytest.mark.parametrize("name", ["kr16", "ur10"])
def test_pybullet_flange_link_matches_fk(name):
    pb = pytest.importorskip("pybullet")
    arm = load_arm(name)
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(
            str(arm.pybullet_urdf()), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
        )
        info = [
            pb.getJointInfo(body, j, physicsClientId=cid) for j in range(pb.getNumJoints(body, physicsClientId=cid))
        ]
        joint_idx = {i[1].decode(): i[0] for i in info}
        link_idx = {i[12].decode(): i[0] for i in info}
        idx = [joint_idx[n] for n in arm.joint_names]
        flange = link_idx[arm.flange_frame]
        # the URDF limits reach pybullet unchanged
        np.testing.assert_allclose([info[j][8] for j in idx], arm.lower_rad, atol=1e-9)
        np.testing.assert_allclose([info[j][9] for j in idx], arm.upper_rad, atol=1e-9)
        rng = np.random.default_rng(2)
        for _ in range(5):
            q = rng.uniform(np.maximum(arm.lower_rad, -3), np.minimum(arm.upper_rad, 3))
            for j, v in zip(idx, q):
                pb.resetJointState(body, j, float(v), physicsClientId=cid)
            st = pb.getLinkState(body, flange, computeForwardKinematics=True, physicsClientId=cid)
            R = np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            T = arm.fk(q)
            np.testing.assert_allclose(st[4], T[:3, 3], atol=1e-5)  # pybullet reports floats
            np.testing.assert_allclose(R, T[:3, :3], atol=1e-5)
        # no link got pybullet's 1 kg default mass for a missing inertial
        masses = [pb.getDynamicsInfo(body, j, physicsClientId=cid)[0] for j in range(len(info))]
        if name == "kr16":
            assert sum(masses) == pytest.approx(165.0, abs=0.1)  # 235 kg minus the 70 kg base
        assert masses[flange] < 0.01
    finally:
        pb.disconnect(physicsClientId=cid)


def test_default_mount():
    T = default_T_flange_sensor()
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[:3, 3], (DEFAULT_OFFSET_M, 0, 0))
    assert 0.02 <= DEFAULT_OFFSET_M <= 0.2  # "a few centimetres out along the roll axis"
    # the roll axis (flange x) lies in the scan plane (sensor x-y) through the sensor origin
    roll_axis_in_sensor = T[:3, :3].T @ np.array([1.0, 0, 0])
    assert abs(roll_axis_in_sensor[2]) < 1e-12


def test_perturb_mount_in_sensor_frame():
    T = default_T_flange_sensor()
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # any rotated mount
    dx = perturb_mount(T, (0.01, 0, 0, 0, 0, 0))
    np.testing.assert_allclose(dx[:3, 3] - T[:3, 3], T[:3, 0] * 0.01, atol=1e-15)
    a, b, c = 0.01, -0.02, 0.03
    P = perturb_mount(T, (0, 0, 0, a, b, c))
    D = np.linalg.inv(T) @ P
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    np.testing.assert_allclose(D[:3, :3], Rx @ Ry @ Rz, atol=1e-12)
    np.testing.assert_allclose(perturb_mount(T, np.zeros(6)), T)
    with pytest.raises(RobotError, match="6 finite numbers"):
        perturb_mount(T, (1, 2, 3))
    with pytest.raises(RobotError, match="6 finite numbers"):
        perturb_mount(T, (0, 0, 0, 0, 0, np.nan))
