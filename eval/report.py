"""The paper's figures and a self-contained ``report.md`` for one evaluation.

Figures (PNG, fixed names, matplotlib with the Agg backend, no viewer):

- ``cloud_input.png`` / ``cloud_corrected.png``: the cloud coloured by reflectance in orthographic
  top, front and side views;
- ``cloud_error.png``: the error heat map in the same views, with the colour bar and the error
  histogram beside it as CloudCompare shows them;
- ``trajectory_error.png``: the point-to-point distance of the trajectory over time and the change
  of orientation over time, distorted vs corrected (the paper's plots below each cloud figure).

Views are rasterised from the points with a numpy z-buffer (one pixel per point, nearest point
wins), so a few million points take well under a second per view. The scans of a closed room
would show the outside of the ceiling and of the near walls in an orthographic view; a point is
therefore drawn only when its scanner looked at it from the viewer's side (the ray from the
sensor to the point points away from the viewer), which is back-face culling without normals.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval.metrics import Histogram, TrajectoryErrors, subsample_indices
from slam.errors import InputError
from slam.types import PointCloud, Survey

log = logging.getLogger(__name__)

__all__ = [
    "VIEWS",
    "FIGURE_NAMES",
    "Report",
    "rasterize_view",
    "sensor_origins",
    "plot_cloud_views",
    "plot_trajectory_errors",
    "CloudViews",
    "draw_cloud_views",
    "write_report",
]

# name -> (viewing direction into the scene, image up); image right = direction x up
VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "top": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),  # from above: x right, y up
    "front": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # from +x towards the robot: y right, z up
    "side": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),  # from -y: x right, z up
}

FIGURE_NAMES = {
    "input": "cloud_input.png",
    "corrected": "cloud_corrected.png",
    "error": "cloud_error.png",
    "trajectory": "trajectory_error.png",
}

_PNG_META = {"Software": None}  # no library version in the bytes: same input -> same file


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


@dataclass(frozen=True)
class Report:
    """What :func:`write_report` wrote: ``markdown`` (report.md) and ``figures`` name -> path."""

    markdown: Path
    figures: Mapping[str, Path]


def sensor_origins(survey, cloud: PointCloud) -> np.ndarray:
    """(P, 3) position of the sensor that measured each point (pose of its profile), metres.

    ``survey``: a :class:`Survey` or anything with ``trajectory`` and ``profile_id`` (N,)
    (e.g. :class:`eval.evaluation.SurveyCloud`).
    """
    return _sensor_origins(survey, cloud.profile)


def _sensor_origins(survey, profile: np.ndarray) -> np.ndarray:
    pid = survey.profile_id if hasattr(survey, "profile_id") else survey.profiles.profile_id
    order = np.argsort(pid, kind="stable")
    pos = np.clip(np.searchsorted(pid[order], profile), 0, len(pid) - 1)
    if len(pid) and not np.array_equal(pid[order][pos], np.asarray(profile).astype(np.int64)):
        raise InputError("sensor_origins: the cloud holds profile ids that the survey does not have")
    return survey.trajectory.positions_m[order[pos]]


@dataclass(frozen=True)
class _Raster:
    """Where the nearest visible points of one view land: ``idx`` (K,) point indices and ``pix``
    (K,) flat pixel indices of an image ``shape`` (H, W) with ``extent`` for imshow."""

    shape: tuple[int, int]
    extent: tuple[float, float, float, float]
    pix: np.ndarray
    idx: np.ndarray

    def image(self, values: np.ndarray) -> np.ndarray:
        img = np.full(self.shape[0] * self.shape[1], np.nan)
        # ties (same depth, same pixel) resolve to the last point in input order: deterministic
        img[self.pix] = np.asarray(values, dtype=float)[self.idx]
        return img.reshape(self.shape)


def _raster(
    xyz: np.ndarray,
    keep: np.ndarray,
    view: str,
    ray_dirs: np.ndarray | None,
    bounds_m: tuple[np.ndarray, np.ndarray] | None,
    width_px: int,
) -> _Raster:
    """The z-buffer of the points ``keep`` (P,) bool of xyz (P, 3) in ``view`` (see rasterize_view)."""
    d, up = (np.asarray(a, dtype=float) for a in VIEWS[view])
    right = np.cross(d, up)
    if bounds_m is None:
        lo, hi = (xyz.min(axis=0), xyz.max(axis=0)) if len(xyz) else (np.zeros(3), np.ones(3))
    else:
        lo, hi = (np.asarray(b, dtype=float) for b in bounds_m)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    u0, u1 = float((corners @ right).min()), float((corners @ right).max())
    v0, v1 = float((corners @ up).min()), float((corners @ up).max())
    span = max(u1 - u0, v1 - v0, 1e-6)
    px = span / width_px
    W = max(1, int(math.ceil((u1 - u0) / px)))
    H = max(1, int(math.ceil((v1 - v0) / px)))
    if ray_dirs is not None:
        keep = keep & (np.asarray(ray_dirs, dtype=float) @ d > 0)  # seen from the viewer's side
    sel = np.flatnonzero(keep)
    pix = idx = np.zeros(0, np.int64)
    if len(sel):
        p = xyz[sel]
        iu = np.clip(((p @ right - u0) / px).astype(np.int64), 0, W - 1)
        iv = np.clip(((v1 - p @ up) / px).astype(np.int64), 0, H - 1)
        pix = iv * W + iu
        depth = p @ d  # smaller = nearer to the viewer
        zbuf = np.full(H * W, np.inf)
        np.minimum.at(zbuf, pix, depth)
        win = np.flatnonzero(depth == zbuf[pix])
        pix, idx = pix[win], sel[win]
    return _Raster((H, W), (u0, u0 + W * px, v1 - H * px, v1), pix, idx)


def rasterize_view(
    xyz_m: np.ndarray,
    values: np.ndarray,
    view: str,
    *,
    ray_dirs: np.ndarray | None = None,
    bounds_m: tuple[np.ndarray, np.ndarray] | None = None,
    width_px: int = 560,
) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Orthographic z-buffer raster of points (P, 3) with scalar ``values`` (P,).

    Returns the image (H, W) float64 (NaN where no point) with row 0 at the top, and the extent
    (left, right, bottom, top) in metres for ``imshow``. ``ray_dirs`` (P, 3), sensor-to-point
    directions, enables the back-face culling described in the module docstring; ``bounds_m``
    (lo (3,), hi (3,)) fixes the framing so that several clouds share it.
    """
    if view not in VIEWS:
        raise InputError(f"rasterize_view: unknown view {view!r}; use one of {', '.join(VIEWS)}")
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    val = np.asarray(values, dtype=float).ravel()
    keep = np.isfinite(val) & np.isfinite(xyz).all(axis=1)
    r = _raster(xyz, keep, view, ray_dirs, bounds_m, width_px)
    return r.image(val), r.extent


