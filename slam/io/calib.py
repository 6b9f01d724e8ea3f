"""Calibration file: which arm, where the scanner sits on its flange, and the scanner's offsets.

YAML (``.yaml`` / ``.yml``) or JSON (``.json``; other suffixes: JSON first, then YAML)::

    robot: kr16                 # an arm name robots.load_arm knows (kr16, ur10, panda, ...)
    T_flange_sensor:            # 4x4, maps sensor-frame points into the flange frame, metres
      - [1, 0, 0, 0.0]
      - [0, 1, 0, 0.0]
      - [0, 0, 1, 0.05]
      - [0, 0, 0, 1]
    time_offset_s: 0.0123       # optional: arm stamp minus laser stamp of the same instant, s
    range_offset_m: -0.008      # optional: measured minus true range (the scanner's constant error), m
    sigma:                      # optional: standard deviation of each estimated component
      x_m: 2.0e-05              #   mount components in the sensor frame, as --calib-error:
      roll_deg: 0.0015          #   T_flange_sensor = T_initial @ make_T(Rx Ry Rz, (x, y, z))
      time_offset_s: 1.0e-04
      range_offset_m: 2.0e-04
    determined:                 # optional: whether the motion determines each estimated component
      x_m: false                #   (same keys as sigma)
      roll_deg: true

``robot`` and ``T_flange_sensor`` are required; the others are optional (a file with only the
first two stays valid) and no other key is allowed (a typo must not be ignored silently). The
time offset has the sign of sync.json's ``rsi_delay_s`` (and of dataset.json's
``truth.arm_behind_laser_s``), the range offset that of dataset.json's ``truth.range_bias_m``:
applying the file subtracts it from every measured range.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.errors import InputError
from slam.io.files import read_text

KEYS = ("robot", "T_flange_sensor")
#: optional keys
OPTIONAL_KEYS = ("time_offset_s", "range_offset_m", "sigma", "determined")
#: the components ``sigma`` and ``determined`` may name (mount in the sensor frame, then the offsets)
COMPONENT_KEYS = ("x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "time_offset_s", "range_offset_m")
#: tolerance of the rigidity check: |R^T R - I| and |det R - 1|
RIGID_TOL = 1e-6


def _load(p: Path) -> object:
    text = read_text(p, "a calibration file (YAML or JSON)", missing="calibration file not found")
    suffix = p.suffix.lower()
    errors = []
    parsers = ("yaml",) if suffix in (".yaml", ".yml") else ("json",) if suffix == ".json" else ("json", "yaml")
    for kind in parsers:
        try:
            if kind == "json":
                return json.loads(text)
            import yaml

            return yaml.safe_load(text)
        except RecursionError:
            errors.append(f"{kind}: nested too deeply")
        except Exception as e:  # json/yaml raise many exception types on bad input
            msg = str(e).replace("\n", " ")
            errors.append(f"{kind}: {msg[:120]}")
    raise InputError(f"{p}: not valid {' or '.join(parsers).upper()} ({'; '.join(errors)})")


def _number(v: object, where: str) -> float:
    # YAML 1.1 reads "1e-3" (no dot) as a string: accept strings that are plain numbers
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            pass
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where} = {str(v)[:30]!r} is not a finite number")
    return float(v)


@dataclass(frozen=True)
class CalibrationFile:
    """The content of a calibration file.

    robot : arm name; T_flange_sensor : (4, 4) mount, metres.
    time_offset_s : arm stamp minus laser stamp, s, or None when the file has none.
    range_offset_m : measured minus true range, m, or None.
    sigma : component (:data:`COMPONENT_KEYS`) -> standard deviation in the unit of its name.
    determined : component -> whether the motion determines it.
    """

    robot: str
    T_flange_sensor: np.ndarray
    time_offset_s: float | None = None
    range_offset_m: float | None = None
    sigma: dict[str, float] = field(default_factory=dict)
    determined: dict[str, bool] = field(default_factory=dict)


def parse_calibration(data: object, source: str = "calibration") -> tuple[str, np.ndarray]:
    """Validate a calibration mapping. Returns (robot, T_flange_sensor (4, 4) float64)."""
    f = parse_calibration_file(data, source)
    return f.robot, f.T_flange_sensor


def _component_map(v: object, key: str, source: str, kind: str) -> dict:
    if not isinstance(v, dict):
        raise InputError(f"{source}: '{key}' must be a mapping of components ({', '.join(COMPONENT_KEYS)})")
    out = {}
    for k, x in v.items():
        if k not in COMPONENT_KEYS:
            raise InputError(f"{source}: {key}: unknown component {str(k)!r} (allowed: {', '.join(COMPONENT_KEYS)})")
        if kind == "sigma":
            val = _number(x, f"{source}: {key}.{k}")
            if val < 0:
                raise InputError(f"{source}: {key}.{k} = {val} must not be negative")
            out[k] = val
        else:
            if not isinstance(x, bool):
                raise InputError(f"{source}: {key}.{k} = {str(x)[:30]!r} must be true or false")
            out[k] = x
    return out


def parse_calibration_file(data: object, source: str = "calibration") -> CalibrationFile:
    """Validate a calibration mapping with its optional keys (see the module docstring)."""
    allowed = KEYS + OPTIONAL_KEYS
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a mapping with keys {', '.join(KEYS)}, got {type(data).__name__}")
    unknown = [str(k) for k in data if k not in allowed]
    if unknown:
        raise InputError(f"{source}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(allowed)})")
    missing = [k for k in KEYS if k not in data]
    if missing:
        raise InputError(f"{source}: missing key(s) {', '.join(missing)}")
    robot = data["robot"]
    if not isinstance(robot, str) or not robot.strip():
        raise InputError(f"{source}: 'robot' must be a non-empty string (an arm name such as kr16 or ur10)")
    M = data["T_flange_sensor"]
    if not isinstance(M, list) or len(M) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in M):
        raise InputError(f"{source}: 'T_flange_sensor' must be a 4x4 matrix as 4 lists of 4 numbers")
    T = np.empty((4, 4))
    for i, row in enumerate(M):
        for j, v in enumerate(row):
            T[i, j] = _number(v, f"{source}: T_flange_sensor[{i}][{j}]")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=RIGID_TOL, rtol=0):
        raise InputError(f"{source}: T_flange_sensor last row is {T[3].tolist()}, must be [0, 0, 0, 1]")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > RIGID_TOL or abs(det - 1) > RIGID_TOL:
        raise InputError(
            f"{source}: T_flange_sensor is not a rigid transform (rotation part: |R^T R - I| = {err:.2e}, "
            f"det = {det:.6f}; need an orthonormal rotation with det +1)"
        )
    T[3] = [0, 0, 0, 1]
    opt: dict = {}
    for k in ("time_offset_s", "range_offset_m"):
        if data.get(k) is not None:
            opt[k] = _number(data[k], f"{source}: {k}")
    if data.get("sigma") is not None:
        opt["sigma"] = _component_map(data["sigma"], "sigma", source, "sigma")
    if data.get("determined") is not None:
        opt["determined"] = _component_map(data["determined"], "determined", source, "determined")
    return CalibrationFile(robot=robot.strip(), T_flange_sensor=T, **opt)


def read_calibration(path: Path | str) -> tuple[str, np.ndarray]:
    """Read a calibration file.

    Returns
    -------
    (robot name, T_flange_sensor (4, 4) float64, metres).

    Raises
    ------
    InputError for unreadable or malformed files, unknown or missing keys, a matrix that is not
    4x4 or not rigid (rotation not orthonormal within 1e-6), non-numbers.
    """
    p = Path(path)
    return parse_calibration(_load(p), str(p))


def read_calibration_file(path: Path | str) -> CalibrationFile:
    """Read a calibration file with its optional keys (time and range offset, sigma, determined).

    Raises InputError as :func:`read_calibration` does, and for optional values that are not
    finite numbers (sigma: not negative) or booleans (determined), or unknown component names.
    """
    p = Path(path)
    return parse_calibration_file(_load(p), str(p))


def write_calibration(
    path: Path | str,
    robot: str,
    T_flange_sensor: np.ndarray,
    *,
    time_offset_s: float | None = None,
    range_offset_m: float | None = None,
    sigma: dict[str, float] | None = None,
    determined: dict[str, bool] | None = None,
) -> None:
    """Write a calibration file; YAML for ``.yaml`` / ``.yml``, JSON otherwise.

    The optional values are written only when given (``sigma`` / ``determined``: component ->
    value, keys of :data:`COMPONENT_KEYS`, in that order). Numbers are written with 17
    significant digits so that reading gives the same values.
    """
    p = Path(path)
    bad = sorted((set(sigma or {}) | set(determined or {})) - set(COMPONENT_KEYS))
    if bad:
        raise InputError(f"{p}: unknown component(s) {', '.join(bad)} (allowed: {', '.join(COMPONENT_KEYS)})")
    data: dict = {"robot": robot, "T_flange_sensor": np.asarray(T_flange_sensor, dtype=float).tolist()}
    if time_offset_s is not None:
        data["time_offset_s"] = time_offset_s
    if range_offset_m is not None:
        data["range_offset_m"] = range_offset_m
    if sigma:
        data["sigma"] = {k: sigma[k] for k in COMPONENT_KEYS if k in sigma}
    if determined:
        data["determined"] = {k: determined[k] for k in COMPONENT_KEYS if k in determined}
    f = parse_calibration_file(data, str(p))  # the same checks as reading
    data["robot"], data["T_flange_sensor"] = f.robot, [[float(v) for v in r] for r in f.T_flange_sensor]
    for k in ("time_offset_s", "range_offset_m"):
        if k in data:
            data[k] = getattr(f, k)
    if sigma:
        data["sigma"] = {k: f.sigma[k] for k in data["sigma"]}
    if p.suffix.lower() in (".yaml", ".yml"):
        # %.17e always has a dot and a signed exponent, so YAML 1.1 reads it as a float, exactly
        lines = [f"robot: {json.dumps(f.robot)}", "T_flange_sensor:"]
        lines += ["  - [" + ", ".join(f"{v:.17e}" for v in r) + "]" for r in data["T_flange_sensor"]]
        for k in ("time_offset_s", "range_offset_m"):
            if k in data:
                lines.append(f"{k}: {data[k]:.17e}")
        if "sigma" in data:
            lines.append("sigma:")
            lines += [f"  {k}: {v:.17e}" for k, v in data["sigma"].items()]
        if "determined" in data:
            lines.append("determined:")
            lines += [f"  {k}: {'true' if v else 'false'}" for k, v in data["determined"].items()]
        p.write_text("\n".join(lines) + "\n")
    else:
        p.write_text(json.dumps(data, indent=2) + "\n")
