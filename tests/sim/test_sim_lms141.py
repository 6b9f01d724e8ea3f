"""The LMS141 model: beam geometry, exact hits, range gate, noise statistics, dropouts, intensity,
mixed pixels, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from scenes import Scene, laboratory
from sim import lms141 as L
from sim.lms141 import Lms141Model, NoiseConfig, RayCaster, ScannerError

from _sim_lms141_oracle import distance_to_mesh, first_hit_bruteforce, point_triangle_distance

# --- helpers ----------------------------------------------------------------------------------


def _scene(parts: list[tuple[trimesh.Trimesh, float]], name: str = "test") -> Scene:
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    refl = np.concatenate([np.full(len(m.faces), r) for m, r in parts])
    return Scene(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), refl, name)


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def _wall_scene(distance_m: float, reflectance: float) -> Scene:
    """A flat wall facing the origin at x = distance (plus a far enclosure so nothing escapes)."""
    return _scene([(_box([distance_m, -300, -300], [distance_m + 0.2, 300, 300]), reflectance)])


def _cone_rays(n_profiles: int, half_angle_rad: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 541, 3) rays from the origin in random directions within a cone about +x."""
    rng = np.random.default_rng(seed)
    shape = (n_profiles, L.N_BEAMS)
    c = rng.uniform(math.cos(half_angle_rad), 1.0, shape)
    phi = rng.uniform(0, 2 * np.pi, shape)
    s = np.sqrt(1 - c * c)
    d = np.stack([c, s * np.cos(phi), s * np.sin(phi)], axis=-1)
    return np.zeros_like(d), d


def _fan(n_profiles: int, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, 541, 3) the scanner's fan in the x-y plane from (0, 0, z), every profile the same."""
    d = np.broadcast_to(L.beam_directions_sensor(), (n_profiles, L.N_BEAMS, 3)).copy()
    o = np.zeros_like(d)
    o[..., 2] = z
    return o, d