def _axis_labels(view: str) -> tuple[str, str]:
    d, up = (np.asarray(a) for a in VIEWS[view])
    right = np.cross(d, up)
    names = "xyz"

    def lab(a):
        i = int(np.argmax(np.abs(a)))
        return ("" if a[i] > 0 else "-") + names[i] + " [m]"

    return lab(right), lab(up)


def plot_cloud_views(
    path: Path,
    xyz_m: np.ndarray,
    values: np.ndarray,
    *,
    title: str,
    ray_dirs: np.ndarray | None = None,
    bounds_m: tuple[np.ndarray, np.ndarray] | None = None,
    cmap: str = "gray",
    vmin: float | None = None,
    vmax: float | None = None,
    colorbar_label: str | None = None,
    histogram: Histogram | None = None,
    n_above: int = 0,
    width_px: int = 560,
    background: tuple[float, float, float] = (0.05, 0.07, 0.2),
    raster_cache: dict | None = None,
) -> Path:
    """One row of top / front / side views; with ``histogram`` a colour bar + histogram beside.

    The histogram's bars share the colour bar's value axis, as CloudCompare draws it; ``n_above``
    points beyond ``vmax`` are drawn in the top colour and counted in the histogram title. The raster
    is coarser for small clouds (about one point per pixel of the visible half), so that sparse
    clouds still read as surfaces; ``width_px`` is the upper bound. ``raster_cache``: a dict
    shared by several figures of the same points with all their values finite (e.g. reflectance
    and error of one cloud): the views are rasterised once.
    """
    plt = _mpl()
    lo, hi, norm, cm = _colour_scale(plt, values, vmin, vmax, cmap, background)
    n_pts = int(np.isfinite(np.asarray(values, dtype=float)).sum())
    width_px = int(np.clip(1.5 * math.sqrt(max(n_pts, 1) / 2.0), 120, width_px))
    side = histogram is not None or colorbar_label is not None
    ratios = [1.0, 1.0, 1.0] + ([0.06, 0.35] if side else [])
    fig = plt.figure(figsize=(16.0 if side else 14.0, 4.6), dpi=110)
    gs = fig.add_gridspec(1, len(ratios), width_ratios=ratios, wspace=0.3)
    im = _draw_views(fig, gs, xyz_m, values, ray_dirs, bounds_m, width_px, raster_cache, cm, norm)
    if side and im is not None:
        _draw_colour_side(fig, gs, im, cm, norm, lo, hi, colorbar_label, histogram, n_above)
    fig.suptitle(title)
    fig.savefig(path, metadata=_PNG_META)
    plt.close(fig)
    return Path(path)


