"""``ctbench run``: every stage in its own folder, skipped when up to date, figures and .rrd."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from eval.run import run_pipeline
from eval.runspec import RunSpec, parse_spec
from slam.errors import InputError

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    spec = RunSpec(program="x", time_scale=0.05, distortions=("linear:x:0.3",), correct=False)
    return spec, out, run_pipeline(spec, out)


def test_each_stage_writes_its_folder_and_the_report_holds_the_figures(quick_run):
    spec, out, res = quick_run
    assert res.stages_run == ("dataset", "cloud", "distorted", "eval")
    for sub in (
        "dataset/recording.bag",
        "cloud/cloud.ply",
        "distorted/trajectory.tum",
        "eval/metrics.json",
        "eval/report.md",
        "eval/recording.rrd",
    ):
        assert (out / sub).exists(), sub
    report = (out / "eval" / "report.md").read_text()
    pngs = [p.name for p in (out / "eval").glob("*.png")]
    assert pngs and all(f"({p})" in report for p in pngs)
    for p in (out / "eval").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the distortion is what the metrics see: 0.3 m at the end of a linear ramp
    assert res.metrics_input["trajectory.position_error_max_m"] == pytest.approx(0.3, abs=0.01)
    assert res.metrics_corrected == {}


def test_an_up_to_date_run_skips_every_stage(quick_run):
    spec, out, _ = quick_run
    again = run_pipeline(spec, out)
    assert again.stages_run == ()
    assert again.metrics_input == quick_run[2].metrics_input


def test_another_configuration_needs_force_and_then_reuses_the_unchanged_stages(quick_run, tmp_path):
    spec, out, _ = quick_run
    other = spec.model_copy(update={"distortions": ("sine:z:0.1:3",)})
    with pytest.raises(InputError, match="another configuration; pass --force"):
        run_pipeline(other, out)
    res = run_pipeline(other, out, force=True)
    assert res.stages_run == ("distorted", "eval")  # the dataset and the cloud were reused
    assert res.metrics_input["trajectory.position_error_max_m"] == pytest.approx(0.1, abs=0.01)
    run_pipeline(spec, out, force=True)  # restore for the other tests of this module


def test_every_stage_after_a_rebuilt_one_is_rebuilt(quick_run):
    """The cloud is rebuilt (its folder was lost): the distorted survey and the evaluation made from
    the old cloud are stale even though their markers match the configuration."""
    import shutil

    spec, out, first = quick_run
    shutil.rmtree(out / "cloud")
    before = (out / "eval" / "metrics.json").stat().st_mtime_ns
    res = run_pipeline(spec, out)
    assert res.stages_run == ("cloud", "distorted", "eval")
    assert (out / "eval" / "metrics.json").stat().st_mtime_ns != before
    assert (
        res.metrics_input["trajectory.position_error_max_m"] == first.metrics_input["trajectory.position_error_max_m"]
    )


def test_the_rrd_holds_the_documented_entities(quick_run):
    from rerun.chunk import RrdReader

    _, out, _ = quick_run
    paths = {c.entity_path for c in RrdReader(out / "eval" / "recording.rrd").store().stream()}
    for p in ("scene", "trajector", "cloud", "arm", "error"):
        assert any(p in q for q in paths), (p, sorted(paths))


def test_run_specs_reject_unknown_keys_and_bad_distortions():
    with pytest.raises(InputError, match="unknown key"):
        parse_spec({"program": "x", "rsi_delay": 3}, "test")
    with pytest.raises(InputError, match="distortion"):
        parse_spec({"program": "x", "distortions": ["linear:x"]}, "test")


def test_the_run_command_prints_the_key_numbers(tmp_path):
    out = tmp_path / "r"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "eval",
            "run",
            "--program",
            "x",
            "--time-scale",
            "0.05",
            "--distortion",
            "linear:yaw:2",
            "--sync",
            "truth",
            "--no-correct",
            "--no-rrd",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    assert "trajectory max orientation error" in r.stdout and "report:" in r.stdout
    m = json.loads((out / "eval" / "metrics.json").read_text())
    assert m["trajectory.orientation_error_max_deg"] == pytest.approx(2.0, abs=0.05)
    assert not (out / "eval" / "recording.rrd").exists()
