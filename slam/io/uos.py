"""3DTK ``uos`` export: one ``scanNNN.3d`` + ``scanNNN.pose`` per profile.

3DTK (slam6D, show, ...) reads a folder of scans with ``-f uos``: ``scanNNN.3d`` holds one
point per line, ``x y z`` in the scan's local frame, and ``scanNNN.pose`` the scan pose as
``x y z`` then ``rx ry rz``. Its conventions (3DTK ``src/scanio/scan_io_uos.cc`` and
``slam6d/globals.icc`` ``EulerToMatrix4``):

- units centimetres, angles degrees;
- a left-handed frame: x right, y up, z forward;
- the pose rotation is R = Rx(rx) · Ry(ry) · Rz(rz), and a local point p goes to the global
  frame as R p + t (EulerToMatrix4 fills a column-major matrix whose first row is
  (cy cz, -cy sz, sy), which is the first row of Rx Ry Rz);
- numbering is ``scan%03d`` counted from 0 (3DTK's -s / -e pick the range).

Conversion from our right-handed metric frames (DESIGN.md): a point (x, y, z) in metres
becomes (−100 y, 100 z, 100 x) centimetres, i.e. p_L = 100 C p_R with

    C = [[0, −1, 0],
         [0,  0, 1],
         [1,  0, 0]]   (det C = −1: a reflection, which is what turns the handedness).

A pose T_world_scan = (R, t) acts as p_world = R p_scan + t, so in 3DTK's frame
p_L,world = C R Cᵀ p_L,scan + 100 C t: the rotation written is R_L = C R Cᵀ (a proper rotation
again, det = +1) and the translation t_L = 100 C t. The Euler angles are those of R_L in the
Rx·Ry·Rz convention (:func:`slam.se3.euler_xyz_from_R`).

The scan frame of profile n is the sensor pose at its stamp (trajectory pose n); points built
with per-beam poses are expressed in that frame, so the export reproduces the world points
exactly whatever the pose mode. Digits: coordinates ``%.6f`` cm (1e-8 m), pose translations
``%.9f`` cm, angles ``%.12f`` degrees.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from slam import se3
from slam.errors import InputError
from slam.io.outdir import write_json
from slam.types import Survey

#: right-handed metric -> 3DTK left-handed axes (without the factor 100)
C_RH_TO_LH = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
CM_PER_M = 100.0


def pose_to_uos(T_world_scan: np.ndarray) -> np.ndarray:
    """(N, 4, 4) right-handed metric poses -> (N, 6) 3DTK pose values: x y z [cm], rx ry rz [deg]."""
    T = np.asarray(T_world_scan, dtype=float).reshape(-1, 4, 4)
    C = C_RH_TO_LH
    R_L = np.einsum("ij,njk,lk->nil", C, T[:, :3, :3], C)
    t_L = CM_PER_M * T[:, :3, 3] @ C.T
    return np.column_stack([t_L, np.rad2deg(se3.euler_xyz_from_R(R_L))])


def pose_from_uos(values: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_to_uos`: (N, 6) -> (N, 4, 4) right-handed metric poses."""
    v = np.asarray(values, dtype=float).reshape(-1, 6)
    C = C_RH_TO_LH
    R_L = se3.R_from_euler_xyz(np.deg2rad(v[:, 3:]))
    R = np.einsum("ji,njk,kl->nil", C, R_L, C)
    t = (v[:, :3] / CM_PER_M) @ C  # C^T t_L
    return se3.make_T(R, t)


def points_to_uos(p_m: np.ndarray) -> np.ndarray:
    """(P, 3) right-handed metres -> (P, 3) 3DTK left-handed centimetres."""
    return CM_PER_M * np.asarray(p_m, dtype=float) @ C_RH_TO_LH.T


def points_from_uos(p_cm: np.ndarray) -> np.ndarray:
    """(P, 3) 3DTK left-handed centimetres -> (P, 3) right-handed metres."""
    return (np.asarray(p_cm, dtype=float) / CM_PER_M) @ C_RH_TO_LH


