"""The simulated rig end to end: program -> IK -> pybullet -> RSI + LMS141 -> dataset folder.

Truth model. pybullet runs at ``control_rate_hz`` (1 kHz); the actual joint angles there are the
truth. Between two controller samples the sensor pose is interpolated (SLERP + linear), which at
1 ms spacing is far below every other error (the wrist turns < 0.7 deg per ms at full a6 speed).
Every beam is cast from the sensor pose at its own time (the arm moves during the 15 ms sweep).
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from robots import ik as robot_ik
from robots import load_arm
from robots.mount import default_T_flange_sensor, perturb_mount
from scenes import load_scene
from sim import lms141
from sim.clocks import ClockConfig, laser_times, sample_rsi
from sim.execute import ArmTruth, can_run_in_child, start_execution
from sim.programs import Program, plan
from slam import se3
from slam.io.bag import write_ros1_bag
from slam.io.outdir import atomic_output_dir, check_output_dir, write_json
from slam.io.ply import write_ply
from slam.io.tum import write_tum
from slam.types import JointStream, PoseStream, Profiles, Trajectory

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]

#: beams per block of the ray computation (its temporaries stay in the cache)
RAYS_BLOCK = 32768


class SimConfig(BaseModel):
    """Everything that determines a simulated dataset (with the seed: the same bytes out)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    program: Program
    time_scale: float = Field(1.0, gt=0, description="multiplies every duration of the program")
    seed: int = Field(0, ge=0)
    scene: str = Field("lab", description="'lab' (procedural laboratory) or a mesh file path")
    robot: str = "kr16"
    noise: lms141.NoiseConfig = Field(default_factory=lms141.NoiseConfig)
    clocks: ClockConfig = Field(default_factory=ClockConfig)
    calib_error: tuple[float, float, float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        description="mount error dx, dy, dz (m), droll, dpitch, dyaw (deg) in the sensor frame",
    )
    plan_rate_hz: float = Field(100.0, ge=20)
    control_rate_hz: float = Field(1000.0, ge=1000)
    chunk_profiles: int = Field(
        500, ge=1, description="profiles per ray-casting chunk (fixed: part of the seeded stream)"
    )

    @field_validator("calib_error")
    @classmethod
    def _finite(cls, v):
        if not all(np.isfinite(v)):
            raise ValueError("calib_error must be 6 finite numbers")
        return v


@dataclass(frozen=True)
class SimResult:
    """What :func:`simulate` wrote and measured."""

    out_dir: Path
    n_profiles: int
    n_profiles_moving: int
    n_joint_samples: int
    n_points: int
    duration_s: float
    timings_s: dict[str, float] = field(default_factory=dict)
    """Wall time (s) of the main thread's stages; with the arm in a child process ``execute`` is
    the child's run, which overlaps ``scan`` and ``arm_wait`` (the scan waiting for the arm)."""
    wall_s: float = 0.0
    """Wall time of the whole simulation, seconds."""