def _colour_scale(plt, values, vmin: float | None, vmax: float | None, cmap: str, background):
    """The value range (lo, hi; the finite values' range where not given), its normalisation and
    the colour map with ``background`` for pixels without a point."""
    from matplotlib import colors as mcolors

    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    lo = float(vmin) if vmin is not None else (float(finite.min()) if finite.size else 0.0)
    hi = float(vmax) if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    if not hi > lo:
        hi = lo + 1e-9
    norm = mcolors.Normalize(vmin=lo, vmax=hi, clip=True)
    cm = plt.get_cmap(cmap).with_extremes(bad=(*background, 1.0))
    return lo, hi, norm, cm


def _draw_views(fig, gs, xyz_m, values, ray_dirs, bounds_m, width_px: int, raster_cache: dict | None, cm, norm):
    """The top, front and side views in the first three cells of ``gs``; returns the last image
    (None without views). Rasters are taken from and added to ``raster_cache`` when every point
    is drawn."""
    im = None
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    val = np.asarray(values, dtype=float).ravel()
    keep = np.isfinite(val) & np.isfinite(xyz).all(axis=1)
    cache = raster_cache if raster_cache is not None and bool(keep.all()) else {}
    for k, view in enumerate(VIEWS):
        ax = fig.add_subplot(gs[0, k])
        if (view, width_px) not in cache:
            cache[(view, width_px)] = _raster(xyz, keep, view, ray_dirs, bounds_m, width_px)
        r = cache[(view, width_px)]
        img, ext = r.image(val), r.extent
        im = ax.imshow(img, extent=ext, cmap=cm, norm=norm, interpolation="nearest", origin="upper")
        ax.set_title(view)
        xl, yl = _axis_labels(view)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal")
    return im


def _draw_colour_side(
    fig, gs, im, cm, norm, lo: float, hi: float, colorbar_label: str | None, histogram: Histogram | None, n_above: int
) -> None:
    """The colour bar in cell 3 of ``gs`` and, with ``histogram``, the histogram beside it on the
    colour bar's value axis."""
    cax = fig.add_subplot(gs[0, 3])
    cb = fig.colorbar(im, cax=cax, extend="max" if n_above else "neither")
    # ticks and label on the left: the histogram sits on the right of the colour scale
    cax.yaxis.set_ticks_position("left")
    cax.yaxis.set_label_position("left")
    if colorbar_label:
        cb.set_label(colorbar_label)
    if histogram is not None:
        hax = fig.add_subplot(gs[0, 4], sharey=cax)
        e, c = histogram.edges, histogram.counts
        centres = 0.5 * (e[:-1] + e[1:])
        hax.barh(centres, c, height=np.diff(e), color=cm(norm(centres)), edgecolor="none")
        hax.set_ylim(lo, hi)
        hax.set_xlabel("points")
        hax.tick_params(labelleft=False)
        hax.set_title("histogram" + (f"\n({n_above} above)" if n_above else ""), fontsize=9)


