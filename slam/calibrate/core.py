"""The self-calibration driver: from a :class:`Recording` and an initial guess to a
:class:`CalibrationResult` (see :mod:`slam.calibrate` for the method)."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from slam import se3
from slam.calibrate.motion import FlangeMotion, build_samples
from slam.calibrate.options import COMPONENTS, CalibrateOptions
from slam.calibrate.result import CalibrationError, CalibrationResult
from slam.calibrate.solve import State, find_pairs, gauss_newton, information, jackknife, world_points
from slam.errors import InputError
from slam.types import Recording

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]
#: fewest pairs a step needs
MIN_PAIRS = 500


def _arm_stream(recording: Recording, robot: str | None) -> tuple[str, np.ndarray, np.ndarray]:
    """(robot name, arm stamps (M,), T_base_flange (M, 4, 4)) with non-increasing stamps dropped."""
    name = robot or recording.robot
    if recording.joints is not None:
        import robots
        from slam.io.bag import match_joint_names

        arm = robots.load_arm(name)
        js = recording.joints
        cols = match_joint_names(tuple(js.names), tuple(arm.joint_names))
        if cols is None:
            raise InputError(
                f"joint names {list(js.names)} of the recording do not match arm {name!r} "
                f"{list(arm.joint_names)}; pass --robot NAME for the arm that recorded it"
            )
        t, q = js.stamps_s, js.q_rad[:, cols]
        keep = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]]) if len(t) > 1 else np.ones(len(t), bool)
        t, q = t[keep], q[keep]
        if len(t) < 4:
            raise InputError(f"the arm stream has {len(t)} usable sample(s); the calibration needs at least 4")
        return arm.name, t, arm.fk(q)
    t, T = recording.poses.stamps_s, recording.poses.T_base_flange
    keep = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]]) if len(t) > 1 else np.ones(len(t), bool)
    if keep.sum() < 4:
        raise InputError(f"the pose stream has {int(keep.sum())} usable sample(s); the calibration needs at least 4")
    return name, t[keep], T[keep]


def _fix(st: State, comps: list[int]) -> None:
    """Put the given components back to the initial guess (mount correction 0, offsets initial)."""
    rv = se3.rotvec_from_R(st.R_D)
    for k in comps:
        if k < 3:
            st.t_D[k] = 0.0
        elif k < 6:
            rv[k - 3] = 0.0
    st.R_D = se3.R_from_rotvec(rv)


def _determined(
    info: np.ndarray, active: np.ndarray, prior_sigma: np.ndarray, ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which active components the data determine.

    A component is determined when its marginal posterior standard deviation (the data's
    information plus the prior of every active component) is below ``ratio`` times its prior one.
    Marginal, not conditional on fixing others: two components of which the motion only
    determines a combination are both undetermined (fixing one at a wrong initial value would
    move the other by its error).

    Returns (determined mask (8,), marginal posterior sigma (8,), NaN for inactive components).
    """
    post = np.full(8, np.nan)
    a = np.nonzero(active)[0]
    if not len(a):
        return active.copy(), post
    C = np.linalg.inv(info[np.ix_(a, a)] + np.diag(1.0 / prior_sigma[a] ** 2))
    post[a] = np.sqrt(np.diag(C))
    det = active.copy()
    det[a] = post[a] / prior_sigma[a] < ratio
    return det, post


def _leak(info: np.ndarray, det: np.ndarray, fixed: np.ndarray, prior_sigma: np.ndarray) -> np.ndarray:
    """(8,) standard deviation that the determined components inherit from the estimated but
    undetermined ones, which stay at their initial values with their prior uncertainty: the
    sensitivity -H_dd^-1 H_du times the prior covariance of the undetermined ones."""
    out = np.zeros(8)
    d, u = np.nonzero(det)[0], np.nonzero(fixed)[0]
    if not len(d) or not len(u):
        return out
    S = np.linalg.solve(info[np.ix_(d, d)], info[np.ix_(d, u)])
    out[d] = np.sqrt(np.einsum("ij,j,ij->i", S, prior_sigma[u] ** 2, S))
    return out


