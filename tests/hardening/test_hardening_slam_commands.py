"""`ctbench distort` and `ctbench correct` on broken surveys and bad options (issue 7): one line
naming the file / option, exit 2, no output folder; unbroken, the same folders work."""

import pytest

from _hardening_common import (
    SURVEY_BREAKS,
    assert_nothing_written,
    break_survey,
    cli,
    one_line_error,
    slug,
    write_good_survey,
)

COMMANDS = {
    "distort": lambda inp, out: cli("distort", inp, "--out", out, "--linear", "x:0.1"),
    "correct": lambda inp, out: cli("correct", inp, "--out", out, "--k", "10", "--l", "20", "--iterations", "1"),
}


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return write_good_survey(tmp_path_factory.mktemp("hsc") / "good")


@pytest.mark.parametrize("how", SURVEY_BREAKS)
@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_a_broken_survey_is_named(good, tmp_path, cmd, how):
    bad = tmp_path / slug(how)
    msg = break_survey(good, bad, how)
    out = tmp_path / "o"
    one_line_error(COMMANDS[cmd](bad, out), msg)
    assert_nothing_written(out)


def test_distort_works_on_the_unbroken_survey(good, tmp_path):
    r = COMMANDS["distort"](good, tmp_path / "o")
    assert r.rc == 0, r.err
    assert {p.name for p in (tmp_path / "o").iterdir()} == {
        "trajectory.tum",
        "cloud.ply",
        "survey.json",
        "distortion.json",
    }


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--preset", "spiral"],
            "unknown preset 'spiral'; choose one of circle, multiline, multiline-sine, multiline-sine40, x-a, x-b, circle-sine",
        ),
        (["--k", "0"], "--k: Input should be greater than or equal to 1"),
        (["--d-max", "-0.5"], "--d-max:"),
        (["--iterations", "-1"], "--iterations:"),
        (["--param", "no_such_knob=1"], "--param no_such_knob: Extra inputs are not permitted"),
        (["--param", "k"], "--param 'k': expected KEY=VALUE"),
        (["--k", "many"], "Invalid value for '--k': Input should be a valid integer"),
    ],
)
def test_correct_options_out_of_range(good, tmp_path, args, message):
    out = tmp_path / "o"
    one_line_error(cli("correct", good, "--out", out, *args), message)
    assert_nothing_written(out)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--linear", "x"], "--linear 'x': expected AXIS:AMP"),
        (["--linear", "x:inf"], "--linear 'x:inf': numbers must be finite"),
        (["--sine", "roll:2:-3"], "--sine 'roll:2:-3': the wavenumber (periods over the trajectory) must be positive"),
        (["--linear", "x:one"], "--linear 'x:one': expected AXIS:AMP with numbers"),
    ],
)
def test_distort_options_out_of_range(good, tmp_path, args, message):
    out = tmp_path / "o"
    one_line_error(cli("distort", good, "--out", out, *args), message)
    assert_nothing_written(out)
