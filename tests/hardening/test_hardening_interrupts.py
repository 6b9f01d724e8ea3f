"""Interruptions (issue 7): SIGINT / SIGTERM to a running command, an exception midway. What is
left must never look complete: no output folder (or, for `run`, only stage folders carrying their
stage.json marker), no temporary `.tmp-*` folders; a rerun resumes from what was finished."""

import signal
import time
from pathlib import Path

import pytest

from _hardening_common import leftovers, popen

INTERRUPTED = "ctbench: interrupted ({}); partial outputs were removed, finished ones kept"


def _wait_for(pred, proc, timeout_s=120.0, what=""):
    t0 = time.monotonic()
    while not pred():
        assert proc.poll() is None, f"the command ended before {what}: {proc.communicate()}"
        assert time.monotonic() - t0 < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.02)


def _stop(proc, sig):
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def _last_line(err: str) -> str:
    return [ln for ln in err.splitlines() if ln.strip()][-1]


def test_sigint_while_simulate_writes_its_dataset_leaves_nothing(tmp_path):
    # the signal arrives while the temporary dataset folder is being filled
    p = popen("simulate", "--program", "circle", "--time-scale", "0.3", "--out", "D", cwd=tmp_path)
    _wait_for(lambda: any(x.name.startswith(".tmp-D") for x in tmp_path.iterdir()), p, what="the temporary folder")
    rc, out, err = _stop(p, signal.SIGINT)
    assert rc == 130, err
    assert _last_line(err) == INTERRUPTED.format("SIGINT") and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_sigterm_while_simulate_computes_leaves_nothing(tmp_path):
    p = popen("simulate", "--program", "circle", "--time-scale", "0.3", "--out", "D", cwd=tmp_path)
    # pybullet announces itself when the command has started (imported inside the command)
    for line in p.stderr:
        if "pybullet build time" in line:
            break
    time.sleep(1.0)
    assert p.poll() is None
    rc, out, err = _stop(p, signal.SIGTERM)
    assert rc == 143, err
    assert _last_line(err) == INTERRUPTED.format("SIGTERM") and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_sigint_during_a_run_keeps_only_marked_stages(tmp_path):
    out = tmp_path / "R"
    p = popen("run", "--program", "x", "--time-scale", "0.05", "--no-correct", "--no-rrd", "--out", out, cwd=tmp_path)
    _wait_for(lambda: (out / "dataset" / "stage.json").exists(), p, what="the dataset stage")
    rc, _, err = _stop(p, signal.SIGINT)
    assert rc == 130, err
    assert _last_line(err) == INTERRUPTED.format("SIGINT")
    assert leftovers(tmp_path) == []
    stages = sorted(d.name for d in out.iterdir() if d.is_dir())
    assert "dataset" in stages and "eval" not in stages
    for s in stages:
        assert (out / s / "stage.json").exists(), f"{s} has no stage.json marker"
    assert not (out / "run.json").exists()


def test_an_exception_while_writing_a_cloud_leaves_nothing(tmp_path, monkeypatch):
    import slam.io.survey_io as survey_io

    from _hardening_common import cli

    ds = tmp_path / "ds"
    assert cli("simulate", "--program", "x", "--time-scale", "0.05", "--out", ds).rc == 0
    real = survey_io.write_cloud

    def half_then_fail(path, cloud):
        real(path, cloud)
        path.write_bytes(path.read_bytes()[:1000])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(survey_io, "write_cloud", half_then_fail)
    r = cli("cloud", ds, "--out", tmp_path / "c")
    assert r.rc == 3 and r.err_lines == [
        "ctbench: internal error: OSError: [Errno 28] No space left on device (run with --debug for the traceback)"
    ]
    assert not (tmp_path / "c").exists() and leftovers(tmp_path) == []


