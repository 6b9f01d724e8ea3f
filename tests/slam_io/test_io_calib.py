"""Calibration files (YAML / JSON): round trip and the errors for malformed content."""

import json

import numpy as np
import pytest

from slam.errors import InputError
from slam.io.calib import read_calibration, write_calibration

from _slam_io_data import random_T


@pytest.mark.parametrize("name", ["c.yaml", "c.yml", "c.json", "c.calib"])
def test_round_trip(tmp_path, name):
    T = random_T(1, seed=7, scale=0.1)[0]
    write_calibration(tmp_path / name, "ur10", T)
    robot, T2 = read_calibration(tmp_path / name)
    assert robot == "ur10" and np.array_equal(T2, T)


def test_hand_written_yaml_with_exponents(tmp_path):
    p = tmp_path / "h.yaml"
    p.write_text(
        "# mount\nrobot: kr16\nT_flange_sensor:\n  - [1, 0, 0, 1e-3]\n  - [0, 1, 0, 0]\n"
        "  - [0, 0, 1, 0.05]\n  - [0, 0, 0, 1]\n"
    )
    robot, T = read_calibration(p)
    assert robot == "kr16" and T[0, 3] == 1e-3 and T[2, 3] == 0.05


def _write(tmp_path, data, name="c.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data) if isinstance(data, (dict, list)) else data)
    return p


I4 = np.eye(4).tolist()


@pytest.mark.parametrize(
    "data, match",
    [
        (
            {"robot": "kr16", "T_flange_sensor": I4, "offset": 1},
            r"unknown key\(s\) offset \(allowed: robot, T_flange_sensor, time_offset_s",
        ),
        ({"robot": "kr16"}, r"missing key\(s\) T_flange_sensor"),
        ({"robot": "kr16", "T_flange_sensor": np.eye(3).tolist()}, r"must be a 4x4 matrix"),
        ({"robot": "kr16", "T_flange_sensor": [[1, 0, 0, 0]] * 3 + [[0, 0, 0]]}, r"must be a 4x4 matrix"),
        (
            {"robot": "kr16", "T_flange_sensor": [[1, 0, 0, "a"]] + I4[1:]},
            r"T_flange_sensor\[0\]\[3\] = 'a' is not a finite number",
        ),
        ({"robot": "kr16", "T_flange_sensor": [[1, 0, 0, True]] + I4[1:]}, r"is not a finite number"),
        ({"robot": "kr16", "T_flange_sensor": (2 * np.eye(4)).tolist()}, r"last row|not a rigid transform"),
        ({"robot": "kr16", "T_flange_sensor": [[1, 0.1, 0, 0]] + I4[1:]}, r"not a rigid transform"),
        ({"robot": "kr16", "T_flange_sensor": np.diag([1, 1, -1, 1.0]).tolist()}, r"det = -1"),
        ({"robot": "kr16", "T_flange_sensor": I4[:3] + [[0, 0, 1, 1]]}, r"last row"),
        ({"robot": 16, "T_flange_sensor": I4}, r"'robot' must be a non-empty string"),
        ([1, 2], r"expected a mapping"),
        ("{not json", r"not valid JSON"),
    ],
)
def test_malformed(tmp_path, data, match):
    with pytest.raises(InputError, match=match):
        read_calibration(_write(tmp_path, data))


def test_bad_yaml_and_missing(tmp_path):
    with pytest.raises(InputError, match=r"not valid YAML"):
        read_calibration(_write(tmp_path, "robot: [unclosed\n", "c.yaml"))
    with pytest.raises(InputError, match=r"calibration file not found"):
        read_calibration(tmp_path / "none.yaml")


def test_not_text_or_a_folder(tmp_path):
    """The shared reader errors (slam.io.files) name the file and what was expected."""
    from slam.io.outdir import read_json

    (tmp_path / "b.yaml").write_bytes(b"robot: kr16\n\xff\xfe")
    with pytest.raises(InputError, match=r"b\.yaml: not a text file \(byte 12 is not UTF-8\); expected a calibration"):
        read_calibration(tmp_path / "b.yaml")
    with pytest.raises(InputError, match=r": is a folder, expected a calibration file \(YAML or JSON\)"):
        read_calibration(tmp_path)
    with pytest.raises(InputError, match=r": is a folder, expected a JSON file"):
        read_json(tmp_path)
    (tmp_path / "d.json").write_bytes(b'{"a": "\xff"}')
    with pytest.raises(InputError, match=r"d\.json: not a text file \(byte 7 is not UTF-8\)"):
        read_json(tmp_path / "d.json")
