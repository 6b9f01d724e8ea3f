"""The continuous-time SLAM of a survey (``ctbench correct``).

Writes the corrected survey (``trajectory.tum``, ``cloud.ply``, ``survey.json``) and
``slam.json``: the parameters, per-iteration statistics (mean pose change, pair counts, wall time
of pairs / assembly / solve), the metascan stage, unconstrained stretches, warnings.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eval.stages.options import parse_key_values
from slam.errors import InputError, validation_issue


@dataclass(frozen=True)
class CorrectRun:
    """What ``run_correct`` wrote: the output folder and the SLAM result."""

    out_dir: Path
    result: Any  # slam.ctslam.SlamResult


OPTION_NAMES = {
    "metascans.k": "--k",
    "metascans.l": "--l",
    "pairs.td_s": "--td",
    "pairs.d_max_m": "--d-max",
    "solver.iterations": "--iterations",
    "points.voxel_m": "--voxel",
}


def build_params(
    preset: str | None = None,
    k: int | None = None,
    l: int | None = None,
    td: float | None = None,
    d_max: float | None = None,
    iterations: int | None = None,
    voxel: float | None = None,
    params: list[str] | dict | None = None,
):
    """SlamParams from a preset (default: the default configuration) and explicit options; errors
    name the option."""
    from pydantic import ValidationError

    from slam.ctslam import SlamParams, load_preset

    base = load_preset(preset) if preset else SlamParams()
    over: dict[str, Any] = dict(params) if isinstance(params, dict) else parse_key_values(params or [], "--param")
    over = {key: _listed(v) for key, v in over.items()}
    for key, val in (
        ("metascans.k", k),
        ("metascans.l", l),
        ("pairs.td_s", td),
        ("pairs.d_max_m", d_max),
        ("solver.iterations", iterations),
        ("points.voxel_m", voxel),
    ):
        if val is not None:
            over[key] = val
    try:
        return base.with_overrides(over)
    except ValidationError as e:
        loc, msg, _ = validation_issue(e)
        name = OPTION_NAMES.get(loc, f"--param {loc}" if loc else "parameters")
        raise InputError(f"{name}: {msg}") from None


def _listed(v: Any) -> Any:
    """``"2,1.5,1"`` (a list option given on the command line) as [2.0, 1.5, 1.0]."""
    if isinstance(v, str) and "," in v:
        try:
            return [float(x) for x in v.split(",")]
        except ValueError:
            return v
    return v


def run_correct(inp: Path | str, out: Path | str, params, force: bool = False, progress=None) -> CorrectRun:
    """Read the survey ``inp``, correct it, write survey + slam.json to ``out`` (atomically)."""
    from slam.ctslam import correct
    from slam.io.outdir import atomic_output_dir, check_output_dir, write_json
    from slam.io.survey_io import read_survey, write_survey

    check_output_dir(Path(out), force)
    survey = read_survey(inp)
    res = correct(survey, params, progress=progress)
    with atomic_output_dir(out, force=force) as tmp:
        write_survey(tmp, res.survey, extra={"slam": params.model_dump(mode="json")})
        write_json(tmp / "slam.json", {"input": str(inp), **res.report.to_dict()})
    return CorrectRun(Path(out), res)
