"""``ctbench run``: simulate -> cloud -> distort -> correct -> evaluate in one go."""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands._common import echo, stage_progress
from eval.stages.options import parse_floats, parse_key_values

KEY_METRICS = (
    ("trajectory.position_error_max_m", "trajectory max position error", "m"),
    ("trajectory.orientation_error_max_deg", "trajectory max orientation error", "deg"),
    ("cloud.c2c_mean_m", "cloud C2C mean to truth", "m"),
    ("cloud.c2c_p95_m", "cloud C2C p95", "m"),
    ("cloud.c2c_max_m", "cloud C2C max", "m"),
    ("truth.point_error_mean_m", "point error vs truth, mean*", "m"),
    ("truth.point_error_median_m", "point error vs truth, median*", "m"),
    ("truth.point_error_p95_m", "point error vs truth, p95*", "m"),
    ("truth.point_error_all_mean_m", "point error vs truth, mean, all", "m"),
)


def print_summary(res) -> None:
    """The key numbers of a run, before and after correction."""
    echo(f"run {res.spec.program}: {', '.join(res.spec.distortions) or 'no distortion'} -> {res.out_dir}")
    echo(f"  stages run: {', '.join(res.stages_run) or 'none (all up to date)'}")
    after = res.metrics_corrected
    for key, label, unit in KEY_METRICS:
        b = res.metrics_input.get(key)
        a = after.get(key)
        if b is None and a is None:
            continue
        fb = "-" if b is None else f"{b:.4f}"
        fa = "-" if a is None else f"{a:.4f}"
        echo(f"  {label:34s} {fb:>9} -> {fa:>9} {unit}" if after else f"  {label:34s} {fb:>9} {unit}")
    m = after or res.metrics_input
    if m.get("truth.mixed_pixel_share") is not None:
        drop = m.get("truth.dropout_share")
        echo(
            f"  * mixed pixels left out: {100 * m['truth.mixed_pixel_share']:.1f} % of the points"
            + (f"; dropouts {100 * drop:.2f} % of the beams hitting the scene" if drop is not None else "")
        )
    if res.report is not None:
        echo(f"  report: {res.report}")
    if res.rrd is not None:
        echo(f"  rerun recording: {res.rrd} (view with: rerun {res.rrd})")


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run_cmd(
        program: str = typer.Option(..., "--program", help="circle, multiline or x."),
        out: Path = typer.Option(..., "--out", help="Run folder (dataset/, cloud/, distorted/, corrected/, eval/)."),
        distortion: list[str] | None = typer.Option(
            None,
            "--distortion",
            help="linear:AXIS:AMP, sine:AXIS:AMP:WAVENUMBER or random-walk:AXIS:AMP[:SEED] "
            "(repeatable); axes x y z (m), roll pitch yaw (deg); wavenumber = periods "
            "over the whole trajectory.",
        ),
        preset: str | None = typer.Option(
            None, "--preset", help="SLAM preset (a Table 1 row group; NAME:paper for the paper's own values)."
        ),
        seed: int = typer.Option(0, "--seed", min=0),
        time_scale: float = typer.Option(1.0, "--time-scale", help="Multiplies every duration of the program."),
        scene: str = typer.Option("lab", "--scene"),
        robot: str = typer.Option("kr16", "--robot"),
        rsi_delay_ms: float = typer.Option(0.0, "--rsi-delay-ms", min=0),
        laser_offset_ms: float = typer.Option(0.0, "--laser-offset-ms"),
        calib_error: str = typer.Option("0,0,0,0,0,0", "--calib-error", help="'dx,dy,dz,droll,dpitch,dyaw' (m, deg)."),
        noise: str = typer.Option("default", "--noise", help="default or none."),
        sync: str = typer.Option(
            "standstill",
            "--sync",
            help="standstill (estimate), none (stamps as recorded) or truth (the injected offset).",
        ),
        per_beam_poses: bool = typer.Option(True, "--per-beam-poses/--per-profile-poses"),
        calibrate: bool = typer.Option(
            False,
            "--calibrate",
            help="Self-calibrate (ctbench calibrate) after the cloud and build the cloud again with the result.",
        ),
        calibrate_estimate: str = typer.Option(
            "mount,time,range", "--calibrate-estimate", help="What --calibrate estimates (mount, time, range)."
        ),
        correct: bool = typer.Option(True, "--correct/--no-correct", help="Run the continuous-time SLAM."),
        slam: list[str] | None = typer.Option(None, "--slam", help="SLAM parameter KEY=VALUE (repeatable)."),
        param: list[str] | None = typer.Option(None, "--param", help="Program parameter KEY=VALUE (repeatable)."),
        rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Write eval/recording.rrd."),
        force: bool = typer.Option(False, "--force", help="Replace stage outputs of another configuration."),
    ) -> None:
        """Simulate, build the cloud, distort, correct and evaluate, each stage in its own subfolder."""
        from eval.run import run_pipeline
        from eval.runspec import CALIB_KEYS, parse_spec

        ce = parse_floats(calib_error, 6, "--calib-error")
        spec = parse_spec(
            {
                "program": program,
                "distortions": tuple(distortion or ()),
                "preset": preset,
                "seed": seed,
                "time_scale": time_scale,
                "scene": scene,
                "robot": robot,
                "rsi_delay_ms": rsi_delay_ms,
                "laser_offset_ms": laser_offset_ms,
                "noise": noise,
                "sync": sync,
                "per_beam_poses": per_beam_poses,
                "calibrate": calibrate,
                "calibrate_estimate": calibrate_estimate,
                "correct": correct,
                "slam": parse_key_values(slam or [], "--slam"),
                "params": parse_key_values(param or [], "--param"),
                "rrd": rrd,
                **dict(zip(CALIB_KEYS, ce)),
            },
            "ctbench run",
        )
        with stage_progress() as cb:
            res = run_pipeline(spec, out, force=force, progress=cb)
        print_summary(res)