def write_uos(out_dir: Path | str, survey: Survey, reflectance: bool = False) -> int:
    """Write the 3DTK export of ``survey`` into ``out_dir`` (created if missing).

    Parameters
    ----------
    out_dir : folder for ``scan000.3d``, ``scan000.pose``, ... and ``uos.json`` (profile ids of
        the scan numbers, units); commands wrap it in an atomic output folder.
    survey : the survey; every profile is one scan, also one without valid points.
    reflectance : append the intensity as a 4th column (read it with 3DTK's ``-f uosr``).

    Returns
    -------
    the number of scans written.
    """
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    cloud = survey.points_world()
    T = survey.trajectory.T_world_sensor
    N = len(survey)
    # profile rows of the points (points_world lists them profile by profile)
    ids = survey.profiles.profile_id
    row = np.searchsorted(ids, cloud.profile) if len(ids) and np.all(np.diff(ids) > 0) else None
    if row is None:
        lut = {int(v): i for i, v in enumerate(ids.tolist())}
        row = np.array([lut[int(v)] for v in cloud.profile.tolist()], dtype=np.int64)
    p_local = se3.transform_points(se3.inv_T(T)[row], cloud.xyz_m) if len(cloud) else np.zeros((0, 3))
    p_L = points_to_uos(p_local)
    poses = pose_to_uos(T) if N else np.zeros((0, 6))
    bounds = np.searchsorted(row, np.arange(N + 1))
    for n in range(N):
        a, b = int(bounds[n]), int(bounds[n + 1])
        if reflectance:
            vals = np.column_stack([p_L[a:b], cloud.intensity[a:b].astype(float)])
            fmt = "%.6f %.6f %.6f %.6f\n"
        else:
            vals = p_L[a:b]
            fmt = "%.6f %.6f %.6f\n"
        (d / f"scan{n:03d}.3d").write_text((fmt * (b - a)) % tuple(vals.ravel().tolist()))
        x = poses[n]
        (d / f"scan{n:03d}.pose").write_text(f"{x[0]:.9f} {x[1]:.9f} {x[2]:.9f}\n{x[3]:.12f} {x[4]:.12f} {x[5]:.12f}\n")
    from slam.io.survey_io import _runs

    write_json(
        d / "uos.json",
        {
            "format": "3DTK uos" + ("r" if reflectance else ""),
            "units": "centimetres, degrees; left-handed x right, y up, z forward; R = Rx Ry Rz",
            "n_scans": N,
            "profile_id_runs": _runs(ids),
            "stamps_s": [float(s) for s in survey.profiles.stamps_s],
        },
    )
    return N


_SCAN_RE = re.compile(r"^scan(\d{3,})\.3d$")
_HEADER_RE = re.compile(r"^\d+ x \d+\s*$")  # old uos files start with "W x H"


def read_uos(in_dir: Path | str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Read a 3DTK uos folder back into right-handed metres.

    Returns
    -------
    list, in scan-number order, of (T_world_scan (4, 4), points_local_m (P, 3)); the world
    points are ``transform_points(T_world_scan, points_local_m)``.
    """
    d = Path(in_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder")
    scans = sorted(((int(m.group(1)), f) for f in d.iterdir() if (m := _SCAN_RE.match(f.name))), key=lambda x: x[0])
    if not scans:
        raise InputError(f"{d}: no scanNNN.3d files")
    out = []
    for _num, f in scans:
        pose_file = f.with_suffix(".pose")
        if not pose_file.exists():
            raise InputError(f"{f}: no matching {pose_file.name}")
        try:
            pv = np.array(pose_file.read_text().split(), dtype=float)
        except ValueError:
            raise InputError(f"{pose_file}: not 6 numbers") from None
        if pv.shape != (6,):
            raise InputError(f"{pose_file}: expected 6 numbers (x y z rx ry rz), found {pv.size}")
        lines = f.read_text().splitlines()
        if lines and _HEADER_RE.match(lines[0]):
            lines = lines[1:]
        lines = [ln for ln in lines if ln.strip()]
        if lines:
            try:
                rows = [ln.split()[:3] for ln in lines]
                pts = np.array(rows, dtype=float)
            except ValueError:
                raise InputError(f"{f}: every line must start with 3 numbers x y z") from None
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise InputError(f"{f}: every line must start with 3 numbers x y z")
        else:
            pts = np.zeros((0, 3))
        out.append((pose_from_uos(pv)[0], points_from_uos(pts)))
    return out
