"""``ctbench evaluate``: metrics, figures, report and rerun recording of a corrected survey."""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands._common import echo, stage_progress
from slam.errors import InputError, validation_message


def _fmt(v, unit: str, scale: float = 1.0) -> str:
    return "—" if v is None else f"{v * scale:.4f} {unit}"


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    def evaluate_cmd(
        estimate: Path = typer.Option(
            ..., "--estimate", help="Survey folder to evaluate (trajectory.tum + cloud.ply + survey.json)."
        ),
        out: Path = typer.Option(..., "--out", help="Output folder: metrics.json, report.md, figures."),
        reference: Path | None = typer.Option(
            None, "--reference", help="Reference survey folder (e.g. the corrected undistorted data)."
        ),
        truth: Path | None = typer.Option(
            None, "--truth", help="Simulated dataset folder (truth/trajectory.tum, truth/points.ply, dataset.json)."
        ),
        input_dir: Path | None = typer.Option(
            None, "--input", help="The input (distorted) survey, for side-by-side figures and input.* metrics."
        ),
        rrd: Path | None = typer.Option(None, "--rrd", help="Also write a rerun recording to this .rrd file."),
        spawn: bool = typer.Option(
            False, "--spawn", help="Open the recording in the rerun viewer when one is installed."
        ),
        c2c_model: str = typer.Option(
            "none", "--c2c-model", help="C2C local model: 'none' (nearest point) or 'plane' (least squares, k=6)."
        ),
        max_distance: float | None = typer.Option(
            None, "--max-distance", help="C2C max distance, m (points beyond are counted apart)."
        ),
        align: bool = typer.Option(
            False, "--align", help="Umeyama SE(3) alignment before APE (default off: the first pose fixes the frame)."
        ),
        no_figures: bool = typer.Option(False, "--no-figures", help="Write metrics.json only (no report.md / PNGs)."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder / recording."),
    ) -> None:
        """Compare a survey with a reference survey and/or the simulated truth."""
        from eval.evaluation import evaluate_dirs
        from eval.viz import spawn_viewer

        if reference is None and truth is None:
            raise InputError("ctbench evaluate: give --reference DIR or --truth DATASET (or both)")
        if spawn and rrd is None:
            rrd = out / "recording.rrd"
        if rrd is not None and not force and rrd.exists():
            raise InputError(f"--rrd {rrd} exists; pass --force to overwrite it")
        opts = _options(c2c_model, max_distance, align, no_figures)
        with stage_progress() as cb:
            res = evaluate_dirs(
                estimate,
                out,
                reference_dir=reference,
                truth_dir=truth,
                input_dir=input_dir,
                rrd=rrd,
                force=force,
                options=opts,
                progress=cb,
            )
        for line in _summary(res):
            echo(line)
        if res.rrd_path is not None and spawn:
            echo("  " + spawn_viewer(res.rrd_path).message)


def _options(c2c_model: str, max_distance: float | None, align: bool, no_figures: bool):
    """The :class:`eval.evaluation.EvaluateOptions` of the command line; errors name the option."""
    from pydantic import ValidationError

    from eval.evaluation import EvaluateOptions

    try:
        return EvaluateOptions(
            c2c_local_model=c2c_model, c2c_max_distance_m=max_distance, ape_align=align, figures=not no_figures
        )
    except ValidationError as e:
        raise InputError(f"invalid evaluate option {validation_message(e)}") from None


def _summary(res) -> list[str]:
    """The lines the command prints about an :class:`eval.evaluation.EvaluateDirsResult`: the
    main metrics and the files written."""
    m = res.evaluation.metrics
    lines = [
        f"evaluated {m.get('evaluation.profiles')} profiles, {m.get('evaluation.points')} points "
        f"against the {res.evaluation.primary}",
        f"  trajectory: max {_fmt(m.get('trajectory.position_error_max_m'), 'm')}, "
        f"mean {_fmt(m.get('trajectory.position_error_mean_m'), 'm')}, "
        f"orientation max {_fmt(m.get('trajectory.orientation_error_max_deg'), 'deg')}",
        f"  cloud C2C: mean {_fmt(m.get('cloud.c2c_mean_m'), 'm')}, p95 {_fmt(m.get('cloud.c2c_p95_m'), 'm')}, "
        f"max {_fmt(m.get('cloud.c2c_max_m'), 'm')}",
    ]
    if "truth.point_error_mean_m" in m:
        lines += _truth_summary(m)
    lines.append(f"  {res.metrics_path}" + (f", {res.report_path}" if res.report_path else ""))
    if res.rrd_path is not None:
        lines.append(f"  rerun recording: {res.rrd_path}")
    return lines


def _truth_summary(m) -> list[str]:
    """The lines about the per-point errors against the truth, the mixed pixels and the dropouts."""
    left_out = "mixed pixels left out" if m.get("truth.mixed_pixel_share") is not None else "every point"
    lines = [
        f"  truth: point error ({left_out}) mean {_fmt(m.get('truth.point_error_mean_m'), 'm')}, "
        f"median {_fmt(m.get('truth.point_error_median_m'), 'm')}, "
        f"p95 {_fmt(m.get('truth.point_error_p95_m'), 'm')}; every point: mean "
        f"{_fmt(m.get('truth.point_error_all_mean_m'), 'm')}, max {_fmt(m.get('truth.point_error_all_max_m'), 'm')}"
    ]
    share = m.get("truth.mixed_pixel_share")
    drop = m.get("truth.dropout_share")
    if share is not None or drop is not None:
        pct = lambda v, d: "—" if v is None else f"{100 * v:.{d}f} %"
        lines.append(
            f"  truth: mixed pixels {pct(share, 1)} of the points, dropouts {pct(drop, 2)} of the beams "
            f"hitting the scene"
        )
    return lines
