"""The KR 16-2 URDF against the facts of DESIGN.md and against its own primitives."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from robots.arm import KR16_URDF

# DESIGN.md "Reference facts": origin from the previous joint, axis, range (deg), speed (deg/s)
DESIGN = {
    "joint_a1": ((0, 0, 0.675), (0, 0, -1), (-185, 185), 156),
    "joint_a2": ((0.26, 0, 0), (0, 1, 0), (-155, 35), 156),
    "joint_a3": ((0.68, 0, 0), (0, 1, 0), (-130, 154), 156),
    "joint_a4": ((0.67, 0, -0.035), (-1, 0, 0), (-350, 350), 330),
    "joint_a5": ((0, 0, 0), (0, 1, 0), (-130, 130), 330),
    "joint_a6": ((0, 0, 0), (-1, 0, 0), (-350, 350), 615),
}


def _vec(s):
    return np.array([float(v) for v in s.split()])


def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@pytest.fixture(scope="module")
def root():
    return ET.parse(KR16_URDF).getroot()


def test_joint_table_matches_design(root):
    joints = {j.get("name"): j for j in root.findall("joint")}
    for name, (origin, axis, (lo, hi), speed) in DESIGN.items():
        j = joints[name]
        assert j.get("type") == "revolute"
        np.testing.assert_allclose(_vec(j.find("origin").get("xyz")), origin, atol=1e-12)
        np.testing.assert_allclose(_vec(j.find("origin").get("rpy")), 0.0, atol=1e-12)
        np.testing.assert_allclose(_vec(j.find("axis").get("xyz")), axis, atol=1e-12)
        lim = j.find("limit")
        assert np.degrees(float(lim.get("lower"))) == pytest.approx(lo, abs=1e-6)
        assert np.degrees(float(lim.get("upper"))) == pytest.approx(hi, abs=1e-6)
        assert np.degrees(float(lim.get("velocity"))) == pytest.approx(speed, abs=1e-6)
        assert float(lim.get("effort")) > 0
    fl = joints["joint_a6-flange"]
    assert (fl.find("parent").get("link"), fl.find("child").get("link")) == ("link_6", "flange")
    np.testing.assert_allclose(_vec(fl.find("origin").get("xyz")), (0.158, 0, 0), atol=1e-12)
    t0 = joints["flange-tool0"]
    assert (t0.find("parent").get("link"), t0.find("child").get("link")) == ("flange", "tool0")
    np.testing.assert_allclose(_vec(t0.find("origin").get("rpy")), (0, np.pi / 2, 0), atol=1e-12)


def _primitive_inertia(geom, m):
    box = geom.find("box")
    if box is not None:
        a, b, c = _vec(box.get("size"))
        return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * m / 12.0
    cyl = geom.find("cylinder")
    r, h = float(cyl.get("radius")), float(cyl.get("length"))
    perp = m * (3 * r * r + h * h) / 12.0
    return np.diag([perp, perp, m * r * r / 2.0])  # URDF cylinders lie along their local z


def test_masses_and_inertias_are_those_of_the_primitives(root):
    total = 0.0
    for link in root.findall("link"):
        inert = link.find("inertial")
        assert inert is not None, f"{link.get('name')} has no inertial (pybullet would add 1 kg)"
        m = float(inert.find("mass").get("value"))
        total += m
        i = inert.find("inertia")
        I = np.array(
            [
                [float(i.get("ixx")), float(i.get("ixy")), float(i.get("ixz"))],
                [float(i.get("ixy")), float(i.get("iyy")), float(i.get("iyz"))],
                [float(i.get("ixz")), float(i.get("iyz")), float(i.get("izz"))],
            ]
        )
        assert np.all(np.linalg.eigvalsh(I) > 0)
        col = link.find("collision")
        if col is None:  # flange, tool0: token frames
            assert m <= 0.01
            continue
        vis = link.find("visual")
        vg, cg = vis.find("geometry")[0], col.find("geometry")[0]
        assert (vg.tag, vg.attrib) == (cg.tag, cg.attrib)
        assert vis.find("origin").attrib == col.find("origin").attrib
        # the inertial sits at the primitive's centre, tensor in link axes = R I_prim R^T
        np.testing.assert_allclose(
            _vec(inert.find("origin").get("xyz")), _vec(col.find("origin").get("xyz")), atol=1e-12
        )
        R = _rpy(*_vec(col.find("origin").get("rpy")))
        expected = R @ _primitive_inertia(col.find("geometry"), m) @ R.T
        np.testing.assert_allclose(I, expected, rtol=1e-4, atol=1e-9)
    # KUKA datasheet: about 235 kg
    assert total == pytest.approx(235.0, abs=1.0)