def plot_trajectory_errors(
    path: Path,
    series: Sequence[tuple[str, TrajectoryErrors]],
    *,
    title: str = "Trajectory against the reference",
) -> Path:
    """Point-to-point distance and change of orientation over time, one line per series.

    ``series``: (label, errors) pairs, e.g. ("distorted", ...), ("corrected", ...). Orientation:
    solid = angle between the viewing directions (the paper's "change of orientation vector"),
    dotted = full rotation angle of R_ref^T R_est.
    """
    plt = _mpl()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(11.0, 6.5), dpi=110, sharex=True)
    t0 = min((float(e.stamps_s[0]) for _, e in series if len(e.stamps_s)), default=0.0)
    for k, (label, e) in enumerate(series):
        col = f"C{k}"
        t = e.stamps_s - t0
        a1.plot(t, e.position_error_m, color=col, lw=1.0, label=f"{label} (max {e.position.max:.4f} m)")
        a2.plot(
            t,
            np.degrees(e.viewing_angle_rad),
            color=col,
            lw=1.0,
            label=f"{label}: viewing direction (max {math.degrees(e.viewing.max):.3f}°)",
        )
        a2.plot(
            t,
            np.degrees(e.orientation_error_rad),
            color=col,
            lw=0.8,
            ls=":",
            label=f"{label}: rotation angle (max {math.degrees(e.orientation.max):.3f}°)",
        )
    a1.set_ylabel("point-to-point distance [m]")
    a1.set_title("position error")
    a1.grid(True, alpha=0.3)
    a1.legend(fontsize=8, loc="upper right")
    a2.set_ylabel("change of orientation [deg]")
    a2.set_xlabel("time since the first profile [s]")
    a2.grid(True, alpha=0.3)
    a2.legend(fontsize=8, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, metadata=_PNG_META)
    plt.close(fig)
    return Path(path)


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.4g}"
        return f"{v:.4f}"
    return str(v)


_KEY_NUMBERS = (
    ("trajectory.position_error_max_m", "trajectory: max point-to-point distance", "m"),
    ("trajectory.position_error_mean_m", "trajectory: mean point-to-point distance", "m"),
    ("trajectory.orientation_error_max_deg", "trajectory: max orientation change", "deg"),
    ("trajectory.viewing_angle_max_deg", "trajectory: max viewing-direction change", "deg"),
    ("cloud.c2c_max_m", "cloud: max C2C distance", "m"),
    ("cloud.c2c_p95_m", "cloud: 95 % of points within", "m"),
    ("cloud.c2c_mean_m", "cloud: mean C2C distance", "m"),
    ("truth.point_error_mean_m", "truth: mean per-point error (mixed pixels left out)", "m"),
    ("truth.point_error_median_m", "truth: median per-point error (mixed pixels left out)", "m"),
    ("truth.point_error_p95_m", "truth: 95 % of points within (mixed pixels left out)", "m"),
    ("truth.point_error_all_mean_m", "truth: mean per-point error, every point", "m"),
    ("truth.point_error_all_max_m", "truth: max per-point error, every point", "m"),
    ("truth.mixed_pixel_share", "truth: share of points the simulator flagged as mixed pixels", "—"),
    ("truth.dropout_share", "truth: share of beams hitting the scene whose return was dropped", "—"),
    ("truth.surface_distance_p95_m", "truth: 95 % of points within (surface)", "m"),
    ("map.mean_map_entropy", "map: mean map entropy (lower = crisper)", "—"),
    ("map.mean_plane_variance_m2", "map: mean plane variance", "m²"),
)


