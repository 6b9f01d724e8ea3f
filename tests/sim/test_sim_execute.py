"""The arm's pybullet loop in a child process: the same angles, errors carried over, nothing left."""

import glob
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from robots import RobotError, load_arm
from sim.execute import start_execution


def _plan(arm, seconds=1.5):
    """A short joint path: every joint moves by a smooth 0.2 rad bump."""
    t = np.linspace(0.0, seconds, int(seconds * 100) + 1)
    bump = 0.2 * np.sin(np.pi * t / seconds) ** 2
    return t, arm.home_q_rad[None, :] + bump[:, None] * np.linspace(0.5, 1.0, arm.n_joints)[None, :]


def _leftovers():
    dirs = [Path("/dev/shm"), Path(tempfile.gettempdir())]
    return [p for d in dirs for p in glob.glob(str(d / "ctbench-arm-*"))]


def test_the_child_gives_the_same_angles_as_the_loop_in_this_process():
    arm = load_arm("kr16")
    t, q = _plan(arm)
    before = _leftovers()
    with start_execution(arm, t, q, 1000.0, parallel=False) as run:
        serial = run.result()
    with start_execution(arm, t, q, 1000.0, parallel=True) as run:
        assert run.parallel
        first = np.array(run.rows(200))  # the first rows, possibly before the loop has ended
        child = run.result()
    assert np.array_equal(serial.q_rad, child.q_rad)
    assert np.array_equal(first, serial.q_rad[:200])
    assert np.array_equal(serial.stamps_s, child.stamps_s)
    assert serial.tracking_error_max_rad == child.tracking_error_max_rad > 0
    assert _leftovers() == before


@dataclass
class _WrongArm:
    """An arm whose joint names the URDF does not have (the child must report it)."""

    name: str = "wrong"
    joint_names: tuple = ("no_such_joint",) * 6
    urdf: str = ""

    def pybullet_urdf(self):
        return self.urdf


def test_an_error_in_the_child_is_raised_here_with_its_message_and_nothing_is_left():
    arm = load_arm("kr16")
    t, q = _plan(arm, 0.5)
    before = _leftovers()
    bad = _WrongArm(urdf=str(arm.pybullet_urdf()))
    with pytest.raises(RobotError, match=r"pybullet model of wrong lacks joints \['no_such_joint'"):
        with start_execution(bad, t, q, 1000.0, parallel=True) as run:
            run.result()
    with pytest.raises(RobotError, match=r"pybullet model of wrong lacks joints"):
        start_execution(bad, t, q, 1000.0, parallel=False)
    assert _leftovers() == before


def test_leaving_early_stops_the_child_and_removes_its_files():
    arm = load_arm("kr16")
    t, q = _plan(arm, 20.0)  # 20 000 steps: still running when we leave
    before = _leftovers()
    with pytest.raises(KeyboardInterrupt):
        with start_execution(arm, t, q, 1000.0, parallel=True) as run:
            run.rows(10)
            proc = run._proc
            raise KeyboardInterrupt
    assert proc.poll() is not None  # stopped, not left running
    assert _leftovers() == before


def test_the_child_imports_this_package_whatever_the_working_directory_holds(tmp_path, monkeypatch):
    """Run from a folder with another project's sim/ (say, another checkout): the child must not
    import that one (``python -c`` puts the working directory first on the path)."""
    fake = tmp_path / "sim"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "execute.py").write_text("raise ImportError('the wrong sim package')\n")
    monkeypatch.chdir(tmp_path)
    arm = load_arm("kr16")
    t, q = _plan(arm, 0.5)
    with start_execution(arm, t, q, 1000.0, parallel=True) as run:
        child = run.result()
    with start_execution(arm, t, q, 1000.0, parallel=False) as run:
        assert np.array_equal(child.q_rad, run.result().q_rad)
