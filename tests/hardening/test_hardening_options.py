"""Options out of range and bad configuration files, for every command (issue 7): one line naming
the option / file / key, a non-zero exit, no output folder (and, for `run`, no stage run first)."""

import pytest

from _hardening_common import assert_nothing_written, cli, one_line_error


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["simulate", "--out", "OUT", "--program", "x", "--time-scale", "-0.5"],
            "--time-scale must be positive, got -0.5",
        ),
        (
            ["simulate", "--out", "OUT", "--program", "x", "--seed", "-1"],
            "Invalid value for '--seed': Input should be greater than or equal to 0 (see 'ctbench simulate --help')",
        ),
        (["simulate", "--out", "OUT", "--program", "x", "--rsi-delay-ms", "-3"], "Invalid value for '--rsi-delay-ms'"),
        (
            ["simulate", "--out", "OUT", "--program", "x", "--noise", "loud"],
            "--noise 'loud': choose 'default' or 'none'",
        ),
        (["simulate", "--out", "OUT", "--program", "x", "--bogus"], "No such option: --bogus"),
        (["simulate", "--program"], "Option '--program' requires an argument"),
        (
            ["run", "--out", "OUT", "--program", "x", "--time-scale", "-1"],
            "ctbench run: time_scale: Input should be greater than 0",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--preset", "nope"],
            "unknown preset 'nope'; choose one of circle, multiline, multiline-sine, multiline-sine40, x-a, x-b, circle-sine (optionally NAME:paper)",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--slam", "nope=1"],
            "SLAM option nope: Extra inputs are not permitted",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--slam", "metascans.k=0"],
            "SLAM option metascans.k: Input should be greater than or equal to 1",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--distortion", "linear:q:1"],
            "--distortion 'linear:q:1': unknown axis 'q'; choose one of x, y, z, roll, pitch, yaw",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--distortion", "sine:x:0.2:0"],
            "--distortion 'sine:x:0.2:0': the wavenumber (periods over the trajectory) must be positive",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--distortion", "shear:x:1"],
            "ctbench run: distortion 'shear:x:1': use linear:AXIS:AMP, sine:AXIS:AMP:WAVENUMBER or random-walk:AXIS:AMP[:SEED]",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--sync", "ntp"],
            "ctbench run: sync: Input should be 'standstill', 'none' or 'truth'",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--laser-offset-ms", "5000"],
            "ctbench run: laser_offset_ms: Input should be less than or equal to 2000",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--param", "nope=1"],
            "invalid simulation option nope: Extra inputs are not permitted",
        ),
        (
            ["run", "--out", "OUT", "--program", "x", "--calib-error", "0,0,0"],
            "--calib-error '0,0,0': expected 6 comma-separated numbers, got 3",
        ),
        (
            ["table", "--out", "OUT", "--rows", "circle-none,nope"],
            "--rows: unknown row(s) nope; rows: circle-none, circle-linear",
        ),
        (["table", "--out", "OUT", "--seed", "-2"], "Invalid value for '--seed'"),
        (
            ["sweep", "--out", "OUT", "sync", "--workers", "0"],
            "Invalid value for '--workers': Input should be greater than or equal to 1 (see 'ctbench sweep --help')",
        ),
        (
            ["sweep", "--out", "OUT", "no-such-sweep"],
            "sweep file no-such-sweep not found (built-in sweeps: sync, calibration)",
        ),
        (["frobnicate"], "No such command 'frobnicate'"),
    ],
)
def test_options_out_of_range(tmp_path, args, message):
    out = tmp_path / "out"
    one_line_error(cli(*(out if a == "OUT" else a for a in args)), message)
    assert_nothing_written(out)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--format", "xyz"], "--format 'xyz': choose 'ply' or 'uos'"),
        (["--offset-ms", "5", "--no-sync"], "give either --offset-ms or --no-sync, not both"),
        (["--offset-ms", "nan"], "--offset-ms must be a finite number, got nan"),
        (["--tf-frames", "base_link"], "--tf-frames 'base_link': expected PARENT:CHILD, e.g. base_link:flange"),
        (["--joint-topic", "/js", "--pose-topic", "/tool"], "give either --joint-topic or --pose-topic, not both"),
    ],
)
def test_cloud_options_out_of_range(tmp_path, args, message):
    ds = tmp_path / "ds"
    ds.mkdir()
    out = tmp_path / "out"
    one_line_error(cli("cloud", ds, "--out", out, *args), message)
    assert_nothing_written(out)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--c2c-model", "cubic"], "invalid evaluate option c2c_local_model: Input should be 'none' or 'plane'"),
        (["--max-distance", "-1"], "invalid evaluate option c2c_max_distance_m: Input should be greater than 0"),
        ([], "ctbench evaluate: give --reference DIR or --truth DATASET (or both)"),
    ],
)
def test_evaluate_options_out_of_range(tmp_path, args, message):
    est = tmp_path / "est"
    est.mkdir()
    out = tmp_path / "out"
    extra = ["--truth", est] if args else []
    one_line_error(cli("evaluate", "--estimate", est, "--out", out, *args, *extra), message)
    assert_nothing_written(out)


