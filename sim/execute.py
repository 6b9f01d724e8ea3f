"""Execution of a planned joint trajectory in pybullet (DIRECT mode).

The planner's joint samples are interpolated (cubic spline) to the controller rate; pybullet's
joint position controller tracks them with velocity feed-forward while the dynamics (gravity,
inertia of the links of the URDF) act. The joint angles the simulated arm actually reaches are
the truth of the whole benchmark: RSI samples them, the scanner pose comes from them.

pybullet steps one sample after the other (about 30 us per 1 kHz step with the motor command
and the state read-out, all under the GIL), so a full program costs seconds on one core.
:func:`start_execution` can run that loop in a child process that publishes the rows of joint
angles as they are computed, so that the laser is simulated on the other core meanwhile; the
rows are the same bytes whichever way the loop runs (one function computes them).
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robots.errors import RobotError

#: rows of joint angles between two publications of the child's progress (0.5 s of motion)
PUBLISH_EVERY = 500


@dataclass(frozen=True)
class ArmTruth:
    """Actual joint angles of the executed program.

    stamps_s : (K,) seconds from the start of the recording, at the controller rate.
    q_rad : (K, J) actual joint angles, radians.
    tracking_error_max_rad : largest |actual - planned| over the run, radians.
    """

    stamps_s: np.ndarray
    q_rad: np.ndarray
    tracking_error_max_rad: float


@dataclass(frozen=True)
class _Gains:
    position_gain: float = 0.6
    velocity_gain: float = 1.0
    max_force_scale: float = 50.0


def controller_targets(
    stamps_s: np.ndarray, q_plan_rad: np.ndarray, rate_hz: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Controller times (K,), target angles (K, J) and velocities (K, J) of a planned path.

    The cubic spline (clamped: zero velocity at both ends) through the planner's samples,
    evaluated at ``rate_hz`` over [stamps_s[0], stamps_s[-1]].
    """
    from scipy.interpolate import CubicSpline

    if rate_hz < 1000:
        raise RobotError(f"controller rate {rate_hz} Hz is below the required 1 kHz")
    spline = CubicSpline(stamps_s, q_plan_rad, axis=0, bc_type="clamped")
    n = int(np.floor((stamps_s[-1] - stamps_s[0]) * rate_hz + 1e-9)) + 1
    t = stamps_s[0] + np.arange(n) / rate_hz
    return t, spline(t), spline(t, 1)


def _track(
    urdf: str,
    arm_name: str,
    joint_names: tuple[str, ...],
    q_target: np.ndarray,
    qd_target: np.ndarray,
    q_out: np.ndarray,
    rate_hz: float,
    gains: _Gains,
    publish: Callable[[int], None],
) -> None:
    """The pybullet loop: writes the actual angles of step k into ``q_out[k]`` (K, J).

    ``publish(m)`` is called whenever rows [0, m) are final (every :data:`PUBLISH_EVERY` rows
    and at the end). The one implementation behind both ways of running the arm.
    """
    import pybullet as pb

    n = len(q_target)
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setTimeStep(1.0 / rate_hz, physicsClientId=cid)
        pb.setPhysicsEngineParameter(numSubSteps=0, physicsClientId=cid)
        body = pb.loadURDF(urdf, useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        names = {
            pb.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
            for j in range(pb.getNumJoints(body, physicsClientId=cid))
        }
        missing = [nm for nm in joint_names if nm not in names]
        if missing:
            raise RobotError(f"pybullet model of {arm_name} lacks joints {missing}")
        idx = [names[nm] for nm in joint_names]
        for j, q0 in zip(idx, q_target[0]):
            pb.resetJointState(body, j, float(q0), 0.0, physicsClientId=cid)
            pb.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=cid)
        J = len(idx)
        forces = [100.0 * gains.max_force_scale] * J
        kp = [gains.position_gain] * J
        kd = [gains.velocity_gain] * J
        q_out[0] = q_target[0]
        set_motors = pb.setJointMotorControlArray
        step = pb.stepSimulation
        get_states = pb.getJointStates
        mode = pb.POSITION_CONTROL
        # the loop runs at pybullet's own step cost: Python lists in, rows kept as lists and
        # written to q_out once per publication (a numpy row per step costs ~10 % of the loop)
        targets, velocities = q_target.tolist(), qd_target.tolist()
        rows: list[list[float]] = []
        k0 = 1
        for k in range(1, n):
            set_motors(
                body,
                idx,
                mode,
                targetPositions=targets[k],
                targetVelocities=velocities[k],
                positionGains=kp,
                velocityGains=kd,
                forces=forces,
                physicsClientId=cid,
            )
            step(physicsClientId=cid)
            rows.append([s[0] for s in get_states(body, idx, physicsClientId=cid)])
            if k % PUBLISH_EVERY == 0:
                q_out[k0 : k + 1] = rows
                rows, k0 = [], k + 1
                publish(k + 1)
        if rows:
            q_out[k0:n] = rows
        publish(n)
    finally:
        pb.disconnect(physicsClientId=cid)


