"""The rerun recording: write a small .rrd and read it back with the SDK's RrdReader (0.41)."""

from __future__ import annotations

import numpy as np

from eval import metrics as M
from eval import viz as V
from slam import se3
from slam.types import JointStream

import _eval_synth as S


class _TwoLinkArm:
    """Stands in for robots.Arm: fk_links(q (M, 2)) -> (M, 3, 4, 4) and link_names."""

    link_names = ("base_link", "link_1", "tool0")

    def fk_links(self, q):
        q = np.atleast_2d(q)
        M_ = len(q)
        T0 = np.repeat(np.eye(4)[None], M_, axis=0)
        T1 = se3.make_T(np.stack([se3.rot_z(a) for a in q[:, 0]]), np.tile([0, 0, 0.5], (M_, 1)))
        T2 = T1 @ se3.make_T(np.stack([se3.rot_y(a) for a in q[:, 1]]), np.tile([0.8, 0, 0], (M_, 1)))
        return np.stack([T0, T1, T2], axis=1)


def test_recording_entities_and_times(tmp_path):
    from rerun.chunk import RrdReader

    truth = S.truth_survey(n_profiles=60, n_beams=31)
    dist = S.distorted(truth)
    corr = S.partly_corrected(truth)
    pc_c = corr.points_world()
    c2c = M.cloud_to_cloud(pc_c.xyz_m, truth.points_world().xyz_m)
    t = truth.profiles.stamps_s
    joints = JointStream(np.arange(t[0], t[-1], 0.004), np.zeros((len(np.arange(t[0], t[-1], 0.004)), 2)), ("a1", "a2"))
    out = tmp_path / "run.rrd"
    info = V.write_recording(
        out,
        scene=S.room_mesh(),
        arm=_TwoLinkArm(),
        joints=joints,
        scanner=corr,
        trajectories={"truth": truth.trajectory, "distorted": dist.trajectory, "corrected": corr.trajectory},
        clouds={"corrected": pc_c},
        error_clouds={"corrected": (pc_c, c2c.distances_m)},
        error_series={
            "distorted": M.trajectory_errors(dist.trajectory, truth.trajectory),
            "corrected": M.trajectory_errors(corr.trajectory, truth.trajectory),
        },
        max_points=1000,
    )
    assert out.is_file() and out.stat().st_size > 1000
    assert abs(info.duration_s - (t[-1] - t[0])) < 1e-6

    reader = RrdReader(out)
    recs = reader.recordings()
    assert len(recs) == 1 and recs[0].application_id == "ctbench"
    store = reader.store()
    entities = {c.entity_path for c in store.stream()}
    expected = {
        "/world",
        "/world/scene",
        "/world/arm/skeleton",
        "/world/arm/links/base_link",
        "/world/arm/links/link_1",
        "/world/arm/links/tool0",
        "/world/scanner",
        "/world/scanner/rays",
        "/world/trajectory/truth",
        "/world/trajectory/distorted",
        "/world/trajectory/corrected",
        "/world/cloud/corrected",
        "/world/error/corrected",
        "/errors/position_m/distorted",
        "/errors/position_m/corrected",
        "/errors/orientation_deg/corrected",
        "/errors/viewing_deg/corrected",
    }
    assert expected <= entities, expected - entities
    assert {"/" + p for p in info.entity_paths} <= entities
    schema = str(store.schema())
    for col in (
        "/world/scene:Mesh3D:vertex_positions",
        "/world/scanner:Transform3D:translation",
        "/world/scanner/rays:LineStrips3D:strips",
        "/errors/position_m/corrected:Scalars:scalars",
        "/world/cloud/corrected:Points3D:colors",
    ):
        assert col in schema, col
    assert "timeline:time" in schema
    # the time-varying entities carry the timeline, static ones do not
    chunks = {c.entity_path: c for c in store.stream() if not c.is_static}
    assert "time" in chunks["/world/scanner"].timeline_names
    assert "time" in chunks["/errors/position_m/corrected"].timeline_names
    n_rows = sum(c.num_rows for c in store.stream() if c.entity_path == "/errors/position_m/corrected")
    assert n_rows == 60


def test_spawn_without_viewer(monkeypatch, tmp_path):
    monkeypatch.setattr(V, "find_viewer", lambda: None)
    r = V.spawn_viewer(tmp_path / "x.rrd")
    assert not r.spawned and "no rerun viewer" in r.message
    monkeypatch.setattr(V, "find_viewer", lambda: "/bin/true")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = V.spawn_viewer(tmp_path / "x.rrd")
    assert not r.spawned and "no display" in r.message