SWEEP_FILES = [
    ("[base]\ntime_scale = 'fast'\n", "time_scale: Input should be a valid number"),
    ("[base]\nseed = -1\n", "seed: Input should be greater than or equal to 0"),
    ("[base]\ncorrect = 'maybe'\n", "correct: Input should be a valid boolean"),
    ("[base]\nparams.radius_m = 'big'\n", "params.radius_m: Input should be a valid number"),
    ("[base]\nslam = 3\n", "slam: Input should be a valid dictionary"),
    ("[base]\nrsi_delay_ms = 5000\n", "rsi_delay_ms: Input should be less than or equal to 2000"),
    (
        "[base]\ndistortions = 'linear:x'\n",
        "distortion 'linear:x': use linear:AXIS:AMP, sine:AXIS:AMP:WAVENUMBER or random-walk:AXIS:AMP[:SEED]",
    ),
    (
        "[base]\ndistortions = 5\n",
        "distortions: Input should be a valid tuple",
    ),  # a validation message, not a TypeError
    ("cells = 3\n", "[base] and [grid] must be tables and [[cells]] an array of tables"),
    (
        "[[cells]]\nprogram = 'x'\n[[cells]]\nprogramme = 'x'\n",
        "unknown key(s) programme; valid keys: calib_dpitch_deg, calib_droll_deg",
    ),
    ("name = 'a'\nname = 'b'\n", "not valid TOML"),
    ("[grid]\nprogram = []\n", "grid key 'program' must be a non-empty list"),
]


@pytest.mark.parametrize("text, message", SWEEP_FILES)
def test_a_sweep_file_with_unknown_keys_or_wrong_types(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out"
    one_line_error(cli("sweep", f, "--out", out), f"{f}: ", message)
    assert_nothing_written(out)


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "robot: kr16\nT_flange_sensor: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\nmount: left\n",
            "unknown key(s) mount (allowed: robot, T_flange_sensor, time_offset_s, range_offset_m, sigma, determined)",
        ),
        (
            "robot: kr16\nT_flange_sensor: [[1,0,0,0],[0,1,0,0],[0,0,1,0]]\n",
            "'T_flange_sensor' must be a 4x4 matrix as 4 lists of 4 numbers",
        ),
        (
            "robot: kr16\nT_flange_sensor: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,'x']]\n",
            "T_flange_sensor[3][3] = 'x' is not a finite number",
        ),
        (
            "robot: 16\nT_flange_sensor: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
            "'robot' must be a non-empty string",
        ),
        ("robot: [kr16\n", "not valid YAML"),
    ],
)
def test_a_calibration_file_with_unknown_keys_or_wrong_types(tmp_path, text, message):
    from slam.io.bag import write_ros1_bag

    cal = tmp_path / "cal.yaml"
    cal.write_text(text)
    bag = tmp_path / "rec.bag"
    write_ros1_bag(bag, None, None, None)  # the calibration is read before the bag's messages
    out = tmp_path / "out"
    one_line_error(cli("cloud", bag, "--out", out, "--calibration", cal), f"{cal}: ", message)
    assert_nothing_written(out)


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"robot": 16}', "dataset.json: 'robot' must be a string"),
        ('{"robot": "kr16", "T_flange_sensor": [[1, 0], [0, 1]]}', "T_flange_sensor has shape (2, 2), need (4, 4)"),
        ('{"robot": "kr16",', "dataset.json: not valid JSON"),
        ("[1, 2, 3]", "dataset.json: expected a JSON object"),
    ],
)
def test_a_dataset_json_with_wrong_types(tmp_path, content, message):
    from slam.io.bag import write_ros1_bag

    ds = tmp_path / "ds"
    ds.mkdir()
    write_ros1_bag(ds / "recording.bag", None, None, None)
    (ds / "dataset.json").write_text(content)
    out = tmp_path / "out"
    one_line_error(cli("cloud", ds, "--out", out), message)
    assert_nothing_written(out)


