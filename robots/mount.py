"""The scanner mount: where the SICK LMS141 sits on the flange (``T_flange_sensor``).

Frames. Flange: x = wrist roll axis out of the wrist, z = the flange's z (ROS-I ``flange``).
Sensor (the LMS1xx ROS driver's ``laser`` frame): the scan plane is the sensor x-y plane,
beams at angle a point along (cos a, sin a, 0), a in [-135, +135] deg, 0 along +x.

Default mount: the sensor a few centimetres out along the roll axis (``DEFAULT_OFFSET_M`` =
0.09 m: an adapter plate and bracket, as on the paper's rig where the scanner sits on a
gripper), with the identity rotation: sensor x = roll axis, sensor z = flange z. The scan
plane therefore contains the roll axis, the 270 deg fan looks forward and to both sides, and
its 90 deg blind sector faces back towards the wrist; rolling a6 turns the scan plane about
the roll axis and sweeps the whole room, which is what the paper's Circle and Multiline
programs rely on.
"""

from __future__ import annotations

import numpy as np

from robots.errors import RobotError

DEFAULT_OFFSET_M = 0.09


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = c
    R[j, j] = c
    R[i, j] = -s
    R[j, i] = s
    return R


def default_T_flange_sensor(offset_m: float = DEFAULT_OFFSET_M) -> np.ndarray:
    """Nominal mount of the LMS141 on the flange.

    Parameters
    ----------
    offset_m : float
        Distance of the sensor origin from the flange face along the roll axis (m).

    Returns
    -------
    T_flange_sensor : ndarray (4, 4)
        Maps sensor-frame points into the flange frame: identity rotation, translation
        (offset_m, 0, 0).
    """
    T = np.eye(4)
    T[0, 3] = float(offset_m)
    return T


def perturb_mount(T_flange_sensor: np.ndarray, error6) -> np.ndarray:
    """Apply a calibration error to a mount, in the sensor frame.

    Parameters
    ----------
    T_flange_sensor : ndarray (4, 4)
    error6 : sequence of 6 floats
        (dx, dy, dz) metres and (droll, dpitch, dyaw) radians, expressed in the sensor frame.

    Returns
    -------
    ndarray (4, 4)
        ``T_flange_sensor @ make_T(Rx(droll) @ Ry(dpitch) @ Rz(dyaw), (dx, dy, dz))``.

    Raises
    ------
    RobotError
        ``error6`` is not 6 finite numbers or the mount is not a 4x4 matrix.
    """
    T = np.asarray(T_flange_sensor, dtype=float)
    if T.shape != (4, 4):
        raise RobotError(f"mount: T_flange_sensor must be (4, 4), got {T.shape}")
    e = np.asarray(error6, dtype=float).reshape(-1)
    if e.shape != (6,) or not np.all(np.isfinite(e)):
        raise RobotError(
            f"mount error must be 6 finite numbers (dx, dy, dz m, droll, dpitch, dyaw rad), got {error6!r}"
        )
    D = np.eye(4)
    D[:3, :3] = _rot(0, e[3]) @ _rot(1, e[4]) @ _rot(2, e[5])
    D[:3, 3] = e[:3]
    return T @ D
