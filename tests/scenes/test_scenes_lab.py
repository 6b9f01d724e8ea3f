"""The procedural laboratory: determinism, closure, the clear zone, reflectance, structure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from trimesh.ray.ray_pyembree import RayMeshIntersector

from scenes import CLEAR_RADIUS_M, CLEAR_Z_RANGE_M, LABEL_NAMES, REMISSION, Scene, SceneError, laboratory

SEEDS = (0, 1, 7)


@pytest.fixture(scope="module", params=SEEDS)
def lab(request) -> Scene:
    return laboratory(request.param)


def _bytes(s: Scene) -> bytes:
    return (
        np.ascontiguousarray(s.mesh.vertices).tobytes()
        + np.ascontiguousarray(s.mesh.faces).tobytes()
        + s.reflectance.tobytes()
        + s.labels.tobytes()
    )


def test_same_seed_same_bytes_other_seed_other_room():
    a, b, c = laboratory(5), laboratory(5), laboratory(6)
    assert _bytes(a) == _bytes(b)
    assert _bytes(a) != _bytes(c)
    assert a.name == "laboratory(seed=5)"


def test_size_and_triangle_budget(lab):
    lo, hi = lab.mesh.bounds
    ext = hi - lo
    assert 10.5 < max(ext[:2]) < 16.0 and 8.0 < min(ext[:2]) < 14.0  # ~12 x 9 m, turned
    assert lo[2] == 0.0 and 3.5 <= hi[2] <= 4.0
    assert 1000 < lab.n_faces < 8000


def test_reflectance_per_face_from_the_sick_examples(lab):
    r = lab.reflectance
    assert r.shape == (lab.n_faces,) and r.dtype == np.float64
    assert np.all((r >= 0) & (r <= 1))
    # every value is one of the remission examples with at most 15 % per-object variation
    examples = np.array(sorted(REMISSION.values()))
    ratio = r[:, None] / examples[None, :]
    assert np.all(np.any((ratio >= 0.85 - 1e-12) & (ratio <= 1.0 + 1e-12), axis=1))
    assert r.min() < 0.025 and r.max() > 0.85  # black rubber mat and white plaster both there
    with pytest.raises(ValueError):
        r[0] = 0.3  # read-only


def test_watertight_boxes_and_shell(lab):
    assert lab.mesh.is_watertight  # the shell and every box are closed and do not share vertices
    assert lab.mesh.is_winding_consistent


def test_labels_cover_the_furniture(lab):
    present = {lab.label_names[i] for i in np.unique(lab.labels)}
    assert lab.label_names == LABEL_NAMES
    for kind in ("floor", "ceiling", "wall", "fence", "shelf", "table", "box", "pillar", "lamp", "mat"):
        assert kind in present, kind
    assert len(lab.faces_labelled("fence")) > 500  # posts, rails and many bars
    assert len(lab.faces_labelled("no such kind")) == 0


def _xy_distance_to_triangles(tri_xy: np.ndarray) -> np.ndarray:
    """2D distance from the origin to triangles projected on the floor (T, 3, 2)."""
    a, b = tri_xy, np.roll(tri_xy, -1, axis=1)
    ab = b - a
    s = np.clip(np.einsum("tkj,tkj->tk", -a, ab) / np.maximum(np.einsum("tkj,tkj->tk", ab, ab), 1e-300), 0, 1)
    edge = np.linalg.norm(a + s[..., None] * ab, axis=2).min(axis=1)
    cross = ab[..., 0] * (-a[..., 1]) - ab[..., 1] * (-a[..., 0])
    inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
    return np.where(inside, 0.0, edge)


def test_clear_zone_is_free(lab):
    tri = lab.mesh.triangles
    zlo, zhi = tri[:, :, 2].min(axis=1), tri[:, :, 2].max(axis=1)
    in_band = (zhi > CLEAR_Z_RANGE_M[0]) & (zlo < CLEAR_Z_RANGE_M[1])
    # no triangle is slanted, so its floor projection bounds where it is at any height in the band
    d = _xy_distance_to_triangles(tri[in_band][:, :, :2])
    assert d.min() >= CLEAR_RADIUS_M
    v = lab.mesh.vertices
    band = (v[:, 2] > CLEAR_Z_RANGE_M[0]) & (v[:, 2] < CLEAR_Z_RANGE_M[1])
    assert np.all(np.linalg.norm(v[band, :2], axis=1) >= CLEAR_RADIUS_M)
    # the fence stands at 2.5-3 m around the cell
    fence = tri[lab.faces_labelled("fence")]
    r = np.linalg.norm(fence[:, :, :2].reshape(-1, 2), axis=1)
    assert 2.4 < r.min() and r.max() < 3.0


def test_robot_stands_on_the_floor(lab):
    ix = RayMeshIntersector(lab.mesh)
    f = ix.intersects_first(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    assert lab.label_names[lab.labels[f[0]]] == "floor"
    floor = lab.mesh.triangles[lab.faces_labelled("floor")]
    assert np.all(floor[:, :, 2] == 0.0)


def test_closed_any_ray_from_the_cell_hits_within_40_m(lab):
    rng = np.random.default_rng(11)
    n = 4000
    r, a = 1.9 * np.sqrt(rng.random(n)), rng.uniform(0, 2 * np.pi, n)
    o = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(0.5, 1.8, n)]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ix = RayMeshIntersector(lab.mesh)
    tri, ray, loc = ix.intersects_id(o, d, multiple_hits=False, return_locations=True)
    assert len(np.unique(ray)) == n
    assert np.linalg.norm(loc - o[ray], axis=1).max() < 40.0


def test_room_has_no_trivial_symmetry(lab):
    """The horizontal range ring seen from the base differs from its mirror images and its half
    turn (SLAM needs structure in every direction) and the walls are not along the robot axes."""
    n = 720
    a = np.arange(n) * 2 * np.pi / n
    o = np.tile([0.0, 0.0, 2.7], (n, 1))  # above the fence, below the lamps
    d = np.c_[np.cos(a), np.sin(a), np.zeros(n)]
    ix = RayMeshIntersector(lab.mesh)
    _, ray, loc = ix.intersects_id(o, d, multiple_hits=False, return_locations=True)
    rng_ = np.full(n, np.nan)
    rng_[ray] = np.linalg.norm(loc - o[ray], axis=1)
    assert np.all(np.isfinite(rng_))
    for other in (np.roll(rng_[::-1], 1), np.roll(rng_, n // 2), np.roll(rng_[::-1], n // 2 + 1)):
        assert np.mean(np.abs(rng_ - other)) > 0.3
    walls = lab.mesh.face_normals[lab.faces_labelled("wall")]
    ang = np.degrees(np.arctan2(walls[:, 1], walls[:, 0])) % 90.0
    assert np.all(np.minimum(ang, 90.0 - ang) > 3.0)
    assert len(np.unique(np.round(ang, 6))) >= 2  # the chamfered corner adds a diagonal wall


def test_scene_validates_its_fields():
    base = laboratory(0)
    with pytest.raises(SceneError, match="reflectance"):
        Scene(base.mesh, np.full(3, 0.5), "x")
    with pytest.raises(SceneError, match=r"\[0, 1\]"):
        Scene(base.mesh, np.full(base.n_faces, 1.5), "x")
    with pytest.raises(SceneError, match="labels"):
        Scene(base.mesh, base.reflectance, "x", labels=np.zeros(2))
    with pytest.raises(SceneError, match="trimesh"):
        Scene("not a mesh", base.reflectance, "x")  # type: ignore[arg-type]


def test_yaw_varies_between_objects():
    s = laboratory(2)
    fn = s.mesh.face_normals[s.faces_labelled("box")]
    yaw = np.degrees(np.arctan2(fn[:, 1], fn[:, 0])) % 90.0
    horizontal = np.abs(s.mesh.face_normals[s.faces_labelled("box")][:, 2]) < 0.5
    assert len(np.unique(np.round(yaw[horizontal], 1))) > 10  # boxes at many different angles
    assert math.isfinite(float(yaw.sum()))
