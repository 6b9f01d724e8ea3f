"""The lines ``ctbench correct`` prints about what the data decided (metascan stage, normals)."""

from types import SimpleNamespace

from eval.commands.correct import _choices
from slam.ctslam import SlamParams


def _it(i, tilt=None, renewed=False):
    return SimpleNamespace(iteration=i, normals_tilt_rad=tilt, normals_renewed=renewed)


def test_a_skipped_lum_and_kept_normals_are_reported_with_their_figures():
    rep = SimpleNamespace(
        metascan_check={"sequential_move_m": 0.0172, "skipped": True},
        iterations=[_it(0), _it(4, 0.0007), _it(5)],
    )
    assert _choices(rep, SlamParams()) == [
        "metascans: LUM skipped, the sequential pass moved no point by more than 17 mm (limit 25 mm); "
        "semi-rigid from the fine d_max",
        "normals: kept (the trajectory's change would tilt them by 0.70 mrad at most)",
    ]


def test_a_checked_lum_and_renewed_normals_are_reported():
    rep = SimpleNamespace(
        metascan_check={"sequential_move_m": 0.9, "before": 0.01, "after": 0.008, "kept": True},
        iterations=[_it(3), _it(4, 0.02, True), _it(8, 0.0001), _it(12, 0.3, True)],
    )
    assert _choices(rep, SlamParams()) == [
        "metascans: correction kept by the surface check",
        "normals: estimated again before iteration(s) 4, 12",
    ]


def test_nothing_is_reported_where_nothing_was_decided():
    assert _choices(SimpleNamespace(metascan_check={}, iterations=[_it(0)]), SlamParams()) == []
