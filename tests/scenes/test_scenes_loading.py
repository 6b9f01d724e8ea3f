"""Mesh files in (OBJ, PLY, STL, GLB) and the lab|PATH switch."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenes import SceneError, laboratory, load_mesh, load_scene


def _two_boxes() -> trimesh.Trimesh:
    a = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    b = trimesh.creation.box(
        extents=(0.3, 0.3, 3.0), transform=trimesh.transformations.translation_matrix([4.0, -1.0, 1.5])
    )
    return trimesh.util.concatenate([a, b])


def _same_geometry(m: trimesh.Trimesh, ref: trimesh.Trimesh) -> None:
    assert len(m.faces) == len(ref.faces)
    np.testing.assert_allclose(m.bounds, ref.bounds, atol=1e-6)
    np.testing.assert_allclose(m.area, ref.area, rtol=1e-6)
    # every triangle of the file is a triangle of the reference (vertex order may change)
    key = lambda mm: np.sort(np.round(mm.triangles.reshape(len(mm.faces), -1), 5), axis=0)
    np.testing.assert_allclose(key(m), key(ref), atol=1e-5)


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb"])
def test_round_trip_through_files(tmp_path, ext):
    ref = _two_boxes()
    path = tmp_path / f"scene.{ext}"
    ref.export(path)
    s = load_mesh(path)
    _same_geometry(s.mesh, ref)
    assert s.name == path.name
    assert s.reflectance.shape == (len(ref.faces),) and np.all(s.reflectance == 0.5)
    assert np.all(load_mesh(path, reflectance=0.2).reflectance == 0.2)


def test_glb_scene_graph_is_flattened_with_transforms(tmp_path):
    sc = trimesh.Scene()
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    sc.add_geometry(box, node_name="a", transform=trimesh.transformations.translation_matrix([10.0, 0.0, 0.0]))
    sc.add_geometry(box, node_name="b", transform=trimesh.transformations.rotation_matrix(np.pi / 4, [0, 0, 1]))
    path = tmp_path / "two.glb"
    sc.export(path)
    s = load_mesh(path)
    assert len(s.mesh.faces) == 24
    lo, hi = s.mesh.bounds
    np.testing.assert_allclose([lo[0], hi[0]], [-np.sqrt(0.5), 10.5], atol=1e-6)


def test_the_laboratory_survives_a_file(tmp_path):
    lab = laboratory(0)
    path = tmp_path / "lab.ply"
    lab.mesh.export(path)
    _same_geometry(load_scene(path).mesh, lab.mesh)


def test_bad_files_name_the_file(tmp_path):
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(b"\x00\x01 not an stl at all" * 3)
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    unknown = tmp_path / "mesh.xyz123"
    unknown.write_text("1 2 3\n")
    points = tmp_path / "points.ply"
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(points)
    for p in (garbage, empty, unknown, points, tmp_path / "missing.obj"):
        with pytest.raises(SceneError, match=p.name):
            load_mesh(p)


def test_bad_reflectance(tmp_path):
    path = tmp_path / "b.stl"
    _two_boxes().export(path)
    for r in (-0.1, 1.5, float("nan")):
        with pytest.raises(SceneError, match="reflectance"):
            load_mesh(path, reflectance=r)


def test_load_scene_switch(tmp_path):
    a = load_scene("lab", seed=3)
    b = laboratory(3)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.reflectance, b.reflectance)
    assert load_scene("laboratory").name == "laboratory(seed=0)"
    with pytest.raises(SceneError, match="nowhere.obj"):
        load_scene(str(tmp_path / "nowhere.obj"))
