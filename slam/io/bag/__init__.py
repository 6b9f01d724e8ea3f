"""ROS bags: writing the simulated recording, reading real and simulated recordings.

- :mod:`slam.io.bag.write`: one writer for ROS1 bags and ROS2 bag folders (:func:`write_bag`,
  with :func:`write_ros1_bag` / :func:`write_ros2_bag`), the messages of :mod:`slam.io.bag.messages`;
- :mod:`slam.io.bag.read`: :func:`read_recording` of a ROS1 ``.bag``, a ROS2 bag folder, a ROS2
  ``.db3`` or ``.mcap`` file, or a dataset folder (``recording.bag`` + ``dataset.json``), streamed
  into the accumulators of :mod:`slam.io.bag.accumulate`;
- :mod:`slam.io.bag.repair`: duplicates, stamps that do not increase and invalid ranges;
- :mod:`slam.io.bag.stamps`: float seconds to and from ROS (sec, nsec).

The same inputs give the same bytes (ROS1). Reading errors are :class:`InputError` naming the
file, the topic and the message index.
"""

from slam.io.bag.accumulate import match_joint_names
from slam.io.bag.messages import JOINT_TYPE, LASER_TYPE, POSE_TYPE, POSE_TYPES, SCAN_TIME_S, TF_TYPE, TRANSFORM_TYPE
from slam.io.bag.read import KR16_JOINTS, read_recording
from slam.io.bag.repair import MAX_DROP_FRACTION
from slam.io.bag.stamps import sec_nsec_to_stamps, stamps_to_ns, stamps_to_sec_nsec
from slam.io.bag.write import BagLayout, write_bag, write_ros1_bag, write_ros2_bag

__all__ = [
    "JOINT_TYPE",
    "KR16_JOINTS",
    "LASER_TYPE",
    "MAX_DROP_FRACTION",
    "POSE_TYPE",
    "POSE_TYPES",
    "SCAN_TIME_S",
    "TF_TYPE",
    "TRANSFORM_TYPE",
    "BagLayout",
    "match_joint_names",
    "read_recording",
    "sec_nsec_to_stamps",
    "stamps_to_ns",
    "stamps_to_sec_nsec",
    "write_bag",
    "write_ros1_bag",
    "write_ros2_bag",
]