def _markdown(
    title: str,
    metrics: Mapping[str, Any],
    figures: Mapping[str, Path],
    meta: Mapping[str, Any],
    notes: Sequence[str],
) -> str:
    lines = [f"# {title}", ""]
    if meta:
        lines += ["| | |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in meta.items()]
        lines.append("")
    key_rows = [(lab, unit, metrics[k], k) for k, lab, unit in _KEY_NUMBERS if k in metrics]
    input_rows = {k: metrics.get("input." + k) for _, _, _, k in key_rows}
    has_input = any(v is not None for v in input_rows.values())
    if key_rows:
        lines += ["## Key numbers", ""]
        if has_input:
            lines += ["| metric | unit | input (distorted) | corrected |", "|---|---|---:|---:|"]
            lines += [f"| {lab} | {unit} | {_fmt(input_rows[k])} | {_fmt(v)} |" for lab, unit, v, k in key_rows]
        else:
            lines += ["| metric | unit | value |", "|---|---|---:|"]
            lines += [f"| {lab} | {unit} | {_fmt(v)} |" for lab, unit, v, _ in key_rows]
        lines.append("")
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    captions = {
        "input": "Input (distorted) point cloud, coloured by reflectance: top, front and side views.",
        "corrected": "Corrected point cloud, coloured by reflectance.",
        "error": "Error of the corrected cloud as a heat map, with the colour bar and the histogram of the errors.",
        "trajectory": "Point-to-point distance and change of orientation of the trajectory against the reference over time.",
    }
    if figures:
        lines += ["## Figures", ""]
        for name in ("input", "corrected", "error", "trajectory"):
            if name in figures:
                lines += [f"![{name}]({figures[name].name})", "", f"*{captions[name]}*", ""]
    sections: dict[str, list[tuple[str, Any]]] = {}
    for k in sorted(metrics):
        sec = k.split(".", 1)[0]
        sections.setdefault(sec, []).append((k, metrics[k]))
    if sections:
        lines += ["## All metrics", ""]
        for sec, rows in sections.items():
            lines += [f"### {sec}", "", "| key | value |", "|---|---:|"]
            lines += [f"| `{k}` | {_fmt(v)} |" for k, v in rows]
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


@dataclass
class CloudViews:
    """The reflectance figures :func:`draw_cloud_views` drew and what the error figure shares
    with them (the framing, the corrected cloud's subsample, rays and rasterised views)."""

    figures: dict[str, Path]
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    corrected_sel: np.ndarray | None = None
    corrected_xyz: np.ndarray | None = None
    corrected_rays: np.ndarray | None = None
    corrected_cache: dict | None = None


def draw_cloud_views(
    out_dir: Path | str,
    *,
    corrected: Survey | None = None,
    corrected_cloud: PointCloud | None = None,
    input_survey: Survey | None = None,
    input_cloud: PointCloud | None = None,
    max_points: int | None = 4_000_000,
    width_px: int = 560,
) -> CloudViews:
    """The reflectance figures of the input and corrected clouds (``cloud_input.png``,
    ``cloud_corrected.png``), framed on the corrected cloud; see :func:`write_report`. Needs
    no metric, so it can run while they are computed."""
    out = Path(out_dir)
    figures: dict[str, Path] = {}
    clouds: dict[str, tuple[PointCloud, Any]] = {}
    for name, sv, pc in (("input", input_survey, input_cloud), ("corrected", corrected, corrected_cloud)):
        if pc is None and sv is not None:
            pc = sv.points_world()
        if pc is not None:
            clouds[name] = (pc, sv)
    all_xyz = [c.xyz_m for c, _ in clouds.values() if len(c)]
    views = CloudViews(figures)
    if all_xyz:
        # frame on the corrected cloud (robust percentiles: a badly distorted input may fly off)
        ref_xyz = clouds["corrected"][0].xyz_m if "corrected" in clouds and len(clouds["corrected"][0]) else all_xyz[0]
        lo, hi = np.percentile(ref_xyz, [0.5, 99.5], axis=0)
        pad = 0.05 * (hi - lo) + 1e-3
        views.bounds = (lo - pad, hi + pad)
    for name, (pc, sv) in clouds.items():
        if not len(pc):
            continue
        sel = subsample_indices(len(pc), max_points)
        xyz = pc.xyz_m[sel] if len(sel) < len(pc) else pc.xyz_m
        r = xyz - _sensor_origins(sv, pc.profile[sel]) if sv is not None else None
        cache: dict = {}  # the corrected cloud's views, rasterised once for reflectance and error
        inten = pc.intensity[sel].astype(float)
        hi_i = float(np.percentile(inten, 99)) if inten.size else 1.0
        figures[name] = plot_cloud_views(
            out / FIGURE_NAMES[name],
            xyz,
            inten,
            title=f"{'Input (distorted)' if name == 'input' else 'Corrected'} point cloud — reflectance",
            ray_dirs=r,
            bounds_m=views.bounds,
            cmap="gray",
            vmin=0.0,
            vmax=hi_i if hi_i > 0 else 1.0,
            width_px=width_px,
            raster_cache=cache,
        )
        if name == "corrected":
            views.corrected_sel, views.corrected_xyz, views.corrected_rays, views.corrected_cache = sel, xyz, r, cache
    return views


def write_report(
    out_dir: Path | str,
    metrics: Mapping[str, Any],
    *,
    corrected: Survey | None = None,
    corrected_cloud: PointCloud | None = None,
    input_survey: Survey | None = None,
    input_cloud: PointCloud | None = None,
    point_errors_m: np.ndarray | None = None,
    error_vmax_m: float | None = None,
    error_label: str = "distance to the reference [m]",
    trajectory_series: Sequence[tuple[str, TrajectoryErrors]] = (),
    title: str = "ctbench evaluation",
    meta: Mapping[str, Any] | None = None,
    notes: Sequence[str] = (),
    max_points: int | None = 4_000_000,
    width_px: int = 560,
    views: CloudViews | None = None,
) -> Report:
    """Write ``report.md`` and the PNG figures into ``out_dir`` (which must exist).

    Parameters
    ----------
    metrics : the flat ``metrics.json`` dictionary (keys as :func:`eval.metrics.metrics_to_dict`;
        keys prefixed ``input.`` are shown beside the corrected ones).
    corrected, input_survey : surveys whose clouds are drawn (reflectance); the clouds may be
        passed precomputed as ``corrected_cloud`` / ``input_cloud`` (``Survey.points_world()``).
        A survey may also be given as trajectory + profile ids (:class:`eval.evaluation.SurveyCloud`).
    point_errors_m : (P,) error of every corrected point (NaN = none), drawn as the heat map.
    error_vmax_m : top of the heat map's colour scale (default: the 99th percentile of the errors,
        so that a few outliers do not turn the whole map blue); points above are counted.
    trajectory_series : (label, TrajectoryErrors) to plot over time, e.g. distorted, corrected.
    max_points : clouds above this size are subsampled (every k-th point) for the figures only.
    views : the reflectance figures drawn beforehand by :func:`draw_cloud_views` with the same
        clouds (None: drawn here).
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise InputError(f"write_report: output folder {out} does not exist")
    if views is None:
        views = draw_cloud_views(
            out,
            corrected=corrected,
            corrected_cloud=corrected_cloud,
            input_survey=input_survey,
            input_cloud=input_cloud,
            max_points=max_points,
            width_px=width_px,
        )
    figures = dict(views.figures)
    if point_errors_m is not None and views.corrected_xyz is not None:
        n_pts = len(corrected_cloud) if corrected_cloud is not None else len(corrected.points_world())
        figures["error"] = _error_figure(out, views, point_errors_m, n_pts, error_vmax_m, error_label, width_px)
    if trajectory_series:
        figures["trajectory"] = plot_trajectory_errors(out / FIGURE_NAMES["trajectory"], list(trajectory_series))
    md = out / "report.md"
    md.write_text(_markdown(title, metrics, figures, dict(meta or {}), list(notes)))
    return Report(markdown=md, figures=figures)


def _error_figure(
    out: Path,
    views: CloudViews,
    point_errors_m: np.ndarray,
    n_pts: int,
    error_vmax_m: float | None,
    error_label: str,
    width_px: int,
) -> Path:
    """The error heat map of the corrected cloud (``n_pts`` points) on the views of its
    reflectance figure, the colour scale topped at ``error_vmax_m`` (default: the 99th percentile)."""
    sel, xyz = views.corrected_sel, views.corrected_xyz
    err = np.asarray(point_errors_m, dtype=float)
    if err.shape != (n_pts,):
        raise InputError(f"write_report: point_errors_m has shape {err.shape}, need ({n_pts},)")
    fin = err[np.isfinite(err)]
    top = float(error_vmax_m) if error_vmax_m is not None else (float(np.percentile(fin, 99)) if fin.size else 1.0)
    top = top if top > 0 else (float(fin.max()) if fin.size and fin.max() > 0 else 1.0)
    h = Histogram.of(err, bins=64, upper=top)
    n_above = int((fin > top).sum())
    return plot_cloud_views(
        out / FIGURE_NAMES["error"],
        xyz,
        err[sel],
        title="Error of the corrected cloud",
        ray_dirs=views.corrected_rays,
        bounds_m=views.bounds,
        cmap="turbo",
        vmin=0.0,
        vmax=top,
        colorbar_label=error_label,
        histogram=h,
        n_above=n_above,
        width_px=width_px,
        background=(1.0, 1.0, 1.0),
        raster_cache=views.corrected_cache,
    )
