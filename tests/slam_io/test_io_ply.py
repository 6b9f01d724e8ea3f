"""PLY: own writer/reader round trips, cross-checks with plyfile, malformed files."""

import numpy as np
import plyfile
import pytest

from slam.errors import InputError
from slam.io.ply import read_cloud, read_ply, read_truth_points, write_cloud, write_ply, write_truth_points
from slam.types import PointCloud

from _slam_io_data import EPOCH

ALL_TYPES = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]


def _columns(n=257, seed=0):
    rng = np.random.default_rng(seed)
    cols = {}
    for t in ALL_TYPES:
        dt = np.dtype(t)
        if dt.kind == "f":
            cols[f"c_{t}"] = rng.normal(0, 1e3, n).astype(dt)
        else:
            info = np.iinfo(dt)
            cols[f"c_{t}"] = rng.integers(info.min, info.max, n, endpoint=True, dtype=dt)
    return cols


def _cloud(n=500, seed=1):
    rng = np.random.default_rng(seed)
    return PointCloud(
        xyz_m=rng.normal(0, 10, (n, 3)),
        intensity=rng.uniform(0, 255, n).astype(np.float32),
        profile=np.sort(rng.integers(0, 15000, n)).astype(np.int32),
        beam=rng.integers(0, 541, n).astype(np.int32),
        stamp_s=EPOCH + np.sort(rng.uniform(0, 300, n)),
    )


def test_round_trip_every_type(tmp_path):
    cols = _columns()
    write_ply(tmp_path / "a.ply", cols)
    back = read_ply(tmp_path / "a.ply")
    assert list(back) == list(cols)
    for k in cols:
        assert back[k].dtype == cols[k].dtype and np.array_equal(back[k], cols[k])
    head = (tmp_path / "a.ply").read_bytes()[:200]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n")


def test_plyfile_reads_our_cloud_identically(tmp_path):
    c = _cloud()
    write_cloud(tmp_path / "cloud.ply", c)
    v = plyfile.PlyData.read(str(tmp_path / "cloud.ply"))["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "intensity", "profile", "beam", "time"]
    assert [p.val_dtype for p in v.properties] == ["f8", "f8", "f8", "f4", "i4", "i4", "f8"]
    assert np.array_equal(np.column_stack([v["x"], v["y"], v["z"]]), c.xyz_m)
    assert np.array_equal(v["intensity"], c.intensity)
    assert np.array_equal(v["profile"], c.profile) and np.array_equal(v["beam"], c.beam)
    assert np.array_equal(v["time"], c.stamp_s)
    back = read_cloud(tmp_path / "cloud.ply")
    for f in ("xyz_m", "intensity", "profile", "beam", "stamp_s"):
        assert np.array_equal(getattr(back, f), getattr(c, f))


@pytest.mark.parametrize("mode", ["ascii", "big", "little"])
def test_we_read_plyfile_output_identically(tmp_path, mode):
    cols = _columns(50)
    rec = np.empty(50, dtype=[(k, v.dtype) for k, v in cols.items()])
    for k, v in cols.items():
        rec[k] = v
    el = plyfile.PlyElement.describe(rec, "vertex")
    faces = np.array([([0, 1, 2],), ([3, 4, 5],)], dtype=[("vertex_indices", "i4", (3,))])
    face_el = plyfile.PlyElement.describe(faces, "face")
    kw = {"text": True} if mode == "ascii" else {"byte_order": ">" if mode == "big" else "<"}
    plyfile.PlyData([el, face_el], **kw).write(str(tmp_path / "p.ply"))
    back = read_ply(tmp_path / "p.ply")
    for k in cols:
        if mode == "ascii" and cols[k].dtype.kind == "f":
            assert np.allclose(back[k], cols[k], rtol=1e-6)  # plyfile prints floats with limited digits
        else:
            assert np.array_equal(back[k], cols[k]), k


def test_type_aliases_and_elements_before_vertex(tmp_path):
    n = 3
    head = (
        b"ply\r\nformat binary_little_endian 1.0\r\ncomment made by hand\r\nobj_info x\r\n"
        b"element camera 1\r\nproperty float32 fx\r\nproperty uint8 id\r\n"
        b"element vertex 3\r\nproperty float64 x\r\nproperty int32 k\r\nproperty uint16 u\r\nend_header\r\n"
    )
    cam = np.array([(500.0, 7)], dtype=[("fx", "<f4"), ("id", "u1")]).tobytes()
    v = np.array([(1.5, -3, 9), (2.5, 4, 10), (3.5, 5, 11)], dtype=[("x", "<f8"), ("k", "<i4"), ("u", "<u2")])
    (tmp_path / "h.ply").write_bytes(head + cam + v.tobytes())
    back = read_ply(tmp_path / "h.ply")
    assert np.array_equal(back["x"], [1.5, 2.5, 3.5]) and np.array_equal(back["k"], [-3, 4, 5])
    assert back["u"].dtype == np.uint16 and len(back["u"]) == n


def test_cloudcompare_scalar_names_and_optional_intensity(tmp_path):
    c = _cloud(20)
    write_ply(
        tmp_path / "cc.ply",
        {
            "x": c.xyz_m[:, 0],
            "y": c.xyz_m[:, 1],
            "z": c.xyz_m[:, 2],
            "scalar_profile": c.profile.astype(np.float32),
            "scalar_beam": c.beam.astype(np.float32),
            "scalar_time": c.stamp_s,
        },
    )
    back = read_cloud(tmp_path / "cc.ply")
    assert np.array_equal(back.profile, c.profile) and np.all(back.intensity == 0)


def test_truth_points_round_trip(tmp_path):
    c = _cloud(100)
    write_truth_points(tmp_path / "t.ply", c.xyz_m, c.profile, c.beam)
    xyz, prof, beam = read_truth_points(tmp_path / "t.ply")
    assert np.array_equal(xyz, c.xyz_m) and np.array_equal(prof, c.profile) and np.array_equal(beam, c.beam)
    v = plyfile.PlyData.read(str(tmp_path / "t.ply"))["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "profile", "beam"]


def test_written_in_blocks_the_bytes_of_one_record_array(tmp_path, monkeypatch):
    import slam.io.ply as ply

    cols = _columns(1003) | {"flag": np.arange(1003) % 3 == 0}
    rec = np.empty(1003, [(k, "<" + ("u1" if v.dtype == bool else v.dtype.str[1:])) for k, v in cols.items()])
    for k, v in cols.items():
        rec[k] = v
    head = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 1003\n"
        + "".join(
            f"property {t} {k}\n"
            for k, t in zip(cols, ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "uchar"])
        )
        + "end_header\n"
    )
    for block in (1, 100, 1 << 20):  # one row, a few rows, everything at a time
        monkeypatch.setattr(ply, "_BLOCK_BYTES", block)
        write_ply(tmp_path / "b.ply", cols)
        assert (tmp_path / "b.ply").read_bytes() == head.encode() + rec.tobytes()


