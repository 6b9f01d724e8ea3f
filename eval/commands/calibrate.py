"""``ctbench calibrate``: the mount, the time offset and the range offset from a recording.

Reads a dataset folder or any bag ``ctbench cloud`` reads (same topic, robot and
``--calibration`` options; the calibration given is the initial guess) and writes into
``--out``:

- ``calibration.yaml``: robot, T_flange_sensor, time_offset_s, range_offset_m, and the standard
  deviation and the "determined" flag of every estimated component (:mod:`slam.io.calib`), ready
  for ``ctbench cloud --calibration``;
- ``report.md`` with ``residuals.png``: the estimates with their standard deviations, the map
  quality before and after (mean map entropy and plane variance, which need no truth), the
  point-to-plane residuals before and after, the iterations;
- ``calibration.json``: the whole result; ``config.json``: the resolved options.

The calibration is targetless (:mod:`slam.calibrate`). A component the motion does not
determine is left at its initial value and named in a warning; a calibration that does not
converge writes its outputs and ends with exit code 1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from eval.commands import _common as rec_opt
from eval.commands._common import echo, stage_progress
from eval.stages.calibrate import SHOW, CalibrateRun, build_calibrate_options, run_calibrate, show_value


def register(app: typer.Typer) -> None:
    @app.command("calibrate")
    def calibrate_cmd(
        inp: Path = rec_opt.RECORDING_IN,
        out: Path = typer.Option(..., "--out", help="Output folder."),
        estimate: str = typer.Option(
            "mount,time,range",
            "--estimate",
            help="What to estimate: any of mount, time, range (or single components: x, y, z, roll, pitch, yaw).",
        ),
        scan_topic: str = rec_opt.SCAN_TOPIC,
        joint_topic: str | None = rec_opt.JOINT_TOPIC,
        pose_topic: str | None = rec_opt.POSE_TOPIC,
        tf_frames: str | None = rec_opt.TF_FRAMES,
        robot: str | None = rec_opt.ROBOT,
        calibration: Path | None = typer.Option(
            None,
            "--calibration",
            help="Initial guess: a calibration file (robot, T_flange_sensor, optional time_offset_s, range_offset_m).",
        ),
        offset_ms: float | None = typer.Option(
            None,
            "--offset-ms",
            help="Initial time offset (arm behind laser), ms [default: the calibration file's, else 0].",
        ),
        param: list[str] = typer.Option([], "--param", help="Calibration parameter KEY=VALUE (repeatable)."),
        no_map_quality: bool = typer.Option(False, "--no-map-quality", help="Skip the map quality before/after."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        """Estimate the scanner mount, the time offset and the range offset from the recording itself."""
        import shlex
        import sys

        opts = build_calibrate_options(estimate, param)
        command = "ctbench " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
        with stage_progress() as cb:
            run = run_calibrate(
                inp,
                out,
                scan_topic=scan_topic,
                joint_topic=joint_topic,
                pose_topic=pose_topic,
                tf_frames=tf_frames,
                robot=robot,
                calibration=calibration,
                offset_ms=offset_ms,
                options=opts,
                map_quality=not no_map_quality,
                force=force,
                command=command,
                progress=cb,
            )
        for line in _summary(run):
            echo(line)
        if not run.result.converged:
            raise typer.Exit(1)


def _summary(run: CalibrateRun) -> list[str]:
    """The lines the command prints about a calibration: convergence, each estimated component
    with its standard deviation, the map quality before and after, the warnings and the files."""
    from slam.calibrate import COMPONENTS

    res = run.result
    lines = [
        f"calibrate: {res.counts['profiles_moving']} moving profiles, {res.counts['pairs']} pairs; "
        + (
            "converged"
            if res.converged
            else "DID NOT CONVERGE: the outputs are written for inspection; "
            "neither the estimate nor its sigma can be used"
        )
    ]
    init = np.concatenate([np.zeros(6), [res.time_offset_initial_s, res.range_offset_initial_m]])
    for i, c in enumerate(COMPONENTS):
        if c not in res.estimated:
            continue
        unit = SHOW[c][0]
        val = show_value(c, init[i] + res.correction[i])
        tail = (
            f"+- {show_value(c, res.sigma[c])} {unit}"
            if res.determined[c]
            else f"{unit} (not determined, initial value kept)"
        )
        lines.append(f"  {c:6s} {val:>10s} {tail}")
    if run.quality_before and run.quality_after:
        lines.append(
            f"  map entropy {run.quality_before['mean_map_entropy']:.4f} -> {run.quality_after['mean_map_entropy']:.4f}, "
            f"plane variance {run.quality_before['mean_plane_variance_m2'] * 1e6:.3f} -> "
            f"{run.quality_after['mean_plane_variance_m2'] * 1e6:.3f} mm^2"
        )
    for w in list(run.recording_meta.get("warnings", [])) + list(res.warnings):
        lines.append(f"  warning: {w}")
    lines.append(f"  {run.out_dir}/ (calibration.yaml, report.md, calibration.json)")
    return lines
