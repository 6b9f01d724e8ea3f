"""The calibration file's optional fields, the options, and the sweep summary's "after calibration"."""

import json

import numpy as np
import pytest

from slam.calibrate import CalibrateOptions, parse_estimate
from slam.errors import InputError
from slam.io.calib import read_calibration, read_calibration_file, write_calibration

T = np.array([[0.0, -1.0, 0.0, 0.09], [1.0, 0.0, 0.0, -0.012], [0.0, 0.0, 1.0, 0.003], [0, 0, 0, 1.0]])
SIGMA = {"x_m": 3.1e-5, "roll_deg": 0.0021, "time_offset_s": 1.2e-4, "range_offset_m": 2.5e-4}
DET = {"x_m": False, "roll_deg": True, "time_offset_s": True, "range_offset_m": True}


@pytest.mark.parametrize("name", ["c.yaml", "c.json"])
def test_round_trip_with_every_optional_field(tmp_path, name):
    p = tmp_path / name
    write_calibration(
        p, "kr16", T, time_offset_s=0.0371234567891234, range_offset_m=-0.0081339, sigma=SIGMA, determined=DET
    )
    f = read_calibration_file(p)
    assert f.robot == "kr16" and np.array_equal(f.T_flange_sensor, T)
    assert f.time_offset_s == 0.0371234567891234 and f.range_offset_m == -0.0081339
    assert f.sigma == SIGMA and f.determined == DET
    robot, T2 = read_calibration(p)  # the robot-and-mount reader reads the full file too
    assert robot == "kr16" and np.array_equal(T2, T)


def test_a_file_with_robot_and_mount_only_stays_valid(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(
        "robot: kr16\nT_flange_sensor:\n  - [1, 0, 0, 0.09]\n  - [0, 1, 0, 0]\n  - [0, 0, 1, 0]\n  - [0, 0, 0, 1]\n"
    )
    f = read_calibration_file(p)
    assert f.time_offset_s is None and f.range_offset_m is None and f.sigma == {} and f.determined == {}
    assert f.T_flange_sensor[0, 3] == 0.09


I4 = np.eye(4).tolist()


@pytest.mark.parametrize(
    "extra, match",
    [
        ({"time_offset_s": "soon"}, r"time_offset_s = 'soon' is not a finite number"),
        ({"range_offset_m": float("nan")}, r"range_offset_m = 'nan' is not a finite number"),
        ({"sigma": {"x_m": -1.0}}, r"sigma.x_m = -1.0 must not be negative"),
        ({"sigma": {"dx": 1.0}}, r"sigma: unknown component 'dx' \(allowed: x_m, y_m"),
        ({"sigma": [1, 2]}, r"'sigma' must be a mapping of components"),
        ({"determined": {"yaw_deg": "yes"}}, r"determined.yaw_deg = 'yes' must be true or false"),
    ],
)
def test_bad_optional_fields_are_named(tmp_path, extra, match):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"robot": "kr16", "T_flange_sensor": I4, **extra}))
    with pytest.raises(InputError, match=match) as e:
        read_calibration_file(p)
    assert str(p) in str(e.value)


def test_writing_an_unknown_component_is_refused(tmp_path):
    with pytest.raises(InputError, match=r"unknown component\(s\) dyaw"):
        write_calibration(tmp_path / "c.yaml", "kr16", T, sigma={"dyaw": 0.1})


def test_estimate_words():
    assert parse_estimate("mount,time,range") == ("x", "y", "z", "roll", "pitch", "yaw", "time", "range")
    assert parse_estimate("range, mount") == ("x", "y", "z", "roll", "pitch", "yaw", "range")
    assert parse_estimate("time,yaw") == ("yaw", "time")
    assert CalibrateOptions(estimate="time").estimate == ("time",)
    for bad, msg in (("", "name at least one"), ("mount,clock", "unknown word 'clock'")):
        with pytest.raises(ValueError, match=msg):
            parse_estimate(bad)


def test_sweep_summary_has_the_after_calibration_column():
    from eval.sweep_plots import summarise

    base = {"status": "ok", "program": "multiline", "sync": "truth", "calib_dx_m": "0", "calib_dyaw_deg": "0"}
    rows = [
        {
            **base,
            "correct": "True",
            "calibrate": "",
            "cloud.c2c_mean_m_before": "0.0115",
            "cloud.c2c_mean_m_after": "0.0102",
        },
        {
            **base,
            "calib_dyaw_deg": "2",
            "correct": "True",
            "calibrate": "",
            "cloud.c2c_mean_m_before": "0.0438",
            "cloud.c2c_mean_m_after": "0.0185",
        },
        {
            **base,
            "calib_dyaw_deg": "2",
            "correct": "False",
            "calibrate": "True",
            "cloud.c2c_mean_m_before": "0.0112",
            "cloud.c2c_mean_m_after": "",
        },
        {
            **base,
            "correct": "False",
            "calibrate": "True",
            "cloud.c2c_mean_m_before": "0.0111",
            "cloud.c2c_mean_m_after": "",
        },
    ]
    lines = summarise(rows)
    assert "no mount error: map error 0.0111 m after calibration" in lines
    assert (
        "calib_dyaw_deg = 2: map error 0.0438 m before, 0.0185 m after correction (58 % absorbed), "
        "0.0112 m after calibration"
    ) in lines
    assert not any(ln.startswith("calib_dx_m") for ln in lines)