def test_same_input_same_bytes(tmp_path):
    write_cloud(tmp_path / "a.ply", _cloud(seed=5))
    write_cloud(tmp_path / "b.ply", _cloud(seed=5))
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def _good(tmp_path):
    write_cloud(tmp_path / "g.ply", _cloud(10))
    return (tmp_path / "g.ply").read_bytes()


def test_truncated(tmp_path):
    data = _good(tmp_path)
    (tmp_path / "t.ply").write_bytes(data[:-7])
    with pytest.raises(
        InputError, match=r"t\.ply: truncated PLY: 10 vertices need 440 bytes of data, the file has 433"
    ):
        read_ply(tmp_path / "t.ply")
    (tmp_path / "h.ply").write_bytes(data[:60])
    with pytest.raises(InputError, match=r"h\.ply: PLY header has no 'end_header'"):
        read_ply(tmp_path / "h.ply")


@pytest.mark.parametrize(
    "head, match",
    [
        (b"plx\n", r"not a PLY file"),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
            r"unknown PLY type 'quad'",
        ),
        (b"ply\nformat binary_middle_endian 1.0\nend_header\n", r"unknown format"),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n", r"no 'format' line"),
        (
            b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n",
            r"no 'vertex' element \(elements: face\)",
        ),
        (b"ply\nformat ascii 1.0\nelement vertex two\nend_header\n", r"element count 'two' is not an integer"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3\n",
            r"vertex 1 \(data line 2\) has 1 values, expected 2",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n",
            r"2 vertices expected, 1 data lines",
        ),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty int x\nend_header\n1.5\n", r"not valid integers"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nbogus line\nend_header\n1\n",
            r"unknown keyword 'bogus'",
        ),
    ],
)
def test_wrong_header_or_data(tmp_path, head, match):
    (tmp_path / "w.ply").write_bytes(head)
    with pytest.raises(InputError, match=match):
        read_ply(tmp_path / "w.ply")


def test_missing_required_property_lists_existing(tmp_path):
    write_ply(tmp_path / "m.ply", {"x": np.zeros(3), "y": np.zeros(3), "z": np.zeros(3), "beam": np.zeros(3, np.int32)})
    with pytest.raises(
        InputError, match=r"m\.ply: PLY vertex element has no property 'profile' \(it has: x, y, z, beam\)"
    ):
        read_cloud(tmp_path / "m.ply")


def test_missing_file_and_bad_columns(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_ply(tmp_path / "nope.ply")
    with pytest.raises(InputError, match="has 2 values, others 3"):
        write_ply(tmp_path / "x.ply", {"a": np.zeros(3), "b": np.zeros(2)})
    with pytest.raises(InputError, match="dtype int64"):
        write_ply(tmp_path / "x.ply", {"a": np.zeros(3, np.int64)})
