"""ct-SLAM on a short simulated Multiline (noise-free, --time-scale 0.1, per-beam poses).

The last tests run the default configuration unchanged, as a user would. The others check one
mechanism each on the paper's formulation (``CLASSIC``), with the time parameters scaled to the
program, which runs ten times faster than the paper's: td 0.4 s (paper 4 s), metascans of 40
profiles (0.8 s; paper 400 = 8 s), and the random-walk intensities of the smoothness term by
1/sqrt(0.1) (the same correction then costs the same, see ``slam/ctslam/semirigid.py``).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from eval.cli import main
from eval.distort import DistortionSpec, distort
from eval.stages.simulate import build_sim_config
from sim.simulate import simulate
from slam import se3
from slam.assemble import AssembleOptions, assemble
from slam.ctslam import SlamParams, correct
from slam.errors import SlamError
from slam.io.bag import read_recording
from slam.io.survey_io import read_survey, write_survey
from slam.io.tum import read_tum
from slam.types import Survey, Trajectory

SCALE = 0.1
# the mechanism tests below: the paper's formulation (one pose per profile, a fixed first-order
# prior, damped steps, the plain pair search), each test switching on what it checks
CLASSIC = {
    "metascans.check": False,
    "normals.renew_iteration": 0,
    "normals.renew_every": 0,
    "pairs.d_max_factors": (1.0,),
    "pairs.by_orientation": False,
    "pairs.tangent_max_angle_deg": 0.0,
    "pairs.tangent_max_turn_rel": 0.0,
    "pairs.tangent_all_targets": False,
    "pairs.target_min_turn_rel": 0.0,
    "prior.acc_sigma_m": 0.0,
    "prior.acc_sigma_rad": 0.0,
    "prior.estimate": False,
    "solver.damping_m": 0.05,
    "solver.knot_s": 0.0,
    "pairs.anchor_end": False,
}
PARAMS = SlamParams().with_overrides(
    {
        **CLASSIC,
        "pairs.td_s": 4.0 * SCALE,
        "metascans.k": 40,
        "metascans.l": 40,
        "prior.vel_sigma_m": 0.001 / SCALE**0.5,
        "prior.vel_sigma_rad": 0.0001 / SCALE**0.5,
        "normals.neighbours": 12,
        "metascans.queries": 300,
        "metascans.d_max_factors": (1.0,),
        "solver.iterations": 10,
        "pairs.anchor_s": 8.0 * SCALE,
        "normals.window_s": 1.0 * SCALE,
    }
)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("ctslam_sim") / "ml"
    simulate(build_sim_config("multiline", seed=3, time_scale=SCALE, noise="none"), d)
    survey = assemble(read_recording(d), AssembleOptions(per_beam_poses=True, no_sync=True)).survey
    truth = read_tum(d / "truth" / "trajectory.tum").T_world_sensor[survey.profiles.profile_id]
    return survey, truth


def _errors(traj: Trajectory, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.linalg.norm(traj.positions_m - truth[:, :3, 3], axis=1)
    R = np.einsum("nji,njk->nik", truth[:, :3, :3], traj.T_world_sensor[:, :3, :3])
    return pos, np.rad2deg(se3.rotation_angle(R))


def test_input_is_the_truth(sim):
    survey, truth = sim
    pos, rot = _errors(survey.trajectory, truth)
    assert pos.max() < 1e-3 and rot.max() < 0.01


def test_undistorted_input_stays_within_5mm(sim):
    survey, truth = sim
    res = correct(survey, PARAMS)
    pos, rot = _errors(res.survey.trajectory, truth)
    assert pos.max() < 0.005, pos.max()
    assert rot.max() < 0.05, rot.max()
    np.testing.assert_allclose(
        res.survey.trajectory.T_world_sensor[0], survey.trajectory.T_world_sensor[0], atol=1e-12
    )  # the first profile fixes the frame


@pytest.mark.parametrize(
    "spec",
    [
        DistortionSpec(kind="linear", axis="x", amplitude=0.3),
        DistortionSpec(kind="linear", axis="z", amplitude=0.3),
        DistortionSpec(kind="linear", axis="yaw", amplitude=np.deg2rad(3.0)),
    ],
    ids=lambda s: s.label(),
)
def test_linear_distortion_is_reduced(sim, spec):
    survey, truth = sim
    bad = distort(survey, [spec])
    pos0, rot0 = _errors(bad.trajectory, truth)
    res = correct(bad, PARAMS)
    pos, rot = _errors(res.survey.trajectory, truth)
    # the issue asks for 5x; we reach far more (a few mm from 0.3 m, a few hundredths of a degree from 3)
    if spec.axis in ("x", "y", "z"):
        assert pos.max() <= pos0.max() / 5
    else:
        assert rot.max() <= rot0.max() / 5
    assert pos.max() < 0.01, pos.max()
    assert rot.max() < 0.1, rot.max()
    assert res.report.iterations and res.report.iterations[-1].mean_dt_m < 1e-3


@pytest.mark.slow
def test_pairs_by_orientation_reduce_a_z_drift(sim):
    """The options of ``multiline-sine40``: the pair search by surface orientation (horizontal /
    other targets apart, pairs accepted by the scan line where the scanner does not turn), the
    targets only where it turns, and the normals re-estimated after the coarse iterations and
    every second one after them correct a drift on z as the plain search does; the report says
    where they were renewed."""
    survey, truth = sim
    bad = distort(survey, [DistortionSpec(kind="linear", axis="z", amplitude=0.3)])
    # the short program rolls 10x faster (about 80 deg/s along its lines, 0 in the raises)
    opts = {
        "pairs.by_orientation": True,
        "pairs.tangent_max_angle_deg": 10.0,
        "pairs.tangent_max_turn_deg_s": 20.0,
        "pairs.tangent_all_targets": True,
        "normals.renew_iteration": 3,
        "normals.renew_every": 2,
        "normals.renew_residual_share": 0.0,  # at every scheduled iteration
    }
    res = correct(bad, PARAMS.with_overrides({**opts, "pairs.target_min_turn_deg_s": 20.0}))
    pos, rot = _errors(res.survey.trajectory, truth)
    assert pos.max() < 0.01, pos.max()
    assert rot.max() < 0.1, rot.max()
    done = [s.iteration for s in res.report.iterations]
    assert [s.iteration for s in res.report.iterations if s.normals_renewed] == [i for i in (3, 5, 7, 9) if i in done]
    # the raises (no roll) lose their targets, not their queries (one iteration each, with and
    # without the option)
    short = {**opts, "solver.iterations": 1}
    every = correct(bad, PARAMS.with_overrides(short)).report
    turning = correct(bad, PARAMS.with_overrides({**short, "pairs.target_min_turn_deg_s": 20.0})).report
    assert turning.n_queries == every.n_queries == res.report.n_queries
    assert turning.n_targets == res.report.n_targets
    still = _still_fraction(bad, 20.0)
    assert 0.05 < still < 0.5, still
    dropped = every.n_targets - turning.n_targets
    assert 0 < dropped <= 1.5 * still * every.n_targets, (dropped, every.n_targets, still)


def _still_fraction(survey, deg_s):
    """The fraction of profiles where the trajectory turns at most ``deg_s``."""
    R = survey.trajectory.T_world_sensor[:, :3, :3]
    rate = np.rad2deg(se3.step_angles(R)) / np.diff(survey.trajectory.stamps_s)
    return float(np.mean(rate <= deg_s))


def test_targets_only_where_the_scanner_turns_needs_a_turning_input(sim):
    """A turn threshold the input never exceeds leaves no target: a clear error naming the option."""
    survey, _ = sim
    with pytest.raises(SlamError, match="target_min_turn_deg_s=1e\\+06"):
        correct(survey, PARAMS.with_overrides({"pairs.target_min_turn_deg_s": 1e6, "solver.iterations": 1}))


# the second-order smoothness of the linear presets, at the test's time scale: its cost
# int |c''|^2 / sigma^2 dt grows as SCALE^-3 for the same correction, and the data of the short
# program, SCALE times fewer profiles, weigh SCALE times less: sigma x SCALE^-2
ACCEL = PARAMS.with_overrides(
    {
        "prior.vel_sigma_m": 0.01 / SCALE**0.5,
        "prior.vel_sigma_rad": 0.001 / SCALE**0.5,
        "prior.acc_sigma_m": 2e-5 / SCALE**2,
        "prior.acc_sigma_rad": 2e-5 / SCALE**2,
    }
)


@pytest.mark.slow
@pytest.mark.parametrize(
    "spec",
    [
        DistortionSpec(kind="linear", axis="x", amplitude=0.3),
        DistortionSpec(kind="linear", axis="yaw", amplitude=np.deg2rad(3.0)),
    ],
    ids=lambda s: s.label(),
)
def test_second_order_smoothness_corrects_a_linear_drift(sim, spec):
    """With the second-order term a constant drift costs nothing: the correction is at least as
    good as with the first-order term alone, and within 3 mm / 0.05 deg of the truth everywhere."""
    survey, truth = sim
    bad = distort(survey, [spec])
    res = correct(bad, ACCEL)
    pos, rot = _errors(res.survey.trajectory, truth)
    assert pos.max() < 0.003, pos.max()
    assert rot.max() < 0.05, rot.max()
    first, _ = _errors(correct(bad, PARAMS).survey.trajectory, truth)
    assert pos.max() <= first.max() + 2e-4, (pos.max(), first.max())


def test_a_constant_range_offset_is_estimated_and_removed(sim):
    """The scanner measures every range 20 mm too long: the semi-rigid step finds the offset and
    the corrected cloud is without it."""
    survey, truth = sim
    P = survey.profiles
    biased = Survey(
        dataclasses.replace(P, ranges_m=P.ranges_m + np.float32(0.02)), survey.trajectory, survey.per_beam_poses
    )
    res = correct(biased, PARAMS)
    assert res.report.range_bias_m == pytest.approx(0.02, abs=0.002)
    # the rolling scanner sees the surfaces from many directions: the lever is well above the limit
    assert res.report.range_offset_lever > 1.5 * PARAMS.range_offset.min_lever
    pos, _ = _errors(res.survey.trajectory, truth)
    assert pos.max() < 0.005, pos.max()
    ok = np.isfinite(P.ranges_m)
    dr = res.survey.profiles.ranges_m[ok].astype(float) - P.ranges_m[ok]
    assert np.abs(dr).max() < 0.002
    assert [it.range_bias_m for it in res.report.iterations][-1] == res.report.range_bias_m
    off = correct(biased, PARAMS.with_overrides({"range_offset.estimate": False}))
    assert off.report.range_bias_m == 0.0
    np.testing.assert_array_equal(off.survey.profiles.ranges_m, biased.profiles.ranges_m)


def test_a_range_offset_without_enough_lever_is_not_estimated(sim):
    """Below ``range_offset.min_lever`` the offset stays 0 from the first iteration on, with a
    warning, and the output keeps the measured ranges."""
    survey, _ = sim
    P = survey.profiles
    biased = Survey(
        dataclasses.replace(P, ranges_m=P.ranges_m + np.float32(0.02)), survey.trajectory, survey.per_beam_poses
    )
    # |g| = |n.(d_p - d_q)| <= 2 for unit rays and normals: no survey reaches a lever of 2.5
    res = correct(biased, PARAMS.with_overrides({"range_offset.min_lever": 2.5, "solver.iterations": 2}))
    assert 0.0 < res.report.range_offset_lever <= 2.0
    assert [it.range_bias_m for it in res.report.iterations] == [0.0, 0.0]
    assert res.report.range_bias_m == 0.0
    assert any("range offset is not estimated: its lever" in w for w in res.report.warnings)
    np.testing.assert_array_equal(res.survey.profiles.ranges_m, biased.profiles.ranges_m)


def test_a_range_offset_beyond_its_limit_is_reported_and_not_applied(sim):
    """The offset is held within 3 prior sigmas; one that runs to the limit is not trusted."""
    survey, _ = sim
    P = survey.profiles
    biased = Survey(
        dataclasses.replace(P, ranges_m=P.ranges_m + np.float32(0.02)), survey.trajectory, survey.per_beam_poses
    )
    res = correct(biased, PARAMS.with_overrides({"range_offset.prior_m": 0.005, "solver.iterations": 3}))
    assert max(abs(it.range_bias_m) for it in res.report.iterations) == pytest.approx(0.015)
    assert res.report.range_bias_m == 0.0
    assert any("range offset ran to its limit" in w for w in res.report.warnings)
    np.testing.assert_array_equal(res.survey.profiles.ranges_m, biased.profiles.ranges_m)


def test_rigid_offset_of_one_stretch_is_recovered(sim):
    survey, truth = sim
    N = len(survey)
    a, b = N // 2, N // 2 + N // 5  # a fifth of the trajectory, offset as one rigid body (4 cm)
    T = np.array(survey.trajectory.T_world_sensor)
    T[a:b, :3, 3] += [0.03, -0.02, 0.015]
    bad = survey.with_trajectory(Trajectory(survey.trajectory.stamps_s, T))
    pos0, _ = _errors(bad.trajectory, truth)
    res = correct(bad, PARAMS)
    pos, rot = _errors(res.survey.trajectory, truth)
    assert pos0[a:b].min() > 0.035
    # the two steps of the input are found and not held by the smoothness term
    assert res.report.input_jumps == [a - 1, b - 1]
    assert pos.max() < 0.005, pos.max()
    assert rot.max() < 0.05, rot.max()


def test_correct_command_end_to_end(sim, tmp_path, capsys):
    survey, truth = sim
    inp = tmp_path / "in"
    write_survey(inp, distort(survey, [DistortionSpec(kind="linear", axis="x", amplitude=0.3)]))
    out = tmp_path / "out"
    args = [
        "correct",
        str(inp),
        "--out",
        str(out),
        "--k",
        "40",
        "--l",
        "40",
        "--td",
        "0.4",
        "--iterations",
        "4",
        "--param",
        f"prior.vel_sigma_m={PARAMS.prior.vel_sigma_m}",
        "--param",
        f"prior.vel_sigma_rad={PARAMS.prior.vel_sigma_rad}",
        "--param",
        "normals.neighbours=12",
        "--param",
        "metascans.queries=300",
        "--param",
        "pairs.anchor_s=0.8",
    ]
    assert main(args) == 0, capsys.readouterr().err
    assert f"corrected {len(survey)} profiles" in capsys.readouterr().out
    rep = json.loads((out / "slam.json").read_text())
    assert rep["params"]["metascans"]["k"] == 40 and rep["params"]["pairs"]["td_s"] == 0.4
    assert rep["iterations"] and {"pairs", "mean_dt_m", "t_pairs_s", "t_assembly_s", "t_solve_s"} <= set(
        rep["iterations"][0]
    )
    assert rep["wall_s"]["total"] > 0
    got = read_survey(out)
    assert len(got) == len(survey) and got.per_beam_poses
    pos, _ = _errors(got.trajectory, truth)
    assert pos.max() < 0.01


# The default configuration, unchanged, on error shapes of the full-size acceptance rows
# (benchmarks/bench_ctslam.py): the bounds are the full-size ones (linear 3 mm / 0.1 deg; sine 0.06 m
# of 0.2 m, here 30 % of the amplitude; random walk 15 mm / 0.1 deg). The sine's period is 12 s, as
# a wavenumber of 20 on the full Multiline; the random walk moves all six axes at once.
@pytest.mark.slow
@pytest.mark.parametrize(
    "dists, pos_max_m, rot_max_deg",
    [
        (["linear:x:0.3"], 0.003, 0.1),
        (["linear:yaw:3"], 0.003, 0.1),
        (["sine:x:0.05:2"], 0.015, 0.1),
        (
            [
                f"random-walk:{a}:{0.1 if a in 'xyz' else 1.0}:{i}"
                for i, a in enumerate(("x", "y", "z", "roll", "pitch", "yaw"))
            ],
            0.015,
            0.1,
        ),
    ],
    ids=["linear-x", "linear-yaw", "sine-x", "random-walk"],
)
def test_the_default_corrects_a_short_program(sim, dists, pos_max_m, rot_max_deg):
    from eval.distort import parse_distortion

    survey, truth = sim
    bad = distort(survey, [parse_distortion(d) for d in dists])
    pos0, rot0 = _errors(bad.trajectory, truth)
    res = correct(bad, SlamParams())
    pos, rot = _errors(res.survey.trajectory, truth)
    assert pos.max() < pos_max_m, (pos.max(), pos0.max())
    assert rot.max() < rot_max_deg, (rot.max(), rot0.max())
    # the input's error, where it exceeds the bound, is reduced at least threefold
    assert pos0.max() < pos_max_m or pos.max() < pos0.max() / 3
    assert rot0.max() < rot_max_deg or rot.max() < rot0.max() / 3
    # what the data chose is recorded: the prior's sigmas per axis, every iteration
    sig = res.report.iterations[-1].sigmas
    assert len(sig["vel_m"]) == 3 and len(sig["acc_rad"]) == 3 and sig["pair"] > 0
    # ... whether LUM ran: the drifts move the metascans far beyond a tenth of d_max
    if dists[0].startswith(("linear:x", "random-walk")):
        assert not res.report.metascan_check.get("skipped") and "kept" in res.report.metascan_check
        assert res.report.d_max_factors == list(SlamParams().pairs.d_max_factors)
    # ... and where the normals were estimated again: at the scheduled iterations, only where the
    # trajectory had changed enough since their estimate to tilt them past the limit
    n = SlamParams().normals
    for st in res.report.iterations:
        scheduled = st.iteration >= n.renew_iteration and (st.iteration - n.renew_iteration) % n.renew_every == 0
        assert (st.normals_tilt_rad is not None) == scheduled
        if scheduled:
            limit = n.renew_residual_share * st.sigmas["pair"] / SlamParams().pairs.d_max_m
            assert st.normals_renewed == (st.normals_tilt_rad > limit)
        else:
            assert not st.normals_renewed


@pytest.mark.slow
def test_the_default_leaves_an_undistorted_survey_to_the_semi_rigid_stage(sim):
    """Undistorted: the sequential pass moves no metascan point by a tenth of d_max, so LUM and its
    check are skipped, the semi-rigid stage starts at the fine d_max, the normals are not
    estimated again, and the trajectory stays on the truth."""
    survey, truth = sim
    res = correct(survey, SlamParams())
    mc = res.report.metascan_check
    assert mc.get("skipped") is True and mc["sequential_move_m"] < 0.1 * SlamParams().pairs.d_max_m, mc
    assert "kept" not in mc
    # ... and the semi-rigid iterations start at the fine d_max
    assert res.report.d_max_factors == [SlamParams().pairs.d_max_factors[-1]]
    assert not any(st.normals_renewed for st in res.report.iterations)
    pos, rot = _errors(res.survey.trajectory, truth)
    assert pos.max() < 0.002, pos.max()
    assert rot.max() < 0.05, rot.max()
