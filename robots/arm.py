"""Arm models: the KUKA KR 16-2 of this project or any fixed-base arm of example-robot-data.

Pinocchio (``pin``) parses the URDF; forward kinematics is then re-implemented over numpy
arrays from the model's joint placements and axes, because the simulator and the assembly call
it for hundreds of thousands of samples at once, where a Python loop over pinocchio calls
would dominate the run time. Pinocchio stays the reference (tests compare against
``pin.framesForwardKinematics``) and serves the single-pose jacobian and IK.

Every arm exposes the same *flange* convention: the frame at the mounting face whose x axis is
the wrist roll axis pointing out of the wrist (the ROS-Industrial ``flange`` frame; ``tool0``
is that frame rotated +90 deg about y, z out of the wrist). Poses are ``T_base_flange``, base =
the URDF root (pinocchio's universe), which ctbench places at the world origin.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from robots.errors import RobotError

KR16_URDF = Path(__file__).resolve().parent / "data" / "kr16_2.urdf"

# KR 16-2 joint speeds (deg/s), KUKA datasheet as listed in DESIGN.md; the URDF carries the
# same values, they are repeated here so that the Arm does not depend on URDF rounding.
_KR16_SPEEDS_DEG_S = (156.0, 156.0, 156.0, 330.0, 330.0, 615.0)
# Elbow up, forearm horizontal, tool looking forward along base +x and 30 deg down, wrist not
# flipped (a5 > 0). Not a5 = 0: that is the wrist singularity (a4 and a6 collinear), from which
# an IK seed may fall on either wrist branch (a4, a5, a6) or (a4 + 180, -a5, a6 + 180).
_KR16_HOME_DEG = (0.0, -90.0, 90.0, 0.0, 30.0, 0.0)
# The usual UR "up" pose (elbow bent, tool pointing down); q = 0 is a stretched singular arm.
_UR_HOME_DEG = (0.0, -90.0, 90.0, -90.0, -90.0, 0.0)

# Frames searched (in this order) as the tool mounting frame of an example-robot-data arm;
# all follow the z-out-of-the-wrist convention of ``tool0``.
_TOOL_FRAME_CANDIDATES = ("tool0", "panda_link8", "tool_frame", "ee_fixed_link", "end_effector")
FLANGE_LINK = "ctbench_flange"  # the flange link added to example-robot-data arms

# flange = tool0 rotated -90 deg about y, so that flange x = tool0 z (out of the wrist).
_R_TOOL0_FLANGE = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass(frozen=True, eq=False)
class _Chain:
    """Numpy form of the kinematic tree of the arm's revolute joints (internal).

    Joint j moves its frame by ``T_parent_j(q) = [R_place_j @ Rot(axis_j, q), p_place_j]``.
    The rotation part is stored as three constant matrices so that, with Rodrigues,
    ``R_place @ Rot(a, q) = A0 + sin(q) A1 + (1 - cos(q)) A2``: one broadcast per joint.
    """

    parents: np.ndarray  # (J,) int, index of the parent joint in the chain, -1 = base
    A0: np.ndarray  # (J,3,3) R_place
    A1: np.ndarray  # (J,3,3) R_place @ K
    A2: np.ndarray  # (J,3,3) R_place @ K @ K
    p_place: np.ndarray  # (J,3) m
    R_place: np.ndarray  # (J,3,3)
    axis: np.ndarray  # (J,3) unit, in the joint frame
    frame_joint: np.ndarray  # (F,) int, chain joint carrying each frame (-1 = base)
    frame_R: np.ndarray  # (F,3,3) frame placement in its joint frame
    frame_p: np.ndarray  # (F,3)
    flange_ancestors: np.ndarray  # (J,) bool, joints that move the flange
    p_offset: np.ndarray  # (J,) bool, p_place != 0

    @classmethod
    def from_model(cls, model: pin.Model, frame_ids: list[int]) -> _Chain:
        nj = model.njoints - 1
        parents = np.array([model.parents[i] - 1 for i in range(1, nj + 1)], dtype=int)
        R_place = np.empty((nj, 3, 3))
        p_place = np.empty((nj, 3))
        axis = np.empty((nj, 3))
        for i in range(1, nj + 1):
            jm = model.joints[i]
            kind = jm.shortname()
            if kind == "JointModelRX":
                a = np.array([1.0, 0.0, 0.0])
            elif kind == "JointModelRY":
                a = np.array([0.0, 1.0, 0.0])
            elif kind == "JointModelRZ":
                a = np.array([0.0, 0.0, 1.0])
            elif kind == "JointModelRevoluteUnaligned":
                a = np.array(jm.extract().axis, dtype=float)
                a = a / np.linalg.norm(a)
            else:
                raise RobotError(
                    f"arm model: joint {model.names[i]!r} is a {kind}; ctbench handles revolute "
                    "joints with a 1-D position only (no continuous or prismatic arm joints)"
                )
            M = model.jointPlacements[i]
            R_place[i - 1] = M.rotation
            p_place[i - 1] = M.translation
            axis[i - 1] = a
        K = np.stack([_skew(a) for a in axis])
        A1 = R_place @ K
        A2 = A1 @ K
        fj, fR, fp = [], [], []
        for fid in frame_ids:
            f = model.frames[fid]
            fj.append(f.parentJoint - 1)
            fR.append(f.placement.rotation)
            fp.append(f.placement.translation)
        anc = np.zeros(nj, dtype=bool)
        j = fj[0]  # frame_ids[0] is the flange
        while j >= 0:
            anc[j] = True
            j = parents[j]
        return cls(
            parents=parents,
            A0=R_place.copy(),
            A1=A1,
            A2=A2,
            p_place=p_place,
            R_place=R_place,
            axis=axis,
            frame_joint=np.array(fj, dtype=int),
            frame_R=np.array(fR),
            frame_p=np.array(fp),
            flange_ancestors=anc,
            p_offset=np.any(p_place != 0.0, axis=1),
        )

    def joint_frames(self, q: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """World rotations (M,3,3) and positions (M,3) of every joint frame, for q (M,J)."""
        s = np.sin(q)
        c1 = 1.0 - np.cos(q)
        Rs: list[np.ndarray] = []
        ps: list[np.ndarray] = []
        for j in range(len(self.parents)):
            B = self.A0[j] + s[:, j, None, None] * self.A1[j] + c1[:, j, None, None] * self.A2[j]
            par = self.parents[j]
            if par < 0:
                Rs.append(B)
                ps.append(np.broadcast_to(self.p_place[j], (len(q), 3)))
            else:
                Rp = Rs[par]
                Rs.append(Rp @ B)
                # wrist joints often share their parent's origin: skip the zero offset
                ps.append(ps[par] + Rp @ self.p_place[j] if self.p_offset[j] else ps[par])
        return Rs, ps

    def frame_pose(self, Rs, ps, k: int, M: int) -> tuple[np.ndarray, np.ndarray]:
        """World pose (R (M,3,3), p (M,3)) of frame k of ``frame_ids``."""
        j = self.frame_joint[k]
        if j < 0:
            return (np.broadcast_to(self.frame_R[k], (M, 3, 3)), np.broadcast_to(self.frame_p[k], (M, 3)))
        return Rs[j] @ self.frame_R[k], ps[j] + Rs[j] @ self.frame_p[k]


# Samples per block in the vectorised kinematics: keeps the per-joint temporaries in cache and
# the memory flat for millions of samples.
_BLOCK = 16384


def _homogeneous(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


@dataclass(frozen=True, eq=False)
class Arm:
    """A fixed-base serial arm (frozen; build it with :func:`load_arm`).

    Attributes
    ----------
    name : str
        ``"kr16"`` or the example-robot-data name (``"ur10"``, ``"panda"``, ...).
    joint_names : tuple of str
        The J arm joints in chain order (KR16: ``joint_a1`` .. ``joint_a6``), the order of
        every ``q_rad`` column.
    lower_rad, upper_rad : ndarray (J,)
        Joint position limits, radians.
    max_speed_rad_s : ndarray (J,)
        Joint speed limits, rad/s.
    home_q_rad : ndarray (J,)
        A rest configuration inside the limits (KR16: elbow up, tool looking along +x).
    link_names : tuple of str
        The L link frames that :meth:`fk_links` returns, base first.
    flange_frame : str
        Name of the flange frame in ``pin_model`` and of the flange link in
        :meth:`pybullet_urdf` (KR16: ``"flange"``; other arms: ``"ctbench_flange"``).
    urdf_path : Path
        The URDF the model was built from (for example-robot-data arms: the cached,
        geometry-free copy with the flange link added, identical to ``pybullet_urdf()``).
    pin_model : pinocchio.Model
        The pinocchio model holding exactly the J arm joints (other joints locked).
    """

    name: str
    joint_names: tuple[str, ...]
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_speed_rad_s: np.ndarray
    home_q_rad: np.ndarray
    link_names: tuple[str, ...]
    flange_frame: str
    urdf_path: Path
    pin_model: pin.Model = field(repr=False)
    _chain: _Chain = field(repr=False)
    _source_urdf: Path | None = field(default=None, repr=False)

    def __reduce__(self):
        # pickle (dask workers, multiprocessing) by name: the model is rebuilt, not serialised.
        return (load_arm, (self.name,))

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def _q2d(self, q_rad) -> tuple[np.ndarray, bool]:
        q = np.asarray(q_rad, dtype=float)
        single = q.ndim == 1
        q2 = q[None, :] if single else q
        if q2.ndim != 2 or q2.shape[1] != self.n_joints:
            raise RobotError(
                f"arm {self.name}: joint array has shape {q.shape}, expected ({self.n_joints},) "
                f"or (M, {self.n_joints}) radians in the order {self.joint_names}"
            )
        return q2, single

    def fk(self, q_rad: np.ndarray) -> np.ndarray:
        """Flange pose in the base frame, vectorised.

        Parameters
        ----------
        q_rad : ndarray (M, J) or (J,)
            Joint angles, radians, columns in ``joint_names`` order.

        Returns
        -------
        T_base_flange : ndarray (M, 4, 4), or (4, 4) for a (J,) input
            Flange frame (x = roll axis out of the wrist) in the base frame, metres.
        """
        q, single = self._q2d(q_rad)
        c = self._chain
        out = np.empty((len(q), 4, 4))
        for a in range(0, len(q), _BLOCK):
            qb = q[a : a + _BLOCK]
            Rs, ps = c.joint_frames(qb)
            R, p = c.frame_pose(Rs, ps, 0, len(qb))
            out[a : a + _BLOCK] = _homogeneous(R, p)
        return out[0] if single else out

    def fk_links(self, q_rad: np.ndarray) -> np.ndarray:
        """Poses of all ``link_names`` frames in the base frame (for visualisation).

        Parameters
        ----------
        q_rad : ndarray (M, J) or (J,)

        Returns
        -------
        T_base_link : ndarray (M, L, 4, 4), or (L, 4, 4) for a (J,) input
        """
        q, single = self._q2d(q_rad)
        c = self._chain
        L = len(self.link_names)
        out = np.empty((len(q), L, 4, 4))
        for a in range(0, len(q), _BLOCK):
            qb = q[a : a + _BLOCK]
            Rs, ps = c.joint_frames(qb)
            for k in range(L):
                R, p = c.frame_pose(Rs, ps, k + 1, len(qb))
                out[a : a + _BLOCK, k] = _homogeneous(R, p)
        return out[0] if single else out

    def fk_jacobian(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and geometric jacobian together, vectorised (used by the IK).

        Parameters
        ----------
        q_rad : ndarray (M, J)

        Returns
        -------
        T_base_flange : ndarray (M, 4, 4)
        jac : ndarray (M, 6, J)
            Base-aligned jacobian at the flange origin: rows 0-2 linear velocity (m/s per
            rad/s), rows 3-5 angular velocity, both in base axes.
        """
        q, _ = self._q2d(q_rad)
        c = self._chain
        M, J = q.shape
        Rs, ps = c.joint_frames(q)
        R, p = c.frame_pose(Rs, ps, 0, M)
        jac = np.zeros((M, 6, J))
        for j in range(J):
            if not c.flange_ancestors[j]:
                continue
            # The joint axis is invariant under its own rotation: world axis = R_j @ a_j.
            w = Rs[j] @ c.axis[j]
            jac[:, 3:, j] = w
            jac[:, :3, j] = np.cross(w, p - ps[j])
        return _homogeneous(R, p), jac

    def jacobian(self, q_rad: np.ndarray) -> np.ndarray:
        """Geometric jacobian at the flange, base-aligned (pinocchio LOCAL_WORLD_ALIGNED).

        Parameters
        ----------
        q_rad : ndarray (J,) or (M, J)

        Returns
        -------
        ndarray (6, J) or (M, 6, J)
            Rows: linear velocity of the flange origin (m/s), then angular velocity (rad/s),
            in base axes, per unit joint speed (rad/s).
        """
        q, single = self._q2d(q_rad)
        if single:
            data = self.pin_model.createData()
            fid = self.pin_model.getFrameId(self.flange_frame)
            pin.computeJointJacobians(self.pin_model, data, q[0])
            pin.updateFramePlacements(self.pin_model, data)
            return np.array(pin.getFrameJacobian(self.pin_model, data, fid, pin.LOCAL_WORLD_ALIGNED))
        return self.fk_jacobian(q)[1]

    def pybullet_urdf(self) -> Path:
        """A URDF that ``pybullet.loadURDF(..., useFixedBase=True)`` loads.

        Joint and link names equal ``joint_names`` / ``flange_frame``; the flange link is
        present, so ``getLinkState`` of it matches :meth:`fk`. For example-robot-data arms it
        is a cached copy without visual/collision geometry (execution only needs the chain
        and the inertias; pybullet cannot read their .dae visuals anyway).
        """
        return self.urdf_path


