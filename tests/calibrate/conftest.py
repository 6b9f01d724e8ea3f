"""Datasets shared by the calibration tests (simulated once per session)."""

import pytest

from eval.cli import main
from slam.io.bag import read_recording

from _calib_data import INJECTED, make_dataset, truth


@pytest.fixture(scope="session")
def circle(tmp_path_factory):
    """Short Circle (a tenth of the duration, standstills 0.3 s), default noise: (folder, recording, truth)."""
    d = make_dataset(
        tmp_path_factory.mktemp("calds") / "circle", "circle", calib_error=INJECTED, rsi_delay_ms=23.0, seed=4
    )
    return d, read_recording(d), truth(d)


@pytest.fixture(scope="session")
def calibrated(circle, tmp_path_factory):
    """``ctbench calibrate`` of the shared Circle from the nominal mount and zero offsets (half the
    samples of the default budget, for time): its folder."""
    out = tmp_path_factory.mktemp("calout") / "cal"
    assert (
        main(
            [
                "calibrate",
                str(circle[0]),
                "--out",
                str(out),
                "--param",
                "max_samples=80000",
                "--param",
                "coarse_samples=40000",
            ]
        )
        == 0
    )
    return out
