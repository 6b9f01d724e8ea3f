"""TUM trajectory files: one pose per line, ``t tx ty tz qx qy qz qw``.

The format of the TUM RGB-D benchmark and of ``evo``: stamp in seconds, position in metres,
unit quaternion in x, y, z, w order (the pose maps sensor-frame points into the world frame).

Precision (what :func:`write_tum` prints and why):

- stamps ``%.9f``: 1 ns; a float64 epoch stamp (~1.5e9 s) has a resolution of ~0.24 µs, so the
  printed decimal parses back to the very same float.
- positions ``%.9f``: 1 nm, i.e. round trip within 0.5e-9 m.
- quaternions ``%.12f``: 5e-13 per component, i.e. round trip within ~1e-12 rad.

Quaternions are written with w >= 0 (q and -q are the same rotation).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam import se3
from slam.errors import InputError
from slam.io.files import first_non_number, read_text
from slam.types import Trajectory

#: largest |norm(q) - 1| that is silently normalised; beyond it the line is rejected
QUAT_NORM_TOL = 1e-2


def format_tum(traj: Trajectory) -> str:
    """The text of a TUM file for ``traj`` (one line per pose, trailing newline)."""
    n = len(traj)
    if n == 0:
        return ""
    q = se3.quat_xyzw_from_R(traj.T_world_sensor[:, :3, :3])
    cols = np.column_stack([traj.stamps_s, traj.positions_m, q])
    line = "%.9f %.9f %.9f %.9f %.12f %.12f %.12f %.12f\n"
    # one %-format over the flat array: fast and exactly the same bytes for the same input
    return (line * n) % tuple(cols.ravel().tolist())


def write_tum(path: Path | str, traj: Trajectory) -> None:
    """Write ``traj`` as a TUM file (``t tx ty tz qx qy qz qw``).

    Parameters
    ----------
    path : output file (overwritten).
    traj : poses T_world_sensor (N, 4, 4) at stamps_s (N,) seconds.
    """
    Path(path).write_text(format_tum(traj))


def read_tum(path: Path | str, allow_empty: bool = False) -> Trajectory:
    """Read a TUM trajectory file.

    Blank lines and lines starting with ``#`` are skipped. Each other line must hold exactly 8
    numbers. Quaternions are normalised when their norm is within 1 % of one and rejected
    otherwise; stamps must be strictly increasing.

    Parameters
    ----------
    path : the TUM file.
    allow_empty : accept a file without poses (a survey without profiles).

    Returns
    -------
    Trajectory with stamps_s (N,) seconds and T_world_sensor (N, 4, 4).

    Raises
    ------
    InputError naming the file and line for any malformed content.
    """
    p = Path(path)
    text = read_text(p, "a TUM trajectory file")
    if "\x00" in text:
        raise InputError(f"{p}: contains NUL bytes; not a TUM trajectory text file")

    lines = text.split("\n")
    ends_with_newline = text.endswith("\n")
    if ends_with_newline:
        lines = lines[:-1]
    rows: list[list[float]] = []
    line_no: list[int] = []
    for i, line in enumerate(lines):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        is_last = i == len(lines) - 1
        if len(parts) != 8:
            if is_last and not ends_with_newline and len(parts) < 8:
                raise InputError(
                    f"{p}:{i + 1}: truncated last line ({len(parts)} of 8 columns and no newline at the end)"
                )
            raise InputError(f"{p}:{i + 1}: expected 8 columns 't tx ty tz qx qy qz qw', found {len(parts)}")
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            bad = first_non_number(parts)
            raise InputError(f"{p}:{i + 1}: {bad[:40]!r} is not a number") from None
        if not all(np.isfinite(vals)):
            raise InputError(f"{p}:{i + 1}: NaN or infinite value")
        rows.append(vals)
        line_no.append(i + 1)

    if not rows:
        if allow_empty:
            return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
        raise InputError(f"{p}: no poses (empty TUM file)")

    a = np.asarray(rows, dtype=float)
    stamps = a[:, 0]
    pos = a[:, 1:4]
    q = a[:, 4:8]
    norm = np.linalg.norm(q, axis=1)
    bad = np.nonzero(~(np.abs(norm - 1.0) <= QUAT_NORM_TOL))[0]
    if len(bad):
        k = int(bad[0])
        what = "zero quaternion" if norm[k] < 1e-9 else f"quaternion norm {norm[k]:.6g} is not 1"
        raise InputError(f"{p}:{line_no[k]}: {what} (qx qy qz qw = {' '.join(f'{v:g}' for v in q[k])})")
    q = q / norm[:, None]
    if len(stamps) > 1:
        d = np.diff(stamps)
        nz = np.nonzero(d <= 0)[0]
        if len(nz):
            k = int(nz[0]) + 1
            raise InputError(
                f"{p}:{line_no[k]}: stamp {stamps[k]:.9f} s is not after the previous one "
                f"({stamps[k - 1]:.9f} s at line {line_no[k - 1]}); stamps must increase"
            )
    T = se3.make_T(se3.R_from_quat_xyzw(q), pos)
    return Trajectory(stamps, T)
