"""The normals' renewal test: how far a change of the trajectory can tilt normals estimated
before it, against hand-computed cases."""

import numpy as np
import pytest

from slam import se3
from slam.ctslam.correct import _normal_tilt, _renew_tilt_limit
from slam.ctslam.params import NormalOptions, SlamParams


def _line(n: int, dt_s: float, yaw_rate: float = 0.0, v_xyz=(0.0, 0.0, 0.0)):
    t = np.arange(n) * dt_s
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = se3.R_from_rotvec(np.outer(t * yaw_rate, [0.0, 0.0, 1.0]))
    T[:, :3, 3] = np.outer(t, v_xyz)
    return t, T


def test_tilt_of_an_added_turn_rate_is_the_turn_within_the_window():
    t, T0 = _line(500, 0.02)
    _, T1 = _line(500, 0.02, yaw_rate=0.003)  # 3 mrad/s more turn: 3 mrad over the 1-s window
    got = _normal_tilt(T0, T1, t, NormalOptions(window_s=1.0, radius_m=0.2))
    assert got == pytest.approx(0.003, rel=1e-9)


def test_tilt_of_an_added_velocity_is_the_shift_within_the_window_over_the_radius():
    t, T0 = _line(500, 0.02, v_xyz=(0.1, 0.0, 0.0))
    _, T1 = _line(500, 0.02, v_xyz=(0.1, 0.0, 0.002))  # 2 mm more over 0.5 s, over 0.25 m
    got = _normal_tilt(T0, T1, t, NormalOptions(window_s=0.5, radius_m=0.25))
    assert got == pytest.approx(0.002 * 0.5 / 0.25, rel=1e-9)


def test_a_rigid_move_of_the_whole_run_tilts_nothing():
    t, T0 = _line(300, 0.02, yaw_rate=0.2, v_xyz=(0.3, 0.1, 0.0))
    G = np.eye(4)
    G[:3, :3] = se3.R_from_rotvec(np.array([0.1, -0.2, 0.3]))
    G[:3, 3] = [1.0, 2.0, -0.5]
    got = _normal_tilt(T0, np.einsum("ij,njk->nik", G, T0), t, NormalOptions())
    assert got < 1e-12


def test_the_limit_is_the_share_of_the_pair_sigma_at_d_max():
    p = SlamParams().with_overrides({"normals.renew_residual_share": 0.2, "pairs.d_max_m": 0.4})
    assert _renew_tilt_limit(0.008, p) == pytest.approx(0.2 * 0.008 / 0.4)
    assert _renew_tilt_limit(np.array([0.004, 0.008, 0.002]), p) == pytest.approx(0.2 * 0.008 / 0.4)