def test_an_existing_output_is_kept_without_force(tmp_path):
    # every command refuses to overwrite before doing any work, and leaves the folder as it was
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    ds = tmp_path / "ds"
    ds.mkdir()
    for args in (
        ["cloud", ds],
        ["distort", ds, "--linear", "x:1"],
        ["correct", ds],
        ["evaluate", "--estimate", ds, "--truth", ds],
    ):
        one_line_error(cli(*args, "--out", out), f"output folder {out} exists; pass --force to overwrite it")
    assert [p.name for p in out.iterdir()] == ["precious.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "out"]


def test_a_run_with_a_bad_later_option_starts_no_stage(tmp_path):
    # the preset is only needed by the correction stage, but it is checked before the simulation
    out = tmp_path / "run"
    r = cli("run", "--program", "x", "--time-scale", "0.05", "--preset", "x-c", "--out", out)
    one_line_error(r, "unknown preset 'x-c'")
    assert not out.exists()


def test_unexpected_failures_are_one_line_too(tmp_path, monkeypatch):
    # a bug (not a bad input) still ends with one line and exit 3; --debug lets it through
    import eval.stages.cloud as cloud_stage

    def boom(*a, **k):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(cloud_stage, "build_options", boom)
    r = cli("cloud", tmp_path, "--out", tmp_path / "o")
    assert r.rc == 3 and r.err_lines == [
        "ctbench: internal error: ZeroDivisionError: float division by zero (run with --debug for the traceback)"
    ]
    with pytest.raises(ZeroDivisionError):
        cli("--debug", "cloud", tmp_path, "--out", tmp_path / "o")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("cmd", ["simulate", "cloud", "distort", "correct", "evaluate", "run", "table", "sweep"])
def test_an_output_that_is_a_file_is_named(tmp_path, cmd):
    # every command names the output, `sweep` and `table` too (no internal NotADirectoryError / FileExistsError)
    from slam.io.bag import write_ros1_bag

    out = tmp_path / "out"
    out.write_text("not a folder")
    inp = tmp_path / "in"
    inp.mkdir()
    write_ros1_bag(tmp_path / "rec.bag", None, None, None)
    sweep = tmp_path / "s.toml"
    sweep.write_text("[base]\nprogram = 'x'\n")
    args = {
        "simulate": ["--program", "x"],
        "cloud": [tmp_path / "rec.bag"],
        "distort": [inp, "--linear", "x:1"],
        "correct": [inp],
        "evaluate": ["--estimate", inp, "--truth", inp],
        "run": ["--program", "x"],
        "table": ["--rows", "circle-none"],
        "sweep": [sweep],
    }[cmd]
    for force in ([], ["--force"]) if cmd not in ("sweep", "table", "run") else ([],):
        line = one_line_error(cli(cmd, *args, "--out", out, *force), str(out))
        assert "exists" in line
    assert out.read_text() == "not a folder"


def test_a_command_module_that_does_not_import_is_a_loud_error():
    # a broken command must stop `ctbench` with the import error, not leave its subcommand out
    import subprocess
    import sys

    code = "import sys; sys.modules['eval.commands.table'] = None; import eval.cli"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "eval.commands.table" in r.stderr and "ModuleNotFoundError" in r.stderr