def _lab_rays(n_profiles: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Scanner fans in random orientations from random points of the robot cell."""
    rng = np.random.default_rng(seed)
    R = trimesh.transformations.random_rotation_matrix
    T = np.stack([R(rng.random(3)) for _ in range(n_profiles)])
    r, a = 1.8 * np.sqrt(rng.random(n_profiles)), rng.uniform(0, 2 * np.pi, n_profiles)
    T[:, :3, 3] = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(0.5, 1.8, n_profiles)]
    return L.rays_world(T)


ONLY_RANGE_NOISE = NoiseConfig(bias=False, dropouts=False, mixed_pixels=False, intensity_noise=False)
ONLY_MIXING = NoiseConfig(range_noise=False, bias=False, dropouts=False, intensity_noise=False)


@pytest.fixture(scope="module")
def lab_caster() -> RayCaster:
    return RayCaster(laboratory(0))


# --- constants and beam geometry ----------------------------------------------------------------


def test_lms141_constants():
    a = L.beam_angles_rad()
    assert a.shape == (541,) and L.N_BEAMS == 541
    assert a[0] == pytest.approx(-2.35619449, abs=1e-8) and a[-1] == pytest.approx(2.35619449, abs=1e-8)
    assert np.allclose(np.diff(a), 0.0087266, atol=1e-7)
    assert L.BEAM_DT_S == pytest.approx(1 / 36000) and L.BEAM_DT_S == pytest.approx(27.78e-6, rel=1e-3)
    assert L.SWEEP_S == pytest.approx(0.015) and L.SCAN_PERIOD_S == 0.02
    assert (L.RANGE_MIN_M, L.RANGE_MAX_M) == (0.5, 40.0)


def test_beam_directions_counter_clockwise_in_the_xy_plane():
    d = L.beam_directions_sensor()
    assert d.shape == (541, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.all(d[:, 2] == 0)
    np.testing.assert_allclose(d[270], [1, 0, 0], atol=1e-15)  # the middle beam looks along +x
    np.testing.assert_allclose(d[450], [0, 1, 0], atol=1e-12)  # +90 deg: +y, counter-clockwise
    np.testing.assert_allclose(d[0], [-math.sqrt(0.5), -math.sqrt(0.5), 0], atol=1e-12)


def test_rays_world_per_profile_and_per_beam():
    rng = np.random.default_rng(3)
    T = np.stack([trimesh.transformations.random_rotation_matrix(rng.random(3)) for _ in range(4)])
    T[:, :3, 3] = rng.normal(size=(4, 3))
    o, d = L.rays_world(T)
    np.testing.assert_allclose(d[2, 100], T[2, :3, :3] @ L.beam_directions_sensor()[100])
    np.testing.assert_allclose(o[3, 7], T[3, :3, 3])
    Tb = np.repeat(T[:, None], 541, axis=1).copy()
    Tb[:, 5, :3, 3] += 1.0
    ob, db = L.rays_world(Tb)
    np.testing.assert_allclose(db, d)
    np.testing.assert_allclose(ob[:, 5], o[:, 5] + 1.0)
    with pytest.raises(ScannerError, match="shape"):
        L.rays_world(np.zeros((3, 4)))


# --- ray casting --------------------------------------------------------------------------------


def test_noise_free_hits_lie_on_the_mesh(lab_caster):
    scene = lab_caster.scene
    o, d = _lab_rays(200, seed=5)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    t, f = lab_caster.cast(o, d)
    assert np.all(f >= 0) and np.all(np.isfinite(t))  # the lab is closed
    X = o + t[:, None] * d
    tri = scene.mesh.triangles
    assert point_triangle_distance(X, tri[f]).max() < 1e-6
    k = np.random.default_rng(0).choice(len(o), 200, replace=False)
    assert distance_to_mesh(X[k], tri).max() < 1e-6
    # the first hit: an independent float64 Moller-Trumbore over every triangle
    np.testing.assert_allclose(t[k], first_hit_bruteforce(o[k], d[k], tri), rtol=0, atol=1e-9)


def test_hits_aimed_at_triangle_edges_stay_exact(lab_caster):
    """Rays through the edges and corners of random triangles, where embree's float32 test
    cannot tell the neighbouring faces apart: the float64 re-check must pick the first one."""
    scene = lab_caster.scene
    rng = np.random.default_rng(8)
    tri = scene.mesh.triangles
    n = 600
    f = rng.integers(0, len(tri), n)
    k = rng.integers(0, 3, n)
    s = rng.random(n)
    s[: n // 4] = 0.0  # a quarter exactly through a vertex
    target = tri[f, k] + s[:, None] * (tri[f, (k + 1) % 3] - tri[f, k])
    r, a = 1.8 * np.sqrt(rng.random(n)), rng.uniform(0, 2 * np.pi, n)
    o = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(0.5, 1.8, n)]
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, face = lab_caster.cast(o, d)
    hit = face >= 0
    assert hit.mean() > 0.99
    X = o[hit] + t[hit, None] * d[hit]
    assert point_triangle_distance(X, tri[face[hit]]).max() < 1e-6
    # a ray that only touches a silhouette edge (its target) may count as a hit or not; but no
    # hit is reported before any surface, and none after a surface the ray clearly goes through
    earliest = np.minimum(first_hit_bruteforce(o[hit], d[hit], tri), np.linalg.norm(target - o, axis=1)[hit])
    clear = first_hit_bruteforce(o[hit], d[hit], tri, margin=1e-6)
    assert np.all(t[hit] >= earliest - 1e-9) and np.all(t[hit] <= clear + 1e-9)
    assert np.mean(np.abs(t[hit] - earliest) < 1e-9) > 0.6


def test_cast_agrees_with_trimesh(lab_caster):
    o, d = _lab_rays(50, seed=9)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    _, f = lab_caster.cast(o, d)
    ref = lab_caster._intersector.intersects_first(o, d)
    assert np.mean(ref == f) > 0.999


def test_same_hits_without_trimeshs_embree_wrapper(lab_caster, monkeypatch):
    from trimesh.ray import ray_pyembree

    monkeypatch.setattr(ray_pyembree.RayMeshIntersector, "_scene", None)
    own = RayCaster(lab_caster.scene)
    assert own.embree_scene is not lab_caster.embree_scene
    o, d = _lab_rays(20, seed=13)
    a, b = own.cast(o, d), lab_caster.cast(o, d)
    assert np.array_equal(a[1], b[1]) and np.allclose(a[0], b[0], rtol=0, atol=1e-12)


def test_misses_are_inf_and_minus_one():
    c = RayCaster(_wall_scene(5.0, 0.5))
    t, f = c.cast(np.zeros((2, 3)), np.array([[1.0, 0, 0], [-2.0, 0, 0]]))
    assert t[0] == pytest.approx(5.0, abs=1e-12) and f[0] >= 0
    assert t[1] == np.inf and f[1] == -1


# --- the measurement model ------------------------------------------------------------------------


def test_noise_none_gives_exact_ranges(lab_caster):
    o, d = _lab_rays(60, seed=2)
    b = Lms141Model(NoiseConfig.none()).measure(lab_caster, o, d, np.random.default_rng(0))
    t, f = lab_caster.cast(o.reshape(-1, 3), d.reshape(-1, 3))
    t, f = t.reshape(b.ranges_m.shape), f.reshape(b.ranges_m.shape)
    in_gate = (t >= 0.5) & (t <= 40.0)
    assert np.array_equal(b.valid, in_gate)
    assert np.array_equal(b.face, f)
    np.testing.assert_allclose(b.true_ranges_m[in_gate], t[in_gate], rtol=0, atol=1e-12)
    assert np.array_equal(b.ranges_m[in_gate], b.true_ranges_m[in_gate].astype(np.float32))
    assert np.array_equal(np.isnan(b.true_ranges_m), np.isnan(b.ranges_m))
    assert not b.mixed.any() and not b.dropped.any()
    assert b.ranges_m.dtype == np.float32 and b.intensities.dtype == np.float32
    assert b.true_ranges_m.dtype == np.float64 and b.face.dtype == np.int64
    assert np.all(b.intensities[~b.valid] == 0) and np.all(b.intensities[b.valid] > 0)


def test_range_gate():
    near = RayCaster(_wall_scene(0.3, 1.0))
    far = RayCaster(_wall_scene(45.0, 1.0))
    ok = RayCaster(_wall_scene(39.0, 1.0))
    o, d = _cone_rays(2, 0.01, seed=0)
    m = Lms141Model(NoiseConfig.none())
    assert np.all(np.isnan(m.measure(near, o, d, np.random.default_rng(0)).ranges_m))
    assert np.all(np.isnan(m.measure(far, o, d, np.random.default_rng(0)).ranges_m))
    b = m.measure(ok, o, d, np.random.default_rng(0))
    assert np.all(b.valid) and np.allclose(b.ranges_m, 39.0, atol=3e-3)


@pytest.mark.parametrize("distance_m", [3.0, 20.0])
def test_range_noise_matches_sigma(distance_m):
    caster = RayCaster(_wall_scene(distance_m, 1.0))
    o, d = _cone_rays(300, math.radians(5), seed=1)
    cfg = ONLY_RANGE_NOISE
    b = Lms141Model(cfg).measure(caster, o, d, np.random.default_rng(4))
    assert b.valid.all()
    res = (b.ranges_m.astype(float) - b.true_ranges_m).ravel()
    sig = cfg.sigma_m(b.true_ranges_m.ravel())
    expected = 0.012 if distance_m <= 10 else 0.012 + 0.008 * (distance_m - 10) / 30
    assert sig.mean() == pytest.approx(expected, rel=0.01)
    z = res / sig
    assert abs(z.mean()) < 4 / math.sqrt(len(z))
    assert z.std() == pytest.approx(1.0, rel=0.02)
    assert res.std() == pytest.approx(expected, rel=0.03)


def test_bias_is_constant_and_within_30_mm():
    m = Lms141Model(NoiseConfig())
    assert m.bias_m is None
    draws = np.array([m.sample_bias_m(np.random.default_rng(s)) for s in range(500)])
    assert np.all(np.abs(draws) <= 0.030) and draws.min() < -0.025 and draws.max() > 0.025
    caster = RayCaster(_wall_scene(4.0, 1.0))
    o, d = _cone_rays(20, 0.1, seed=3)
    with pytest.raises(ScannerError, match="bias"):
        m.measure(caster, o, d, np.random.default_rng(0))
    cfg = NoiseConfig(range_noise=False, dropouts=False, mixed_pixels=False, intensity_noise=False)
    fixed = Lms141Model(cfg, bias_m=0.021)
    b = fixed.measure(caster, o, d, np.random.default_rng(0))
    np.testing.assert_allclose(b.ranges_m - b.true_ranges_m, 0.021, atol=2e-6)
    drawn = Lms141Model.from_rng(cfg, np.random.default_rng(7))
    assert drawn.bias_m == Lms141Model.from_rng(cfg, np.random.default_rng(7)).bias_m
    assert abs(drawn.bias_m) <= 0.03
    assert Lms141Model(NoiseConfig(bias=False)).bias_m == 0.0
    assert Lms141Model(NoiseConfig(bias_m=-0.01)).bias_m == -0.01
    with pytest.raises(ValueError):
        NoiseConfig(bias_m=0.2)


def test_dropouts_rise_with_range_for_black_rubber():
    o, d = _cone_rays(40, math.radians(2), seed=6)
    cfg = NoiseConfig(range_noise=False, bias=False, mixed_pixels=False, intensity_noise=False)
    frac = []
    for r in (3.0, 8.0, 14.0, 20.0):
        b = Lms141Model(cfg).measure(RayCaster(_wall_scene(r, 0.02)), o, d, np.random.default_rng(1))
        assert np.array_equal(b.dropped, ~b.valid)
        frac.append(b.dropped.mean())
    assert frac[0] < 0.01 and frac[0] < frac[1] < frac[2] <= frac[3] and frac[3] > 0.95
    white = Lms141Model(cfg).measure(RayCaster(_wall_scene(20.0, 1.0)), o, d, np.random.default_rng(1))
    assert white.dropped.mean() < 0.01
    assert np.all(np.isnan(white.true_ranges_m[white.dropped]))


def test_intensity_from_reflectance_incidence_and_range():
    m = Lms141Model(NoiseConfig.none())
    o = np.zeros((1, 3, 3))
    d = np.array([[[1.0, 0, 0], [math.cos(1.0), math.sin(1.0), 0], [math.cos(1.2), 0, math.sin(1.2)]]])

    def intensity(dist, refl):
        return m.measure(RayCaster(_wall_scene(dist, refl)), o, d, np.random.default_rng(0)).intensities[0]

    i_white, i_wood, i_far = intensity(2.0, 1.0), intensity(2.0, 0.4), intensity(20.0, 1.0)
    assert 800 < i_white[0] <= 1000  # RSSI-like scale: white plaster close by ~ 1000
    assert i_wood[0] == pytest.approx(0.4 * i_white[0], abs=1)
    assert i_white[0] > i_white[1] > i_white[2] > 0  # grazing returns are weaker
    assert 0.3 * i_white[0] < i_far[0] < 0.7 * i_white[0]  # far targets read lower
    assert np.all(i_white == np.rint(i_white))


def _edge_scene(back_m: float) -> Scene:
    """A 0.6 m wide plate at 3 m in front of a wider plate at ``back_m``, inside a closed box."""
    return _scene(
        [
            (_box([3.0, -0.3, -1], [3.05, 0.3, 1]), 1.0),
            (_box([back_m, -2.0, -1], [back_m + 0.05, 2.0, 1]), 0.4),
            (_box([-8, -8, -8], [8, 8, 8]), 1.0),
        ]
    )


def _neighbour_ranges(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    left = np.concatenate([np.full((len(t), 1), np.nan), t[:, :-1]], axis=1)
    right = np.concatenate([t[:, 1:], np.full((len(t), 1), np.nan)], axis=1)
    return left, right


@pytest.mark.parametrize("back_m", [3.4, 7.0])
def test_mixed_pixels_only_at_depth_edges(back_m):
    caster = RayCaster(_edge_scene(back_m))
    o, d = _fan(400)
    cfg = ONLY_MIXING
    b = Lms141Model(cfg).measure(caster, o, d, np.random.default_rng(2))
    t = b.true_ranges_m
    r = b.ranges_m.astype(float)
    left, right = _neighbour_ranges(t)
    changed = np.abs(r - t) > 1e-5
    assert not np.any(changed & ~b.mixed)
    with np.errstate(invalid="ignore"):
        at_edge = (np.abs(left - t) > cfg.edge_threshold_m) | (np.abs(right - t) > cfg.edge_threshold_m)
    assert changed.sum() > 100  # both plate edges, in most of the 400 profiles
    assert not np.any(b.mixed & ~at_edge)
    lo = np.fmin(np.fmin(left, right), t)
    hi = np.fmax(np.fmax(left, right), t)
    assert np.all((r[changed] >= lo[changed] - 1e-6) & (r[changed] <= hi[changed] + 1e-6))
    # at the plate's edges (beams within 30 deg of +x; the enclosure's corners mix too)
    plate = changed & (np.abs(L.beam_angles_rad()) < math.radians(30))[None, :]
    assert plate.sum() > 100
    if back_m - 3.05 < cfg.echo_separation_m:
        # merged echoes: points float between the surfaces
        assert np.mean((r[plate] > lo[plate] + 0.01) & (r[plate] < hi[plate] - 0.01)) > 0.5
    else:
        # separate echoes: the strongest surface is reported, its own range exactly
        on_one = np.isclose(r, t, atol=1e-5) | np.isclose(r, left, atol=1e-5) | np.isclose(r, right, atol=1e-5)
        assert on_one[plate].all()
    none = Lms141Model(NoiseConfig.none()).measure(caster, o, d, np.random.default_rng(2))
    assert not none.mixed.any()


def test_mixed_pixels_in_the_lab_only_at_edges(lab_caster):
    o, d = _lab_rays(80, seed=12)
    b = Lms141Model(ONLY_MIXING).measure(lab_caster, o, d, np.random.default_rng(3))
    t = b.true_ranges_m
    left, right = _neighbour_ranges(lab_caster.cast(o.reshape(-1, 3), d.reshape(-1, 3))[0].reshape(t.shape))
    with np.errstate(invalid="ignore"):
        at_edge = (np.abs(left - t) > 0.05) | (np.abs(right - t) > 0.05)
    assert b.mixed.sum() > 0 and not np.any(b.mixed & ~at_edge)
    assert 0.001 < b.mixed.mean() < 0.3


def test_same_seed_same_output_and_independent_streams(lab_caster):
    o, d = _lab_rays(150, seed=4)  # more than one chunk
    m = Lms141Model.from_rng(NoiseConfig(), np.random.default_rng(0))
    a = m.measure(lab_caster, o, d, np.random.default_rng(42))
    b = m.measure(lab_caster, o, d, np.random.default_rng(42))
    c = m.measure(lab_caster, o, d, np.random.default_rng(43))
    serial = RayCaster(lab_caster.scene, overlap=False)
    s = m.measure(serial, o, d, np.random.default_rng(42))
    for field in ("ranges_m", "intensities", "true_ranges_m", "face", "mixed", "dropped"):
        assert getattr(a, field).tobytes() == getattr(b, field).tobytes() == getattr(s, field).tobytes()
    assert a.ranges_m.tobytes() != c.ranges_m.tobytes()
    # switching the mixed pixels off leaves the range noise of the other beams unchanged
    no_mix = Lms141Model(m.noise.model_copy(update={"mixed_pixels": False}), m.bias_m)
    e = no_mix.measure(lab_caster, o, d, np.random.default_rng(42))
    both = a.valid & e.valid & ~a.mixed
    assert both.mean() > 0.5
    np.testing.assert_allclose(a.ranges_m[both], e.ranges_m[both], rtol=0, atol=2e-6)


def test_default_noise_on_the_lab_is_plausible(lab_caster):
    o, d = _lab_rays(60, seed=1)
    m = Lms141Model.from_rng(NoiseConfig(), np.random.default_rng(1))
    b = m.measure(lab_caster, o, d, np.random.default_rng(1))
    assert np.array_equal(np.isnan(b.ranges_m), np.isnan(b.true_ranges_m))
    assert b.valid.mean() > 0.9
    err = (b.ranges_m.astype(float) - b.true_ranges_m)[b.valid & ~b.mixed] - m.bias_m
    assert 0.010 < err.std() < 0.016
    assert np.all(b.intensities[b.valid] >= 0) and b.intensities[b.valid].max() < 1200


def test_bad_input():
    caster = RayCaster(_wall_scene(4.0, 1.0))
    m = Lms141Model(NoiseConfig.none())
    o, d = _cone_rays(3, 0.1, seed=0)
    with pytest.raises(ScannerError, match="unit"):
        m.measure(caster, o, 2 * d, np.random.default_rng(0))
    with pytest.raises(ScannerError, match="shape"):
        m.measure(caster, o, d[..., :2], np.random.default_rng(0))
    with pytest.raises(ScannerError, match="origins"):
        m.measure(caster, o[:2], d, np.random.default_rng(0))
    b = m.measure(caster, np.zeros((3, 1, 3)), d, np.random.default_rng(0))  # one origin per profile
    assert b.valid.all()
    empty = m.measure(caster, np.zeros((0, 541, 3)), np.zeros((0, 541, 3)), np.random.default_rng(0))
    assert empty.ranges_m.shape == (0, 541)
    t, f = caster.cast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert t.shape == f.shape == (0,)