class _PoseTrack(se3.PoseInterpolator):
    """True sensor poses at the controller rate, interpolated to any beam time (vectorised)."""

    def rays(self, t: np.ndarray, d_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins (P,3) and world directions (P,3) of sensor-frame directions (P,3) at times t (P,)."""
        k, a = self.index(t)
        return super().rays(k, a, d_sensor)


class _TrackWindow(se3.PoseInterpolator):
    """Rows [k0, k0 + len) of the true sensor poses of a uniformly sampled truth of n rows.

    Interval and fraction of a time are computed as :class:`_PoseTrack` computes them on the
    whole truth (same origin, step and clipping), so that a window gives the same bytes for the
    times it covers; the laser is simulated window by window while the arm still runs.
    """

    def __init__(self, stamps_s: np.ndarray, T: np.ndarray, k0: int, n_total: int, t0_s: float, dt_s: float):
        super().__init__(stamps_s, T)
        self._k0, self._n, self._t0, self._dt = int(k0), int(n_total), float(t0_s), float(dt_s)

    def global_index(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval (M,) in the whole truth and fraction (M,), as ``_PoseTrack.index``."""
        x = (np.asarray(t_s, dtype=float) - self._t0) / self._dt
        k = np.clip(np.floor(x).astype(np.int64), 0, self._n - 2)
        return k, np.clip(x - k, 0.0, 1.0)

    def index(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k, a = self.global_index(t_s)
        return k - self._k0, a

    def rays(self, k_global: np.ndarray, a: np.ndarray, d_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return super().rays(k_global - self._k0, a, d_sensor)


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("ctbench", "numpy", "scipy", "pin", "pybullet", "trimesh", "embreex", "rosbags"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


@dataclass(frozen=True)
class SimData:
    """A simulated recording in memory, before it is written.

    truth : the arm's actual joint angles at the controller rate; t_first_s : (N,) true
    first-beam time of every profile (simulation time); truth_points_m (P,3) with truth_profile,
    truth_beam (P,): noise-free hit of every valid beam, truth_mixed (P,) bool: its range was
    changed by a mixed pixel (the footprint on two surfaces); T_flange_sensor_true : (4, 4) the
    mount the laser was simulated with. ``track`` (built on first use) gives the true sensor
    pose at any time.
    """

    cfg: SimConfig
    arm_name: str
    scene_name: str
    truth: ArmTruth
    t_first_s: np.ndarray
    profiles: Profiles
    joints: JointStream
    tool: PoseStream
    truth_trajectory: Trajectory
    truth_points_m: np.ndarray
    truth_profile: np.ndarray
    truth_beam: np.ndarray
    truth_mixed: np.ndarray
    T_flange_sensor_true: np.ndarray
    meta: dict
    timings_s: dict

    @functools.cached_property
    def track(self) -> _PoseTrack:
        """True sensor poses at the controller rate, interpolated to any time (SLERP + linear)."""
        arm = load_arm(self.cfg.robot)
        return _PoseTrack(self.truth.stamps_s, arm.fk(self.truth.q_rad) @ self.T_flange_sensor_true)


class _Timer:
    """Wall time per stage of the main thread (a stage may be entered several times)."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}
        self._tick = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.s[name] = self.s.get(name, 0.0) + now - self._tick
        self._tick = now

    def rounded(self) -> dict[str, float]:
        return {k: round(v, 3) for k, v in self.s.items()}


def run_simulation(cfg: SimConfig, progress: Progress | None = None, parallel: bool | None = None) -> SimData:
    """Simulate one recording in memory (see :func:`simulate`, which also writes it).

    ``parallel``: run the arm (pybullet) in a child process while the laser is simulated here
    (None: when :func:`sim.execute.can_run_in_child`). The result is the same either way.
    """
    clock = _Timer()

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    master = np.random.SeedSequence(cfg.seed)
    _rng_reserved, rng_clock, rng_noise, rng_bias = (np.random.default_rng(s) for s in master.spawn(4))
    arm = load_arm(cfg.robot)
    clock.lap("setup")

    # 1. plan and solve the program
    path = plan(cfg.program, cfg.time_scale, cfg.plan_rate_hz)
    q_plan = robot_ik.solve_path(arm, path.T_base_flange, arm.home_q_rad, path.stamps_s)
    clock.lap("ik")
    report("plan", 1.0)

    # 2. execute in pybullet (the actual joint angles are the truth), 3. the laser: every beam
    # from the pose at its own time, window by window of the truth as the arm produces it
    if parallel is None:
        parallel = can_run_in_child()
    # with the arm in a child, the scan's progress is the one to show (it follows the arm's)
    with start_execution(
        arm,
        path.stamps_s,
        q_plan,
        cfg.control_rate_hz,
        parallel=parallel,
        progress=None if parallel else (lambda f: report("execute", f)),
    ) as run:
        clock.lap("execute" if not run.parallel else "arm_start")
        scene = load_scene(cfg.scene, seed=cfg.seed)
        T_fs_nominal = default_T_flange_sensor()
        err = np.asarray(cfg.calib_error, dtype=float)
        T_fs_true = perturb_mount(T_fs_nominal, np.concatenate([err[:3], np.radians(err[3:])]))
        t_truth = run.stamps_s
        angles = lms141.beam_angles_rad()
        B = len(angles)
        beam_dt = lms141.BEAM_DT_S
        t_first, laser_stamps = laser_times(t_truth[-1], (B - 1) * beam_dt, cfg.clocks, rng_clock)
        model = lms141.Lms141Model.from_rng(cfg.noise, rng_bias)
        # with the arm on the other core, one thread here; else the cast overlaps the noise model
        caster = lms141.RayCaster(scene, overlap=not run.parallel)
        clock.lap("setup")
        scan = _scan(cfg, arm, run, T_fs_true, t_first, model, caster, rng_noise, clock, report)
        truth = run.result()
        clock.lap("arm_wait" if run.parallel else "scan")
    arm_wall_s = run.wall_s

    # 4. RSI stream, tool poses by direct kinematics with the nominal model (as the RSI handler)
    rsi = sample_rsi(truth.stamps_s, truth.q_rad, cfg.clocks, rng_clock)
    joints = JointStream(rsi.stamps_s, rsi.q_rad, arm.joint_names)
    tool = PoseStream(rsi.stamps_s, arm.fk(rsi.q_rad))
    profiles = Profiles(
        stamps_s=laser_stamps,
        ranges_m=scan.ranges,
        intensities=scan.intens,
        angles_rad=angles,
        beam_dt_s=beam_dt,
        range_min_m=lms141.RANGE_MIN_M,
        range_max_m=lms141.RANGE_MAX_M,
    )
    truth_traj = Trajectory(laser_stamps, scan.T_first)
    N = len(t_first)
    t0m, t1m = path.moving_interval_s
    moving = (t_first >= t0m) & (t_first + (B - 1) * beam_dt <= t1m)
    clock.lap("streams")

    off = cfg.clocks.laser_clock_offset_s
    meta = {
        "robot": arm.name,
        "T_flange_sensor": T_fs_nominal,
        "program": cfg.program.name,
        "seed": cfg.seed,
        "config": cfg.model_dump(mode="json"),
        "scene": scene.name,
        "counts": {
            "profiles": int(N),
            "profiles_moving": int(moving.sum()),
            "joint_samples": int(len(joints)),
            "points": int(len(scan.points)),
            "beams": int(B),
            # beams whose central ray hit the scene, of them those whose weak return was
            # dropped, and the valid ones whose range a mixed pixel changed (points.ply 'mixed')
            "beams_hit": scan.n_hit,
            "beams_dropped": scan.n_dropped,
            "beams_mixed": int(np.count_nonzero(scan.mixed)),
        },
        "truth": {
            "T_flange_sensor": T_fs_true,
            "rsi_delay_s": cfg.clocks.rsi_delay_s,
            "laser_clock_offset_s": off,
            "arm_behind_laser_s": cfg.clocks.rsi_delay_s - off,
            "moving_interval_s": [cfg.clocks.epoch_s + t0m + off, cfg.clocks.epoch_s + t1m + off],
            "range_bias_m": model.bias_m,
            "tracking_error_max_deg": float(np.degrees(truth.tracking_error_max_rad)),
            "epoch_s": cfg.clocks.epoch_s,
        },
        "versions": _versions(),
    }
    timings = clock.rounded()
    if run.parallel and arm_wall_s is not None:
        timings["execute"] = round(arm_wall_s, 3)  # in the child, overlapping the scan
    return SimData(
        cfg=cfg,
        arm_name=arm.name,
        scene_name=scene.name,
        truth=truth,
        t_first_s=t_first,
        profiles=profiles,
        joints=joints,
        tool=tool,
        truth_trajectory=truth_traj,
        truth_points_m=scan.points,
        truth_profile=scan.profile,
        truth_beam=scan.beam,
        truth_mixed=scan.mixed,
        T_flange_sensor_true=T_fs_true,
        meta=meta,
        timings_s=timings,
    )


@dataclass(frozen=True)
class _Scan:
    """The laser's output: ranges, intensities (N, B), the first-beam poses (N, 4, 4), truth points
    with their mixed-pixel flag, and counts of the beams that hit the scene and were dropped."""

    ranges: np.ndarray
    intens: np.ndarray
    T_first: np.ndarray
    points: np.ndarray
    profile: np.ndarray
    beam: np.ndarray
    mixed: np.ndarray
    n_hit: int
    n_dropped: int


def _scan(
    cfg: SimConfig,
    arm,
    run,
    T_fs_true: np.ndarray,
    t_first: np.ndarray,
    model: lms141.Lms141Model,
    caster: lms141.RayCaster,
    rng_noise: np.random.Generator,
    clock: _Timer,
    report,
) -> _Scan:
    """Every profile, in chunks of ``cfg.chunk_profiles`` (each with its own seeded stream).

    With ``caster.overlap`` a worker thread computes the rays of the next chunk and casts them
    while this thread turns the current one into measurements (numpy and embreex release the
    GIL); the random streams are used here only, in chunk order: the same output either way.
    """
    beams = _ChunkBeams(cfg.chunk_profiles, arm, run, T_fs_true, t_first, clock)
    parts = _ScanParts(beams.N, beams.B)
    chunk_seeds = rng_noise.integers(0, 2**63 - 1, size=len(beams.starts))
    threaded = caster.overlap and len(beams.starts) > 1

    def cast(g):
        return beams.rays(g, caster if threaded else None)

    def finish(c: int, n0: int, n1: int, o: np.ndarray, d: np.ndarray, hits) -> None:
        batch = model.measure(caster, o, d, np.random.default_rng(int(chunk_seeds[c])), hits=hits)
        parts.add(batch, n0, n1, o, d)
        report("scan", n1 / beams.N)

    n_chunks = len(beams.starts)
    if threaded:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="rays") as pool:
            nxt = pool.submit(cast, beams.window(0))
            for c in range(n_chunks):
                cur = nxt.result()
                if c + 1 < n_chunks:
                    nxt = pool.submit(cast, beams.window(c + 1))
                finish(c, *cur)
    else:
        for c in range(n_chunks):
            finish(c, *cast(beams.window(c)))
    return parts.result(beams.T_first)


class _ChunkBeams:
    """The chunks of ``rows`` profiles of :func:`_scan`: the truth window of each (waiting for the
    arm if needed), the first-beam poses ``T_first`` (N, 4, 4) filled in as windows are taken, and
    the rays of every beam at its own time."""

    def __init__(self, rows: int, arm, run, T_fs_true: np.ndarray, t_first: np.ndarray, clock: _Timer) -> None:
        self._arm, self._run, self._T_fs, self._t_first, self._clock = arm, run, T_fs_true, t_first, clock
        self._t_truth = run.stamps_s
        self._n_truth = len(self._t_truth)
        self._t0, self._dt = float(self._t_truth[0]), float(self._t_truth[1] - self._t_truth[0])
        d_s = lms141.beam_directions_sensor()
        self.B = len(d_s)
        self.N = len(t_first)
        self.T_first = np.empty((self.N, 4, 4))
        self._rows = rows
        self.starts = list(range(0, self.N, rows))
        self._d_tile = np.tile(d_s, (rows, 1))
        self._beam_offsets = np.arange(self.B)[None, :] * lms141.BEAM_DT_S

    def window(self, c: int):
        """The truth window of chunk c and its beams' intervals: (n0, n1, window, k, a)."""
        n0 = self.starts[c]
        n1 = min(self.N, n0 + self._rows)
        tb = (self._t_first[n0:n1, None] + self._beam_offsets).ravel()
        x = (tb - self._t0) / self._dt  # the interval of every beam as _PoseTrack.index finds it on the whole truth
        k = np.clip(np.floor(x).astype(np.int64), 0, self._n_truth - 2)
        a = np.clip(x - k, 0.0, 1.0)
        k0, k1 = int(k.min()), int(k.max()) + 2
        self._clock.lap("scan")
        q = self._run.rows(k1)[k0:k1]
        self._clock.lap("arm_wait")
        win = _TrackWindow(self._t_truth[k0:k1], self._arm.fk(q) @ self._T_fs, k0, self._n_truth, self._t0, self._dt)
        self.T_first[n0:n1] = win.poses(self._t_first[n0:n1])
        return n0, n1, win, k, a

    def rays(self, g, caster: lms141.RayCaster | None):
        """Origins and directions (n, B, 3) of every beam of the chunk ``g`` (from :meth:`window`),
        and embree's hits when ``caster`` is given: (n0, n1, o, d, hits or None)."""
        n0, n1, win, k, a = g
        B = self.B
        m = (n1 - n0) * B
        o, d = np.empty((m, 3)), np.empty((m, 3))
        for s0 in range(0, m, RAYS_BLOCK):  # blocks whose temporaries stay in the cache
            sl = slice(s0, min(m, s0 + RAYS_BLOCK))
            o[sl], d[sl] = win.rays(k[sl], a[sl], self._d_tile[sl])
        o, d = o.reshape(n1 - n0, B, 3), d.reshape(n1 - n0, B, 3)
        return n0, n1, o, d, caster.cast_profiles(o, d) if caster is not None else None


class _ScanParts:
    """The measurements of :func:`_scan` as the chunks are finished: ranges and intensities
    (N, B), and the truth points of the valid beams with their profile, beam and mixed-pixel flag,
    written chunk after chunk into arrays sized for every beam (no list of parts to concatenate
    at the end; the pages past the last valid beam are never touched)."""

    def __init__(self, N: int, B: int) -> None:
        self.B = B
        self.ranges = np.empty((N, B), np.float32)
        self.intens = np.empty((N, B), np.float32)
        self.pts = np.empty((N * B, 3))
        self.prof = np.empty(N * B, np.int32)
        self.beam = np.empty(N * B, np.int32)
        self.mix = np.empty(N * B, bool)
        self.n = 0
        self.n_hit = self.n_dropped = 0

    def add(self, batch: lms141.ScanBatch, n0: int, n1: int, o: np.ndarray, d: np.ndarray) -> None:
        """Store the measurements of profiles [n0, n1) from their rays ``o``, ``d`` (n, B, 3)."""
        self.n_hit += int(np.count_nonzero(batch.face >= 0))
        self.n_dropped += int(np.count_nonzero(batch.dropped))
        self.ranges[n0:n1] = batch.ranges_m
        self.intens[n0:n1] = batch.intensities
        r_true = batch.true_ranges_m.ravel()
        ok = np.flatnonzero(np.isfinite(r_true))
        a, b = self.n, self.n + len(ok)
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        pts = self.pts[a:b]
        np.take(d, ok, axis=0, out=pts)  # truth point = origin + direction x true range
        pts *= np.take(r_true, ok)[:, None]
        pts += np.take(o, ok, axis=0)
        nn, bb = np.divmod(ok, self.B)
        self.prof[a:b] = nn + n0
        self.beam[a:b] = bb
        np.take(batch.mixed.ravel(), ok, out=self.mix[a:b])
        self.n = b

    def result(self, T_first: np.ndarray) -> _Scan:
        """The whole scan."""
        n = self.n
        return _Scan(
            self.ranges,
            self.intens,
            T_first,
            self.pts[:n],
            self.prof[:n],
            self.beam[:n],
            self.mix[:n],
            self.n_hit,
            self.n_dropped,
        )


def write_truth(path: Path, data: SimData) -> None:
    """``truth/points.ply``: the columns of :func:`slam.io.ply.write_truth_points` (x y z float64,
    profile beam int32) and ``mixed`` (uchar, 1 where a mixed pixel changed the measured range:
    such a beam may lie metres off its truth point; readers that do not know it ignore it)."""
    xyz = np.asarray(data.truth_points_m, dtype=np.float64).reshape(-1, 3)
    write_ply(
        path,
        {
            "x": xyz[:, 0],
            "y": xyz[:, 1],
            "z": xyz[:, 2],
            "profile": data.truth_profile.astype(np.int32),
            "beam": data.truth_beam.astype(np.int32),
            "mixed": data.truth_mixed.astype(np.uint8),
        },
        comments=(
            "ctbench truth points: noise-free hit of every valid beam, metres, robot base frame; "
            "mixed = 1 where a mixed pixel changed the measured range",
        ),
    )


def write_dataset(data: SimData, out: Path | str, force: bool = False) -> None:
    """Write ``data`` as a dataset folder (DESIGN.md, Files), atomically.

    The truth files are written in a second thread while the bag is (the bag's serialisation
    holds the GIL; the PLY's copies and writes mostly do not).
    """
    with atomic_output_dir(Path(out), force) as tmp:
        (tmp / "truth").mkdir()

        def truth_files() -> None:
            write_truth(tmp / "truth" / "points.ply", data)
            write_tum(tmp / "truth" / "trajectory.tum", data.truth_trajectory)

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="truth-files") as pool:
            side = pool.submit(truth_files)
            write_ros1_bag(tmp / "recording.bag", data.profiles, data.joints, data.tool)
            side.result()
        write_json(tmp / "dataset.json", data.meta)


def simulate(
    cfg: SimConfig, out: Path | str, force: bool = False, progress: Progress | None = None, parallel: bool | None = None
) -> SimResult:
    """Simulate one recording and write the dataset folder ``out`` (see DESIGN.md, Files).

    Parameters
    ----------
    cfg : the resolved configuration (saved in dataset.json).
    out : dataset folder; written atomically (a temporary sibling renamed at the end).
    force : replace an existing ``out``.
    progress : optional callback (stage name, fraction done of that stage).
    parallel : run the arm in a child process while the laser is simulated (None: when the
        process may and there is a second core); the same bytes either way.

    Raises
    ------
    RobotError if the arm cannot execute the program; SceneError for an unusable scene;
    InputError if ``out`` exists without ``force``.
    """
    out = Path(out)
    check_output_dir(out, force)  # fail before minutes of work, not after
    t_start = time.perf_counter()
    data = run_simulation(cfg, progress, parallel=parallel)
    t0 = time.perf_counter()
    write_dataset(data, out, force)
    now = time.perf_counter()
    timings = {**data.timings_s, "write": round(now - t0, 3)}
    c = data.meta["counts"]
    log.info(
        "simulated %s: %d profiles, %d points in %.1f s", cfg.program.name, c["profiles"], c["points"], now - t_start
    )
    return SimResult(
        out_dir=out,
        n_profiles=c["profiles"],
        n_profiles_moving=c["profiles_moving"],
        n_joint_samples=c["joint_samples"],
        n_points=c["points"],
        duration_s=float(data.truth.stamps_s[-1]),
        timings_s=timings,
        wall_s=round(now - t_start, 3),
    )
