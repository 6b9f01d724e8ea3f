"""``ctbench cloud``: a recording (dataset folder or bag) to a 3D cloud, with the time sync.

Writes into ``--out``: ``trajectory.tum``, ``cloud.ply``, ``survey.json`` (or, with ``--format
uos``, the 3DTK ``scanNNN.3d`` / ``scanNNN.pose`` files), ``sync.json`` (the offset found, the
standstills of both streams, counts) and ``config.json`` (the resolved options).

Every beam takes the pose of its own time by default (``--per-profile-poses``: one pose per
profile). A ``--calibration`` file gives the arm and the mount and, when it holds them, the time
offset (used as ``--offset-ms``, unless ``--offset-ms`` or ``--no-sync`` is given) and the range
offset (subtracted from every range).
"""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands import _common as rec_opt
from eval.commands._common import echo, stage_progress
from eval.stages.cloud import run_cloud


def register(app: typer.Typer) -> None:
    @app.command("cloud")
    def cloud_cmd(
        inp: Path = rec_opt.RECORDING_IN,
        out: Path = typer.Option(..., "--out", help="Output folder."),
        scan_topic: str = rec_opt.SCAN_TOPIC,
        joint_topic: str | None = rec_opt.JOINT_TOPIC,
        pose_topic: str | None = rec_opt.POSE_TOPIC,
        tf_frames: str | None = rec_opt.TF_FRAMES,
        robot: str | None = rec_opt.ROBOT,
        calibration: Path | None = typer.Option(
            None,
            "--calibration",
            help="YAML/JSON file with robot and T_flange_sensor, optionally time_offset_s "
            "and range_offset_m (applied; from ctbench calibrate).",
        ),
        offset_ms: float | None = typer.Option(
            None, "--offset-ms", help="Force the arm stream's delay behind the laser, ms."
        ),
        no_sync: bool = typer.Option(False, "--no-sync", help="Take the stamps as they are (no time sync)."),
        per_beam_poses: bool = typer.Option(
            True,
            "--per-beam-poses/--per-profile-poses",
            help="Every beam at the pose of its own time, or one pose per profile.",
        ),
        keep_all: bool = typer.Option(False, "--keep-all", help="Keep the standstills too (not only the motion)."),
        fmt: str = typer.Option("ply", "--format", help="'ply' (trajectory.tum + cloud.ply) or 'uos' (3DTK)."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        """Build the 3D cloud of a recording: time sync, kinematics, interpolation, mount."""
        with stage_progress() as cb:
            run = run_cloud(
                inp,
                out,
                scan_topic=scan_topic,
                joint_topic=joint_topic,
                pose_topic=pose_topic,
                tf_frames=tf_frames,
                robot=robot,
                calibration=calibration,
                offset_ms=offset_ms,
                no_sync=no_sync,
                per_beam_poses=per_beam_poses,
                keep_all=keep_all,
                fmt=fmt,
                force=force,
                progress=cb,
            )
        res = run.result
        c = res.meta["counts"]
        s = res.sync
        if s is None or s.method == "none":
            sync_txt = "no sync (stamps as recorded)"
        elif s.method == "forced":
            sync_txt = f"offset forced to {s.rsi_delay_s * 1e3:.3f} ms"
        else:
            sync_txt = f"arm delay {s.rsi_delay_s * 1e3:.3f} +- {s.uncertainty_s * 1e3:.3f} ms ({s.method})"
        echo(f"cloud: {c['profiles_kept']} of {c['profiles_in']} profiles kept, {run.n_points} points; {sync_txt}")
        for w in list(run.recording_meta.get("warnings", [])) + list(res.meta.get("warnings", [])):
            echo(f"  warning: {w}")
        echo(
            f"  {run.out_dir}/ ({'3DTK scans' if fmt == 'uos' else 'trajectory.tum, cloud.ply'}, sync.json, config.json)"
        )
