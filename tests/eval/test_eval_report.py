"""Figures and report.md: the z-buffer raster by hand, and a full report from a synthetic survey."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from eval import metrics as M
from eval import report as R
from slam.errors import InputError

import _eval_synth as S


def test_rasterize_nearest_point_wins_and_culling():
    # two points on the same vertical line: the top view shows the higher one
    xyz = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [1.0, 1.0, 0.0]])
    val = np.array([10.0, 20.0, 30.0])
    img, ext = R.rasterize_view(xyz, val, "top", width_px=10)
    assert np.nanmax(img) == 30.0 and 20.0 in img and 10.0 not in img
    assert np.count_nonzero(np.isfinite(img)) == 2
    assert ext[0] == pytest.approx(0.0) and ext[3] == pytest.approx(1.0)
    # the top-left pixel (x=0, y=1 in the top view) holds nothing, the top-right holds x=1, y=1
    assert np.isnan(img[0, 0]) and img[0, -1] == 30.0
    # back-face culling: a point whose sensor looked up at it (a ceiling) is hidden from above
    rays = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, -1.0]])
    img2, _ = R.rasterize_view(xyz, val, "top", ray_dirs=rays, width_px=10)
    assert np.count_nonzero(np.isfinite(img2)) == 1 and np.nanmax(img2) == 30.0
    with pytest.raises(InputError, match="unknown view"):
        R.rasterize_view(xyz, val, "diagonal")


def test_write_report_files(tmp_path):
    truth = S.truth_survey(n_profiles=80, n_beams=61)
    dist = S.distorted(truth)
    corr = S.partly_corrected(truth)
    pc_t, pc_c = truth.points_world(), corr.points_world()
    c2c = M.cloud_to_cloud(pc_c.xyz_m, pc_t.xyz_m)
    te_c = M.trajectory_errors(corr.trajectory, truth.trajectory)
    te_d = M.trajectory_errors(dist.trajectory, truth.trajectory)
    metrics = M.metrics_to_dict(trajectory=te_c, cloud=c2c)
    metrics.update(M.metrics_to_dict(trajectory=te_d, prefix="input."))
    rep = R.write_report(
        tmp_path,
        metrics,
        corrected=corr,
        input_survey=dist,
        point_errors_m=c2c.distances_m,
        trajectory_series=[("distorted", te_d), ("corrected", te_c)],
        meta={"program": "synthetic"},
    )
    assert set(rep.figures) == {"input", "corrected", "error", "trajectory"}
    for name, path in rep.figures.items():
        assert path == tmp_path / R.FIGURE_NAMES[name]
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.format == "PNG" and im.size[0] > 400 and im.size[1] > 200
            # not a blank canvas: many distinct colours
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 20
    md = rep.markdown.read_text()
    for f in R.FIGURE_NAMES.values():
        assert f"]({f})" in md
    assert "| trajectory: max point-to-point distance | m | 0.5000 | 0.0500 |" in md
    assert "`cloud.c2c_p95_m`" in md
    # deterministic bytes for the same inputs
    again = tmp_path / "again"
    again.mkdir()
    R.write_report(again, metrics, corrected=corr, point_errors_m=c2c.distances_m)
    assert (again / "cloud_error.png").read_bytes() == (tmp_path / "cloud_error.png").read_bytes()
    with pytest.raises(InputError, match="point_errors_m"):
        R.write_report(again, metrics, corrected=corr, point_errors_m=np.zeros(3))
