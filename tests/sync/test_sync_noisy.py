"""slam.sync with the LMS141's default range noise (issue 3): the delay within 1 ms on the truth.

Short (--time-scale 0.1) noisy simulations of the three programs, a seed the benchmark does not use.
The RSI delay is applied to the recorded joint stamps, which is what the simulator does
(``RSI stamp = true sample time + rsi_delay``, sim/clocks.py). One delay per program keeps the file
short; benchmarks/bench_cloud.py covers every program x delay x noise at both time scales.
"""

import json

import numpy as np
import pytest

import robots
from slam.assemble import AssembleOptions, assemble
from slam.io.bag import read_recording
from slam.sync import WholeMotionOptions, fit_whole_motion

from _sync_common import delayed, simulate_short

CASES = {"x": 17.3, "circle": 36.0, "multiline": 100.0}


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    out = {}
    for prog, d in simulate_short(tmp_path_factory.mktemp("sync_noisy"), CASES, seed=11, noise="default").items():
        out[prog] = (read_recording(d), json.loads((d / "dataset.json").read_text())["truth"])
    return out


@pytest.mark.parametrize("prog", list(CASES))
def test_noisy_delay_within_1ms(noisy, prog):
    rec, truth = noisy[prog]
    delay = CASES[prog] / 1e3
    s = assemble(delayed(rec, delay), AssembleOptions()).sync
    true = truth["arm_behind_laser_s"] + delay
    err = s.rsi_delay_s - true
    assert s.method == "fit"
    assert "whole_s" in s.estimates and s.counts["whole_residuals"] > 1000
    assert abs(err) < 1e-3
    # the reported uncertainty is honest (covers the error) and informative (well below a ms)
    assert 0 < s.uncertainty_s < 1e-3
    assert abs(err) < 4 * s.uncertainty_s


def test_whole_motion_converges_from_a_few_ms_off(noisy):
    """Stage 4 alone, started 6 ms off on the noisy X (whose ends alone are good to a few ms only)."""
    rec, truth = noisy["x"]
    arm = robots.load_arm(rec.robot)
    js = rec.joints
    T_bs = arm.fk(js.q_rad) @ rec.T_flange_sensor
    mv = truth["moving_interval_s"]
    true = truth["arm_behind_laser_s"]
    wf = fit_whole_motion(
        rec.profiles, js.stamps_s, T_bs, true + 6e-3, (mv[0] - 0.3, mv[1] + 0.3), WholeMotionOptions()
    )
    assert wf is not None and wf.converged
    assert abs(wf.delta_s - true) < 1e-3
    assert 0 < wf.sigma_s < 1e-3 and np.isfinite(wf.scale_m)
    assert abs(wf.steps_s[0]) > 3e-3  # it did move: the first step takes most of the way