def execute(
    arm,
    stamps_s: np.ndarray,
    q_plan_rad: np.ndarray,
    rate_hz: float = 1000.0,
    position_gain: float = 0.6,
    velocity_gain: float = 1.0,
    max_force_scale: float = 50.0,
    progress: Callable[[float], None] | None = None,
) -> ArmTruth:
    """Track ``q_plan_rad`` (M,J) given at ``stamps_s`` (M,) with pybullet position control.

    Parameters
    ----------
    arm : robots.Arm
    stamps_s : (M,) increasing planner times, seconds.
    q_plan_rad : (M, J) planned joint angles, radians.
    rate_hz : controller and physics rate (>= 1000 Hz).
    position_gain, velocity_gain : pybullet's POSITION_CONTROL gains.
    max_force_scale : motor force limit, in multiples of a nominal 100 N m.
    progress : optional callback receiving the fraction done.

    Returns
    -------
    ArmTruth at ``rate_hz`` covering [stamps_s[0], stamps_s[-1]].
    """
    with start_execution(
        arm,
        stamps_s,
        q_plan_rad,
        rate_hz,
        parallel=False,
        gains=_Gains(position_gain, velocity_gain, max_force_scale),
        progress=progress,
    ) as run:
        return run.result()


#: environment variable: "0" keeps the arm in the calling process, "1" always starts the child
#: (unset: a child when there is a second core). A sweep's pool or Dask workers set "0": their
#: cells already fill every core.
ARM_PROCESS_ENV = "CTBENCH_ARM_PROCESS"


def can_run_in_child() -> bool:
    """Whether the arm runs in a child process by default (see :data:`ARM_PROCESS_ENV`)."""
    v = os.environ.get(ARM_PROCESS_ENV, "").strip()
    if v in ("0", "1"):
        return v == "1"
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return cores >= 2


