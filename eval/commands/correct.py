"""``ctbench correct``: the continuous-time SLAM of a survey.

Writes into ``--out`` the corrected survey (``trajectory.tum``, ``cloud.ply``, ``survey.json``)
and ``slam.json``: the parameters, per-iteration statistics (mean pose change, pair counts, wall
time of pairs / assembly / solve), the metascan stage, unconstrained stretches, warnings.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from eval.commands._common import echo
from eval.stages.correct import build_params, run_correct


def register(app: typer.Typer) -> None:
    @app.command("correct")
    def correct_cmd(
        inp: Path = typer.Argument(..., metavar="IN", help="Survey folder (trajectory.tum + cloud.ply)."),
        out: Path = typer.Option(..., "--out", help="Output folder."),
        preset: str | None = typer.Option(
            None,
            "--preset",
            help="A tuned preset instead of the default configuration: circle, multiline, "
            "multiline-sine (wavenumber ~20), multiline-sine40, x-a, x-b, circle-sine, NAME:paper (the paper's "
            "method, point-to-point, with Table 1's k, l and iterations) or a .toml file of overrides.",
        ),
        k: int | None = typer.Option(None, "--k", help="A metascan every k profiles."),
        l: int | None = typer.Option(None, "--l", help="Profiles per metascan (l >= k)."),
        td: float | None = typer.Option(None, "--td", help="Pairs only between points at least td seconds apart."),
        d_max: float | None = typer.Option(None, "--d-max", help="Largest point-pair distance, m."),
        iterations: int | None = typer.Option(None, "--iterations", help="Semi-rigid iterations at most."),
        voxel: float | None = typer.Option(None, "--voxel", help="Point reduction voxel, m."),
        param: list[str] | None = typer.Option(
            None, "--param", help="Any parameter as a dotted KEY=VALUE (repeatable), e.g. pairs.metric=point."
        ),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        """Continuous-time SLAM (the paper's): metascans + LUM, then semi-rigid iterations."""
        from tqdm import tqdm

        params = build_params(preset, k, l, td, d_max, iterations, voxel, param)
        bars: dict[str, tqdm] = {}

        def progress(done: int, total: int, stage: str) -> None:
            if not sys.stderr.isatty():
                return
            bar = bars.get(stage)
            if bar is None:
                for b in bars.values():
                    b.close()
                bar = bars[stage] = tqdm(total=total, desc=f"{stage:>10}", unit="it", leave=False)
            bar.n = done
            bar.refresh()

        try:
            run = run_correct(inp, out, params, force, progress)
        finally:
            for b in bars.values():
                b.close()
        rep = run.result.report
        its = rep.iterations
        last = its[-1] if its else None
        echo(
            f"corrected {rep.n_profiles} profiles: {rep.n_metascans} metascans, {len(its)} semi-rigid "
            f"iteration(s){' (converged)' if rep.converged else ''}"
            + (f", last: {last.pairs} pairs, mean change {last.mean_dt_m:.2e} m" if last else "")
            + f"; {rep.wall_s.get('total', 0.0):.1f} s"
        )
        for line in _choices(rep, params):
            echo(f"  {line}")
        if params.range_offset.estimate and its:
            echo(f"  range offset of the scanner: {1000 * rep.range_bias_m:+.1f} mm (removed from the corrected cloud)")
        for w in rep.warnings:
            echo(f"  warning: {w}")
        echo(f"  {run.out_dir}/ (trajectory.tum, cloud.ply, survey.json, slam.json)")


def _choices(rep, params) -> list[str]:
    """What the data decided in the run: whether LUM ran after the sequential pass and whether its
    correction was kept; where the normals were estimated again."""
    out = []
    mc = rep.metascan_check
    move = mc.get("sequential_move_m")
    if mc.get("skipped"):
        out.append(
            f"metascans: LUM skipped, the sequential pass moved no point by more than {1000 * move:.0f} mm "
            f"(limit {1000 * params.metascans.skip_share * params.pairs.d_max_m:.0f} mm); "
            f"semi-rigid from the fine d_max"
        )
    elif "kept" in mc:
        out.append(f"metascans: correction {'kept' if mc['kept'] else 'refused'} by the surface check")
    asked = [st for st in rep.iterations if st.normals_tilt_rad is not None]
    if asked:
        done = [st.iteration for st in asked if st.normals_renewed]
        out.append(
            "normals: estimated again before iteration(s) " + ", ".join(map(str, done))
            if done
            else f"normals: kept (the trajectory's change would tilt them by {1000 * max(st.normals_tilt_rad for st in asked):.2f} mrad at most)"
        )
    return out
