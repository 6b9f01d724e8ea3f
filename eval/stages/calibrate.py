"""The mount, the time offset and the range offset from a recording (``ctbench calibrate``).

Writes ``calibration.yaml`` (robot, T_flange_sensor, time_offset_s, range_offset_m, and the
standard deviation and the "determined" flag of every estimated component, :mod:`slam.io.calib`),
``report.md`` with ``residuals.png``, ``calibration.json`` (the whole result) and
``config.json`` (the resolved options). The calibration is targetless (:mod:`slam.calibrate`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from eval.stages.options import parse_key_values
from slam.errors import InputError, validation_issue

#: calibration-file key of each component (slam.io.calib.COMPONENT_KEYS) and the factor from
#: the library's units (m, rad, s, m) to the file's
FILE_KEYS = {
    "x": ("x_m", 1.0),
    "y": ("y_m", 1.0),
    "z": ("z_m", 1.0),
    "roll": ("roll_deg", 180 / math.pi),
    "pitch": ("pitch_deg", 180 / math.pi),
    "yaw": ("yaw_deg", 180 / math.pi),
    "time": ("time_offset_s", 1.0),
    "range": ("range_offset_m", 1.0),
}
#: how the report shows each component: unit and factor from the library's units
SHOW = {
    "x": ("mm", 1e3),
    "y": ("mm", 1e3),
    "z": ("mm", 1e3),
    "roll": ("deg", 180 / math.pi),
    "pitch": ("deg", 180 / math.pi),
    "yaw": ("deg", 180 / math.pi),
    "time": ("ms", 1e3),
    "range": ("mm", 1e3),
}


@dataclass(frozen=True)
class CalibrateRun:
    """What :func:`run_calibrate` wrote: the folder, the result and the map quality before/after
    (dicts of mean_map_entropy, mean_plane_variance_m2, or None when not computed)."""

    out_dir: Path
    result: Any  # slam.calibrate.CalibrationResult
    quality_before: dict | None
    quality_after: dict | None
    recording_meta: dict


def build_calibrate_options(estimate: str | None = None, params: list[str] | dict | None = None):
    """:class:`slam.calibrate.CalibrateOptions` from ``--estimate`` and ``--param KEY=VALUE``;
    errors name the option."""
    from slam.calibrate import CalibrateOptions

    over: dict[str, Any] = dict(params) if isinstance(params, dict) else parse_key_values(params or [], "--param")
    if estimate is not None:
        over["estimate"] = estimate
    try:
        return CalibrateOptions(**over)
    except ValidationError as e:
        loc, msg, kind = validation_issue(e)
        name = "--estimate" if loc == "estimate" else f"--param {loc}" if loc else "options"
        if kind == "extra_forbidden":
            msg = f"unknown calibration parameter; valid: {', '.join(sorted(CalibrateOptions.model_fields))}"
        raise InputError(f"{name}: {msg}") from None


def _map_quality(
    rec, T_fs: np.ndarray, time_offset_s: float, range_offset_m: float, max_points: int, cloud_step: int | None
) -> tuple[dict, int]:
    """Mean map entropy and plane variance of the recording's cloud with the given calibration
    (per-beam poses, the moving profiles; every n-th profile for at most ``max_points`` points)."""
    from dataclasses import replace

    from eval import metrics as M
    from slam.assemble import AssembleOptions, assemble

    r = replace(rec, T_flange_sensor=np.asarray(T_fs))
    sv = assemble(
        r, AssembleOptions(offset_s=float(time_offset_s), range_offset_m=float(range_offset_m), per_beam_poses=True)
    ).survey
    n_valid = int(np.isfinite(sv.profiles.ranges_m).sum())
    step = max(1, math.ceil(n_valid / max_points))
    if step > 1:
        from slam.types import Survey

        idx = np.arange(0, len(sv), step)
        sv = Survey(sv.profiles.select(idx), sv.trajectory.select(idx), per_beam_poses=True)
    # what the scores cost is the neighbours within 0.3 m of each query point: 5,000 query points
    # with about 256 neighbours each (ctbench evaluate: 10,000 and 512) tell before from after
    q = M.map_quality(sv.points_world().xyz_m, max_query_points=5_000, target_neighbors=256, cloud_step=cloud_step)
    return {
        "mean_map_entropy": float(q.mean_map_entropy),
        "mean_plane_variance_m2": float(q.mean_plane_variance_m2),
        "points_evaluated": int(q.n_used),
        "profile_step": int(step),
    }, int(q.cloud_step)


def run_calibrate(
    inp: Path | str,
    out: Path | str,
    *,
    scan_topic: str = "/scan",
    joint_topic: str | None = None,
    pose_topic: str | None = None,
    tf_frames: str | tuple[str, str] | None = None,
    robot: str | None = None,
    calibration: Path | str | None = None,
    offset_ms: float | None = None,
    options=None,
    map_quality: bool = True,
    map_max_points: int = 500_000,
    force: bool = False,
    command: str | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> CalibrateRun:
    """Calibrate the recording ``inp`` and write the outputs into ``out`` (atomically).

    The initial guess: the mount of ``calibration`` (else the recording's), its time offset (or
    ``offset_ms``, else 0) and its range offset (else 0). ``options``: CalibrateOptions.
    """
    from eval.stages.cloud import parse_tf_frames, read_source
    from slam.calibrate import CalibrateOptions, calibrate
    from slam.io.calib import read_calibration_file
    from slam.io.outdir import check_output_dir

    o = options or CalibrateOptions()
    if joint_topic is not None and pose_topic is not None:
        raise InputError("give either --joint-topic or --pose-topic, not both")
    if offset_ms is not None and not math.isfinite(offset_ms):
        raise InputError(f"--offset-ms must be a finite number, got {offset_ms}")
    frames = parse_tf_frames(tf_frames) if isinstance(tf_frames, str) or tf_frames is None else tuple(tf_frames)
    out = Path(out)
    check_output_dir(out, force)
    cal = read_calibration_file(calibration) if calibration is not None else None
    t0, b0 = _initial_offsets(cal, offset_ms)

    rec, source, report = read_source(inp, scan_topic, joint_topic, pose_topic, frames, robot, calibration, progress)
    res = calibrate(rec, o, time_offset_s=t0, range_offset_m=b0, robot=robot, progress=report)
    q_before = q_after = None
    if map_quality:
        q_before, q_after = _quality_before_after(rec, res, map_max_points, report)
    config = {
        **source,
        "offset_ms": offset_ms,
        "robot": res.robot,
        "options": o.model_dump(mode="json"),
        "map_quality": map_quality,
    }
    whole = {
        **res.to_dict(),
        "map_quality_before": q_before,
        "map_quality_after": q_after,
        "recording_warnings": list(rec.meta.get("warnings", [])),
    }
    _write_calibration_dir(out, force, res, cal, offset_ms, config, whole, q_before, q_after, str(inp), command)
    return CalibrateRun(
        out_dir=out, result=res, quality_before=q_before, quality_after=q_after, recording_meta=dict(rec.meta)
    )


def _initial_offsets(cal, offset_ms: float | None) -> tuple[float, float]:
    """The initial time offset (s; ``offset_ms``, else the calibration file's, else 0) and range
    offset (m; the calibration file's, else 0)."""
    t0 = (
        offset_ms / 1e3
        if offset_ms is not None
        else cal.time_offset_s
        if cal is not None and cal.time_offset_s is not None
        else 0.0
    )
    b0 = cal.range_offset_m if cal is not None and cal.range_offset_m is not None else 0.0
    return t0, b0


def _quality_before_after(rec, res, map_max_points: int, report) -> tuple[dict, dict]:
    """The map quality with the initial guess and with the estimate, on the same profiles."""
    report("map", 0.0)
    q_before, step = _map_quality(
        rec,
        res.T_flange_sensor_initial,
        res.time_offset_initial_s,
        res.range_offset_initial_m,
        map_max_points,
        None,
    )
    report("map", 0.5)
    q_after, _ = _map_quality(rec, res.T_flange_sensor, res.time_offset_s, res.range_offset_m, map_max_points, step)
    report("map", 1.0)
    return q_before, q_after


def _write_calibration_dir(
    out: Path,
    force: bool,
    res,
    cal,
    offset_ms: float | None,
    config: dict,
    whole: dict,
    q_before: dict | None,
    q_after: dict | None,
    source: str,
    command: str | None,
) -> None:
    """Write calibration.yaml, calibration.json, config.json, residuals.png and report.md into
    ``out``, atomically. An offset that was neither estimated nor given stays out of the YAML file."""
    from slam.io.calib import write_calibration
    from slam.io.outdir import atomic_output_dir, write_json

    sigma = {FILE_KEYS[c][0]: res.sigma[c] * FILE_KEYS[c][1] for c in res.estimated if math.isfinite(res.sigma[c])}
    determined = {FILE_KEYS[c][0]: res.determined[c] for c in res.estimated}
    # an offset that was neither estimated nor given stays out of the file (cloud then syncs)
    give_time = "time" in res.estimated or offset_ms is not None or (cal is not None and cal.time_offset_s is not None)
    give_range = "range" in res.estimated or (cal is not None and cal.range_offset_m is not None)
    with atomic_output_dir(out, force) as tmp:
        write_calibration(
            tmp / "calibration.yaml",
            res.robot,
            res.T_flange_sensor,
            time_offset_s=res.time_offset_s if give_time else None,
            range_offset_m=res.range_offset_m if give_range else None,
            sigma=sigma,
            determined=determined,
        )
        write_json(tmp / "calibration.json", whole)
        write_json(tmp / "config.json", config)
        _figure(tmp / "residuals.png", res)
        (tmp / "report.md").write_text(report_markdown(res, q_before, q_after, source, command))


def _figure(path: Path, res) -> None:
    """Histograms of the point-to-plane residuals before and after (same pair search)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    lim = 0.1
    bins = np.linspace(-lim, lim, 201) * 1e3
    for e, label in ((res.residuals_before_m, "initial guess"), (res.residuals_after_m, "estimate")):
        if len(e):
            s = 1.4826 * float(np.median(np.abs(e)))
            ax.hist(
                np.clip(e, -lim, lim) * 1e3,
                bins=bins,
                histtype="step",
                lw=1.3,
                label=f"{label}: {len(e)} pairs, robust sigma {s * 1e3:.2f} mm",
            )
    ax.set_yscale("log")
    ax.set_xlabel("point-to-plane residual [mm] (clipped at +-100 mm)")
    ax.set_ylabel("pairs")
    ax.set_title("Residuals between samples of different time blocks")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def show_value(c: str, v: float | None, digits: int = 4) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    unit, f = SHOW[c]
    return f"{v * f:.{digits}f}"


def report_markdown(res, q_before: dict | None, q_after: dict | None, source: str, command: str | None) -> str:
    """The report of a calibration (Markdown)."""
    lines = _intro_lines(res, source, command)
    lines += _component_lines(res)
    lines += _quality_lines(q_before, q_after)
    lines += _residual_lines(res)
    lines += _iteration_lines(res)
    lines += [
        "",
        "## Counts and timings",
        "",
        "- " + ", ".join(f"{k}: {v}" for k, v in res.counts.items()),
        "- " + ", ".join(f"{k}: {v:.1f} s" for k, v in res.timings_s.items()),
        "",
    ]
    if res.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in res.warnings] + [""]
    return "\n".join(lines)


def _intro_lines(res, source: str, command: str | None) -> list[str]:
    """The report's title, command, what is estimated and whether the solve converged."""
    lines = [f"# Calibration of {source}", ""]
    if command:
        lines += [f"`{command}`", ""]
    lines += [
        "Targetless: the mount (in the sensor frame, T_flange_sensor = T_initial · make_T(Rx Ry Rz, (x, y, z))), "
        "the time offset (arm stamp minus laser stamp) and the range offset (measured minus true range) that make "
        "the surfaces seen at different times agree.",
        "",
    ]
    status = (
        "converged"
        if res.converged
        else (f"**did not converge**: {res.message}. Neither the estimate nor its σ below can be used")
    )
    lines += [f"Status: {status}.", ""]
    return lines


def _component_lines(res) -> list[str]:
    """The table of the components (initial, estimate, correction, σ, determined) and the
    estimated T_flange_sensor."""
    from slam.calibrate import COMPONENTS

    init = np.concatenate([np.zeros(6), [res.time_offset_initial_s, res.range_offset_initial_m]])
    final = init + res.correction
    lines = [
        "| component | unit | initial | estimate | correction | σ (jackknife) | σ formal | determined |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, c in enumerate(COMPONENTS):
        unit = SHOW[c][0]
        if c not in res.estimated:
            lines.append(f"| {c} | {unit} | {show_value(c, init[i])} | not estimated | | | | |")
            continue
        det = "yes" if res.determined[c] else "**no** (left at the initial value)"
        lines.append(
            f"| {c} | {unit} | {show_value(c, init[i])} | {show_value(c, final[i])} | {show_value(c, res.correction[i])} | "
            f"{show_value(c, res.sigma[c])} | {show_value(c, res.sigma_formal[c])} | {det} |"
        )
    lines += [
        "",
        "Mount rows: initial 0 is the initial guess; the estimate is the mount error found in the sensor frame. "
        "σ of an undetermined component is its posterior with the prior (the data do not narrow it).",
        "",
    ]
    lines += ["T_flange_sensor (estimate):", "", "```"]
    lines += ["  ".join(f"{v: .9f}" for v in row) for row in np.asarray(res.T_flange_sensor)]
    lines += ["```", ""]
    return lines


def _quality_lines(q_before: dict | None, q_after: dict | None) -> list[str]:
    """The map quality section (none without both the before and the after values)."""
    if q_before is None or q_after is None:
        return []
    return [
        "## Map quality (no truth needed)",
        "",
        "| | initial guess | estimate |",
        "|---|---|---|",
        f"| mean map entropy | {q_before['mean_map_entropy']:.4f} | {q_after['mean_map_entropy']:.4f} |",
        f"| mean plane variance (mm²) | {q_before['mean_plane_variance_m2'] * 1e6:.3f} | "
        f"{q_after['mean_plane_variance_m2'] * 1e6:.3f} |",
        "",
        f"(Razlaw et al. 2015, radius 0.3 m, {q_after['points_evaluated']} points evaluated, every "
        f"{q_after['profile_step']}-th profile, about 256 neighbours per covariance; lower is crisper; "
        "compare with other clouds evaluated the same way only.)",
        "",
    ]


def _residual_lines(res) -> list[str]:
    """The robust σ of the residuals before and after, and the histogram figure."""
    sb = 1.4826 * float(np.median(np.abs(res.residuals_before_m))) if len(res.residuals_before_m) else float("nan")
    sa = 1.4826 * float(np.median(np.abs(res.residuals_after_m))) if len(res.residuals_after_m) else float("nan")
    return [
        "## Residuals",
        "",
        f"Robust σ of the point-to-plane residuals: {sb * 1e3:.2f} mm with the initial guess, "
        f"{sa * 1e3:.2f} mm with the estimate ({len(res.residuals_before_m)} / {len(res.residuals_after_m)} pairs, "
        "the same wide pair search).",
        "",
        "![residuals](residuals.png)",
        "",
    ]


def _iteration_lines(res) -> list[str]:
    """The table of the iterations: stage, pairs, robust σ and the largest step's component."""
    from slam.calibrate import COMPONENTS

    lines = ["## Iterations", "", "| # | stage | pairs | robust σ (mm) | largest step |", "|---|---|---|---|---|"]
    for k, it in enumerate(res.iterations):
        st = np.array(it["step"])
        big = max(range(8), key=lambda i: abs(st[i]) / _scale_of(COMPONENTS[i]))
        lines.append(
            f"| {k + 1} | {it['stage']} | {it['pairs']} | {it['scale_m'] * 1e3:.2f} | "
            f"{COMPONENTS[big]} {show_value(COMPONENTS[big], st[big], 5)} {SHOW[COMPONENTS[big]][0]} |"
        )
    return lines


def _scale_of(c: str) -> float:
    """A step size of the same weight for every component (1 mm, 0.05 deg, 1 ms, 1 mm)."""
    return {"roll": math.radians(0.05), "pitch": math.radians(0.05), "yaw": math.radians(0.05), "time": 1e-3}.get(
        c, 1e-3
    )