class Execution:
    """A running (or finished) execution of a planned path; see :func:`start_execution`.

    Attributes
    ----------
    stamps_s : (K,) controller times, known before the first step.
    parallel : whether the loop runs in a child process.
    """

    def __init__(
        self,
        arm,
        stamps_s,
        q_plan_rad,
        rate_hz,
        parallel: bool,
        gains: _Gains,
        progress: Callable[[float], None] | None,
    ) -> None:
        self.stamps_s, self._q_target, qd_target = controller_targets(
            np.asarray(stamps_s, float), np.asarray(q_plan_rad, float), rate_hz
        )
        self.parallel = bool(parallel)
        self._progress = progress
        self._n = len(self.stamps_s)
        self._done = 0
        self._proc = None
        self._dir: Path | None = None
        self._t_start = time.perf_counter()
        self.wall_s: float | None = None
        J = self._q_target.shape[1]
        args = (str(arm.pybullet_urdf()), arm.name, tuple(arm.joint_names))
        if not self.parallel:
            self._q = np.empty((self._n, J))
            _track(*args, self._q_target, qd_target, self._q, rate_hz, gains, self._publish_local)
            self.wall_s = time.perf_counter() - self._t_start
            return
        # the child reads the targets and writes the angles through files mapped in memory
        # (tmpfs where there is one): no copy, nothing to pickle. It is a fresh interpreter
        # (not multiprocessing), which never re-imports the caller's main module.
        shm = Path("/dev/shm")
        self._dir = Path(
            tempfile.mkdtemp(prefix="ctbench-arm-", dir=shm if shm.is_dir() and os.access(shm, os.W_OK) else None)
        )
        np.save(self._dir / "q_target.npy", self._q_target)
        np.save(self._dir / "qd_target.npy", qd_target)
        self._mm = np.lib.format.open_memmap(self._dir / "q.npy", mode="w+", dtype=np.float64, shape=(self._n, J))
        self._q = self._mm.view(np.ndarray)
        (self._dir / "job.json").write_text(
            json.dumps(
                {
                    "urdf": args[0],
                    "arm": args[1],
                    "joints": list(args[2]),
                    "rate_hz": rate_hz,
                    "gains": [gains.position_gain, gains.velocity_gain, gains.max_force_scale],
                    "parent": os.getpid(),
                }
            )
        )
        r, w = os.pipe()
        # this very package first on the path: `python -c` would put the working directory
        # there, and another checkout's sim/ in it would be imported instead
        root = str(Path(__file__).resolve().parents[1])
        code = "import sys; sys.path.insert(0, sys.argv[1]); from sim.execute import _child; _child(sys.argv[2], int(sys.argv[3]))"
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, root, str(self._dir), str(w)],
                pass_fds=(w,),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
            )
        except BaseException:
            os.close(r)
            raise
        finally:
            os.close(w)
        os.set_blocking(r, False)
        self._pipe = r
        self._buf = b""
        self._error: str | None = None
        self._eof = False

    def _publish_local(self, m: int) -> None:
        self._done = m
        if self._progress is not None:
            self._progress(m / self._n)

    def _poll(self, timeout_s: float) -> None:
        """Read the child's messages ("<rows done>" or "E <message>" lines) for up to timeout_s."""
        if self._eof:
            return
        ready, _, _ = select.select([self._pipe], [], [], timeout_s)
        if not ready:
            return
        chunk = os.read(self._pipe, 65536)
        if not chunk:
            self._eof = True
            return
        *lines, self._buf = (self._buf + chunk).split(b"\n")
        for ln in lines:
            if ln.startswith(b"E "):
                self._error = ln[2:].decode("utf-8", "replace")
            elif ln:
                m = int(ln)
                if m > self._done:
                    self._done = m
                    if self._progress is not None:
                        self._progress(m / self._n)

    def rows(self, k: int) -> np.ndarray:
        """Block until rows [0, k) of the actual joint angles (K, J) are final; return them."""
        k = min(int(k), self._n)
        while self._done < k:
            if self._eof:
                self._raise_child_error()
            self._poll(0.05)
        return self._q[:k]

    def _raise_child_error(self) -> None:
        code = self._proc.wait()
        if self._error is not None:
            kind, _, text = self._error.partition(": ")
            raise RobotError(text if kind == "RobotError" else f"pybullet execution failed: {self._error}")
        raise RobotError(
            f"the pybullet process of the arm ended (exit code {code}) after {self._done} of {self._n} steps"
        )

    def result(self) -> ArmTruth:
        """The whole truth (waits for the last step)."""
        q = self.rows(self._n)
        if self.parallel:
            q = np.array(q)  # out of the mapped file, which is removed on close
            if self.wall_s is None:
                self.wall_s = time.perf_counter() - self._t_start
            self._proc.wait()
        err = float(np.max(np.abs(q - self._q_target)))
        return ArmTruth(stamps_s=self.stamps_s, q_rad=q, tracking_error_max_rad=err)

    def close(self) -> None:
        """Stop the child (if still running) and remove its files."""
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.terminate()
            self._proc.wait()
            os.close(self._pipe)
            self._proc = None
        if self._dir is not None:
            self._q = self._mm = None
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __enter__(self) -> Execution:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_execution(
    arm,
    stamps_s: np.ndarray,
    q_plan_rad: np.ndarray,
    rate_hz: float = 1000.0,
    *,
    parallel: bool | None = None,
    gains: _Gains | None = None,
    progress: Callable[[float], None] | None = None,
) -> Execution:
    """Execute a planned path (see :func:`execute`), in a child process when ``parallel``.

    ``parallel=None`` runs in a child when :func:`can_run_in_child`. Without a child the loop
    runs to its end before this returns. Use the result as a context manager (it stops the
    child and removes its files); ``rows(k)`` gives the first k rows as soon as they exist,
    ``result()`` the :class:`ArmTruth`. Either way the angles are the same bytes.
    """
    if parallel is None:
        parallel = can_run_in_child()
    return Execution(arm, stamps_s, q_plan_rad, rate_hz, bool(parallel), gains or _Gains(), progress)


def _child(folder: str, fd: int) -> None:
    """Entry point of the arm's child process: runs :func:`_track` on the files in ``folder``
    and writes "<rows done>" lines (or one "E <error>" line) to the pipe ``fd``."""
    out = os.fdopen(fd, "wb", buffering=0)
    d = Path(folder)
    try:
        job = json.loads((d / "job.json").read_text())
        q_target = np.load(d / "q_target.npy")
        qd_target = np.load(d / "qd_target.npy")
        q = np.load(d / "q.npy", mmap_mode="r+")
        rows = q.view(np.ndarray)  # the same memory; a row store into a memmap costs 4x more
        parent = int(job["parent"])

        def publish(m: int) -> None:
            if os.getppid() != parent:  # the parent died without stopping us: clean up, stop
                shutil.rmtree(d, ignore_errors=True)
                os._exit(1)
            # rows are stored in the shared mapping before this write(2) reports them
            out.write(b"%d\n" % m)

        _track(
            job["urdf"],
            job["arm"],
            tuple(job["joints"]),
            q_target,
            qd_target,
            rows,
            float(job["rate_hz"]),
            _Gains(*job["gains"]),
            publish,
        )
        del rows, q
    except BaseException as e:  # reported to the parent, which raises it there
        msg = f"{type(e).__name__}: {e}".replace("\n", " ")
        try:
            out.write(b"E " + msg.encode("utf-8", "replace") + b"\n")
        finally:
            os._exit(1)
    out.close()
