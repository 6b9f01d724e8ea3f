"""``ctbench run``: simulate -> cloud -> distort -> correct -> evaluate in one go.

Each stage writes its own subfolder of the run folder (``dataset/``, ``cloud/``, ``distorted/``,
``corrected/``, ``eval/``; with ``calibrate`` also ``calibration/``, the output of ``ctbench
calibrate`` started from the cloud's time offset, and ``calibrated/``, the cloud built again with
that calibration, which distort / correct / evaluate then take) atomically, then a
``stage.json`` marker holding the hash of the part of the configuration it depends on. A stage whose folder carries the marker of the same
configuration is skipped, so re-running a run (or resuming an interrupted one) only does what is
missing; a folder without a marker (or with another configuration) is rebuilt, and so is every
stage after a rebuilt one (its input changed). A run with a ``variant`` name (``ctbench table``
runs the default and a tuned preset on the same data) writes its correction and evaluation to
``corrected-VARIANT/`` and ``eval-VARIANT/`` and reuses the stages before them.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from eval.allocator import release_freed_memory
from eval.runspec import RunSpec, spec_hash
from slam.errors import InputError, validation_message
from slam.io.outdir import read_json, write_json

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]
STAGES = ("dataset", "cloud", "calibration", "calibrated", "distorted", "corrected", "eval")


@dataclass(frozen=True)
class RunResult:
    """What a run produced.

    metrics_input : metrics of the uncorrected survey (distorted, or the cloud) against the truth.
    metrics_corrected : metrics of the corrected survey (empty when ``correct`` is off).
    """

    out_dir: Path
    spec: RunSpec
    metrics_input: dict
    metrics_corrected: dict
    stages_run: tuple[str, ...]
    wall_s: dict[str, float] = field(default_factory=dict)
    report: Path | None = None
    rrd: Path | None = None


def slam_params_for(spec: RunSpec):
    """The SLAM parameters of a run: the default configuration, or the preset the run names, with
    the run's ``slam`` overrides (dotted keys). Nothing here looks at the distortion: the
    correction configures itself from the survey."""
    from pydantic import ValidationError

    from slam.ctslam import SlamParams, load_preset

    base = load_preset(spec.preset) if spec.preset else SlamParams()
    if not spec.slam:
        return base
    try:
        return base.with_overrides(dict(spec.slam))
    except ValidationError as e:
        raise InputError(f"SLAM option {validation_message(e)}") from None


def _done(folder: Path, h: str) -> bool:
    marker = folder / "stage.json"
    if not marker.exists():
        return False
    try:
        return read_json(marker).get("hash") == h
    except InputError:
        return False


def _mark(folder: Path, stage: str, section: dict, wall_s: float) -> None:
    # written beside and renamed: an interrupted write must not leave a half marker (unreadable,
    # it would make the finished stage look like another configuration's)
    tmp = folder / ".stage.json.tmp"
    write_json(tmp, {"stage": stage, "hash": spec_hash(section), "config": section, "wall_s": round(wall_s, 3)})
    os.replace(tmp, folder / "stage.json")


def _strip_input(metrics: dict) -> tuple[dict, dict]:
    """Split evaluate()'s metrics into (input, estimate) by the ``input.`` prefix."""
    inp = {k[len("input.") :]: v for k, v in metrics.items() if k.startswith("input.")}
    est = {k: v for k, v in metrics.items() if not k.startswith("input.")}
    return inp, est


def run_pipeline(
    spec: RunSpec, out: Path | str, force: bool = False, progress: Progress | None = None, variant: str | None = None
) -> RunResult:
    """Run every stage of ``spec`` into ``out`` (see the module docstring).

    Parameters
    ----------
    spec : the run configuration.
    out : run folder. A stage whose folder holds the marker of the same configuration is skipped
        (its output would be byte-identical); one holding another configuration is replaced only
        with ``force``; one without a marker (an interrupted stage) is rebuilt.
    progress : callback (stage, fraction).
    variant : name of the correction and evaluation folders' suffix (see the module doc).
    """
    from sim.simulate import simulate

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"run output {out} exists and is not a folder")
    sim_cfg, params, cal_opts = _checked_options(spec)
    out.mkdir(parents=True, exist_ok=True)
    stages = _Stages(out, force, progress)
    dataset = stages.run(
        "dataset",
        spec.section("dataset"),
        lambda f: simulate(sim_cfg, f, force=True, progress=stages.progress_of("simulate")),
    )
    cloud = _cloud_stage(stages, spec, dataset)
    base = cloud if cal_opts is None else _calibration_stages(stages, spec, dataset, cloud, cal_opts)
    uncorrected = base
    if spec.distortions:
        uncorrected = stages.run("distorted", spec.section("distorted"), lambda f: _distort(base, f, spec.distortions))
    suffix = f"-{variant}" if variant else ""
    corrected = None if params is None else _correct_stage(stages, spec, uncorrected, params, suffix)
    ev_dir, rrd = _eval_stage(stages, spec, dataset, uncorrected, corrected, suffix)
    return _run_result(stages, spec, ev_dir, rrd, corrected is not None, suffix)


