"""The per-beam response model shared by the end fits (stage 2) and the stop fits (stage 3).

For small motions the range change of every beam is a smooth function of the sensor's
displacement from a reference pose: ``r_nb - r_b = a_b . xi(t_nb + delta)``, where ``xi`` is that
displacement (from the arm stream, main components only, a C2 spline in arm time), ``t_nb`` the
beam's laser-clock time and ``a_b`` an unknown per-beam sensitivity (scene geometry). For each
trial offset ``delta`` the sensitivities are solved by linear least squares; the offset minimising
the residual is found by a grid and bounded Brent refinement (golden section + parabolic), its
uncertainty from the residual's curvature. Gross misfits and systematically misfitting beams are
dropped and the offset refined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize_scalar

from slam import se3
from slam.arrays import strictly_increasing
from slam.sync.options import EndFitOptions


@dataclass(frozen=True)
class OffsetFit:
    """One offset estimate of the response model (seconds) and the size of its fit."""

    delta_s: float
    sigma_s: float
    n_profiles: int
    n_beams: int
    n_entries: int
    rank: int
    rms_m: float
    degree: int = 1


@dataclass(frozen=True)
class Motion:
    """The sensor displacement around a reference pose as k motion coordinates, a C2 spline in arm
    time defined on [lo_s, hi_s] (``spline(t)`` -> (..., k))."""

    spline: CubicSpline
    lo_s: float
    hi_s: float
    k: int

    def at(self, tb: np.ndarray, delta: float) -> np.ndarray:
        """(tb.shape + (k,)) motion coordinates at the laser-clock times ``tb`` seen through ``delta``."""
        return self.spline(np.clip(tb + delta, self.lo_s, self.hi_s).ravel()).reshape(tb.shape + (self.k,))


@dataclass(frozen=True)
class Window:
    """The data of one fit: beam times tb (Nw, B) on the laser clock, range changes y (Nw, B) with
    valid entries w (zeros elsewhere), and the motion they respond to."""

    tb: np.ndarray
    y: np.ndarray
    w: np.ndarray
    motion: Motion

    @property
    def n_profiles(self) -> int:
        return int(self.tb.shape[0])


@dataclass(frozen=True)
class Model:
    """A beam's response: a polynomial of ``degree`` in the first motion coordinate (scaled by
    ``displacement_m``), linear terms in the others, a constant with ``intercept``."""

    degree: int
    displacement_m: float
    intercept: bool = False


def displacement(T_ref: np.ndarray, T: np.ndarray, lever_m: float) -> np.ndarray:
    """(M, 6) sensor displacement from T_ref in the reference sensor frame: translation (m), rotation
    vector times ``lever_m`` (m: the spot displacement at that range)."""
    R0 = T_ref[:3, :3]
    dp = (T[:, :3, 3] - T_ref[:3, 3]) @ R0
    dw = se3.rotvec_from_R(np.einsum("ji,mjk->mik", R0, T[:, :3, :3]))
    return np.concatenate([dp, lever_m * dw], axis=1)


def motion(at: np.ndarray, xe: np.ndarray) -> Motion:
    """The motion coordinates xe (M, k) at arm times ``at`` as a spline (samples whose stamp does not
    increase, from a clamped / repeated stream, dropped)."""
    keep = strictly_increasing(at)
    at_s, xiE = at[keep], xe[keep]
    return Motion(CubicSpline(at_s, xiE, axis=0, extrapolate=False), at_s[0], at_s[-1], xe.shape[1])


def max_steps(mo: Motion, tb: np.ndarray, delta0: float, h: float) -> np.ndarray:
    """(Nw-1, B) largest motion between consecutive profiles (per beam) over offsets delta0 +- h."""
    dx = np.zeros((tb.shape[0] - 1, tb.shape[1]))
    for dd in (delta0 - h, delta0, delta0 + h):
        dx = np.maximum(dx, np.linalg.norm(np.diff(mo.at(tb, dd), axis=0), axis=-1))
    return dx


def jump_mask(yr: np.ndarray, dx: np.ndarray, sig_r: float, anchor: int) -> np.ndarray:
    """Entries (Nw, B) off their surface: beyond a beam's first jump, going out from row ``anchor``.

    A beam that crosses an edge jumps to another surface: its range changes between two profiles by
    far more than the sensor moved (``dx`` (Nw-1, B), the largest displacement between the two
    profiles over the offsets tried). The test does not depend on the trial offset, so every offset
    sees the same data.
    """
    Nw, B = yr.shape
    jump = np.abs(np.diff(yr, axis=0)) > 10.0 * dx + 6.0 * np.sqrt(2.0) * sig_r + 2e-3
    jump = np.nan_to_num(jump, nan=False).astype(bool)  # (Nw-1, B): between rows i and i+1
    off = np.zeros((Nw, B), bool)
    if anchor < Nw - 1:  # rows after the anchor: off from the first jump on
        off[anchor + 1 :] = np.maximum.accumulate(jump[anchor:], axis=0)
    if anchor > 0:  # rows before the anchor, going backwards
        off[:anchor] = np.maximum.accumulate(jump[:anchor][::-1], axis=0)[::-1]
    return off


class _Objective:
    """The residual of the per-beam least-squares fit of one window as a function of the offset.

    Works beam-major ((B, Nw) arrays): the normal equations of all beams are then one stacked
    matrix product, 4.5 times faster than an einsum over the profile-major layout (0.8 vs 3.6 ms
    for 177 profiles x 541 beams x 3 parameters); the constant of the model (``intercept``) enters
    the normal equations through sums instead of a column of ones.
    """

    def __init__(self, win: Window, model: Model):
        self.win, self.model = win, model
        self.n_par = model.degree + win.motion.k - 1 + (1 if model.intercept else 0)
        self._tb = np.ascontiguousarray(win.tb.T)
        self._y = np.ascontiguousarray(win.y.T)

    def design(self, delta: float) -> np.ndarray:
        """(B, Nw, n_par - intercept) regressors of every entry at offset ``delta`` (without the constant)."""
        deg, D, k = self.model.degree, self.model.displacement_m, self.win.motion.k
        X = self.win.motion.at(self._tb, delta)
        if deg == 1:
            return X
        out = np.empty(X.shape[:-1] + (deg + k - 1,))
        x1 = X[..., :1]
        out[..., :1] = x1
        for j in range(2, deg + 1):
            out[..., j - 1 : j] = x1 * (x1 / D) ** (j - 1)
        out[..., deg:] = X[..., 1:]
        return out

    def mask(self, wm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The entry weights (Nw, B) as this objective uses them: beam-major, y times them, and
        per beam their sum and the sum of y times them."""
        wmT = np.ascontiguousarray(wm.T)
        ywm = self._y * wmT
        return wmT, ywm, wmT.sum(axis=1), ywm.sum(axis=1)

    def _fit(self, delta: float, masked: tuple) -> np.ndarray:
        """Residuals (B, Nw) of every entry after the per-beam fit on the weighted entries."""
        wmT, ywm, n_w, sum_y = masked
        X0 = self.design(delta)
        X = X0 * wmT[..., None]
        Xt = X.transpose(0, 2, 1)
        q = X0.shape[-1]
        A = np.empty((len(X), self.n_par, self.n_par))
        g = np.empty((len(X), self.n_par))
        A[:, :q, :q] = Xt @ X
        g[:, :q] = (Xt @ ywm[..., None])[..., 0]
        if self.model.intercept:
            s = (wmT[:, None, :] @ X0)[:, 0]  # per beam the weighted sum of the regressors
            A[:, :q, q] = A[:, q, :q] = s
            A[:, q, q] = n_w
            g[:, q] = sum_y
        ridge = 1e-12 + 1e-9 * np.trace(A, axis1=1, axis2=2)
        A += ridge[:, None, None] * np.eye(self.n_par)
        a = np.linalg.solve(A, g[..., None])
        r = self._y - (X0 @ a[:, :q])[..., 0]
        if self.model.intercept:
            r -= a[:, q]
        return r

    def residuals(self, delta: float, wm: np.ndarray, every: bool = False) -> np.ndarray:
        """Residuals (Nw, B) of the per-beam fit on the entries of ``wm`` (of every valid entry with ``every``)."""
        r = self._fit(delta, self.mask(wm)).T
        return r * (self.win.w if every else wm)

    def cost(self, delta: float, masked: tuple) -> float:
        r = (self._fit(delta, masked) * masked[0]).ravel()
        return float(r @ r)

    def search(self, center: float, half: float, wm: np.ndarray, step_s: float, local: bool = False) -> float:
        """The minimising offset in center +- half: a grid, then bounded Brent around its best node.

        With ``local`` (a refinement from an estimate at ``center``) the grid is walked downhill
        from the centre node until a node below both its neighbours is found, and the rest of the
        grid is not evaluated: the same node as the whole grid's where the cost has one minimum in
        the bracket, which is what a refinement searches (the same offsets on the full Multiline,
        with 22 % fewer cost evaluations).
        """
        masked = self.mask(wm)
        step = max(step_s, 2 * half / 400)
        grid = center + np.arange(-half, half + 0.5 * step, step)
        c = np.full(len(grid), np.inf)
        if local:
            lo = hi = int(np.argmin(np.abs(grid - center)))
            c[lo] = self.cost(grid[lo], masked)
            while True:  # widen the evaluated nodes [lo, hi] until their minimum is inside them
                i = lo + int(np.argmin(c[lo : hi + 1]))
                if i == lo and lo > 0:
                    lo -= 1
                    c[lo] = self.cost(grid[lo], masked)
                elif i == hi and hi < len(grid) - 1:
                    hi += 1
                    c[hi] = self.cost(grid[hi], masked)
                else:
                    break
        else:
            c[:] = [self.cost(d, masked) for d in grid]
        i = int(np.argmin(c))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        if b - a <= 0:
            return float(grid[i])
        r = minimize_scalar(lambda d: self.cost(d, masked), bounds=(a, b), method="bounded", options={"xatol": 1e-6})
        return float(r.x) if r.fun <= c[i] else float(grid[i])


