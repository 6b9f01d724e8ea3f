"""Parameters and bad input of ct-SLAM: clear errors that name the option."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from eval.cli import main
from eval.stages.correct import build_params
from slam.ctslam import SlamParams, correct, load_preset, preset_names
from slam.errors import InputError, SlamError
from slam.io.survey_io import write_survey
from slam.types import Profiles, Survey, Trajectory


def _survey(n=50, b=31):
    ang = np.linspace(-2.3, 2.3, b)
    prof = Profiles(
        100.0 + 0.02 * np.arange(n), np.full((n, b), 2.0, np.float32), np.ones((n, b), np.float32), ang, 1 / 36000
    )
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 1, 3] = np.linspace(0, 0.5, n)
    return Survey(prof, Trajectory(prof.stamps_s, T))


def test_presets_keep_the_paper_values():
    table1 = {"circle": (100, 200, 200), "multiline": (400, 400, 200), "x-a": (4200, 4200, 50), "x-b": (250, 500, 100)}
    for name, (k, l, it) in table1.items():
        p = load_preset(f"{name}:paper")
        assert (p.metascans.k, p.metascans.l, p.solver.iterations, p.pairs.td_s, p.pairs.d_max_m) == (
            k,
            l,
            it,
            4.0,
            0.25,
        )
        assert (p.solver.convergence_m, p.solver.convergence_rad) == (0.0, 0.0)  # the paper's iterations, all of them
        # the paper's method: point-to-point pairs (its Eq. 2), a fixed prior, no range offset
        assert p.pairs.metric == "point" and not p.prior.estimate and not p.range_offset.estimate
    with pytest.raises(SlamError, match="unknown preset"):
        load_preset("spiral")
    with pytest.raises(SlamError, match="variant"):
        load_preset("circle:fast")


def test_every_preset_file_loads_and_validates():
    names = preset_names()
    assert names[:2] == ["circle", "multiline"] and len(names) == 7
    for name in names:
        for variant in ("", ":paper", ":recommended"):
            assert isinstance(load_preset(name + variant), SlamParams)
        assert load_preset(name) == load_preset(f"{name}:recommended")
    # each recommended preset differs from the default configuration
    assert all(load_preset(n) != SlamParams() for n in names)


@pytest.mark.parametrize(
    "text, msg",
    [
        ("[recommended]\npairs.td = 1.0\n", "[recommended]: pairs.td: Extra inputs are not permitted"),
        ("[recommended]\nmetascans.k = 'many'\n", "[recommended]: metascans.k: Input should be a valid integer"),
        ("[paper]\nsolver = 3\n", "[paper]: solver: Input should be a valid dictionary"),
        ("description = 'x'\n[recommended]\n[tuned]\na = 1\n", "unknown key(s) tuned"),
        ("pairs.td_s = 0.0\n", "pairs.td_s: Input should be greater than 0"),
        ("pairs.td_s = \n", "not valid TOML"),
    ],
)
def test_a_bad_preset_file_is_one_line_naming_the_file_and_key(tmp_path, text, msg):
    f = tmp_path / "mine.toml"
    f.write_text(text)
    variant = ":paper" if "[paper]" in text else ""
    with pytest.raises(InputError) as e:
        load_preset(f"{f}{variant}")
    assert str(f) in str(e.value) and msg in str(e.value) and "\n" not in str(e.value)


def test_a_preset_file_of_bare_overrides(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text("description = 'mine'\npairs.td_s = 2.0\n[solver]\niterations = 3\n")
    p = load_preset(str(f))
    assert (p.pairs.td_s, p.solver.iterations, p.metascans.k) == (2.0, 3, SlamParams().metascans.k)
    # and from the command
    assert build_params(preset=str(f), td=1.5).pairs.td_s == 1.5


def test_params_validation():
    with pytest.raises(ValidationError, match="l >= k"):
        SlamParams(metascans={"k": 400, "l": 200})
    for bad in (
        {"pairs": {"d_max_m": 0.0}},
        {"pairs": {"d_max_m": -1.0}},
        {"pairs": {"td_s": 0.0}},
        {"metascans": {"k": 0}},
        {"points": {"voxel_m": 0.0}},
        {"kk": 1},
        {"pairs": {"kk": 1}},
        {"prior": {"acc_sigma_m": 0.0}},
    ):
        with pytest.raises(ValidationError):
            SlamParams(**bad)
    p = SlamParams()
    with pytest.raises(ValidationError):
        p.pairs.td_s = 5.0  # frozen
    q = p.with_overrides({"pairs.td_s": 2.0, "metascans": {"k": 10, "l": 20}})
    assert (q.pairs.td_s, q.metascans.k, q.metascans.l, q.pairs.d_max_m) == (2.0, 10, 20, p.pairs.d_max_m)
    with pytest.raises(ValidationError, match="metascans.k"):
        p.with_overrides({"metascans.k.x": 1})


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"k": 10, "l": 5}, "metascans.l=5 < metascans.k=10"),
        ({"d_max": 0.0}, "--d-max"),
        ({"d_max": -0.1}, "--d-max"),
        ({"td": -1.0}, "--td"),
        ({"params": ["nonsense=1"]}, "--param nonsense: Extra inputs are not permitted"),
        ({"params": ["pairs.nonsense=1"]}, "--param pairs.nonsense"),
        ({"params": ["pairs.td_s=-1"]}, "--td"),
        ({"preset": "nope"}, "unknown preset"),
    ],
)
def test_build_params_errors_name_the_option(kw, msg):
    with pytest.raises((InputError, SlamError), match=msg):
        build_params(**kw)


def test_correct_rejects_parameters_larger_than_the_trajectory():
    s = _survey(50)
    with pytest.raises(SlamError, match="k=60 is larger than the trajectory"):
        correct(s, SlamParams(metascans={"k": 60, "l": 60}))
    with pytest.raises(SlamError, match="l=80 is larger"):
        correct(s, SlamParams(metascans={"k": 10, "l": 80}))


def test_correct_rejects_non_rigid_poses():
    s = _survey(50)
    T = np.array(s.trajectory.T_world_sensor)
    T[7, :3, :3] *= 1.01
    bad = s.with_trajectory(Trajectory(s.trajectory.stamps_s, T))
    with pytest.raises(SlamError, match="pose 7 is not a rigid transform"):
        correct(bad, SlamParams(metascans={"k": 10, "l": 10}))


def test_correct_command_errors(tmp_path, capsys):
    s = _survey(50)
    d = tmp_path / "in"
    write_survey(d, s)
    rc = main(["correct", str(d), "--out", str(tmp_path / "o"), "--k", "100", "--l", "100"])
    assert rc == 2 and "larger than the trajectory" in capsys.readouterr().err
    rc = main(["correct", str(d), "--out", str(tmp_path / "o"), "--d-max", "0"])
    assert rc == 2 and "--d-max" in capsys.readouterr().err
    rc = main(["correct", str(d), "--out", str(tmp_path / "o"), "--k", "20", "--l", "10"])
    assert rc == 2 and "l >= k" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    # a trajectory file with a NaN pose
    lines = (d / "trajectory.tum").read_text().splitlines()
    parts = lines[3].split()
    parts[2] = "nan"
    lines[3] = " ".join(parts)
    (d / "trajectory.tum").write_text("\n".join(lines) + "\n")
    rc = main(["correct", str(d), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "nan" in err.lower()
