"""``ctbench distort``: a Survey with linear, sinusoidal (paper, 4.2) and random-walk trajectory distortions.

Writes into ``--out`` the distorted survey (``trajectory.tum``, ``cloud.ply`` re-projected with
the distorted poses, ``survey.json``) and ``distortion.json`` (the specs, SI units).
"""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands._common import echo
from eval.stages.distort import run_distort

HELP = """Distort the trajectory of a survey (IN: a survey folder from `ctbench cloud`).

--linear AXIS:AMP adds an offset growing linearly in time from 0 at the first profile to AMP at
the last. --sine AXIS:AMP:WAVENUMBER adds AMP * sin(2 pi * WAVENUMBER * tau), tau the time
normalised to [0, 1] over the trajectory: WAVENUMBER is the number of periods over the whole
trajectory (the paper's 12.5, 20, 40). --random-walk AXIS:AMP[:SEED] adds a seeded velocity
random walk (white noise on the acceleration, like the drift of odometry or an INS) scaled so
that its largest excursion over the trajectory is AMP (SEED 0 by default; every axis draws its
own walk). AXIS is x, y, z (base frame, AMP in metres) or roll, pitch, yaw (about the sensor's
own axes, AMP in degrees). Options repeat and combine; offsets on one axis add.
"""


def register(app: typer.Typer) -> None:
    @app.command("distort", help=HELP)
    def distort_cmd(
        inp: Path = typer.Argument(..., metavar="IN", help="Survey folder (trajectory.tum + cloud.ply)."),
        out: Path = typer.Option(..., "--out", help="Output folder."),
        linear: list[str] | None = typer.Option(None, "--linear", help="AXIS:AMP, linear in time (repeatable)."),
        sine: list[str] | None = typer.Option(
            None, "--sine", help="AXIS:AMP:WAVENUMBER, WAVENUMBER = periods over the trajectory (repeatable)."
        ),
        random_walk: list[str] | None = typer.Option(
            None,
            "--random-walk",
            help="AXIS:AMP[:SEED], a velocity random walk whose largest excursion is AMP (repeatable).",
        ),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        res = run_distort(inp, out, linear, sine, force, random_walk)
        echo(
            f"distorted {res.n_profiles} profiles: {'; '.join(res.labels)} "
            f"(largest position offset {res.max_offset_m:.3f} m)"
        )
        echo(f"  {res.out_dir}/ (trajectory.tum, cloud.ply, survey.json, distortion.json)")
