"""PLY point files: our own binary little-endian writer and a reader for what other tools write.

Why not plyfile or trimesh (``benchmarks/bench_io_bag.py --ply``, 7.4 M points of seven columns,
numpy 2.4, plyfile 1.1): plyfile writes the same bytes 1.5 times slower (0.77 vs 0.52 s) and
reads a binary file as fast (0.29 vs 0.30 s, both from the mapped file), but an ascii file 3.5
times slower (4.0 vs 1.1 s for 200,000 vertices, a Python loop over the lines); its errors name
a header line, ours the file and what is wrong (truncated by how many bytes, which property is
missing). trimesh keeps only x y z as the cloud (the other properties in a raw dict).

The writer produces one ``vertex`` element with scalar properties, ``format
binary_little_endian 1.0``, readable by CloudCompare, Open3D, plyfile and MeshLab. The reader
accepts ascii, binary little- and big-endian files, the PLY scalar types under both their
classic names (``char uchar short ushort int uint float double``) and their sized aliases
(``int8 uint8 int16 uint16 int32 uint32 float32 float64``), elements before and after
``vertex`` (skipped; scalar-only before it in binary files), and ``comment`` / ``obj_info``
lines.

Survey clouds (:func:`write_cloud`): ``x y z`` float64 (metres, world frame), ``intensity``
float32, ``profile beam`` int32, ``time`` float64 (seconds). Truth points
(:func:`write_truth_points`): ``x y z`` float64, ``profile beam`` int32.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from slam.errors import InputError
from slam.io.files import first_non_number, open_input
from slam.types import PointCloud

log = logging.getLogger(__name__)

# PLY type name -> numpy base type (without byte order)
_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
# numpy base type -> the classic PLY name we write
_NAMES = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}
_MAX_HEADER = 1 << 16  # a header longer than 64 KiB is not a PLY header
_BLOCK_BYTES = 4 << 20  # the writer interleaves and writes this much at a time (it stays in the cache)


def write_ply(path: Path | str, columns: dict[str, np.ndarray], comments: tuple[str, ...] = ()) -> None:
    """Write one ``vertex`` element with the given scalar columns, binary little-endian.

    Parameters
    ----------
    path : output file (overwritten).
    columns : property name -> (N,) array; the dtype picks the PLY type (int8..uint32,
        float32, float64; bool is written as uchar, int64 is refused). Order is kept.
    comments : header comment lines.

    The records are interleaved and written a block of rows at a time: no copy of the whole
    table, whose fresh pages cost as much as the filling (a 290 MB cloud of 6.7 M points).
    """
    if not columns:
        raise InputError(f"{path}: write_ply needs at least one column")
    n = None
    fields = []
    for name, a in columns.items():
        a = np.asarray(a)
        if not name or any(c.isspace() for c in name):
            raise InputError(f"{path}: PLY property name {name!r} must be non-empty without spaces")
        if a.ndim != 1:
            raise InputError(f"{path}: column {name!r} has shape {a.shape}, need (N,)")
        if n is None:
            n = len(a)
        elif len(a) != n:
            raise InputError(f"{path}: column {name!r} has {len(a)} values, others {n}")
        base = "u1" if a.dtype == bool else a.dtype.str[1:]
        if base not in _NAMES:
            raise InputError(f"{path}: column {name!r} has dtype {a.dtype}, which PLY cannot store")
        fields.append((name, "<" + base))
    assert n is not None
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in comments]
    head.append(f"element vertex {n}")
    head += [f"property {_NAMES[t[1:]]} {name}" for name, t in fields]
    head.append("end_header")
    dtype = np.dtype(fields)
    rows = max(1, _BLOCK_BYTES // dtype.itemsize)
    block = np.empty(min(n, rows), dtype=dtype)
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        for start in range(0, n, rows):
            stop = min(start + rows, n)
            rec = block[: stop - start]
            for name, _ in fields:
                rec[name] = columns[name][start:stop]
            f.write(memoryview(rec).cast("B"))


class _Element:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.props: list[tuple[str, str]] = []  # (name, base type)
        self.has_list = False


def _parse_header(p: Path, data: bytes) -> tuple[str, list[_Element], int]:
    if not data.startswith(b"ply"):
        raise InputError(f"{p}: not a PLY file (it does not start with 'ply')")
    end = data.find(b"end_header", 0, _MAX_HEADER)
    if end < 0:
        raise InputError(f"{p}: PLY header has no 'end_header' line (truncated or not a PLY file)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise InputError(f"{p}: PLY header ends without a newline after 'end_header' (truncated)")
    try:
        head = data[:nl].decode("ascii")
    except UnicodeDecodeError:
        raise InputError(f"{p}: PLY header contains non-ASCII bytes") from None
    lines = [ln.strip() for ln in head.replace("\r", "").split("\n")]
    if lines[0] != "ply":
        raise InputError(f"{p}: not a PLY file (first line {lines[0][:20]!r}, expected 'ply')")
    fmt = None
    elements: list[_Element] = []
    for k, ln in enumerate(lines[1:], start=2):
        parts = ln.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        key = parts[0]
        if key == "format":
            if len(parts) != 3 or parts[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(f"{p}: header line {k}: unknown format {' '.join(parts[1:])[:40]!r}")
            if parts[2] not in ("1.0", "1"):
                raise InputError(f"{p}: header line {k}: unsupported PLY version {parts[2][:10]!r}")
            fmt = parts[1]
        elif key == "element":
            if len(parts) != 3:
                raise InputError(f"{p}: header line {k}: expected 'element NAME COUNT'")
            try:
                cnt = int(parts[2])
            except ValueError:
                raise InputError(f"{p}: header line {k}: element count {parts[2][:20]!r} is not an integer") from None
            if cnt < 0:
                raise InputError(f"{p}: header line {k}: negative element count {cnt}")
            elements.append(_Element(parts[1], cnt))
        elif key == "property":
            if not elements:
                raise InputError(f"{p}: header line {k}: property before any element")
            el = elements[-1]
            if len(parts) == 5 and parts[1] == "list":
                for t in parts[2:4]:
                    if t not in _TYPES:
                        raise InputError(f"{p}: header line {k}: unknown PLY type {t[:20]!r}")
                if _TYPES[parts[2]][0] == "f":
                    raise InputError(f"{p}: header line {k}: list count type {parts[2]!r} must be an integer type")
                el.props.append((parts[4], f"list:{_TYPES[parts[2]]}:{_TYPES[parts[3]]}"))
                el.has_list = True
            elif len(parts) == 3:
                if parts[1] not in _TYPES:
                    raise InputError(
                        f"{p}: header line {k}: unknown PLY type {parts[1][:20]!r} (known: {', '.join(sorted(_TYPES))})"
                    )
                if parts[2] in [n for n, _ in el.props]:
                    raise InputError(f"{p}: header line {k}: property {parts[2]!r} appears twice")
                el.props.append((parts[2], _TYPES[parts[1]]))
            else:
                raise InputError(f"{p}: header line {k}: malformed property line {ln[:60]!r}")
        elif key == "end_header":
            break
        else:
            raise InputError(f"{p}: header line {k}: unknown keyword {key[:20]!r}")
    if fmt is None:
        raise InputError(f"{p}: PLY header has no 'format' line")
    return fmt, elements, nl + 1


def _vertex_index(p: Path, elements: list[_Element]) -> int:
    """Index of the ``vertex`` element, which must hold scalar properties only."""
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InputError(f"{p}: PLY file has no 'vertex' element (elements: {', '.join(names) or 'none'})")
    vertex = elements[names.index("vertex")]
    if vertex.has_list:
        raise InputError(f"{p}: list properties in the vertex element are not supported")
    if not vertex.props:
        raise InputError(f"{p}: the vertex element has no properties")
    return names.index("vertex")


def read_ply(path: Path | str) -> dict[str, np.ndarray]:
    """Read the ``vertex`` element of a PLY file into columns.

    Returns
    -------
    dict property name -> (N,) array in native byte order, in header order.

    Raises
    ------
    InputError for a missing file, a malformed header, no vertex element, list properties in
    the vertex element, or truncated data; the message names the file.
    """
    p = Path(path)
    with open_input(p, "a PLY file") as f:
        head = f.read(_MAX_HEADER + 1024)
        size = os.fstat(f.fileno()).st_size
        fmt, elements, offset = _parse_header(p, head)
        vi = _vertex_index(p, elements)
        vertex = elements[vi]
        if fmt == "ascii":
            f.seek(offset)
            return _read_ascii(p, f.read(), elements, vi)
        order = "<" if fmt == "binary_little_endian" else ">"
        for el in elements[:vi]:
            if el.has_list:
                raise InputError(
                    f"{p}: element {el.name!r} with list properties precedes 'vertex'; not supported in binary files"
                )
            offset += el.count * int(np.dtype([(n, order + t) for n, t in el.props]).itemsize)
        dt = np.dtype([(n, order + t) for n, t in vertex.props])
        need = vertex.count * dt.itemsize
        have = size - offset
        if have < need:
            raise InputError(
                f"{p}: truncated PLY: {vertex.count} vertices need {need} bytes of data, the file has {max(have, 0)}"
            )
        if vertex.count == 0:
            return {n: np.zeros(0, np.dtype(t)) for n, t in vertex.props}
        # each column copied straight from the mapped file: no copy of the whole record array
        try:
            rec = np.memmap(f, dtype=dt, mode="r", offset=offset, shape=(vertex.count,))
        except (OSError, ValueError):  # a file that cannot be mapped
            f.seek(offset)
            rec = np.fromfile(f, dtype=dt, count=vertex.count)
        if len(rec) != vertex.count:
            raise InputError(f"{p}: truncated PLY: {vertex.count} vertices expected, {len(rec)} read")
        return {n: rec[n].astype(rec[n].dtype.newbyteorder("="), copy=True) for n, _ in vertex.props}


def _read_ascii(p: Path, body: bytes, elements: list[_Element], vi: int) -> dict[str, np.ndarray]:
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise InputError(f"{p}: ascii PLY data contains non-ASCII bytes") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    skip = sum(el.count for el in elements[:vi])  # one line per element instance in ascii PLY
    vertex = elements[vi]
    n, ncol = vertex.count, len(vertex.props)
    rows = lines[skip : skip + n]
    if len(rows) < n:
        raise InputError(f"{p}: truncated PLY: {n} vertices expected, {len(rows)} data lines found")
    tokens = " ".join(rows).split()
    if len(tokens) != n * ncol:
        for k, r in enumerate(rows):
            if len(r.split()) != ncol:
                raise InputError(
                    f"{p}: vertex {k} (data line {skip + k + 1}) has {len(r.split())} values, expected {ncol}"
                )
    try:
        vals = np.array(tokens, dtype=float).reshape(n, ncol) if n else np.zeros((0, ncol))
    except ValueError:
        bad = first_non_number(tokens)
        raise InputError(f"{p}: ascii PLY value {bad[:30]!r} is not a number") from None
    out = {}
    for j, (name, t) in enumerate(vertex.props):
        col = vals[:, j]
        if t[0] in "iu":
            info = np.iinfo(np.dtype(t))
            if np.any(col != np.round(col)) or np.any(col < info.min) or np.any(col > info.max):
                raise InputError(f"{p}: ascii PLY property {name!r} ({t}) holds values that are not valid integers")
        out[name] = col.astype(t)
    return out


def _column(p: Path, cols: dict[str, np.ndarray], name: str, required: bool = True) -> np.ndarray | None:
    # CloudCompare exports scalar fields as "scalar_<name>"
    for key in (name, f"scalar_{name}"):
        if key in cols:
            return cols[key]
    if required:
        raise InputError(f"{p}: PLY vertex element has no property {name!r} (it has: {', '.join(cols) or 'none'})")
    return None


def _integer_column(p: Path, a: np.ndarray, name: str) -> np.ndarray:
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise InputError(f"{p}: property {name!r} must hold integers")
    if a.size and (a.min() < np.iinfo(np.int32).min or a.max() > np.iinfo(np.int32).max):
        raise InputError(f"{p}: property {name!r} exceeds the int32 range")
    return a.astype(np.int32, copy=False)


def _xyz(p: Path, cols: dict[str, np.ndarray]) -> np.ndarray:
    x, y, z = (_column(p, cols, c) for c in ("x", "y", "z"))
    xyz = np.empty((len(x), 3))
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = x, y, z
    return xyz


def _read_only(a: np.ndarray, dtype) -> np.ndarray:
    """``a`` as ``dtype``, read-only; no copy when it already is one (the types keep it as it is)."""
    a = np.asarray(a).astype(dtype, copy=False)
    if a.base is not None:
        a = a.copy()
    a.setflags(write=False)
    return a


def write_cloud(path: Path | str, cloud: PointCloud) -> None:
    """Write a survey cloud: x y z float64 (m, world), intensity float32, profile beam int32,
    time float64 (s)."""
    write_ply(
        path,
        {  # (views where the dtype is already right: write_ply converts a block at a time)
            "x": cloud.xyz_m[:, 0],
            "y": cloud.xyz_m[:, 1],
            "z": cloud.xyz_m[:, 2],
            "intensity": cloud.intensity.astype(np.float32, copy=False),
            "profile": cloud.profile.astype(np.int32, copy=False),
            "beam": cloud.beam.astype(np.int32, copy=False),
            "time": cloud.stamp_s.astype(np.float64, copy=False),
        },
        comments=("ctbench survey cloud: metres, robot base frame; profile = /scan message index",),
    )


def read_cloud(path: Path | str) -> PointCloud:
    """Read a survey cloud written by :func:`write_cloud` (or by another tool with the same
    properties; ``scalar_<name>`` as CloudCompare exports is accepted, ``intensity`` is optional).

    Requires x y z, profile, beam, time. Returns a :class:`PointCloud`.
    """
    p = Path(path)
    cols = read_ply(p)
    xyz = _xyz(p, cols)
    profile = _integer_column(p, _column(p, cols, "profile"), "profile")
    beam = _integer_column(p, _column(p, cols, "beam"), "beam")
    t = _column(p, cols, "time")
    if t.dtype != np.float64 and t.size and np.nanmax(np.abs(t)) > 1e5:
        log.warning("%s: 'time' is stored as %s; epoch stamps lose precision in it", p, t.dtype)
    inten = _column(p, cols, "intensity", required=False)
    if inten is None:
        inten = np.zeros(len(xyz), np.float32)
    if not np.all(np.isfinite(xyz)):
        raise InputError(f"{p}: NaN or infinite coordinates")
    if not np.all(np.isfinite(t)):
        raise InputError(f"{p}: NaN or infinite 'time' values")
    return PointCloud(
        xyz_m=_read_only(xyz, np.float64),
        intensity=_read_only(inten, np.float32),
        profile=_read_only(profile, np.int32),
        beam=_read_only(beam, np.int32),
        stamp_s=_read_only(t, np.float64),
    )


def write_truth_points(path: Path | str, xyz_m: np.ndarray, profile: np.ndarray, beam: np.ndarray) -> None:
    """Write truth hit points: x y z float64 (m, base frame), profile beam int32."""
    xyz = np.asarray(xyz_m, dtype=np.float64).reshape(-1, 3)
    write_ply(
        path,
        {
            "x": xyz[:, 0],
            "y": xyz[:, 1],
            "z": xyz[:, 2],
            "profile": np.asarray(profile).astype(np.int32),
            "beam": np.asarray(beam).astype(np.int32),
        },
        comments=("ctbench truth points: noise-free hit of every valid beam, metres, robot base frame",),
    )


def read_truth_points(path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read truth points. Returns (xyz_m (P, 3) float64, profile (P,) int32, beam (P,) int32)."""
    p = Path(path)
    cols = read_ply(p)
    xyz = _xyz(p, cols)
    return (
        xyz,
        _integer_column(p, _column(p, cols, "profile"), "profile"),
        _integer_column(p, _column(p, cols, "beam"), "beam"),
    )