def test_an_exception_in_a_run_stage_keeps_the_finished_stages_and_a_rerun_resumes(tmp_path, monkeypatch):
    import slam.io.survey_io as survey_io
    from eval.run import run_pipeline
    from eval.runspec import parse_spec

    spec = parse_spec(
        {
            "program": "x",
            "time_scale": 0.05,
            "noise": "none",
            "distortions": ["linear:x:0.5"],
            "correct": False,
            "rrd": False,
            "evaluation": "metrics",
        },
        "test",
    )
    real = survey_io.write_survey

    def fail_in_distorted(folder, survey, extra=None):
        real(folder, survey, extra)
        if ".tmp-distorted" in str(folder):
            raise RuntimeError("power cut")

    monkeypatch.setattr(survey_io, "write_survey", fail_in_distorted)
    out = tmp_path / "R"
    with pytest.raises(RuntimeError, match="power cut"):
        run_pipeline(spec, out)
    assert sorted(d.name for d in out.iterdir()) == ["cloud", "dataset"]
    assert (out / "cloud" / "stage.json").exists() and (out / "dataset" / "stage.json").exists()
    assert leftovers(tmp_path) == []
    before = (out / "dataset" / "stage.json").stat().st_mtime_ns
    monkeypatch.setattr(survey_io, "write_survey", real)
    res = run_pipeline(spec, out)
    assert res.stages_run == ("distorted", "eval")
    assert (out / "dataset" / "stage.json").stat().st_mtime_ns == before
    assert res.metrics_input["trajectory.position_error_max_m"] == pytest.approx(0.5, abs=0.05)


def test_a_stage_stopped_between_its_output_and_its_marker_leaves_no_unmarked_folder(tmp_path, monkeypatch):
    """The stage's folder is moved into place before its marker is written; a signal in between
    must not leave a complete-looking folder without a marker, and a rerun builds it again."""
    import eval.run as runmod
    from eval.run import run_pipeline
    from eval.runspec import parse_spec

    spec = parse_spec(
        {"program": "x", "time_scale": 0.05, "correct": False, "rrd": False, "evaluation": "metrics"}, "test"
    )
    real = runmod._mark

    def interrupted_at_eval(folder, stage, section, wall_s):
        if stage == "eval":
            assert (folder / "metrics.json").exists()  # the output has landed
            raise KeyboardInterrupt
        real(folder, stage, section, wall_s)

    monkeypatch.setattr(runmod, "_mark", interrupted_at_eval)
    out = tmp_path / "R"
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(spec, out)
    assert sorted(d.name for d in out.iterdir() if d.is_dir()) == ["cloud", "dataset"]
    assert leftovers(tmp_path) == []
    monkeypatch.setattr(runmod, "_mark", real)
    assert run_pipeline(spec, out).stages_run == ("eval",)
    assert (out / "eval" / "stage.json").exists()


def test_an_exception_while_simulate_writes_leaves_nothing(tmp_path, monkeypatch):
    import sim.simulate as simmod

    from _hardening_common import cli

    def fail(*a, **k):
        raise MemoryError("out of memory")

    monkeypatch.setattr(simmod, "write_truth", fail)
    r = cli("simulate", "--program", "x", "--time-scale", "0.05", "--out", tmp_path / "D")
    assert r.rc == 3 and "MemoryError: out of memory" in r.err_lines[0] and len(r.err_lines) == 1
    assert list(tmp_path.iterdir()) == []


def test_an_exception_while_writing_an_outside_rrd_leaves_nothing(tmp_path, monkeypatch):
    import eval.evaluation as evaluation

    from _hardening_common import cli, write_good_survey

    good = write_good_survey(tmp_path / "s")

    def half_then_fail(path, *a, **k):
        Path(path).write_bytes(b"RRF2" + b"\0" * 100)
        raise RuntimeError("viewer crashed")

    monkeypatch.setattr(evaluation, "_write_rrd", half_then_fail)
    rrd = tmp_path / "views" / "run.rrd"
    rrd.parent.mkdir()
    r = cli("evaluate", "--estimate", good, "--reference", good, "--out", tmp_path / "ev", "--no-figures", "--rrd", rrd)
    assert r.rc == 3 and "RuntimeError: viewer crashed" in r.err_lines[0]
    assert not (tmp_path / "ev").exists() and not rrd.exists()
    assert leftovers(tmp_path) == []
