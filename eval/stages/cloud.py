"""A recording (dataset folder or bag) to a 3D cloud, with the time sync (``ctbench cloud``).

Writes ``trajectory.tum``, ``cloud.ply``, ``survey.json`` (or, with ``fmt="uos"``, the 3DTK
``scanNNN.3d`` / ``scanNNN.pose`` files), ``sync.json`` (the offset found, the standstills of both
streams, counts) and ``config.json`` (the resolved options).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from slam.errors import InputError, validation_message


@dataclass(frozen=True)
class CloudRun:
    """What :func:`run_cloud` wrote."""

    out_dir: Path
    result: Any  # slam.assemble.AssembleResult
    n_points: int
    recording_meta: dict


def parse_tf_frames(text: str | None) -> tuple[str, str] | None:
    if text is None:
        return None
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise InputError(f"--tf-frames {text!r}: expected PARENT:CHILD, e.g. base_link:flange")
    return parts[0].strip(), parts[1].strip()


def read_source(
    inp: Path | str,
    scan_topic: str,
    joint_topic: str | None,
    pose_topic: str | None,
    frames: tuple[str, str] | None,
    robot: str | None,
    calibration: Path | str | None,
    progress: Callable[[str, float], None] | None,
) -> tuple[Any, dict, Callable[[str, float], None]]:
    """Read the recording ``inp`` as ``ctbench cloud`` and ``ctbench calibrate`` do (a pose
    topic or /tf frames, else the joint topic, default ``/rsi/joint_states``).

    Returns (the recording, the input entries of config.json, the ``(stage, fraction)`` callback
    that calls ``progress`` when given; the read reports as stage "read").
    """
    from slam.io.bag import read_recording

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    use_poses = pose_topic is not None or frames is not None
    joints = None if use_poses else (joint_topic or "/rsi/joint_states")
    rec = read_recording(
        inp,
        scan_topic=scan_topic,
        joint_topic=joints,
        pose_topic=pose_topic,
        tf_frames=frames,
        robot=robot,
        calibration=calibration,
        progress=lambda done, total: report("read", done / max(total, 1)),
    )
    config = {
        "input": str(inp),
        "scan_topic": scan_topic,
        "joint_topic": joints,
        "pose_topic": pose_topic,
        "tf_frames": list(frames) if frames else None,
        "calibration": None if calibration is None else str(calibration),
    }
    return rec, config, report


def build_options(
    *,
    robot: str | None = None,
    offset_ms: float | None = None,
    no_sync: bool = False,
    per_beam_poses: bool = True,
    keep_all: bool = False,
    range_offset_m: float = 0.0,
):
    """CLI-style options into :class:`slam.assemble.AssembleOptions` (errors name the option)."""
    from slam.assemble import AssembleOptions

    if offset_ms is not None and no_sync:
        raise InputError("give either --offset-ms or --no-sync, not both")
    if offset_ms is not None and not (offset_ms == offset_ms and abs(offset_ms) != float("inf")):
        raise InputError(f"--offset-ms must be a finite number, got {offset_ms}")
    try:
        return AssembleOptions(
            robot=robot,
            offset_s=None if offset_ms is None else offset_ms / 1000.0,
            no_sync=no_sync,
            per_beam_poses=per_beam_poses,
            keep_all=keep_all,
            range_offset_m=range_offset_m,
        )
    except ValidationError as e:
        raise InputError(f"invalid option {validation_message(e)}") from None


def run_cloud(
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
    no_sync: bool = False,
    per_beam_poses: bool = True,
    keep_all: bool = False,
    fmt: str = "ply",
    force: bool = False,
    progress: Callable[[str, float], None] | None = None,
) -> CloudRun:
    """Read ``inp``, assemble it (:func:`slam.assemble.assemble`) and write the outputs into ``out``.

    The output folder appears complete or not at all (:func:`slam.io.outdir.atomic_output_dir`).
    """
    from slam.assemble import assemble
    from slam.io.outdir import check_output_dir

    frames = _check_cloud_args(fmt, joint_topic, pose_topic, tf_frames)
    offset_ms, range_offset_m, cal_notes = _calibration_offsets(calibration, offset_ms, no_sync)
    opts = build_options(
        robot=robot,
        offset_ms=offset_ms,
        no_sync=no_sync,
        per_beam_poses=per_beam_poses,
        keep_all=keep_all,
        range_offset_m=range_offset_m,
    )
    out = Path(out)
    check_output_dir(out, force)  # fail before reading a large bag, not after

    rec, config, report = read_source(inp, scan_topic, joint_topic, pose_topic, frames, robot, calibration, progress)
    res = assemble(rec, opts, progress=report)
    config = {
        **config,
        "format": fmt,
        "assemble": opts.model_dump(mode="json"),
        "robot": res.meta.get("robot"),
        "T_flange_sensor": res.meta.get("T_flange_sensor"),
    }
    report("write", 0.0)
    _write_cloud(out, force, fmt, res, _sync_entries(res, rec, cal_notes), config)
    report("write", 1.0)
    n_points = int(res.meta["counts"]["valid_points"])
    meta = dict(rec.meta)
    meta["warnings"] = list(meta.get("warnings", [])) + cal_notes
    return CloudRun(out_dir=out, result=res, n_points=n_points, recording_meta=meta)


def _check_cloud_args(
    fmt: str, joint_topic: str | None, pose_topic: str | None, tf_frames: str | tuple[str, str] | None
) -> tuple[str, str] | None:
    """Check the format and the pose source of :func:`run_cloud`; return the /tf frames, if any."""
    if fmt not in ("ply", "uos"):
        raise InputError(f"--format {fmt!r}: choose 'ply' or 'uos'")
    if joint_topic is not None and pose_topic is not None:
        raise InputError("give either --joint-topic or --pose-topic, not both")
    return parse_tf_frames(tf_frames) if isinstance(tf_frames, str) or tf_frames is None else tuple(tf_frames)


def _calibration_offsets(
    calibration: Path | str | None, offset_ms: float | None, no_sync: bool
) -> tuple[float | None, float, list[str]]:
    """The time offset (ms) and range offset (m) to assemble with, taking the calibration file's
    where no option overrides them, and the notes on what of the file is not used."""
    cal_notes: list[str] = []
    range_offset_m = 0.0
    if calibration is not None:
        from slam.io.calib import read_calibration_file

        cal = read_calibration_file(calibration)
        if cal.time_offset_s is not None:
            if offset_ms is None and not no_sync:
                offset_ms = cal.time_offset_s * 1e3
            else:
                cal_notes.append(
                    f"the calibration's time offset {cal.time_offset_s * 1e3:.3f} ms is not used: "
                    + ("--no-sync" if no_sync else f"--offset-ms {offset_ms:g}")
                    + " given"
                )
        range_offset_m = cal.range_offset_m or 0.0
    return offset_ms, range_offset_m, cal_notes


def _sync_entries(res, rec, cal_notes: list[str]) -> dict:
    """The content of sync.json: the offset found (or none), the assembly counts, all warnings."""
    sync = res.sync.to_dict() if res.sync is not None else {"method": "none", "rsi_delay_s": 0.0}
    sync["assemble"] = res.meta["counts"]
    sync["warnings"] = list(rec.meta.get("warnings", [])) + cal_notes + list(res.meta.get("warnings", []))
    return sync


def _write_cloud(out: Path, force: bool, fmt: str, res, sync: dict, config: dict) -> None:
    """Write the survey (PLY or 3DTK), sync.json and config.json into ``out``, atomically."""
    from slam.io.outdir import atomic_output_dir, write_json

    survey = res.survey
    with atomic_output_dir(out, force) as tmp:
        if fmt == "uos":
            from slam.io.tum import write_tum
            from slam.io.uos import write_uos

            write_uos(tmp, survey)
            write_tum(tmp / "trajectory.tum", survey.trajectory)
        else:
            from slam.io.survey_io import write_survey

            write_survey(
                tmp,
                survey,
                extra={
                    "assemble": {k: v for k, v in res.meta.items() if k != "timings_s"},
                    "rsi_delay_s": res.sync.rsi_delay_s if res.sync else 0.0,
                },
            )
        write_json(tmp / "sync.json", sync)
        write_json(tmp / "config.json", config)
