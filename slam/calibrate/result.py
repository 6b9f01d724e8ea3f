"""The result of a self-calibration (one frozen dataclass) and its plain-dict form."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robots.errors import CtbenchError
from slam import se3
from slam.calibrate.options import COMPONENTS


class CalibrationError(CtbenchError):
    """The recording cannot be calibrated (too little motion, too few surfaces seen twice)."""


def mount_components(T_initial: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(6,) x, y, z (m) and roll, pitch, yaw (rad) of ``D = inv(T_initial) @ T`` with
    ``R_D = Rx(roll) Ry(pitch) Rz(yaw)``: the mount error in the sensor frame, as
    :func:`robots.mount.perturb_mount` applies it."""
    D = se3.inv_T(np.asarray(T_initial, float)) @ np.asarray(T, float)
    return np.concatenate([D[:3, 3], se3.euler_xyz_from_R(D[:3, :3])])


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`slam.calibrate.calibrate` found.

    Attributes
    ----------
    robot : arm name.
    T_flange_sensor_initial, T_flange_sensor : (4, 4) initial and estimated mount, metres.
    time_offset_initial_s, time_offset_s : arm stamp minus laser stamp of the same instant, s.
    range_offset_initial_m, range_offset_m : measured minus true range, m.
    estimated : the components asked for (names of :data:`COMPONENTS`).
    determined : component -> whether the motion determines it (estimated ones only); a
        component that it does not determine is left at its initial value.
    correction : (8,) the estimate minus the initial guess per component: mount x, y, z (m),
        roll, pitch, yaw (rad) in the sensor frame, time (s), range (m).
    sigma : component -> standard deviation (m, rad, s, m): the jackknife over time blocks for the
        determined components, the posterior with the prior for the others.
    sigma_formal : component -> standard deviation for independent residuals (too small; for
        comparison).
    converged : whether the steps fell below the tolerances; message says why not.
    iterations : one dict per iteration (stage, pairs, residual scale, step).
    residuals_before_m, residuals_after_m : point-to-plane residuals of the same pair search at
        the initial guess and at the estimate (histograms of the report).
    counts : profiles, samples, pairs; warnings : what the user must know; timings_s : per step.
    """

    robot: str
    T_flange_sensor_initial: np.ndarray
    T_flange_sensor: np.ndarray
    time_offset_initial_s: float
    time_offset_s: float
    range_offset_initial_m: float
    range_offset_m: float
    estimated: tuple[str, ...]
    determined: dict[str, bool]
    correction: np.ndarray
    sigma: dict[str, float]
    sigma_formal: dict[str, float]
    converged: bool
    message: str
    iterations: tuple[dict, ...]
    residuals_before_m: np.ndarray
    residuals_after_m: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def mount_error(self) -> np.ndarray:
        """(6,) the estimated mount relative to the initial one (x, y, z m; roll, pitch, yaw rad)."""
        return mount_components(self.T_flange_sensor_initial, self.T_flange_sensor)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the content of calibration.json); angles also in degrees."""

        def unit(c: str, v: float) -> float:
            return math.degrees(v) if c in ("roll", "pitch", "yaw") else v

        comp = {}
        for i, c in enumerate(COMPONENTS):
            est = c in self.estimated
            comp[c] = {
                "estimated": est,
                "determined": bool(self.determined.get(c, False)),
                "correction": float(unit(c, self.correction[i])),
                "sigma": None if not est else _num(unit(c, self.sigma[c])),
                "sigma_formal": None if not est else _num(unit(c, self.sigma_formal[c])),
                "unit": {"roll": "deg", "pitch": "deg", "yaw": "deg", "time": "s"}.get(c, "m"),
            }
        return {
            "robot": self.robot,
            "T_flange_sensor": np.asarray(self.T_flange_sensor).tolist(),
            "T_flange_sensor_initial": np.asarray(self.T_flange_sensor_initial).tolist(),
            "time_offset_s": float(self.time_offset_s),
            "time_offset_initial_s": float(self.time_offset_initial_s),
            "range_offset_m": float(self.range_offset_m),
            "range_offset_initial_m": float(self.range_offset_initial_m),
            "components": comp,
            "converged": bool(self.converged),
            "message": self.message,
            "iterations": [dict(it) for it in self.iterations],
            "residual_scale_before_m": _num(_scale(self.residuals_before_m)),
            "residual_scale_after_m": _num(_scale(self.residuals_after_m)),
            "counts": {k: int(v) for k, v in self.counts.items()},
            "warnings": list(self.warnings),
            "timings_s": {k: round(float(v), 3) for k, v in self.timings_s.items()},
        }


def _scale(e: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(e))) if len(e) else float("nan")


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None