@dataclass(frozen=True)
class _Stages:
    """The stages of one run folder: each is skipped when up to date, else built and marked; the
    names of those built (in order) and their wall times are kept."""

    out: Path
    force: bool
    progress: Progress | None
    ran: list[str] = field(default_factory=list)
    wall: dict[str, float] = field(default_factory=dict)

    def progress_of(self, stage: str) -> Progress | None:
        """The run's progress callback with the stage's name in front of the sub-stage's."""
        progress = self.progress
        return (lambda s, f: progress(f"{stage}:{s}", f)) if progress else None

    def run(self, name: str, section: dict, fn: Callable[[Path], None]) -> Path:
        """The stage's folder, built by ``fn(folder)`` unless it holds the marker of ``section``."""
        folder = self.out / name
        h = spec_hash(section)
        # a stage built from an upstream stage that was just rebuilt is stale whatever its marker
        # says (the upstream output changed under it, e.g. new SLAM defaults): rebuild it too
        upstream_rebuilt = bool(self.ran)
        if not upstream_rebuilt and _done(folder, h):
            log.info("stage %s: up to date, skipped", name)
            return folder
        if (folder / "stage.json").exists() and not self.force and not upstream_rebuilt:
            raise InputError(f"{folder} holds the output of another configuration; pass --force to replace it")
        release_freed_memory()  # what the previous stage freed: the peak is one stage's, not the sum
        t0 = time.perf_counter()
        try:
            fn(folder)
            self.wall[name] = round(time.perf_counter() - t0, 3)
            _mark(folder, name, section, self.wall[name])
        except BaseException:
            # the stage moves its output into place before the marker is written: stopped in
            # between (a signal, a full disk), the folder is complete but unmarked, and a folder
            # without its marker is a partial output (rebuilt on resume): remove it
            if folder.is_dir() and not (folder / "stage.json").exists():
                shutil.rmtree(folder, ignore_errors=True)
            raise
        self.ran.append(name)
        return folder


def _checked_options(spec: RunSpec):
    """The simulation configuration, the SLAM parameters (None without ``correct``) and the
    calibration options (None without ``calibrate``) of a run. Every option a later stage needs
    is checked here, before the first stage runs: a bad --preset, --slam key or distortion must
    not cost a simulation first."""
    from eval.stages.simulate import build_sim_config

    sim_cfg = build_sim_config(
        spec.program,
        spec.seed,
        spec.time_scale,
        spec.scene,
        spec.robot,
        spec.rsi_delay_ms,
        spec.laser_offset_ms,
        0.0,
        0.0,
        spec.calib_error,
        spec.noise,
        dict(spec.params),
    )
    _distortion_specs(spec.distortions)
    params = slam_params_for(spec) if spec.correct else None
    cal_opts = None
    if spec.calibrate:
        from eval.stages.calibrate import build_calibrate_options

        cal_opts = build_calibrate_options(spec.calibrate_estimate)
    return sim_cfg, params, cal_opts


def _cloud_stage(stages: _Stages, spec: RunSpec, dataset: Path) -> Path:
    """The survey of the dataset, synchronised as ``spec.sync`` says."""
    from eval.stages.cloud import run_cloud

    offset_ms = (spec.rsi_delay_ms - spec.laser_offset_ms) if spec.sync == "truth" else None
    return stages.run(
        "cloud",
        spec.section("cloud"),
        lambda f: run_cloud(
            dataset,
            f,
            offset_ms=offset_ms,
            no_sync=spec.sync == "none",
            per_beam_poses=spec.per_beam_poses,
            force=True,
            progress=stages.progress_of("cloud"),
        ),
    )


def _calibration_stages(stages: _Stages, spec: RunSpec, dataset: Path, cloud: Path, cal_opts) -> Path:
    """The calibration estimated from the recording, and the cloud built again with it (its folder)."""
    from eval.stages.cloud import run_cloud

    calib = stages.run(
        "calibration",
        spec.section("calibration"),
        lambda f: _calibrate(
            dataset, cloud, f, cal_opts, light=spec.evaluation == "metrics", progress=stages.progress_of("calibrate")
        ),
    )
    return stages.run(
        "calibrated",
        spec.section("calibrated"),
        lambda f: run_cloud(
            dataset,
            f,
            calibration=calib / "calibration.yaml",
            per_beam_poses=spec.per_beam_poses,
            force=True,
            progress=stages.progress_of("calibrated"),
        ),
    )