def _robust_entries(obj: _Objective, delta: float, wm: np.ndarray) -> np.ndarray | None:
    """The entries kept after one robust pass at ``delta`` (None: too few would remain).

    Drops gross misfits (a beam jumping to another surface, mixed pixels) and beams whose misfit is
    large against their own signal (a corner or silhouette inside the window); the thresholds stay
    far above the misfit a small offset error causes, which carries the information. The scale comes
    from the entries that carry motion (the standstill ones fit exactly).
    """
    w, y = obj.win.w, obj.win.y
    res = obj.residuals(delta, wm, every=True)
    moving_entries = w & (np.abs(y) > 1e-3)
    rv = np.abs(res[moving_entries]) if moving_entries.any() else np.abs(res[w])
    if not rv.size:
        return None
    scale = 1.4826 * float(np.median(rv))
    keep = w & ~(np.abs(res) > max(4.0 * scale, 0.01))
    frac = keep.sum(axis=0) / np.maximum(w.sum(axis=0), 1)
    keep &= (frac >= 0.7)[None, :]
    cnt = np.maximum(keep.sum(axis=0), 1)
    rb = np.sqrt(np.sum(np.where(keep, res * res, 0.0), axis=0) / cnt)
    ry = np.sqrt(np.sum(np.where(keep, y * y, 0.0), axis=0) / cnt)
    ratio = rb / (ry + scale + 1e-9)
    has = keep.any(axis=0)
    if has.any():
        keep &= (ratio <= max(5.0 * float(np.median(ratio[has])), 0.05))[None, :]
    if keep.sum() <= 0.3 * w.sum():
        return None
    return keep


