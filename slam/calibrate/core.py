"""The self-calibration driver: from a :class:`Recording` and an initial guess to a
:class:`CalibrationResult` (see :mod:`slam.calibrate` for the method)."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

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
    timings: dict[str, float] = {}
    tick = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal tick
        now = time.perf_counter()
        timings[name] = round(timings.get(name, 0.0) + now - tick, 4)
        tick = now

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    T0 = np.asarray(recording.T_flange_sensor if T_flange_sensor is None else T_flange_sensor, dtype=float)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise InputError("initial T_flange_sensor must be a finite 4x4 matrix")
    for name, v in (("time offset", time_offset_s), ("range offset", range_offset_m)):
        if not math.isfinite(v):
            raise InputError(f"initial {name} must be a finite number, got {v}")
    robot_name, t_arm, T_bf = _arm_stream(recording, robot)
    motion = FlangeMotion(t_arm, T_bf)
    P = recording.profiles
    if len(P) < 2:
        raise CalibrationError(f"too little data: the recording has {len(P)} laser profile(s)")
    lap("arm")

    # ---- the moving profiles the arm stream covers (for any offset within a few prior sigmas)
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
    lap("samples")

    active = np.array([c in o.estimate for c in COMPONENTS])
    prior_sigma = np.array(o.prior_sigmas())
    prior_info = 1.0 / prior_sigma**2
    tol = np.array(o.tolerances())
    st = State(np.eye(3), np.zeros(3), float(time_offset_s), float(range_offset_m))
    v0 = st.vector()
    iters: list[dict] = []
    warnings: list[str] = []

    def pairs_at(smp, qmask, hit_r, plane_r, jac=True, cache=None):
        Pw, J = world_points(smp, motion, T0, st, jacobian=jac)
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

    def check(pairs, stage):
        if len(pairs.e_m) < MIN_PAIRS:
            raise CalibrationError(
                f"too few surfaces seen at different times: {len(pairs.e_m)} of {pairs.n_queries} samples found a "
                f"plane of another time block ({stage} stage); the calibration needs at least {MIN_PAIRS} (is the "
                f"initial guess far off, or does the scene lack planar surfaces?)"
            )

    def record(stage, pairs, step, extra=None):
        it = {
            "stage": stage,
            "pairs": int(len(pairs.e_m)),
            "queries": int(pairs.n_queries),
            "scale_m": float(step.scale_m),
            "step": [float(x) for x in step.x],
        }
        it.update(extra or {})
        iters.append(it)
        log.info(
            "calibrate %s: %d pairs, scale %.2f mm, step %s",
            stage,
            len(pairs.e_m),
            step.scale_m * 1e3,
            np.array2string(step.x, precision=6),
        )

    # residuals at the initial guess (the report's "before"), with the coarse stage's samples and search
    res_before = pairs_at(coarse, q_coarse, o.coarse_radius_m, o.coarse_radius_m, jac=False).e_m
    lap("residuals")

    # ---- coarse stage: fewer samples, wide search, the prior holds what the data do not
    scale = None
    n_total = o.coarse_iterations + o.max_iterations
    step = pairs = None
    for k in range(o.coarse_iterations):
        r = o.coarse_radius_m if scale is None else float(np.clip(8 * scale, o.plane_radius_m, o.coarse_radius_m))
        pairs = pairs_at(coarse, q_coarse, r, r)
        check(pairs, "coarse")
        step = gauss_newton(pairs, active, prior_info, st.vector() - v0, o.cauchy_c, min_scale_m=o.min_scale_m)
        st.apply(step.x)
        scale = step.scale_m
        record("coarse", pairs, step, {"radius_m": r})
        report("calibrate", (k + 1) / n_total)
        if np.all(np.abs(step.x) <= 10 * tol):
            break
    lap("coarse")

    # ---- which components the motion determines (on the fine samples, at the coarse estimate)
    r = o.plane_radius_m if scale is None else float(np.clip(8 * scale, 0.5 * o.plane_radius_m, o.plane_radius_m))
    # the fine stage moves the parameters by far less than a plane's radius: the neighbourhoods
    # of its samples are found once and their planes fitted again at every iteration
    fine_cache: dict = {}
    pairs = pairs_at(fine, q_fine, r, o.plane_radius_m, cache=fine_cache)
    check(pairs, "fine")
    step = gauss_newton(pairs, active, prior_info, st.vector() - v0, o.cauchy_c, min_scale_m=o.min_scale_m)
    det, post = _determined(information(pairs, step), active, prior_sigma, o.determined_ratio)
    undetermined = [int(i) for i in np.nonzero(active & ~det)[0]]
    _fix(st, undetermined)
    st.time_s = st.time_s if det[6] or not active[6] else float(time_offset_s)
    st.range_m = st.range_m if det[7] or not active[7] else float(range_offset_m)
    lap("observability")
    if not det.any():
        _nothing_determined(active)

    # ---- fine stage: all samples of the budget, no prior on the determined components. A
    # component whose jackknife deviation at the end is still above determined_ratio times its
    # prior one is not determined after all (the formal deviation the first judgement rests on is
    # too small for correlated residuals): it goes back to its initial value, the rest again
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
                pairs = pairs_at(fine, q_fine, r, o.plane_radius_m, cache=fine_cache)
                check(pairs, "fine")
            step = gauss_newton(pairs, det, None, st.vector() - v0, o.cauchy_c, min_scale_m=o.min_scale_m)
            sig_jk = jackknife(pairs, step, det)
            st.apply(step.x)
            scale = step.scale_m
            record("fine", pairs, step, {"radius_m": r, "sigma_jackknife": [float(s) for s in sig_jk]})
            report("calibrate", min(1.0, (o.coarse_iterations + k + 1) / n_total))
            if np.all((np.abs(step.x) <= np.maximum(tol, 0.1 * sig_jk)) | ~det):
                converged = True
                break
        sig_det, _ = _sigma(information(pairs, step), sig_jk, det, active, prior_sigma)
        rel = sig_det / prior_sigma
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
            st.time_s = float(time_offset_s)
        if 7 in drop:
            st.range_m = float(range_offset_m)
        if not det.any():
            _nothing_determined(active)
        if budget <= 0:
            break
    undetermined += jk_undetermined
    lap("fine")
    info = information(pairs, step)
    sig_det, sig_formal = _sigma(info, sig_jk, det, active, prior_sigma)
    # the undetermined ones: their marginal posterior with the prior at the final pairs
    _, post_final = _determined(info, active, prior_sigma, 2.0)
    sigma = np.where(det, sig_det, post_final)
    for i in jk_undetermined:  # the jackknife said so: its deviation, not the formal posterior's
        sigma[i] = max(sigma[i], post[i])
    for i in undetermined:
        how = "the data and the prior" if i not in jk_undetermined else "the jackknife"
        warnings.append(
            f"the motion does not determine {COMPONENTS[i]} (standard deviation "
            f"{_fmt(COMPONENTS[i], post[i])} from {how}, prior "
            f"{_fmt(COMPONENTS[i], prior_sigma[i])}): left at its initial value"
        )
    message = ""
    if not converged:
        message = (
            f"did not converge in {len([i for i in iters if i['stage'] == 'fine'])} fine iterations: the last step was "
            + ", ".join(f"{COMPONENTS[i]} {_fmt(COMPONENTS[i], step.x[i])}" for i in np.nonzero(det)[0])
            + "; the initial guess may be too far off"
        )
        warnings.append(message)

    res_after = pairs_at(coarse, q_coarse, o.coarse_radius_m, o.coarse_radius_m, jac=False).e_m
    lap("residuals")
    T_est = T0 @ se3.make_T(st.R_D, st.t_D)
    # the mount components from the state itself (T_est = T0 D): a component left at its initial
    # value stays exactly 0 instead of the round-off of inv(T0) T_est
    corr = np.concatenate(
        [st.t_D, se3.euler_xyz_from_R(st.R_D), [st.time_s - time_offset_s, st.range_m - range_offset_m]]
    )
    est = tuple(c for c in COMPONENTS if c in o.estimate)
    return CalibrationResult(
        robot=robot_name,
        T_flange_sensor_initial=T0,
        T_flange_sensor=T_est,
        time_offset_initial_s=float(time_offset_s),
        time_offset_s=float(st.time_s),
        range_offset_initial_m=float(range_offset_m),
        range_offset_m=float(st.range_m),
        estimated=est,
        determined={c: bool(det[i]) for i, c in enumerate(COMPONENTS) if c in est},
        correction=corr,
        sigma={c: float(sigma[i]) for i, c in enumerate(COMPONENTS) if c in est},
        sigma_formal={c: float(sig_formal[i]) for i, c in enumerate(COMPONENTS) if c in est},
        converged=converged,
        message=message,
        iterations=tuple(iters),
        residuals_before_m=res_before,
        residuals_after_m=res_after,
        counts={
            "profiles": len(P),
            "profiles_moving": len(rows),
            "samples": len(samples),
            "samples_fine": len(fine),
            "samples_coarse": len(coarse),
            "blocks": n_blocks,
            "pairs": len(pairs.e_m),
        },
        warnings=tuple(warnings),
        timings_s=timings,
    )


def _fmt(c: str, v: float) -> str:
    if c in ("roll", "pitch", "yaw"):
        return f"{math.degrees(v):.4g} deg"
    if c == "time":
        return f"{v * 1e3:.4g} ms"
    return f"{v * 1e3:.4g} mm"
