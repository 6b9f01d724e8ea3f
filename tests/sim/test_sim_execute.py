"""The arm's pybullet loop in a child process: the same angles, errors carried over, nothing left."""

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


@pytest.fixture
def made_dirs(monkeypatch):
    """The folders the execution makes for its child (the shared angle buffer), recorded as they
    are made: other tests running at the same time make and remove their own, so a listing of
    /dev/shm before and after says nothing about this test's."""
    import sim.execute as ex

    made: list[Path] = []
    real = ex.tempfile.mkdtemp

    def mkdtemp(*a, **k):
        d = real(*a, **k)
        if Path(d).name.startswith("ctbench-arm-"):
            made.append(Path(d))
        return d

    monkeypatch.setattr(ex.tempfile, "mkdtemp", mkdtemp)
    return made


def _left(made: list[Path]) -> list[Path]:
    return [d for d in made if d.exists()]


def test_the_child_gives_the_same_angles_as_the_loop_in_this_process(made_dirs):
    arm = load_arm("kr16")
    t, q = _plan(arm)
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
    assert made_dirs and not _left(made_dirs)


@dataclass
class _WrongArm:
    """An arm whose joint names the URDF does not have (the child must report it)."""

    name: str = "wrong"
    joint_names: tuple = ("no_such_joint",) * 6
    urdf: str = ""

    def pybullet_urdf(self):
        return self.urdf


def test_an_error_in_the_child_is_raised_here_with_its_message_and_nothing_is_left(made_dirs):
    arm = load_arm("kr16")
    t, q = _plan(arm, 0.5)
    bad = _WrongArm(urdf=str(arm.pybullet_urdf()))
    with pytest.raises(RobotError, match=r"pybullet model of wrong lacks joints \['no_such_joint'"):
        with start_execution(bad, t, q, 1000.0, parallel=True) as run:
            run.result()
    with pytest.raises(RobotError, match=r"pybullet model of wrong lacks joints"):
        start_execution(bad, t, q, 1000.0, parallel=False)
    assert made_dirs and not _left(made_dirs)


def test_leaving_early_stops_the_child_and_removes_its_files(made_dirs):
    arm = load_arm("kr16")
    t, q = _plan(arm, 20.0)  # 20 000 steps: still running when we leave
    with pytest.raises(KeyboardInterrupt):
        with start_execution(arm, t, q, 1000.0, parallel=True) as run:
            run.rows(10)
            proc = run._proc
            raise KeyboardInterrupt
    assert proc.poll() is not None  # stopped, not left running
    assert made_dirs and not _left(made_dirs)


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
