"""``ctbench distort``: a Survey with linear, sinusoidal (paper, 4.2) and random-walk trajectory distortions.

Writes into ``--out`` the distorted survey (``trajectory.tum``, ``cloud.ply`` re-projected with
the distorted poses, ``survey.json``) and ``distortion.json`` (the specs, SI units).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer

from eval.commands._common import echo
from slam.errors import InputError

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


@dataclass(frozen=True)
class DistortRun:
    out_dir: Path
    n_profiles: int
    labels: tuple[str, ...]
    max_offset_m: float


def run_distort(inp: Path | str, out: Path | str, linear: list[str] | None = None, sine: list[str] | None = None,
                force: bool = False, random_walk: list[str] | None = None) -> DistortRun:
    """Read the survey ``inp``, distort it, write it to ``out`` (atomically)."""
    from eval.distort import distort, parse_spec
    from slam.io.outdir import atomic_output_dir, check_output_dir, write_json
    from slam.io.survey_io import read_survey, write_survey

    specs = ([parse_spec("linear", t) for t in (linear or [])] + [parse_spec("sine", t) for t in (sine or [])]
             + [parse_spec("random-walk", t) for t in (random_walk or [])])
    if not specs:
        raise InputError("give at least one --linear AXIS:AMP, --sine AXIS:AMP:WAVENUMBER or "
                         "--random-walk AXIS:AMP[:SEED]")
    check_output_dir(Path(out), force)
    survey = read_survey(inp)
    dist = distort(survey, specs)
    moved = float(abs(dist.trajectory.positions_m - survey.trajectory.positions_m).max()) if len(survey) else 0.0
    labels = tuple(s.label() for s in specs)
    with atomic_output_dir(out, force=force) as tmp:
        write_survey(tmp, dist, extra={"distortions": [s.model_dump() for s in specs]})
        write_json(tmp / "distortion.json", {"input": str(inp), "distortions": [s.model_dump() for s in specs],
                                             "labels": list(labels)})
    return DistortRun(Path(out), len(dist), labels, moved)


def register(app: typer.Typer) -> None:
    @app.command("distort", help=HELP)
    def distort_cmd(
        inp: Path = typer.Argument(..., metavar="IN", help="Survey folder (trajectory.tum + cloud.ply)."),
        out: Path = typer.Option(..., "--out", help="Output folder."),
        linear: Optional[list[str]] = typer.Option(None, "--linear", help="AXIS:AMP, linear in time (repeatable)."),
        sine: Optional[list[str]] = typer.Option(
            None, "--sine", help="AXIS:AMP:WAVENUMBER, WAVENUMBER = periods over the trajectory (repeatable)."),
        random_walk: Optional[list[str]] = typer.Option(
            None, "--random-walk", help="AXIS:AMP[:SEED], a velocity random walk whose largest excursion is AMP "
            "(repeatable)."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        res = run_distort(inp, out, linear, sine, force, random_walk)
        echo(f"distorted {res.n_profiles} profiles: {'; '.join(res.labels)} "
             f"(largest position offset {res.max_offset_m:.3f} m)")
        echo(f"  {res.out_dir}/ (trajectory.tum, cloud.ply, survey.json, distortion.json)")