# ---------------------------------------------------------------------------------------------
# loading


def _cache_dir() -> Path:
    base = os.environ.get("CTBENCH_CACHE_DIR")
    root = Path(base) if base else Path(tempfile.gettempdir()) / f"ctbench-cache-{os.getuid()}"
    d = root / "urdf"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _write_cached(name: str, text: str) -> Path:
    """Write text to a content-addressed file in the cache dir (atomic, race-free)."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = _cache_dir() / f"{name}-{digest}.urdf"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    return path


def _token_inertial() -> ET.Element:
    inert = ET.Element("inertial")
    ET.SubElement(inert, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inert, "mass", value="0.001")
    ET.SubElement(inert, "inertia", ixx="1e-07", ixy="0", ixz="0", iyy="1e-07", iyz="0", izz="1e-07")
    return inert


def _kinematic_copy(src: Path, tool_link: str) -> str:
    """URDF text of ``src`` without geometry, with a flange link added under ``tool_link``.

    Links that are massless (or have no inertial) get a 1 g token inertia: pybullet would
    otherwise give them 1 kg and a 1 kg m^2 inertia, and zero-mass links upset its dynamics.
    """
    try:
        root = ET.parse(src).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotError(f"arm URDF {src}: cannot be read ({exc})") from exc
    for tag in ("gazebo", "transmission"):
        for el in root.findall(tag):
            root.remove(el)
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
        inert = link.find("inertial")
        mass = inert.find("mass") if inert is not None else None
        if mass is None or float(mass.get("value", "0")) <= 0.0:
            if inert is not None:
                link.remove(inert)
            link.append(_token_inertial())
    if root.find(f"link[@name='{FLANGE_LINK}']") is None:
        link = ET.SubElement(root, "link", name=FLANGE_LINK)
        link.append(_token_inertial())
        joint = ET.SubElement(root, "joint", name=f"{tool_link}-{FLANGE_LINK}", type="fixed")
        # flange = tool frame rotated -90 deg about y: its x axis is the tool frame's z axis.
        ET.SubElement(joint, "origin", xyz="0 0 0", rpy=f"0 {-np.pi / 2:.17g} 0")
        ET.SubElement(joint, "parent", link=tool_link)
        ET.SubElement(joint, "child", link=FLANGE_LINK)
    ET.indent(root)
    return (
        '<?xml version="1.0"?>\n<!-- ctbench kinematic copy of '
        + str(src)
        + " (geometry removed, flange added) -->\n"
        + ET.tostring(root, encoding="unicode")
        + "\n"
    )


def _erd_source(name: str):
    try:
        import example_robot_data as erd
        from example_robot_data.robots_loader import ROBOTS
    except ImportError as exc:  # pragma: no cover - installed with the project
        raise RobotError(f"arm {name!r}: example-robot-data is not installed ({exc})") from exc
    if name not in ROBOTS:
        raise RobotError(
            f"unknown arm {name!r}: use 'kr16' or an example-robot-data arm such as "
            "ur3, ur5, ur10, panda, z1, kinova (see example_robot_data.robots_loader.ROBOTS)"
        )
    try:
        robot = erd.load(name)
    except Exception as exc:  # the loaders raise plain OSError/ValueError
        raise RobotError(f"arm {name!r}: example-robot-data failed to load it ({exc})") from exc
    return robot


def _reduce_to_arm(model: pin.Model, q_ref: np.ndarray, flange: str):
    """Lock every joint that is not a 1-DoF revolute ancestor of the flange."""
    fid = model.getFrameId(flange)
    keep = set()
    j = model.frames[fid].parentJoint
    while j > 0:
        jm = model.joints[j]
        if jm.nq == 1 and jm.shortname().startswith(("JointModelR",)) and "Unbounded" not in jm.shortname():
            keep.add(j)
        j = model.parents[j]
    lock = [j for j in range(1, model.njoints) if j not in keep]
    if not keep:
        raise RobotError(f"arm model {model.name!r}: no revolute joint moves frame {flange!r}")
    if lock:
        model = pin.buildReducedModel(model, lock, q_ref)
    return model, lock


def _build(
    name: str, model: pin.Model, urdf_path: Path, flange: str, lower, upper, speeds, home, source: Path | None
) -> Arm:
    if model.nq != model.njoints - 1:
        raise RobotError(f"arm {name!r}: only 1-DoF revolute joints are supported")
    if not model.existFrame(flange):
        raise RobotError(f"arm {name!r}: frame {flange!r} missing from {urdf_path}")
    fid = model.getFrameId(flange)
    link_ids = [i for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY]
    chain = _Chain.from_model(model, [fid] + link_ids)
    ro = []
    for a in (lower, upper, speeds, home):
        a = np.array(a, dtype=float)
        a.setflags(write=False)
        ro.append(a)
    if np.any(ro[3] < ro[0] - 1e-12) or np.any(ro[3] > ro[1] + 1e-12):
        raise RobotError(f"arm {name!r}: home configuration outside the joint limits")
    return Arm(
        name=name,
        joint_names=tuple(model.names[i] for i in range(1, model.njoints)),
        lower_rad=ro[0],
        upper_rad=ro[1],
        max_speed_rad_s=ro[2],
        home_q_rad=ro[3],
        link_names=tuple(model.frames[i].name for i in link_ids),
        flange_frame=flange,
        urdf_path=urdf_path,
        pin_model=model,
        _chain=chain,
        _source_urdf=source,
    )


def _load_kr16() -> Arm:
    try:
        model = pin.buildModelFromUrdf(str(KR16_URDF))
    except Exception as exc:
        raise RobotError(f"arm URDF {KR16_URDF}: pinocchio cannot parse it ({exc})") from exc
    return _build(
        "kr16",
        model,
        KR16_URDF,
        "flange",
        model.lowerPositionLimit,
        model.upperPositionLimit,
        np.radians(_KR16_SPEEDS_DEG_S),
        np.radians(_KR16_HOME_DEG),
        None,
    )


def _load_erd(name: str) -> Arm:
    robot = _erd_source(name)
    full = robot.model
    if full.joints[1].shortname() == "JointModelFreeFlyer":
        raise RobotError(f"arm {name!r}: a floating-base robot, not a fixed-base arm")
    tool = next((f for f in _TOOL_FRAME_CANDIDATES if full.existFrame(f)), None)
    if tool is None:
        # No known tool frame: take the body frame deepest in the tree (last link of the arm).
        bodies = [f for f in full.frames if f.type == pin.FrameType.BODY]
        depth = lambda f: len(full.supports[f.parentJoint])
        tool = max(bodies, key=depth).name
    src = Path(robot.urdf)
    text = _kinematic_copy(src, tool)
    path = _write_cached(re.sub(r"[^A-Za-z0-9_]", "_", name), text)
    try:
        model_full = pin.buildModelFromUrdf(str(path))
    except Exception as exc:
        raise RobotError(f"arm {name!r}: pinocchio cannot parse {path} ({exc})") from exc
    # Reference posture (SRDF) of the original model, mapped by joint name onto the copy.
    q_ref = pin.neutral(model_full)
    for j in range(1, model_full.njoints):
        nm = model_full.names[j]
        if full.existJointName(nm) and model_full.joints[j].nq == 1:
            q_ref[model_full.joints[j].idx_q] = robot.q0[full.joints[full.getJointId(nm)].idx_q]
    model, _ = _reduce_to_arm(model_full, q_ref, FLANGE_LINK)
    q_arm = np.array(
        [q_ref[model_full.joints[model_full.getJointId(model.names[j])].idx_q] for j in range(1, model.njoints)]
    )
    lower = np.array(model.lowerPositionLimit)
    upper = np.array(model.upperPositionLimit)
    if name.startswith("ur") and model.nq == 6:
        q_arm = np.radians(_UR_HOME_DEG)
    home = np.clip(q_arm, lower, upper)
    speeds = np.array(model.velocityLimit)
    if np.any(speeds <= 0):
        raise RobotError(f"arm {name!r}: URDF {src} lacks joint velocity limits")
    return _build(name, model, path, FLANGE_LINK, lower, upper, speeds, home, src)


@functools.cache
def load_arm(name: str = "kr16") -> Arm:
    """Load an arm by name.

    Parameters
    ----------
    name : str
        ``"kr16"`` for the KUKA KR 16-2 of ``robots/data/kr16_2.urdf``; any other name is an
        example-robot-data robot (``"ur10"``, ``"ur5"``, ``"panda"``, ...) that is a fixed-base
        arm. Its tool frame (``tool0``, or ``panda_link8`` for the Panda) rotated -90 deg about
        y becomes the flange (x out of the wrist); joints that do not move it (grippers) are
        locked at the reference posture.

    Returns
    -------
    Arm
        Cached per name (the object is immutable).

    Raises
    ------
    RobotError
        Unknown name, floating-base robot, unsupported joint types, unreadable URDF.
    """
    if not isinstance(name, str) or not name:
        raise RobotError(f"arm name must be a non-empty string, got {name!r}")
    if name.lower() in ("kr16", "kr16_2", "kr16-2"):
        return _load_kr16()
    return _load_erd(name)
