"""Self-calibration: the scanner mount, the clock offset and the range offset from the recording.

Targetless: the arm's kinematics are exact, so with the right parameters every surface seen at
different times, from other wrist angles, lands in the same place. Every sample (a few
consecutive beams averaged) lies at ``T_base_flange(t + time) @ T_flange_sensor @ ((r - range) u)``;
the estimate minimises robust point-to-plane distances between samples of different time blocks
over the eight components (mount x, y, z, roll, pitch, yaw in the sensor frame, time offset,
range offset). See :mod:`slam.calibrate.solve` for the pairs and the solve and
:mod:`slam.calibrate.core` for the stages.
"""

from slam.calibrate.core import calibrate
from slam.calibrate.options import COMPONENTS, GROUPS, UNITS, CalibrateOptions, parse_estimate
from slam.calibrate.result import CalibrationError, CalibrationResult, mount_components

__all__ = [
    "COMPONENTS",
    "GROUPS",
    "UNITS",
    "CalibrateOptions",
    "CalibrationError",
    "CalibrationResult",
    "calibrate",
    "mount_components",
    "parse_estimate",
]
