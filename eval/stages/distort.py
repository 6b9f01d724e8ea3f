"""A Survey with linear, sinusoidal (paper, 4.2) and random-walk trajectory distortions (``ctbench distort``).

Writes the distorted survey (``trajectory.tum``, ``cloud.ply`` re-projected with the distorted
poses, ``survey.json``) and ``distortion.json`` (the specs, SI units).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from slam.errors import InputError


@dataclass(frozen=True)
class DistortRun:
    out_dir: Path
    n_profiles: int
    labels: tuple[str, ...]
    max_offset_m: float


def run_distort(
    inp: Path | str,
    out: Path | str,
    linear: list[str] | None = None,
    sine: list[str] | None = None,
    force: bool = False,
    random_walk: list[str] | None = None,
) -> DistortRun:
    """Read the survey ``inp``, distort it, write it to ``out`` (atomically)."""
    from eval.distort import distort, parse_spec
    from slam.io.outdir import atomic_output_dir, check_output_dir, write_json
    from slam.io.survey_io import read_survey, write_survey

    specs = (
        [parse_spec("linear", t) for t in (linear or [])]
        + [parse_spec("sine", t) for t in (sine or [])]
        + [parse_spec("random-walk", t) for t in (random_walk or [])]
    )
    if not specs:
        raise InputError(
            "give at least one --linear AXIS:AMP, --sine AXIS:AMP:WAVENUMBER or --random-walk AXIS:AMP[:SEED]"
        )
    check_output_dir(Path(out), force)
    survey = read_survey(inp)
    dist = distort(survey, specs)
    moved = float(abs(dist.trajectory.positions_m - survey.trajectory.positions_m).max()) if len(survey) else 0.0
    labels = tuple(s.label() for s in specs)
    with atomic_output_dir(out, force=force) as tmp:
        write_survey(tmp, dist, extra={"distortions": [s.model_dump() for s in specs]})
        write_json(
            tmp / "distortion.json",
            {"input": str(inp), "distortions": [s.model_dump() for s in specs], "labels": list(labels)},
        )
    return DistortRun(Path(out), len(dist), labels, moved)
