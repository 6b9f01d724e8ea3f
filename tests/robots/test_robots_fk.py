"""Forward kinematics: DESIGN's reference poses, an independent DH model, pinocchio."""

import numpy as np
import pinocchio as pin
import pytest

from robots import RobotError, load_arm


@pytest.fixture(scope="module")
def kr16():
    return load_arm("kr16")


def _tool0(arm, q_deg):
    T_flange = arm.fk(np.radians(q_deg))
    return T_flange @ _Ry(np.pi / 2)  # DESIGN: tool0 = flange rotated +90 deg about y


def _Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


@pytest.mark.parametrize(
    "q_deg, xyz",
    [
        ((0, 0, 0, 0, 0, 0), (1.768, 0.0, 0.640)),
        ((0, -90, 90, 0, 90, 0), (0.930, 0.0, 1.162)),
    ],
)
def test_design_reference_configurations(kr16, q_deg, xyz):
    np.testing.assert_allclose(_tool0(kr16, q_deg)[:3, 3], xyz, atol=1e-4)


def test_flange_convention_at_zero(kr16):
    # q = 0: arm stretched forward, roll axis (flange x) along base +x, flange z up.
    np.testing.assert_allclose(kr16.fk(np.zeros(6))[:3, :3], np.eye(3), atol=1e-12)
    # tool0 z is the flange x (out of the wrist)
    T = _tool0(kr16, (10, -40, 60, 20, 30, 40))
    np.testing.assert_allclose(T[:3, 2], kr16.fk(np.radians((10, -40, 60, 20, 30, 40)))[:3, 0], atol=1e-12)


def _dh(theta, d, a, alpha):
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha), vectorised over theta."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    T = np.zeros(theta.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def kr16_dh_flange(q):
    """Independent KR16 model: standard DH derived by hand from DESIGN's joint table.

    z_{i-1} on the axis of joint i; axes of a1, a4, a6 are -z / -x in the URDF, hence the
    negated angles. Frame 6 is tool0 (z out of the wrist); flange = tool0 Ry(-90 deg).
    """
    h = np.pi / 2
    table = [  # theta(q), d, a, alpha
        (-q[:, 0], 0.675, 0.26, -h),
        (q[:, 1], 0.0, 0.68, 0.0),
        (q[:, 2] + h, 0.0, 0.035, h),
        (-q[:, 3], 0.67, 0.0, -h),
        (q[:, 4], 0.0, 0.0, h),
        (-q[:, 5], 0.158, 0.0, 0.0),
    ]
    T = np.broadcast_to(np.eye(4), (len(q), 4, 4))
    for theta, d, a, alpha in table:
        T = T @ _dh(theta, d, a, alpha)
    return T @ _Ry(-h)


def test_fk_matches_independent_dh_model(kr16):
    rng = np.random.default_rng(7)
    q = rng.uniform(kr16.lower_rad, kr16.upper_rad, size=(2000, 6))
    np.testing.assert_allclose(kr16.fk(q), kr16_dh_flange(q), atol=1e-12)
    # and the DH model itself reproduces DESIGN's second reference pose
    T = kr16_dh_flange(np.radians([[0, -90, 90, 0, 90, 0]]))[0] @ _Ry(np.pi / 2)
    np.testing.assert_allclose(T[:3, 3], (0.930, 0, 1.162), atol=1e-4)


@pytest.mark.parametrize("name", ["kr16", "ur10", "panda"])
def test_vectorised_fk_and_links_match_pinocchio(name):
    arm = load_arm(name)
    rng = np.random.default_rng(3)
    q = rng.uniform(np.maximum(arm.lower_rad, -4), np.minimum(arm.upper_rad, 4), size=(60, arm.n_joints))
    T = arm.fk(q)
    L = arm.fk_links(q)
    assert T.shape == (60, 4, 4) and L.shape == (60, len(arm.link_names), 4, 4)
    m = arm.pin_model
    d = m.createData()
    fid = m.getFrameId(arm.flange_frame)
    lids = [m.getFrameId(n) for n in arm.link_names]
    for k in range(len(q)):
        pin.framesForwardKinematics(m, d, q[k])
        np.testing.assert_allclose(T[k], d.oMf[fid].homogeneous, atol=1e-12)
        for i, f in enumerate(lids):
            np.testing.assert_allclose(L[k, i], d.oMf[f].homogeneous, atol=1e-12)
    # single configuration: leading shape dropped
    assert arm.fk(q[0]).shape == (4, 4)
    assert arm.fk_links(q[0]).shape == (len(arm.link_names), 4, 4)
    np.testing.assert_allclose(arm.fk(q[0]), T[0])


@pytest.mark.parametrize("name", ["kr16", "ur10"])
def test_jacobian_pinocchio_vectorised_and_finite_differences(name):
    arm = load_arm(name)
    rng = np.random.default_rng(11)
    q = rng.uniform(-2, 2, size=(5, arm.n_joints))
    q = np.clip(q, arm.lower_rad, arm.upper_rad)
    Tv, Jv = arm.fk_jacobian(q)
    np.testing.assert_allclose(Tv, arm.fk(q), atol=1e-12)
    h = 1e-6
    for k in range(len(q)):
        J = arm.jacobian(q[k])
        assert J.shape == (6, arm.n_joints)
        np.testing.assert_allclose(Jv[k], J, atol=1e-12)
        for j in range(arm.n_joints):
            dq = np.zeros(arm.n_joints)
            dq[j] = h
            Tp, Tm = arm.fk(q[k] + dq), arm.fk(q[k] - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ Tv[k, :3, :3].T  # = [w]x
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            np.testing.assert_allclose(J[:3, j], v, atol=1e-7)
            np.testing.assert_allclose(J[3:, j], w, atol=1e-7)


def test_arm_attributes_kr16(kr16):
    assert kr16.joint_names == tuple(f"joint_a{i}" for i in range(1, 7))
    np.testing.assert_allclose(np.degrees(kr16.max_speed_rad_s), (156, 156, 156, 330, 330, 615))
    np.testing.assert_allclose(np.degrees(kr16.lower_rad), (-185, -155, -130, -350, -130, -350))
    np.testing.assert_allclose(np.degrees(kr16.upper_rad), (185, 35, 154, 350, 130, 350))
    assert np.all(kr16.home_q_rad >= kr16.lower_rad) and np.all(kr16.home_q_rad <= kr16.upper_rad)
    T = kr16.fk(kr16.home_q_rad)  # forward looking: roll axis along +x, 30 deg down
    np.testing.assert_allclose(T[:3, 0], (np.cos(np.pi / 6), 0, -np.sin(np.pi / 6)), atol=1e-12)
    assert kr16.home_q_rad[4] > 0.2  # away from the wrist singularity
    assert "flange" in kr16.link_names and kr16.link_names[0] == "base_link"
    with pytest.raises(RobotError, match="shape"):
        kr16.fk(np.zeros(5))
    with pytest.raises(AttributeError):
        kr16.name = "other"


def test_unknown_arm_and_pickling():
    with pytest.raises(RobotError, match="unknown arm 'nope'"):
        load_arm("nope")
    with pytest.raises(RobotError, match="floating-base"):
        load_arm("solo12")
    import pickle

    assert pickle.loads(pickle.dumps(load_arm("kr16"))) is load_arm("kr16")
