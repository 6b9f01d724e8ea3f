"""Calibration file: which arm, and where the scanner sits on its flange.

YAML (``.yaml`` / ``.yml``) or JSON (``.json``; other suffixes: JSON first, then YAML)::

    robot: kr16                 # an arm name robots.load_arm knows (kr16, ur10, panda, ...)
    T_flange_sensor:            # 4x4, maps sensor-frame points into the flange frame, metres
      - [1, 0, 0, 0.0]
      - [0, 1, 0, 0.0]
      - [0, 0, 1, 0.05]
      - [0, 0, 0, 1]

Both keys are required and no other key is allowed (a typo must not be ignored silently).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from slam.errors import InputError
from slam.io.files import read_text

KEYS = ("robot", "T_flange_sensor")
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
        except Exception as e:  # noqa: BLE001 - json/yaml raise many exception types on bad input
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


def parse_calibration(data: object, source: str = "calibration") -> tuple[str, np.ndarray]:
    """Validate a calibration mapping. Returns (robot, T_flange_sensor (4, 4) float64)."""
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a mapping with keys {', '.join(KEYS)}, got {type(data).__name__}")
    unknown = [str(k) for k in data if k not in KEYS]
    if unknown:
        raise InputError(f"{source}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(KEYS)})")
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
    return robot.strip(), T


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


def write_calibration(path: Path | str, robot: str, T_flange_sensor: np.ndarray) -> None:
    """Write a calibration file; YAML for ``.yaml`` / ``.yml``, JSON otherwise.

    Numbers are written with 17 significant digits so that reading gives the same matrix.
    """
    p = Path(path)
    T = np.asarray(T_flange_sensor, dtype=float)
    robot, T = parse_calibration({"robot": robot, "T_flange_sensor": T.tolist()}, str(p))
    rows = [[float(v) for v in r] for r in T]
    if p.suffix.lower() in (".yaml", ".yml"):
        lines = [f"robot: {json.dumps(robot)}", "T_flange_sensor:"]
        # %.17e always has a dot and a signed exponent, so YAML 1.1 reads it as a float, exactly
        lines += ["  - [" + ", ".join(f"{v:.17e}" for v in r) + "]" for r in rows]
        p.write_text("\n".join(lines) + "\n")
    else:
        p.write_text(json.dumps({"robot": robot, "T_flange_sensor": rows}, indent=2) + "\n")