def _correct_stage(stages: _Stages, spec: RunSpec, uncorrected: Path, params, suffix: str) -> Path:
    """The ct-SLAM correction of the uncorrected survey with ``params``."""
    return stages.run(
        f"corrected{suffix}",
        {**spec.section("corrected"), "params": params.model_dump(mode="json")},
        lambda f: _correct(uncorrected, f, params, stages.progress_of("correct")),
    )


def _eval_stage(
    stages: _Stages, spec: RunSpec, dataset: Path, uncorrected: Path, corrected: Path | None, suffix: str
) -> tuple[Path, Path | None]:
    """The evaluation of the corrected survey (else of the uncorrected one) against the truth,
    with the uncorrected survey as its input when there is a correction: the evaluation's
    folder and the recording asked for (None: none)."""
    from eval.evaluation import EvaluateOptions, evaluate_dirs

    ev_section = {**spec.model_dump(mode="json"), "stage": "eval"}
    light = spec.evaluation == "metrics"
    ev_opts = EvaluateOptions(
        figures=not light, map_quality=not light, **({"surface_max_points": 100_000} if light else {})
    )
    ev_dir = stages.out / f"eval{suffix}"
    rrd = (ev_dir / "recording.rrd") if spec.rrd and not light else None
    estimate = corrected if corrected is not None else uncorrected
    stages.run(
        f"eval{suffix}",
        ev_section,
        lambda f: evaluate_dirs(
            estimate,
            f,
            truth_dir=dataset,
            input_dir=uncorrected if corrected is not None else None,
            rrd=rrd,
            force=True,
            options=ev_opts,
            title=_title(spec),
            progress=stages.progress_of("evaluate"),
        ),
    )
    return ev_dir, rrd


def _run_result(
    stages: _Stages, spec: RunSpec, ev_dir: Path, rrd: Path | None, corrected: bool, suffix: str
) -> RunResult:
    """The run's metrics read back from the evaluation, ``run{suffix}.json`` written beside the stages."""
    metrics = read_json(ev_dir / "metrics.json")
    m_in, m_est = _strip_input(metrics)
    if not corrected:
        m_in, m_est = m_est, {}
    out = stages.out
    write_json(
        out / f"run{suffix}.json",
        {"spec": spec.model_dump(mode="json"), "stages_run": stages.ran, "wall_s": stages.wall},
    )
    report = ev_dir / "report.md"
    return RunResult(
        out_dir=out,
        spec=spec,
        metrics_input=m_in,
        metrics_corrected=m_est,
        stages_run=tuple(stages.ran),
        wall_s=stages.wall,
        report=report if report.exists() else None,
        rrd=rrd if rrd is not None and rrd.exists() else None,
    )


def _title(spec: RunSpec) -> str:
    dist = ", ".join(spec.distortions) or "no distortion"
    return f"ctbench run: {spec.program}, {dist}"


def _distortion_specs(distortions: tuple[str, ...]) -> list:
    """``KIND:...`` strings into DistortionSpecs (:func:`eval.distort.parse_distortion`); errors name the string."""
    from eval.distort import parse_distortion

    return [parse_distortion(d) for d in distortions]


def _calibrate(dataset: Path, cloud: Path, out: Path, options, light: bool, progress) -> None:
    """``ctbench calibrate`` of the dataset from the cloud stage's time offset; a calibration that
    does not converge fails the run."""
    from eval.stages.calibrate import run_calibrate
    from slam.calibrate import CalibrationError

    offset_s = float(read_json(cloud / "sync.json").get("rsi_delay_s", 0.0))
    run = run_calibrate(
        dataset, out, offset_ms=offset_s * 1e3, options=options, map_quality=not light, force=True, progress=progress
    )
    if not run.result.converged:
        import shutil

        shutil.rmtree(out, ignore_errors=True)  # not marked as done: a rerun tries again
        raise CalibrationError(f"calibration of {dataset}: {run.result.message}")


def _distort(inp: Path, out: Path, distortions: tuple[str, ...]) -> None:
    from eval.stages.distort import run_distort

    kinds = [d.partition(":") for d in distortions]
    run_distort(
        inp,
        out,
        linear=[r for k, _, r in kinds if k == "linear"],
        sine=[r for k, _, r in kinds if k == "sine"],
        force=True,
        random_walk=[r for k, _, r in kinds if k == "random-walk"],
    )


def _correct(inp: Path, out: Path, params, progress) -> None:
    from eval.stages.correct import run_correct

    run_correct(
        inp,
        out,
        params,
        force=True,
        progress=(lambda done, total, stage: progress(stage, done / max(total, 1))) if progress else None,
    )
