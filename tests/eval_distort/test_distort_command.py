"""ctbench distort: writes a survey whose trajectory carries the distortion; clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from eval.cli import main
from slam.io.survey_io import read_survey, write_survey
from slam.types import Profiles, Survey, Trajectory


@pytest.fixture()
def survey_dir(tmp_path):
    n, b = 20, 9
    ang = np.linspace(-2.0, 2.0, b)
    prof = Profiles(
        1000.0 + 0.02 * np.arange(n), np.full((n, b), 3.0, np.float32), np.ones((n, b), np.float32), ang, 1 / 36000
    )
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = np.linspace(0, 1, n)
    d = tmp_path / "in"
    write_survey(d, Survey(prof, Trajectory(prof.stamps_s, T)))
    return d


def test_distort_command_writes_distorted_survey(survey_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["distort", str(survey_dir), "--linear", "z:0.5", "--sine", "yaw:2:3", "--out", str(out)])
    assert rc == 0, capsys.readouterr()
    a, b = read_survey(survey_dir), read_survey(out)
    dz = b.trajectory.positions_m[:, 2] - a.trajectory.positions_m[:, 2]
    tau = (a.profiles.stamps_s - a.profiles.stamps_s[0]) / (a.profiles.stamps_s[-1] - a.profiles.stamps_s[0])
    np.testing.assert_allclose(dz, 0.5 * tau, atol=1e-6)
    # the cloud was re-projected with the distorted poses
    np.testing.assert_allclose(
        b.points_world().xyz_m[:, 2] - a.points_world().xyz_m[:, 2], np.repeat(0.5 * tau, 9), atol=1e-5
    )
    assert (out / "distortion.json").exists()
    # existing output needs --force
    rc = main(["distort", str(survey_dir), "--linear", "z:0.5", "--out", str(out)])
    assert rc == 2 and "--force" in capsys.readouterr().err


def test_distort_command_random_walk_combines(survey_dir, tmp_path, capsys):
    out = tmp_path / "rw"
    rc = main(["distort", str(survey_dir), "--random-walk", "x:0.3:2", "--linear", "x:0.1", "--out", str(out)])
    assert rc == 0, capsys.readouterr()
    a, b = read_survey(survey_dir), read_survey(out)
    dx = b.trajectory.positions_m[:, 0] - a.trajectory.positions_m[:, 0]
    tau = (a.profiles.stamps_s - a.profiles.stamps_s[0]) / (a.profiles.stamps_s[-1] - a.profiles.stamps_s[0])
    walk = dx - 0.1 * tau  # offsets on one axis add
    assert np.abs(walk).max() == pytest.approx(0.3, abs=1e-6)
    assert "random walk x 0.3 m (seed 2)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, msg",
    [
        ([], "at least one"),
        (["--random-walk", "x"], "AXIS:AMP or AXIS:AMP:SEED"),
        (["--linear", "q:1"], "unknown axis"),
        (["--sine", "x:1"], "AXIS:AMP:WAVENUMBER"),
    ],
)
def test_distort_command_errors(survey_dir, tmp_path, capsys, args, msg):
    rc = main(["distort", str(survey_dir), *args, "--out", str(tmp_path / "o")])
    assert rc == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
