"""TUM files: round trip precision, determinism, and every malformed input as InputError."""

from fractions import Fraction

import numpy as np
import pytest

from slam import se3
from slam.errors import InputError
from slam.io.tum import format_tum, read_tum, write_tum
from slam.types import Trajectory

from _slam_io_data import EPOCH, random_T


def _traj(n=200, seed=0):
    rng = np.random.default_rng(seed)
    stamps = EPOCH + np.cumsum(rng.uniform(0.001, 0.03, n))
    T = random_T(n, seed, scale=5.0)
    return Trajectory(stamps, T)


def test_round_trip_precision(tmp_path):
    tr = _traj()
    write_tum(tmp_path / "a.tum", tr)
    back = read_tum(tmp_path / "a.tum")
    assert np.array_equal(back.stamps_s, tr.stamps_s)  # %.9f recovers epoch float64 stamps exactly
    assert np.abs(back.positions_m - tr.positions_m).max() <= 0.5e-9 + 1e-15
    dR = np.einsum("nji,njk->nik", tr.T_world_sensor[:, :3, :3], back.T_world_sensor[:, :3, :3])
    assert se3.rotation_angle(dR).max() < 1e-9


def test_epoch_stamp_survives_exactly(tmp_path):
    t = 1496275200.123456789  # the float nearest to this decimal
    tr = Trajectory(np.array([t, t + 0.02]), np.repeat(np.eye(4)[None], 2, axis=0))
    write_tum(tmp_path / "a.tum", tr)
    line = (tmp_path / "a.tum").read_text().splitlines()[0]
    # the printed stamp is the float's exact value rounded to 1 ns
    exact_ns = round(Fraction(t) * 10**9)
    assert line.split()[0] == f"{exact_ns // 10**9}.{exact_ns % 10**9:09d}"
    assert read_tum(tmp_path / "a.tum").stamps_s[0] == t


def test_same_input_same_bytes():
    assert format_tum(_traj(seed=4)) == format_tum(_traj(seed=4))


def test_comments_blank_lines_and_no_final_newline(tmp_path):
    p = tmp_path / "c.tum"
    p.write_text("# t tx ty tz qx qy qz qw\n\n1.0 0 0 0 0 0 0 1\n  # indented comment\n2.0 1 2 3 0 0 0 1")
    tr = read_tum(p)
    assert len(tr) == 2 and np.allclose(tr.positions_m[1], [1, 2, 3])


def test_small_quaternion_deviation_is_normalised(tmp_path):
    p = tmp_path / "n.tum"
    q = np.array([0.1, 0.2, 0.3, 0.927]) * 1.003
    p.write_text("1.0 0 0 0 " + " ".join(map(str, q)) + "\n")
    R = read_tum(p).T_world_sensor[0, :3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.allclose(R, se3.R_from_quat_xyzw(q / np.linalg.norm(q)))


@pytest.mark.parametrize(
    "text, match",
    [
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", r"b\.tum:2: expected 8 columns .* found 7"),
        ("1.0 0 0 0 0 0 0 1 9\n", r"b\.tum:1: expected 8 columns .* found 9"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 abc 0 0 0 0 1\n", r"b\.tum:2: 'abc' is not a number"),
        ("1.0 0 0 0 0 0 0 0\n", r"b\.tum:1: zero quaternion"),
        ("1.0 0 0 0 0 0 0 2\n", r"b\.tum:1: quaternion norm 2 is not 1"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n3.0 0 0 0", r"b\.tum:3: truncated last line \(4 of 8 columns"),
        ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", r"b\.tum:2: stamp 1\.000000000 s is not after the previous one"),
        ("2.0 0 0 0 0 0 0 1\n# c\n1.0 0 0 0 0 0 0 1\n", r"b\.tum:3: stamp .* line 1\)"),
        ("1.0 nan 0 0 0 0 0 1\n", r"b\.tum:1: NaN or infinite"),
        ("# only a comment\n", r"b\.tum: no poses"),
        ("", r"b\.tum: no poses"),
    ],
)
def test_malformed(tmp_path, text, match):
    p = tmp_path / "b.tum"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        read_tum(p)


def test_missing_binary_and_folder(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_tum(tmp_path / "none.tum")
    (tmp_path / "bin.tum").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(InputError, match="not a text file"):
        read_tum(tmp_path / "bin.tum")
    with pytest.raises(InputError, match="is a folder"):
        read_tum(tmp_path)


def test_empty_allowed_when_asked(tmp_path):
    (tmp_path / "e.tum").write_text("")
    assert len(read_tum(tmp_path / "e.tum", allow_empty=True)) == 0
