"""Self-calibration on short simulated programs against the simulated truth (issue 16).

The datasets are the programs at a tenth of their duration with the standstills shortened to
0.3 s (0.03 s after scaling: the standstill sync has nothing to work with). Bounds: the full
programs reach (benchmarks/bench_calibrate.py, README) at most about 0.35 mm per translation,
0.01 deg per angle, 0.35 ms of time offset and 0.4 mm of range offset; a tenth of the duration
has a tenth of the data (about three times the noise of every estimate) and, ten times faster,
sparser scan lines on far walls (the mount's component along the roll axis of Circle is seen on
the walls only). The bounds below are three times those figures, with x of Circle six times.
"""

import json

import numpy as np
import pytest

from robots.mount import perturb_mount
from slam import se3
from slam.calibrate import COMPONENTS, CalibrateOptions, CalibrationError, calibrate, mount_components
from slam.io.bag import read_recording

from _calib_data import INJECTED, errors, make_dataset, truth

#: the short programs' bounds (m, rad, s, m), see the module docstring
BOUND = {
    "x": 2.0e-3,
    "y": 1.0e-3,
    "z": 1.0e-3,
    "roll": np.radians(0.03),
    "pitch": np.radians(0.03),
    "yaw": np.radians(0.03),
    "time": 1.0e-3,
    "range": 1.2e-3,
}
#: smaller sample budget for the single-component runs (each takes a few seconds)
FAST = {"max_samples": 60_000, "coarse_samples": 30_000, "coarse_iterations": 4}


def test_combined_error_with_delay_and_range_offset_is_recovered(circle, calibrated):
    # ctbench calibrate from the nominal mount and zero offsets: 12-18 mm, 1.2-2.1 deg, 23 ms and the
    # dataset's range bias to find (the whole result is calibration.json)
    _, _, t = circle
    res = json.loads((calibrated / "calibration.json").read_text())
    assert res["converged"] and not res["warnings"] and res["robot"] == "kr16"
    assert np.allclose(res["T_flange_sensor_initial"], t["T_nominal"])
    est = np.concatenate(
        [
            mount_components(t["T_nominal"], np.array(res["T_flange_sensor"])),
            [res["time_offset_s"], res["range_offset_m"]],
        ]
    )
    for i, c in enumerate(COMPONENTS):
        comp = res["components"][c]
        sigma = comp["sigma"] * (np.pi / 180 if comp["unit"] == "deg" else 1.0)
        err = est[i] - t["components"][i]
        assert comp["determined"], c
        assert abs(err) <= BOUND[c], (c, err, BOUND[c])
        assert abs(err) <= 3.5 * sigma, (c, err, sigma)  # the sigma is honest
    # the surfaces agree far better afterwards
    assert res["residual_scale_after_m"] < 0.5 * res["residual_scale_before_m"]


# each component alone: the initial guess is the truth but for that one component, off by 20 mm,
# 2 deg, 30 ms or 10 mm (the mount in the frame of the true sensor, as calibrate estimates it)
SINGLE = {
    "x": 0.02,
    "y": 0.02,
    "z": 0.02,
    "roll": np.radians(2),
    "pitch": np.radians(2),
    "yaw": np.radians(2),
    "time": 0.03,
    "range": 0.01,
}


@pytest.mark.parametrize("comp", COMPONENTS)
def test_each_component_alone_is_recovered(circle, comp):
    _, rec, t = circle
    i = COMPONENTS.index(comp)
    off = np.zeros(8)
    off[i] = SINGLE[comp]
    T0 = t["T_true"] @ se3.inv_T(perturb_mount(np.eye(4), off[:6]))
    res = calibrate(
        rec,
        CalibrateOptions(estimate=comp, **FAST),
        T_flange_sensor=T0,
        time_offset_s=t["time_s"] - off[6],
        range_offset_m=t["range_m"] - off[7],
    )
    assert res.converged and res.estimated == (comp,) and res.determined[comp]
    got = res.correction[i]
    assert abs(got - off[i]) <= BOUND[comp], (comp, got, off[i])
    assert abs(got - off[i]) <= 3.5 * res.sigma[comp]
    # nothing else moved
    rest = np.delete(
        np.concatenate(
            [
                mount_components(T0, res.T_flange_sensor),
                [res.time_offset_s - t["time_s"] + off[6], res.range_offset_m - t["range_m"] + off[7]],
            ]
        ),
        i,
    )
    assert np.allclose(rest, 0.0, atol=1e-12)


