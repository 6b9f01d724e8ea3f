"""Writing a recording as a ROS1 bag or a ROS2 bag folder: one writer for both.

What the paper's rig records:

- ``/scan`` ``sensor_msgs/LaserScan``: frame ``laser``, angle_min / angle_max / angle_increment
  from :attr:`Profiles.angles_rad`, time_increment = beam_dt_s, scan_time 0.02 s, range limits,
  ranges float32 with NaN where there is no return (the LMS1xx driver reports missing returns
  as non-finite values; NaN keeps "no return" distinct from a real range), intensities.
- ``/rsi/joint_states`` ``sensor_msgs/JointState``: names from :attr:`JointStream.names`,
  positions in radians, velocity and effort empty.
- ``/rsi/tool_pose`` ``geometry_msgs/PoseStamped``: the flange in frame ``base_link``.

Header stamps are absolute (:mod:`slam.io.bag.stamps`); the bag's record time of every message
equals its header stamp. The same inputs give the same bytes (ROS1).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from slam.errors import InputError
from slam.io.bag.messages import STREAM_TYPES, MessageBuilder, messages
from slam.types import JointStream, PoseStream, Profiles

#: ROS2 storage plugins by name
STORAGES = ("sqlite3", "mcap")


@dataclass(frozen=True)
class BagLayout:
    """Topics and frames of a written recording.

    scan_topic, joint_topic, pose_topic : topic names; frame_id : LaserScan header frame;
    pose_frame_id : PoseStamped header frame.
    """

    scan_topic: str = "/scan"
    joint_topic: str = "/rsi/joint_states"
    pose_topic: str = "/rsi/tool_pose"
    frame_id: str = "laser"
    pose_frame_id: str = "base_link"

    @property
    def topics(self) -> tuple[str, str, str]:
        return self.scan_topic, self.joint_topic, self.pose_topic


def write_bag(
    path: Path | str,
    profiles: Profiles | None,
    joints: JointStream | None,
    tool_poses: PoseStream | None,
    *,
    ros: Literal[1, 2] = 1,
    storage: str = "sqlite3",
    layout: BagLayout = BagLayout(),
    overwrite: bool = False,
) -> None:
    """Write the laser, joint and tool-pose streams as a ROS1 bag (``ros`` 1: uncompressed,
    version 2.0) or a ROS2 bag folder (``ros`` 2: ``storage`` "sqlite3" or "mcap", CDR, ROS2 Humble
    definitions, no ``seq`` in headers).

    Parameters
    ----------
    path : the ``.bag`` file or ROS2 folder; written to a temporary sibling and renamed, so an
        interrupted write leaves nothing. Refused if it exists unless ``overwrite``.
    profiles : the LaserScan stream (``None`` to leave the topic out).
    joints : joint angles, radians (``None`` to leave the topic out).
    tool_poses : T_base_flange poses (``None`` to leave the topic out).
    layout : topic names and header frames.
    """
    if ros not in (1, 2):
        raise InputError(f"ROS version {ros!r} unknown; use 1 or 2")
    if ros == 2 and storage not in STORAGES:
        raise InputError(f"ROS2 storage {storage!r} unknown; use 'sqlite3' or 'mcap'")
    path = Path(path)
    tmp_dir = _prepare_target(path, overwrite)
    # the bag takes its final name inside a temporary folder: rosbag2 names its storage file after
    # the bag folder and records that name inside the storage, so a renamed folder would differ
    tmp = tmp_dir / path.name
    b = MessageBuilder(ros)
    present = (profiles is not None, joints is not None, tool_poses is not None)
    try:
        with _writer(tmp, ros, storage) as w:
            conns = {
                r: w.add_connection(layout.topics[r], STREAM_TYPES[r], typestore=b.ts) for r in range(3) if present[r]
            }
            for r, ns, data in messages(profiles, joints, tool_poses, layout.frame_id, layout.pose_frame_id, b):
                w.write(conns[r], ns, data)
        if tmp.is_dir() and path.exists():
            _remove(path)  # a folder cannot replace another
        os.replace(tmp, path)
    finally:
        _remove(tmp_dir)


def _writer(tmp: Path, ros: int, storage: str):
    if ros == 1:
        from rosbags.rosbag1 import Writer

        return Writer(tmp)
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    return Writer(tmp, version=9, storage_plugin=plugin)


def _prepare_target(path: Path, overwrite: bool) -> Path:
    """An empty temporary folder beside ``path`` (refused if ``path`` exists, unless ``overwrite``)."""
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; not overwriting it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    if tmp.exists():
        _remove(tmp)
    tmp.mkdir()
    return tmp


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def write_ros1_bag(
    path: Path | str,
    profiles: Profiles | None,
    joints: JointStream | None,
    tool_poses: PoseStream | None,
    *,
    overwrite: bool = False,
    **layout: str,
) -> None:
    """Write a ROS1 bag (uncompressed, version 2.0): :func:`write_bag` with ``ros=1``; ``layout``
    takes the :class:`BagLayout` fields by name (``scan_topic``, ``joint_topic``, ``pose_topic``,
    ``frame_id``, ``pose_frame_id``). The same inputs give byte-identical files.
    """
    write_bag(path, profiles, joints, tool_poses, ros=1, overwrite=overwrite, layout=BagLayout(**layout))


def write_ros2_bag(
    path: Path | str,
    profiles: Profiles | None,
    joints: JointStream | None,
    tool_poses: PoseStream | None,
    *,
    storage: str = "sqlite3",
    overwrite: bool = False,
    **layout: str,
) -> None:
    """Write a ROS2 bag folder (``storage`` "sqlite3" or "mcap"): :func:`write_bag` with
    ``ros=2``, ``layout`` as in :func:`write_ros1_bag`. The same inputs give byte-identical folders.
    """
    write_bag(
        path, profiles, joints, tool_poses, ros=2, storage=storage, overwrite=overwrite, layout=BagLayout(**layout)
    )