def solve_offset(
    win: Window, model: Model, delta0: float, h: float, options: EndFitOptions, refine: bool = False
) -> OffsetFit:
    """The offset minimising the per-beam fit of the window's range changes to its motion.

    The offset is searched in ``delta0`` +- ``h`` (grid of ``options.step_s``, then bounded
    Brent), refined after two robust passes (each a local search from the estimate before it);
    ``refine``: ``delta0`` is an estimate already, the first search is local too. The uncertainty
    comes from the curvature of the residual and its variance per degree of freedom.
    """
    obj = _Objective(win, model)
    wm = win.w.astype(float)
    d2 = obj.search(delta0, h, wm, options.step_s, local=refine)
    for _ in range(2):
        keep = _robust_entries(obj, d2, wm)
        if keep is None:
            break
        wm = keep.astype(float)
        d2 = obj.search(d2, max(5 * options.step_s, 0.01), wm, options.step_s, local=True)
    n_used = int(wm.sum())
    beams_used = int(np.sum(wm.sum(axis=0) > 0))
    masked = obj.mask(wm)
    c0 = obj.cost(d2, masked)
    e = 5e-4
    curv = (obj.cost(d2 + e, masked) + obj.cost(d2 - e, masked) - 2 * c0) / (e * e)
    dof = max(n_used - beams_used * obj.n_par - 1, 1)
    var_res = c0 / dof
    sigma = float(np.sqrt(2 * var_res / curv)) if curv > 0 else float("inf")
    return OffsetFit(
        delta_s=d2,
        sigma_s=sigma,
        n_profiles=win.n_profiles,
        n_beams=beams_used,
        n_entries=n_used,
        rank=win.motion.k,
        rms_m=float(np.sqrt(var_res)),
        degree=model.degree,
    )


def window(
    streams, n_idx: np.ndarray, r_ref: np.ndarray, mo: Motion, delta0: float, h: float, sig_r: float, anchor: int
) -> Window:
    """The fit window of the profiles ``n_idx``: their range changes against ``r_ref`` (B,), with the
    entries off their surface (a jump going out from row ``anchor``, :func:`jump_mask`) left out.

    streams : :class:`slam.sync.streams.Streams`; sig_r : range noise (m) of the standstill.
    """
    tb = streams.beam_times(n_idx)
    yr = streams.profiles.ranges_m[n_idx].astype(float)
    y = yr - r_ref[None, :]
    w = np.isfinite(y) & (np.abs(np.nan_to_num(y, nan=0.0)) < 0.5)  # a jump to another surface is not smooth
    w &= ~jump_mask(yr, max_steps(mo, tb, delta0, h), sig_r, anchor)
    return Window(tb, np.where(w, y, 0.0), w, mo)