def test_noise_free_recovers_to_a_tenth_of_a_millimetre(tmp_path):
    d = make_dataset(tmp_path / "c", "circle", calib_error=INJECTED, rsi_delay_ms=23.0, seed=4, noise="none")
    t = truth(d)
    res = calibrate(read_recording(d), CalibrateOptions(**FAST))
    assert res.converged
    err = errors(res, t)
    for c in ("x", "y", "z", "range"):
        assert abs(err[c]) <= 1e-4, (c, err[c])
    for c in ("roll", "pitch", "yaw"):
        assert abs(err[c]) <= np.radians(0.005), (c, np.degrees(err[c]))
    assert abs(err["time"]) <= 1e-5


def test_x_reports_what_it_cannot_determine(tmp_path):
    # X does not roll: the mount's translation along the (fixed) roll axis only shifts the whole
    # map, whatever the rest is; the other two translations are seen through the 90 deg turns
    d = make_dataset(tmp_path / "x", "x", calib_error=INJECTED, rsi_delay_ms=23.0, seed=4)
    t = truth(d)
    rec = read_recording(d)
    off = np.array([0.01, 0.01, -0.01, 0, 0, 0])  # the initial guess off in the translations only
    T0 = t["T_true"] @ se3.inv_T(perturb_mount(np.eye(4), off))
    res = calibrate(
        rec,
        CalibrateOptions(estimate="x,y,z"),
        T_flange_sensor=T0,
        time_offset_s=t["time_s"],
        range_offset_m=t["range_m"],
    )
    assert not res.determined["x"] and res.determined["y"] and res.determined["z"]
    assert res.correction[0] == 0.0  # left at the initial value
    assert any("does not determine x" in w for w in res.warnings)
    assert res.sigma["x"] > 0.02  # its sigma says so: about the prior's 50 mm
    for k, c in ((1, "y"), (2, "z")):
        assert abs(res.correction[k] - off[k]) <= 3.5 * res.sigma[c], (c, res.correction[k], off[k], res.sigma[c])
    # everything asked of a motion that determines none of it: one error naming the components
    with pytest.raises(
        CalibrationError,
        match=r"too little motion: it determines none of the components asked "
        r"for \(x, y, z, roll, pitch, yaw, time, range\)",
    ):
        calibrate(rec, CalibrateOptions(**FAST))


def test_too_little_motion_is_a_one_line_error(circle):
    from dataclasses import replace

    from slam.types import JointStream

    _, rec, _ = circle
    # an arm that never moves
    js = rec.joints
    still = replace(rec, joints=JointStream(js.stamps_s, np.repeat(js.q_rad[:1], len(js), axis=0), js.names))
    with pytest.raises(CalibrationError, match=r"too little motion: the sensor moves .* during only 0.0 s"):
        calibrate(still)
    # one second of the recording
    short = replace(rec, profiles=rec.profiles.select(np.arange(50)))
    with pytest.raises(CalibrationError, match=r"too little motion: .* needs at least 3 s of motion"):
        calibrate(short)


def test_a_pose_stream_calibrates_like_the_joints(circle):
    d, _, t = circle
    poses = read_recording(d, joint_topic=None, pose_topic="/rsi/tool_pose")
    assert poses.poses is not None and poses.joints is None
    res = calibrate(poses, CalibrateOptions(**FAST))
    assert res.converged
    err = errors(res, t)
    for c in COMPONENTS:
        assert res.determined[c] and abs(err[c]) <= BOUND[c] and abs(err[c]) <= 3.5 * res.sigma[c], (c, err[c])


def test_the_same_input_gives_the_same_numbers(circle):
    _, rec, t = circle
    runs = [
        calibrate(
            rec, CalibrateOptions(estimate="time", **FAST), T_flange_sensor=t["T_true"], range_offset_m=t["range_m"]
        )
        for _ in range(2)
    ]
    a, b = runs
    assert (
        a.time_offset_s == b.time_offset_s
        and a.sigma == b.sigma
        and np.array_equal(a.residuals_after_m, b.residuals_after_m)
    )
    assert abs(a.time_offset_s - t["time_s"]) <= BOUND["time"]