def _sigma(
    info: np.ndarray, sig_jk: np.ndarray, det: np.ndarray, active: np.ndarray, prior_sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(8,) standard deviation of the determined components (0 elsewhere): the larger of the
    jackknife's and the formal one, combined with what the undetermined components leak into them;
    and (8,) the formal one alone (NaN where not determined)."""
    a = np.nonzero(det)[0]
    formal = np.full(8, np.nan)
    if len(a):
        formal[a] = np.sqrt(np.abs(np.diag(np.linalg.pinv(info[np.ix_(a, a)]))))
    leak = _leak(info, det, active & ~det, prior_sigma)
    return np.where(det, np.hypot(np.maximum(sig_jk, np.nan_to_num(formal)), leak), 0.0), formal


def _nothing_determined(active: np.ndarray) -> None:
    raise CalibrationError(
        "too little motion: it determines none of the components asked for ("
        + ", ".join(COMPONENTS[i] for i in np.nonzero(active)[0])
        + "); the mount needs the wrist to turn while the sensor sees the same surfaces, the time offset a "
        "fast motion, the range offset surfaces seen from different distances"
    )


@dataclass(frozen=True)
class _Guess:
    """The initial guess as given (checked): mount (4, 4), time offset (s), range offset (m)."""

    T0: np.ndarray
    time_s: float
    range_m: float


@dataclass(frozen=True)
class _SampleSets:
    """The moving profiles' rows, all their samples, the fine and coarse subsets with their query
    masks, and the number of time blocks."""

    rows: np.ndarray
    samples: object
    fine: object
    coarse: object
    q_fine: np.ndarray
    q_coarse: np.ndarray
    n_blocks: int


@dataclass(frozen=True)
class _Problem:
    """What every stage reads: options, arm motion, initial guess and the components' priors."""

    o: CalibrateOptions
    motion: FlangeMotion
    guess: _Guess
    active: np.ndarray
    prior_sigma: np.ndarray
    prior_info: np.ndarray
    tol: np.ndarray
    v0: np.ndarray
    n_total: int


@dataclass
class _Run:
    """The mutable part of a calibration: the state, the iterations recorded, the timings and the
    progress callback."""

    st: State
    progress: Progress | None
    iters: list[dict] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    tick: float = field(default_factory=time.perf_counter)

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = round(self.timings.get(name, 0.0) + now - self.tick, 4)
        self.tick = now

    def report(self, stage: str, frac: float) -> None:
        if self.progress is not None:
            self.progress(stage, frac)

    def record(self, stage, pairs, step, extra=None) -> None:
        it = {
            "stage": stage,
            "pairs": int(len(pairs.e_m)),
            "queries": int(pairs.n_queries),
            "scale_m": float(step.scale_m),
            "step": [float(x) for x in step.x],
        }
        it.update(extra or {})
        self.iters.append(it)
        log.info(
            "calibrate %s: %d pairs, scale %.2f mm, step %s",
            stage,
            len(pairs.e_m),
            step.scale_m * 1e3,
            np.array2string(step.x, precision=6),
        )


@dataclass(frozen=True)
class _Observability:
    """Which components the motion determines, judged at the coarse estimate on the fine samples:
    the mask, the marginal posterior sigma (8,), the undetermined ones, and the pairs, step, radius
    and neighbourhood cache the fine stage starts from."""

    det: np.ndarray
    post: np.ndarray
    undetermined: list[int]
    pairs: object
    step: object
    radius_m: float
    fine_cache: dict


@dataclass(frozen=True)
class _Fine:
    """The end of the fine stage: converged, the last jackknife sigma, the components the
    jackknife found undetermined, the last pairs and step."""

    converged: bool
    sig_jk: np.ndarray
    jk_undetermined: list[int]
    pairs: object
    step: object


def calibrate(
    recording: Recording,
    options: CalibrateOptions | None = None,
    *,
    T_flange_sensor: np.ndarray | None = None,
    time_offset_s: float = 0.0,
    range_offset_m: float = 0.0,
    robot: str | None = None,
    progress: Progress | None = None,
) -> CalibrationResult:
    """Estimate the mount, the time offset and the range offset of a recording, targetless.

    Parameters
    ----------
    recording : profiles + joint (or pose) stream + robot + nominal mount.
    options : :class:`CalibrateOptions` (``estimate`` chooses the components).
    T_flange_sensor : (4, 4) initial mount (default: the recording's), metres.
    time_offset_s : initial time offset, arm stamp minus laser stamp, seconds.
    range_offset_m : initial range offset, measured minus true range, metres.
    robot : arm name overriding the recording's (joint streams).
    progress : optional callback ``(stage, fraction)``.

    Returns
    -------
    :class:`CalibrationResult`; components the motion does not determine stay at the initial
    value and are named in ``warnings``; ``converged`` is False (with ``message``) when the steps
    did not fall below the tolerances.

    Raises
    ------
    CalibrationError for too little motion or too few surfaces seen at different times;
    InputError for an arm stream that does not fit the arm.
    """
    o = options or CalibrateOptions()
    guess = _initial_guess(recording, T_flange_sensor, time_offset_s, range_offset_m)
    run = _Run(State(np.eye(3), np.zeros(3), float(guess.time_s), float(guess.range_m)), progress)
    robot_name, t_arm, T_bf = _arm_stream(recording, robot)
    motion = FlangeMotion(t_arm, T_bf)
    P = recording.profiles
    if len(P) < 2:
        raise CalibrationError(f"too little data: the recording has {len(P)} laser profile(s)")
    run.lap("arm")
    S = _sample_sets(P, _moving_rows(P, motion, guess.time_s, o), o)
    run.lap("samples")
    pb = _problem(o, motion, guess)
    # residuals at the initial guess (the report's "before"), with the coarse stage's samples and search
    res_before = _pairs_at(pb, run.st, S.coarse, S.q_coarse, o.coarse_radius_m, o.coarse_radius_m, jac=False).e_m
    run.lap("residuals")
    scale = _coarse_stage(pb, run, S)
    run.lap("coarse")
    obs = _observability(pb, run.st, S, scale)
    run.lap("observability")
    if not obs.det.any():
        _nothing_determined(pb.active)
    fine = _fine_stage(pb, run, S, obs, scale)
    undetermined = obs.undetermined + fine.jk_undetermined
    run.lap("fine")
    sigma, sig_formal = _final_sigmas(pb, obs, fine)
    warnings = _undetermined_warnings(pb, obs, fine, undetermined)
    message = ""
    if not fine.converged:
        message = _not_converged(run.iters, fine.step, obs.det)
        warnings.append(message)
    res_after = _pairs_at(pb, run.st, S.coarse, S.q_coarse, o.coarse_radius_m, o.coarse_radius_m, jac=False).e_m
    run.lap("residuals")
    return _result(
        pb, run, robot_name, obs.det, sigma, sig_formal, fine, message, res_before, res_after, warnings, P, S
    )


def _initial_guess(recording: Recording, T_flange_sensor, time_offset_s, range_offset_m) -> _Guess:
    """The initial mount (default: the recording's) and offsets, checked finite."""
    T0 = np.asarray(recording.T_flange_sensor if T_flange_sensor is None else T_flange_sensor, dtype=float)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise InputError("initial T_flange_sensor must be a finite 4x4 matrix")
    for name, v in (("time offset", time_offset_s), ("range offset", range_offset_m)):
        if not math.isfinite(v):
            raise InputError(f"initial {name} must be a finite number, got {v}")
    return _Guess(T0, time_offset_s, range_offset_m)


def _moving_rows(P, motion: FlangeMotion, time_offset_s, o: CalibrateOptions) -> np.ndarray:
    """The rows of the moving profiles the arm stream covers (for any offset within a few prior
    sigmas); CalibrationError when there are too few."""
    sweep = (P.n_beams - 1) * P.beam_dt_s
    margin = 0.05 + 2.0 * o.prior_time_s
    cover = (P.stamps_s + time_offset_s >= motion.span_s[0] + margin) & (
        P.stamps_s + sweep + time_offset_s <= motion.span_s[1] - margin
    )
    cov_rows = np.nonzero(cover)[0]
    if len(cov_rows) < 2:
        raise CalibrationError(
            f"too little data: no laser profile (stamps {P.stamps_s[0]:.3f} .. {P.stamps_s[-1]:.3f} s) lies inside the "
            f"arm stream ({motion.span_s[0]:.3f} .. {motion.span_s[1]:.3f} s, arm clock) after the initial time offset "
            f"{time_offset_s * 1e3:.3f} ms"
        )
    _, _, v, w = motion.at(P.stamps_s[cov_rows] + 0.5 * sweep + time_offset_s)
    rate = np.linalg.norm(w, axis=1) + 0.5 * np.linalg.norm(v, axis=1)  # spot speed at 2 m over 2 m, rad/s
    moving = rate > math.radians(o.min_motion_deg_s)
    rows = cov_rows[moving]
    dt_scan = float(np.median(np.diff(P.stamps_s))) if len(P) > 1 else 0.02
    moving_s = len(rows) * dt_scan
    if moving_s < o.min_moving_s:
        raise CalibrationError(
            f"too little motion: the sensor moves (turns faster than {o.min_motion_deg_s:g} deg/s or moves faster than "
            f"{2 * math.radians(o.min_motion_deg_s) * 100:.1f} cm/s) during only "
            f"{moving_s:.1f} s ({len(rows)} of {len(P)} profiles); the calibration needs at least {o.min_moving_s:g} s "
            f"of motion, with the wrist turning"
        )
    return rows


def _sample_sets(P, rows: np.ndarray, o: CalibrateOptions) -> _SampleSets:
    """The beam-group samples of the moving profiles in time blocks, and the fine and coarse
    subsets (every n-th profile's) with their query masks; CalibrationError for too few."""
    sweep = (P.n_beams - 1) * P.beam_dt_s
    t_start = float(P.stamps_s[rows[0]])
    duration = float(P.stamps_s[rows[-1]] + sweep - t_start)
    block_s = float(np.clip(duration / o.n_blocks, o.min_block_s, o.max_block_s))
    samples = build_samples(
        P,
        rows,
        group_beams=o.group_beams,
        max_extent_m=o.group_max_extent_m,
        max_line_rms_m=o.group_max_line_rms_m,
        edge_m=o.edge_filter_m,
        min_range_m=o.min_range_m,
        t_start_s=t_start,
        block_s=block_s,
        edge_guard=o.edge_guard,
    )
    n_blocks = int(samples.block.max()) + 1 if len(samples) else 0
    if n_blocks < 8:
        raise CalibrationError(
            f"too little motion: {duration:.1f} s of motion make {n_blocks} time blocks of "
            f"{block_s:.2f} s; the calibration needs at least 8 (lower min_block_s)"
        )
    if len(samples) < 4 * MIN_PAIRS:
        raise CalibrationError(
            f"too few surfaces: only {len(samples)} usable beam groups in {len(rows)} moving "
            f"profiles (returns within range, not at depth edges, on lines)"
        )
    rank = np.searchsorted(rows, samples.profile)
    fine = samples.subset(np.nonzero(rank % max(1, math.ceil(len(samples) / o.max_samples)) == 0)[0])
    coarse = samples.subset(np.nonzero(rank % max(1, math.ceil(len(samples) / o.coarse_samples)) == 0)[0])
    q_every = max(1, round(1.0 / o.query_fraction))
    q_fine = np.arange(len(fine)) % q_every == 0
    q_coarse = np.arange(len(coarse)) % q_every == 0
    return _SampleSets(rows, samples, fine, coarse, q_fine, q_coarse, n_blocks)


def _problem(o: CalibrateOptions, motion: FlangeMotion, guess: _Guess) -> _Problem:
    """The active components, their priors and tolerances, and the initial state vector."""
    prior_sigma = np.array(o.prior_sigmas())
    v0 = State(np.eye(3), np.zeros(3), float(guess.time_s), float(guess.range_m)).vector()
    return _Problem(
        o=o,
        motion=motion,
        guess=guess,
        active=np.array([c in o.estimate for c in COMPONENTS]),
        prior_sigma=prior_sigma,
        prior_info=1.0 / prior_sigma**2,
        tol=np.array(o.tolerances()),
        v0=v0,
        n_total=o.coarse_iterations + o.max_iterations,
    )


def _pairs_at(pb: _Problem, st: State, smp, qmask, hit_r, plane_r, jac=True, cache=None):
    """The point-to-plane pairs of the samples ``smp`` at the state ``st``."""
    o = pb.o
    Pw, J = world_points(smp, pb.motion, pb.guess.T0, st, jacobian=jac)
    return find_pairs(
        Pw,
        J,
        smp,
        qmask,
        hit_radius_m=hit_r,
        plane_radius_m=plane_r,
        neighbours=o.plane_neighbours,
        plane_ratio=o.plane_ratio,
        normal_max_angle_deg=o.normal_max_angle_deg,
        cache=cache,
    )


def _check(pairs, stage: str) -> None:
    if len(pairs.e_m) < MIN_PAIRS:
        raise CalibrationError(
            f"too few surfaces seen at different times: {len(pairs.e_m)} of {pairs.n_queries} samples found a "
            f"plane of another time block ({stage} stage); the calibration needs at least {MIN_PAIRS} (is the "
            f"initial guess far off, or does the scene lack planar surfaces?)"
        )


def _coarse_stage(pb: _Problem, run: _Run, S: _SampleSets) -> float | None:
    """Coarse stage: fewer samples, wide search, the prior holds what the data do not. Returns the
    last step's robust scale (None without iterations)."""
    o, st = pb.o, run.st
    scale = None
    for k in range(o.coarse_iterations):
        r = o.coarse_radius_m if scale is None else float(np.clip(8 * scale, o.plane_radius_m, o.coarse_radius_m))
        pairs = _pairs_at(pb, st, S.coarse, S.q_coarse, r, r)
        _check(pairs, "coarse")
        step = gauss_newton(pairs, pb.active, pb.prior_info, st.vector() - pb.v0, o.cauchy_c, min_scale_m=o.min_scale_m)
        st.apply(step.x)
        scale = step.scale_m
        run.record("coarse", pairs, step, {"radius_m": r})
        run.report("calibrate", (k + 1) / pb.n_total)
        if np.all(np.abs(step.x) <= 10 * pb.tol):
            break
    return scale


def _observability(pb: _Problem, st: State, S: _SampleSets, scale: float | None) -> _Observability:
    """Which components the motion determines (on the fine samples, at the coarse estimate); the
    undetermined ones go back to the initial guess."""
    o = pb.o
    r = o.plane_radius_m if scale is None else float(np.clip(8 * scale, 0.5 * o.plane_radius_m, o.plane_radius_m))
    # the fine stage moves the parameters by far less than a plane's radius: the neighbourhoods
    # of its samples are found once and their planes fitted again at every iteration
    fine_cache: dict = {}
    pairs = _pairs_at(pb, st, S.fine, S.q_fine, r, o.plane_radius_m, cache=fine_cache)
    _check(pairs, "fine")
    step = gauss_newton(pairs, pb.active, pb.prior_info, st.vector() - pb.v0, o.cauchy_c, min_scale_m=o.min_scale_m)
    det, post = _determined(information(pairs, step), pb.active, pb.prior_sigma, o.determined_ratio)
    undetermined = [int(i) for i in np.nonzero(pb.active & ~det)[0]]
    _fix(st, undetermined)
    st.time_s = st.time_s if det[6] or not pb.active[6] else float(pb.guess.time_s)
    st.range_m = st.range_m if det[7] or not pb.active[7] else float(pb.guess.range_m)
    return _Observability(det, post, undetermined, pairs, step, r, fine_cache)


def _fine_stage(pb: _Problem, run: _Run, S: _SampleSets, obs: _Observability, scale: float | None) -> _Fine:
    """Fine stage: all samples of the budget, no prior on the determined components. A component
    whose jackknife deviation at the end is still above determined_ratio times its prior one is
    not determined after all (the formal deviation the first judgement rests on is too small for
    correlated residuals): it goes back to its initial value, the rest again. Clears ``obs.det``
    and sets ``obs.post`` of the components it drops."""
    o, st, det, post = pb.o, run.st, obs.det, obs.post
    pairs, step, r = obs.pairs, obs.step, obs.radius_m
    converged = False
    sig_jk = np.zeros(8)
    jk_undetermined: list[int] = []
    budget = o.max_iterations  # fine iterations of all rounds together
    for rnd in range(len(COMPONENTS) + 1):  # each round drops one component or ends
        converged = False
        for k in range(budget):
            budget -= 1
            if k > 0 or rnd > 0:
                r = float(np.clip(8 * scale, 0.5 * o.plane_radius_m, o.plane_radius_m))
                pairs = _pairs_at(pb, st, S.fine, S.q_fine, r, o.plane_radius_m, cache=obs.fine_cache)
                _check(pairs, "fine")
            step = gauss_newton(pairs, det, None, st.vector() - pb.v0, o.cauchy_c, min_scale_m=o.min_scale_m)
            sig_jk = jackknife(pairs, step, det)
            st.apply(step.x)
            scale = step.scale_m
            run.record("fine", pairs, step, {"radius_m": r, "sigma_jackknife": [float(s) for s in sig_jk]})
            run.report("calibrate", min(1.0, (o.coarse_iterations + k + 1) / pb.n_total))
            if np.all((np.abs(step.x) <= np.maximum(pb.tol, 0.1 * sig_jk)) | ~det):
                converged = True
                break
        sig_det, _ = _sigma(information(pairs, step), sig_jk, det, pb.active, pb.prior_sigma)
        rel = sig_det / pb.prior_sigma
        bad = np.nonzero(det & (rel >= o.determined_ratio))[0]
        if not len(bad):
            break
        # the worst one goes back to its initial value and the rest is solved again; with no
        # iterations left, every one that fails goes back at once
        drop = bad if budget <= 0 else [int(np.argmax(rel))]
        for i in drop:
            det[i] = False
            jk_undetermined.append(int(i))
            post[i] = float(sig_det[i])
        _fix(st, [int(i) for i in drop])
        if 6 in drop:
            st.time_s = float(pb.guess.time_s)
        if 7 in drop:
            st.range_m = float(pb.guess.range_m)
        if not det.any():
            _nothing_determined(pb.active)
        if budget <= 0:
            break
    return _Fine(converged, sig_jk, jk_undetermined, pairs, step)


def _final_sigmas(pb: _Problem, obs: _Observability, fine: _Fine) -> tuple[np.ndarray, np.ndarray]:
    """(8,) sigma of every component (determined: jackknife/formal/leak; undetermined: posterior
    with the prior, at least the jackknife's) and (8,) the formal one."""
    info = information(fine.pairs, fine.step)
    sig_det, sig_formal = _sigma(info, fine.sig_jk, obs.det, pb.active, pb.prior_sigma)
    # the undetermined ones: their marginal posterior with the prior at the final pairs
    _, post_final = _determined(info, pb.active, pb.prior_sigma, 2.0)
    sigma = np.where(obs.det, sig_det, post_final)
    for i in fine.jk_undetermined:  # the jackknife said so: its deviation, not the formal posterior's
        sigma[i] = max(sigma[i], obs.post[i])
    return sigma, sig_formal


def _undetermined_warnings(pb: _Problem, obs: _Observability, fine: _Fine, undetermined: list[int]) -> list[str]:
    warnings: list[str] = []
    for i in undetermined:
        how = "the data and the prior" if i not in fine.jk_undetermined else "the jackknife"
        warnings.append(
            f"the motion does not determine {COMPONENTS[i]} (standard deviation "
            f"{_fmt(COMPONENTS[i], obs.post[i])} from {how}, prior "
            f"{_fmt(COMPONENTS[i], pb.prior_sigma[i])}): left at its initial value"
        )
    return warnings


def _not_converged(iters: list[dict], step, det: np.ndarray) -> str:
    return (
        f"did not converge in {len([i for i in iters if i['stage'] == 'fine'])} fine iterations: the last step was "
        + ", ".join(f"{COMPONENTS[i]} {_fmt(COMPONENTS[i], step.x[i])}" for i in np.nonzero(det)[0])
        + "; the initial guess may be too far off"
    )


def _result(
    pb: _Problem,
    run: _Run,
    robot_name: str,
    det: np.ndarray,
    sigma: np.ndarray,
    sig_formal: np.ndarray,
    fine: _Fine,
    message: str,
    res_before: np.ndarray,
    res_after: np.ndarray,
    warnings: list[str],
    P,
    S: _SampleSets,
) -> CalibrationResult:
    g, st = pb.guess, run.st
    T_est = g.T0 @ se3.make_T(st.R_D, st.t_D)
    # the mount components from the state itself (T_est = T0 D): a component left at its initial
    # value stays exactly 0 instead of the round-off of inv(T0) T_est
    corr = np.concatenate([st.t_D, se3.euler_xyz_from_R(st.R_D), [st.time_s - g.time_s, st.range_m - g.range_m]])
    est = tuple(c for c in COMPONENTS if c in pb.o.estimate)
    return CalibrationResult(
        robot=robot_name,
        T_flange_sensor_initial=g.T0,
        T_flange_sensor=T_est,
        time_offset_initial_s=float(g.time_s),
        time_offset_s=float(st.time_s),
        range_offset_initial_m=float(g.range_m),
        range_offset_m=float(st.range_m),
        estimated=est,
        determined={c: bool(det[i]) for i, c in enumerate(COMPONENTS) if c in est},
        correction=corr,
        sigma={c: float(sigma[i]) for i, c in enumerate(COMPONENTS) if c in est},
        sigma_formal={c: float(sig_formal[i]) for i, c in enumerate(COMPONENTS) if c in est},
        converged=fine.converged,
        message=message,
        iterations=tuple(run.iters),
        residuals_before_m=res_before,
        residuals_after_m=res_after,
        counts={
            "profiles": len(P),
            "profiles_moving": len(S.rows),
            "samples": len(S.samples),
            "samples_fine": len(S.fine),
            "samples_coarse": len(S.coarse),
            "blocks": S.n_blocks,
            "pairs": len(fine.pairs.e_m),
        },
        warnings=tuple(warnings),
        timings_s=run.timings,
    )


def _fmt(c: str, v: float) -> str:
    if c in ("roll", "pitch", "yaw"):
        return f"{math.degrees(v):.4g} deg"
    if c == "time":
        return f"{v * 1e3:.4g} ms"
    return f"{v * 1e3:.4g} mm"
