"""Inverse kinematics: Cartesian flange paths to continuous joint trajectories.

Damped least squares (Levenberg-Marquardt) Newton iterations on the flange pose, each sample
seeded by its neighbour's solution. Seeding from the neighbour is what makes the trajectory
continuous: the solver never jumps to another branch (no wrist flip, no elbow flip) and a
revolute joint value is never wrapped, so a wrist roll of 480 deg shows up as a6 moving through
480 deg (from -240 to +240 deg, say) and is then checked against a6's +-350 deg.

Speed: a Python loop with pinocchio runs only on a thinned-out copy of the path (a knot every
~2 cm / ~3 deg of motion); the joint values between knots are interpolated and refined by
Newton iterations vectorised over all samples at once. A sample whose refined solution strays
from its interpolated seed (a branch change) is re-solved sequentially from its predecessor.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from functools import partial
from typing import NoReturn

import numpy as np
import pinocchio as pin

from robots.arm import Arm
from robots.errors import RobotError

log = logging.getLogger(__name__)

# Convergence: position residual (m) and rotation residual (rad) of the flange.
TOL_POS_M = 1e-6
TOL_ROT_RAD = 1e-6
# Knot spacing of the sequential pass, in flange motion.
_KNOT_POS_M = 0.02
_KNOT_ROT_RAD = np.radians(3.0)
# A refined sample further than this from its interpolated seed is re-solved sequentially.
_STRAY_RAD = 0.2
# Largest joint change in one Newton step (rad): keeps far-seeded solves on their branch.
_MAX_STEP_RAD = 0.3


def _log3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (M,3) of rotation matrices (M,3,3), robust at 0 and near pi."""
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=-1)
    s = np.linalg.norm(w, axis=-1)
    c = np.clip(0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    th = np.arctan2(s, c)
    scale = np.where(s > 1e-12, th / np.where(s > 1e-12, s, 1.0), 1.0)
    out = w * scale[:, None]
    near_pi = c < -0.99
    if np.any(near_pi):
        # sin(th) is small there: take the axis from the symmetric part, sign from w.
        Rn = R[near_pi]
        thn = th[near_pi]
        B = 0.5 * (Rn + np.swapaxes(Rn, 1, 2)) - c[near_pi, None, None] * np.eye(3)
        k = np.argmax(np.einsum("mii->mi", B), axis=1)
        ax = B[np.arange(len(k)), k]
        ax /= np.linalg.norm(ax, axis=1, keepdims=True)
        sign = np.sign(np.einsum("mi,mi->m", ax, w[near_pi]))
        sign[sign == 0] = 1.0
        out[near_pi] = ax * (sign * thn)[:, None]
    return out


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Flange pose error (M,6): position (m) then rotation vector (rad), both in base axes.

    ``e = [p_target - p, log(R_target R^T)]``: the base-aligned twist that moves ``T`` onto
    ``T_target`` to first order, matching the rows of :meth:`Arm.fk_jacobian`.
    """
    ep = T_target[:, :3, 3] - T[:, :3, 3]
    er = _log3(T_target[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2))
    return np.concatenate([ep, er], axis=1)


def _dls_step(jac: np.ndarray, e: np.ndarray, lam2: float | np.ndarray) -> np.ndarray:
    """dq = J^T (J J^T + lam^2 I)^-1 e, batched: jac (M,6,J), e (M,6) -> (M,J)."""
    A = jac @ np.swapaxes(jac, 1, 2)
    A = A + np.asarray(lam2).reshape(-1, 1, 1) * np.eye(6)
    y = np.linalg.solve(A, e[..., None])[..., 0]
    return np.einsum("mij,mi->mj", jac, y)


def _residual_text(e: np.ndarray) -> str:
    return f"residual {np.linalg.norm(e[:3]):.3g} m / {np.degrees(np.linalg.norm(e[3:])):.3g} deg"


class _PoseSolver:
    """Single-pose LM solver on pinocchio (one model data reused across calls)."""

    def __init__(self, arm: Arm, max_iter: int = 200):
        self.arm = arm
        self.model = arm.pin_model
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(arm.flange_frame)
        self.max_iter = max_iter

    def _eval(self, q):
        pin.computeJointJacobians(self.model, self.data, q)
        M = pin.updateFramePlacement(self.model, self.data, self.fid)
        return M

    def _err(self, T_target, M) -> np.ndarray:
        ep = T_target[:3, 3] - M.translation
        er = pin.log3(T_target[:3, :3] @ M.rotation.T)
        return np.concatenate([ep, er])

    def solve(self, T_target: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        q = np.array(q0, dtype=float)
        e = self._err(T_target, self._eval(q))
        cost = float(e @ e)
        lam2 = 1e-6
        for _ in range(self.max_iter):
            if np.linalg.norm(e[:3]) < TOL_POS_M and np.linalg.norm(e[3:]) < TOL_ROT_RAD:
                return q, e, True
            J = pin.getFrameJacobian(self.model, self.data, self.fid, pin.LOCAL_WORLD_ALIGNED)
            A = J @ J.T
            while True:
                dq = J.T @ np.linalg.solve(A + lam2 * np.eye(6), e)
                big = np.max(np.abs(dq))
                if big > _MAX_STEP_RAD:
                    dq *= _MAX_STEP_RAD / big
                q_new = q + dq
                e_new = self._err(T_target, self._eval(q_new))
                cost_new = float(e_new @ e_new)
                if cost_new < cost:
                    q, e, cost = q_new, e_new, cost_new
                    lam2 = max(lam2 / 10.0, 1e-9)
                    break
                lam2 *= 10.0
                if lam2 > 1e3:
                    # No descent direction left: a local minimum of the residual (unreachable).
                    self._eval(q)
                    return q, e, False
            # keep the jacobian of the accepted q for the next iteration
        ok = np.linalg.norm(e[:3]) < TOL_POS_M and np.linalg.norm(e[3:]) < TOL_ROT_RAD
        return q, e, bool(ok)


def ik_pose(arm: Arm, T_base_flange: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
    """Joint angles that put the flange at one pose, found near a seed.

    Parameters
    ----------
    arm : Arm
    T_base_flange : ndarray (4, 4)
        Target flange pose in the base frame (m).
    q_seed : ndarray (J,)
        Start of the iteration, radians; the solution is the one this seed leads to (same
        branch as the seed, as far as the damped Newton steps keep it).

    Returns
    -------
    q_rad : ndarray (J,)
        Converged to < 1e-6 m and < 1e-6 rad. Joint limits are not checked here.

    Raises
    ------
    RobotError
        The pose is not reachable from the seed (the residual stays above the tolerance).
    """
    T = np.asarray(T_base_flange, dtype=float)
    if T.shape != (4, 4):
        raise RobotError(f"ik_pose: T_base_flange must be (4, 4), got {T.shape}")
    q, e, ok = _PoseSolver(arm).solve(T, np.asarray(q_seed, dtype=float))
    if not ok:
        raise RobotError(f"pose not reachable by arm {arm.name}: {_residual_text(e)}")
    return q


def _fmt_limit(lo: float, hi: float) -> str:
    lo_d, hi_d = np.degrees(lo), np.degrees(hi)
    if abs(lo_d + hi_d) < 1e-6:
        return f"limit ±{hi_d:.0f} deg"
    return f"limit {lo_d:.0f}..{hi_d:.0f} deg"


def _at(k: int, stamps_s: np.ndarray | None) -> str:
    if stamps_s is None:
        return f"at sample {k}"
    return f"at t={stamps_s[k]:.3f} s (sample {k})"


def check_joint_trajectory(
    arm: Arm,
    stamps_s: np.ndarray | None,
    q_rad: np.ndarray,
    *,
    speed_margin: float = 1.0,
) -> np.ndarray | None:
    """Check a joint trajectory against the arm's position and speed limits.

    Parameters
    ----------
    arm : Arm
    stamps_s : ndarray (M,) or None
        Sample times (s), strictly increasing; None checks positions only.
    q_rad : ndarray (M, J)
        Joint angles, radians.
    speed_margin : float
        Fraction of ``arm.max_speed_rad_s`` allowed (1.0 = the datasheet speeds).

    Returns
    -------
    ndarray (J,) or None
        Peak finite-difference speed of each joint (rad/s), None without stamps.

    Raises
    ------
    RobotError
        First violation, naming the joint, the value, the time and sample, and the limit:
        ``program unreachable: joint_a6 reaches 412.0 deg at t=12.300 s (sample 615),
        limit ±350 deg``.
    """
    q = np.asarray(q_rad, dtype=float)
    if q.ndim != 2 or q.shape[1] != arm.n_joints:
        raise RobotError(f"joint trajectory has shape {q.shape}, expected (M, {arm.n_joints})")
    st = None if stamps_s is None else np.asarray(stamps_s, dtype=float)
    if st is not None and st.shape != (len(q),):
        raise RobotError(f"joint trajectory: {len(q)} samples but stamps of shape {st.shape}")
    if not np.all(np.isfinite(q)):
        raise RobotError("joint trajectory holds NaN or infinite joint values")
    eps = 1e-9
    bad = (q < arm.lower_rad - eps) | (q > arm.upper_rad + eps)
    if np.any(bad):
        k_first, j = np.argwhere(bad)[0]
        # report the joint's worst excursion, which tells how far off the program is
        over = np.maximum(arm.lower_rad[j] - q[:, j], q[:, j] - arm.upper_rad[j])
        k = int(np.argmax(over))
        first = "" if k == k_first else f" (first outside {_at(k_first, st)})"
        raise RobotError(
            f"program unreachable: {arm.joint_names[j]} reaches {np.degrees(q[k, j]):.1f} deg "
            f"{_at(k, st)}, {_fmt_limit(arm.lower_rad[j], arm.upper_rad[j])}{first}"
        )
    if st is None or len(q) < 2:
        return None
    dt = np.diff(st)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0)) + 1
        raise RobotError(f"joint trajectory: stamps not strictly increasing at sample {k}")
    v = np.abs(np.diff(q, axis=0)) / dt[:, None]
    vmax = arm.max_speed_rad_s * speed_margin
    over = v > vmax * (1.0 + 1e-9)
    if np.any(over):
        # report the worst sample of the first joint that is too fast (the most telling one)
        k0, j = np.argwhere(over)[0]
        k = int(np.argmax(v[:, j]))
        raise RobotError(
            f"program too fast: {arm.joint_names[j]} needs {np.degrees(v[k, j]):.1f} deg/s "
            f"{_at(k + 1, st)}, limit {np.degrees(vmax[j]):.0f} deg/s"
        )
    return v.max(axis=0)


def _knots(T: np.ndarray) -> np.ndarray:
    """Indices of the sequential-pass samples: one per ~2 cm / ~3 deg of flange motion."""
    M = len(T)
    if M <= 2:
        return np.arange(M)
    dp = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    dr = np.linalg.norm(_log3(T[1:, :3, :3] @ np.swapaxes(T[:-1, :3, :3], 1, 2)), axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.maximum(dp / _KNOT_POS_M, dr / _KNOT_ROT_RAD))])
    cell = np.floor(s).astype(np.int64)
    idx = np.flatnonzero(np.diff(cell) > 0) + 1
    return np.unique(np.concatenate([[0], idx, [M - 1]]))


def solve_path(
    arm: Arm,
    T_base_flange: np.ndarray,
    q_seed_rad: np.ndarray,
    stamps_s: np.ndarray | None = None,
    *,
    speed_margin: float = 1.0,
) -> np.ndarray:
    """Continuous joint trajectory that follows a flange path.

    Parameters
    ----------
    arm : Arm
    T_base_flange : ndarray (M, 4, 4)
        Flange poses in the base frame (m), consecutive samples close to each other (the
        path as the controller interpolates it, e.g. every 4-12 ms).
    q_seed_rad : ndarray (J,)
        Configuration the first sample is solved from; it selects the branch (elbow up,
        wrist not flipped) and the turn of unbounded-looking joints (a6 = -240 deg vs +120).
    stamps_s : ndarray (M,) or None
        Sample times (s); when given, joint speeds are checked by finite differences.
    speed_margin : float
        Fraction of the datasheet joint speeds allowed.

    Returns
    -------
    q_rad : ndarray (M, J)
        Joint angles, radians; FK reproduces every pose to < 1e-6 m / 1e-6 rad. In joints
        whose range exceeds 360 deg (KR16 a4, a6) the whole trajectory may be shifted by full
        turns from where the seed led, when only that shift fits it into the limits (same
        poses): ``q_rad[0]`` is then not the nearest solution to the seed in that joint.

    Raises
    ------
    RobotError
        ``pose at sample k (t=...) not reachable: residual ...`` when the flange cannot reach a
        pose, or a limit / speed message from :func:`check_joint_trajectory`.
    """
    T, st, q0 = _checked_path(arm, T_base_flange, q_seed_rad, stamps_s)
    solver = _PoseSolver(arm)
    fail = partial(_raise_unreachable, arm, st)
    # 1. sequential pass over the knots, each seeded by the previous knot's solution.
    knots = _knots(T)
    qk = _solve_knots(solver, T, knots, q0, fail)
    log.debug("solve_path: %d samples, %d knots", len(T), len(knots))
    # 2. interpolate between knots (per joint, in sample index) and refine all samples at once.
    seed = np.stack([np.interp(np.arange(len(T)), knots, qk[:, j]) for j in range(arm.n_joints)], axis=1)
    q, active = _refine_between_knots(arm, T, knots, seed)
    # 3. re-solve sequentially what did not converge or strayed to another branch.
    stray = np.max(np.abs(q - seed), axis=1) > _STRAY_RAD
    _resolve_sequentially(solver, T, q, np.flatnonzero(active | stray), q0, fail)

    _choose_turns(arm, q)
    check_joint_trajectory(arm, st, q, speed_margin=speed_margin)
    return q


def _checked_path(
    arm: Arm, T_base_flange: np.ndarray, q_seed_rad: np.ndarray, stamps_s: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The path (M, 4, 4), its stamps (M,) or None and the seed (J,) as float arrays; raises
    :class:`RobotError` for a shape that does not fit or a pose that is not finite."""
    T = np.asarray(T_base_flange, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise RobotError(f"solve_path: T_base_flange must be (M, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise RobotError("solve_path: the path holds NaN or infinite poses")
    st = None if stamps_s is None else np.asarray(stamps_s, dtype=float)
    if st is not None and st.shape != (len(T),):
        raise RobotError(f"solve_path: {len(T)} poses but stamps of shape {st.shape}")
    q0 = np.asarray(q_seed_rad, dtype=float)
    if q0.shape != (arm.n_joints,):
        raise RobotError(f"solve_path: q_seed_rad must be ({arm.n_joints},), got {q0.shape}")
    return T, st, q0


def _raise_unreachable(arm: Arm, st: np.ndarray | None, k: int, e: np.ndarray) -> NoReturn:
    """Raise the error of a pose (sample k, pose error e (6,)) the arm cannot reach."""
    raise RobotError(
        f"pose at sample {k}{'' if st is None else f' (t={st[k]:.3f} s)'} not reachable "
        f"by arm {arm.name}: {_residual_text(e)}"
    )


def _solve_knots(
    solver: _PoseSolver, T: np.ndarray, knots: np.ndarray, q0: np.ndarray, fail: Callable[[int, np.ndarray], NoReturn]
) -> np.ndarray:
    """Joint angles (K, J) at the knots, each solved from the previous knot's (the first from
    q0); a knot that cannot be solved so is reached sample by sample from the previous one."""
    qk = np.empty((len(knots), len(q0)))
    prev_q, prev_i = q0, None
    for n, i in enumerate(knots):
        q, e, ok = solver.solve(T[i], prev_q)
        if not ok and prev_i is not None:
            # the knot step was too large for this stretch: walk there sample by sample
            q = prev_q
            for k in range(prev_i + 1, i + 1):
                q, e, ok = solver.solve(T[k], q)
                if not ok:
                    fail(k, e)
        elif not ok:
            fail(i, e)
        qk[n] = q
        prev_q, prev_i = q, i
    return qk


def _refine_between_knots(
    arm: Arm, T: np.ndarray, knots: np.ndarray, seed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles (M, J) of every sample refined from the seed by batched damped least squares
    (at most 8 steps), and (M,) the samples that did not converge (the knots are left as they are)."""
    M = len(T)
    q = seed.copy()
    active = np.ones(M, dtype=bool)
    active[knots] = False
    for _ in range(8):
        ia = np.flatnonzero(active)
        if len(ia) == 0:
            break
        Tc, jac = arm.fk_jacobian(q[ia])
        e = pose_error(T[ia], Tc)
        done = (np.linalg.norm(e[:, :3], axis=1) < TOL_POS_M) & (np.linalg.norm(e[:, 3:], axis=1) < TOL_ROT_RAD)
        active[ia[done]] = False
        nd = ~done
        if not np.any(nd):
            break
        dq = _dls_step(jac[nd], e[nd], 1e-8)
        big = np.max(np.abs(dq), axis=1, keepdims=True)
        dq *= np.minimum(1.0, _MAX_STEP_RAD / np.maximum(big, 1e-300))
        q[ia[nd]] += dq
    return q, active


def _resolve_sequentially(
    solver: _PoseSolver,
    T: np.ndarray,
    q: np.ndarray,
    redo: np.ndarray,
    q0: np.ndarray,
    fail: Callable[[int, np.ndarray], NoReturn],
) -> None:
    """In place: the samples ``redo`` of q solved one by one, each from the sample before it (the
    first sample from q0)."""
    if len(redo):
        log.debug("solve_path: re-solving %d samples sequentially", len(redo))
    for k in redo:
        base = q[k - 1] if k > 0 else q0
        qs, e, ok = solver.solve(T[k], base)
        if not ok:
            fail(k, e)
        q[k] = qs


def _choose_turns(arm: Arm, q: np.ndarray) -> None:
    """Shift, in place, whole joint trajectories by full turns to fit the joint limits.

    Only joints whose range exceeds 360 deg (KR16 a4 and a6: +-350 deg) have a choice: q and
    q + 2 pi k give the same pose. The seed fixes the turn of the first sample (a6 = -120 vs
    +240 deg for the same flange roll), which may leave a long roll outside the limits although
    the trajectory fits another turn; then the smallest shift that fits is taken. A trajectory
    that fits no turn is left alone (and reported by the limit check).
    """
    two_pi = 2.0 * np.pi
    for j in range(arm.n_joints):
        lo, hi = arm.lower_rad[j], arm.upper_rad[j]
        if hi - lo <= two_pi:
            continue
        qmin, qmax = q[:, j].min(), q[:, j].max()
        if qmin >= lo and qmax <= hi:
            continue
        kmin = int(np.ceil((lo - qmin) / two_pi - 1e-12))
        kmax = int(np.floor((hi - qmax) / two_pi + 1e-12))
        if kmin <= kmax:
            k = min(max(0, kmin), kmax)
            q[:, j] += two_pi * k
            log.info("solve_path: %s shifted by %+d turn(s) to fit its limits", arm.joint_names[j], k)
