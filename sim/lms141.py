"""The SICK LMS141 2D laser scanner: beam geometry, Embree ray casting and a measurement model.

Facts (DESIGN.md, "SICK LMS141 / LMS1xx", from the SICK documentation and the LMS1xx ROS driver):
50 Hz, 270 deg field of view in 0.5 deg steps = 541 beams, counter-clockwise about the sensor +z
from +x (LaserScan angle_min = -2.35619 rad, angle_increment = 0.0087266 rad); beams 27.78 us
apart, so the sweep takes 15 ms of each 20 ms turn; range 0.5-40 m; systematic error +-30 mm
typical (+-40 max), statistical error 12 mm typical (20 max); spot diameter = range x 15 mrad +
8 mm (wider than the 8.7 mrad beam spacing: mixed pixels at depth edges); remission examples:
black rubber 2 %, black board 10 %, grey cardboard 20 %, wood 40 %, white plaster ~100 %.

Pipeline of :meth:`Lms141Model.measure` (each noise part switchable in :class:`NoiseConfig`):

1. Ray cast with Embree (embreex, the engine behind trimesh's ``RayMeshIntersector``) in float32,
   then every hit refined in float64 on the plane of its triangle, so that a noise-free hit point
   lies on the mesh to ~1e-12 m; hits within 20 um of a triangle edge are re-decided exactly in
   float64 (embree's float32 test may have picked the neighbouring face there).
2. Return signal of the central ray's surface ``S = rho cos(theta) / r^2`` (Lambertian, relative
   to white plaster at normal incidence at 1 m).
3. Mixed pixels: the footprint (15 mrad + 8 mm, a top hat) reaches onto the neighbouring beam's
   surface where the two beams hit different planes and their ranges differ by more than
   ``edge_threshold_m`` (beams on one slanted plane see a continuous surface: no mixing). The edge
   lies at a uniformly random angle between the two beams, which fixes the part of each footprint
   on the other surface. Echoes closer than ``echo_separation_m`` merge into the power-weighted
   mean range (a point floating between the surfaces); farther ones stay apart and the strongest
   echo is reported (the footprint "bleeds" onto a bright near object). A beam whose central ray
   hits nothing reports nothing. Only the neighbouring beams of the same profile are used.
4. Dropouts: a return is lost with probability ``1 / (1 + (S / S_min)^k)`` (taken as 0 below
   1e-6), ``S_min`` being the signal of a 10 % target at ``range_at_10pct_m`` (default 18 m, as
   the LMS1xx datasheets' "range at 10 % remission"; an assumption for the LMS141) and k = 4:
   black rubber (2 %) at normal incidence drops half its returns at 8 m and >99 % at 20 m, white
   plaster at 40 m keeps >99 %.
5. Range: ``r + bias + N(0, sigma(r))``; sigma = 12 mm up to 10 m, then linear to 20 mm at 40 m;
   the bias is one constant per dataset (:meth:`Lms141Model.sample_bias_m`, uniform in +-30 mm).
6. Range gate 0.5-40 m on the measured range; NaN outside and for dropped or missed beams.
7. Intensity (remission value, like the LMS1xx RSSI channel, 0..~1000):
   ``1000 rho cos(theta) / (1 + r / 20 m)`` (1000 = white plaster at normal incidence close by;
   the sensor's range compensation is imperfect, so far targets read lower), times optional 3 %
   multiplicative noise (triangular distribution), rounded to integers; 0 where there is no
   return.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from robots.errors import CtbenchError
from scenes import Scene

log = logging.getLogger(__name__)

# --- SICK LMS141 facts (DESIGN.md "SICK LMS141 / LMS1xx") ----------------------------------------
N_BEAMS = 541
"""Beams per profile: 270 deg in 0.5 deg steps, both ends included."""
ANGLE_MIN_RAD = -3.0 * math.pi / 4.0  # -2.35619449 rad, LaserScan angle_min of the LMS1xx driver
ANGLE_INCREMENT_RAD = math.pi / 360.0  # 0.5 deg = 0.0087266 rad
ANGLE_MAX_RAD = ANGLE_MIN_RAD + (N_BEAMS - 1) * ANGLE_INCREMENT_RAD  # +2.35619449 rad
SCAN_FREQUENCY_HZ = 50.0
SCAN_PERIOD_S = 1.0 / SCAN_FREQUENCY_HZ  # 20 ms per mirror turn
BEAM_DT_S = SCAN_PERIOD_S * ANGLE_INCREMENT_RAD / (2.0 * math.pi)  # 1/36000 s = 27.78 us
SWEEP_S = (N_BEAMS - 1) * BEAM_DT_S  # 15 ms for the 270 deg
RANGE_MIN_M = 0.5
RANGE_MAX_M = 40.0
BEAM_DIVERGENCE_RAD = 0.015  # spot diameter = range x 15 mrad + 8 mm
SPOT_AT_ZERO_M = 0.008
SYSTEMATIC_ERROR_TYPICAL_M = 0.030  # +-30 mm typical (+-40 mm max)
SYSTEMATIC_ERROR_MAX_M = 0.040
STATISTICAL_ERROR_TYPICAL_M = 0.012  # 1 sigma, 12 mm typical (20 mm max)
STATISTICAL_ERROR_MAX_M = 0.020
INTENSITY_SCALE = 1000.0
"""Remission value of white plaster (100 %) at normal incidence close to the sensor."""
INTENSITY_RANGE_FALLOFF_M = 20.0
"""The reported remission halves at this range (imperfect range compensation of the sensor)."""

CHUNK_RAYS = 1 << 16
"""Rays per internal chunk of :meth:`Lms141Model.measure` (whole profiles; keeps arrays in cache)."""


class ScannerError(CtbenchError):
    """Bad input to the scanner model (shapes, non-unit directions, unresolved bias)."""


def profile_chunks(n_profiles: int, n_beams: int) -> list[slice]:
    """The chunks of whole profiles (about :data:`CHUNK_RAYS` rays each) that
    :meth:`Lms141Model.measure` casts and models one after the other."""
    rows = max(1, CHUNK_RAYS // max(n_beams, 1))
    return [slice(n0, min(n_profiles, n0 + rows)) for n0 in range(0, n_profiles, rows)] if n_profiles * n_beams else []


def beam_angles_rad() -> np.ndarray:
    """(541,) float64 beam angles in the sensor frame, counter-clockwise about +z from +x, radians."""
    return ANGLE_MIN_RAD + np.arange(N_BEAMS) * ANGLE_INCREMENT_RAD


def beam_directions_sensor() -> np.ndarray:
    """(541, 3) float64 unit beam directions in the sensor frame (in its x-y plane)."""
    a = beam_angles_rad()
    return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)


def rays_world(T_world_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and directions of every beam from sensor poses.

    Parameters
    ----------
    T_world_sensor : (N, 4, 4) one pose per profile, or (N, 541, 4, 4) one pose per beam (each beam
        at its own time).

    Returns
    -------
    origins_m : (N, 541, 3) float64, world frame, metres.
    dirs : (N, 541, 3) float64 unit vectors, world frame.
    """
    T = np.asarray(T_world_sensor, dtype=np.float64)
    d_s = beam_directions_sensor()
    if T.ndim == 3 and T.shape[1:] == (4, 4):
        dirs = np.einsum("nij,bj->nbi", T[:, :3, :2], d_s[:, :2])
        origins = np.broadcast_to(T[:, None, :3, 3], dirs.shape).copy()
    elif T.ndim == 4 and T.shape[1:] == (N_BEAMS, 4, 4):
        dirs = np.einsum("nbij,bj->nbi", T[:, :, :3, :2], d_s[:, :2])
        origins = np.ascontiguousarray(T[:, :, :3, 3])
    else:
        raise ScannerError(f"rays_world: poses have shape {T.shape}, need (N, 4, 4) or (N, {N_BEAMS}, 4, 4)")
    return origins, dirs


# --- configuration ----------------------------------------------------------------------------


class NoiseConfig(BaseModel):
    """The switchable parts of the LMS141 measurement model (all on by default)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    range_noise: bool = True
    """Statistical range noise, Gaussian."""
    sigma_near_m: float = Field(STATISTICAL_ERROR_TYPICAL_M, ge=0.0)
    """1-sigma range noise up to ``sigma_knee_m``."""
    sigma_knee_m: float = Field(10.0, gt=0.0, lt=RANGE_MAX_M)
    sigma_far_m: float = Field(STATISTICAL_ERROR_MAX_M, ge=0.0)
    """1-sigma at 40 m; linear between the knee and 40 m (and beyond)."""
    bias: bool = True
    """Systematic range bias: one constant per dataset."""
    bias_max_m: float = Field(SYSTEMATIC_ERROR_TYPICAL_M, ge=0.0)
    """The bias is drawn uniformly in [-bias_max_m, +bias_max_m]."""
    bias_m: float | None = None
    """A fixed bias (overrides the draw); None = draw it per dataset."""
    dropouts: bool = True
    """Lose weak returns (low remission, far, grazing)."""
    range_at_10pct_m: float = Field(18.0, gt=0.0)
    """Range at which a 10 % target at normal incidence drops half of its returns."""
    dropout_steepness: float = Field(4.0, gt=0.0)
    mixed_pixels: bool = True
    """Mix ranges at depth edges from the footprint overlap with the neighbouring beams."""
    edge_threshold_m: float = Field(0.05, gt=0.0)
    """Neighbouring ranges differing by more than this form a depth edge."""
    echo_separation_m: float = Field(0.6, gt=0.0)
    """Echoes closer than this merge (weighted mean range); farther ones stay separate."""
    intensity_noise: bool = True
    intensity_noise_rel: float = Field(0.03, ge=0.0)

    @model_validator(mode="after")
    def _check(self) -> NoiseConfig:
        if self.bias_m is not None and abs(self.bias_m) > max(self.bias_max_m, SYSTEMATIC_ERROR_MAX_M):
            raise ValueError(f"bias_m {self.bias_m} m exceeds the LMS141's systematic error limit")
        return self

    @classmethod
    def none(cls) -> NoiseConfig:
        """Perfect ranges: no noise, no bias, no dropouts, no mixed pixels, exact intensities."""
        return cls(range_noise=False, bias=False, dropouts=False, mixed_pixels=False, intensity_noise=False)

    def sigma_m(self, r_m: np.ndarray) -> np.ndarray:
        """1-sigma statistical range noise (m) at ranges ``r_m`` (m)."""
        slope = (self.sigma_far_m - self.sigma_near_m) / (RANGE_MAX_M - self.sigma_knee_m)
        return self.sigma_near_m + slope * np.maximum(np.asarray(r_m) - self.sigma_knee_m, 0.0)

    @property
    def signal_min(self) -> float:
        """Return signal (rho cos / r^2, 1/m^2) at which half of the returns drop."""
        return 0.10 / self.range_at_10pct_m**2


# --- ray casting -------------------------------------------------------------------------------


class RayCaster:
    """First hits of rays on a scene with Embree (embreex through trimesh), refined in float64.

    trimesh's ``RayMeshIntersector`` builds the embreex scene (float32 vertices shifted by their
    minimum); the hot path calls that embreex scene directly, because trimesh's
    ``intersects_first`` copies and converts the rays several times (~2x slower).

    Attributes
    ----------
    scene : the Scene.
    embree_scene : the ``embreex.rtcore_scene.EmbreeScene``; its coordinates are world
        coordinates minus ``embree_shift_m`` (3,), in float32.
    overlap : see ``__init__``.
    """

    EDGE_TOL_M = 1e-5
    """Distance (m) from a triangle edge within which embree's float32 face choice is re-checked
    (float32 coordinates of a ~15 m scene are good to ~1e-6 m)."""
    GRID_TOL_M = 1e-4
    """Tolerance (m) of the face-box test around a float32 hit point (float32 error ~1e-6 m)."""

    def __init__(self, scene: Scene, overlap: bool = True) -> None:
        """Build the Embree scene of ``scene``.

        ``overlap``: :meth:`Lms141Model.measure` casts the next chunk of rays in a second thread
        while it turns the current one into measurements (embreex and numpy release the GIL);
        the results do not depend on it.
        """
        from embreex import rtcore_scene
        from trimesh.ray import ray_pyembree  # imports embreex; fails loudly if it is missing

        self.scene = scene
        self.overlap = bool(overlap)
        mesh = scene.mesh
        self._intersector = ray_pyembree.RayMeshIntersector(mesh, scale_to_box=False)
        wrap = getattr(self._intersector, "_scene", None)  # trimesh's cached embreex wrapper
        if (
            wrap is not None
            and isinstance(getattr(wrap, "scene", None), rtcore_scene.EmbreeScene)
            and getattr(wrap, "scale", None) == 1.0
        ):
            self.embree_scene = wrap.scene
            self.embree_shift_m = np.asarray(wrap.origin, dtype=np.float64)
        else:  # a trimesh without that wrapper: build the same embreex scene here
            from embreex.mesh_construction import TriangleMesh

            self.embree_shift_m = np.asarray(mesh.vertices, dtype=np.float64).min(axis=0)
            self.embree_scene = rtcore_scene.EmbreeScene()
            TriangleMesh(
                scene=self.embree_scene,
                vertices=(np.asarray(mesh.vertices) - self.embree_shift_m).astype(np.float32),
                indices=np.asarray(mesh.faces).astype(np.int32),
            )
        self._run = self.embree_scene.run
        self._shift = self.embree_shift_m

        tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
        F = len(tri)
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        n = np.cross(e1, e2)
        area2 = np.linalg.norm(n, axis=1)
        good = area2 > 0
        n[good] /= area2[good, None]
        n[~good] = 0.0  # degenerate faces: zero normal, treated as a miss below
        self._normals = np.ascontiguousarray(n)
        self._v0, self._e1, self._e2 = v0, e1, e2
        self._lo, self._hi = tri.min(axis=1), tri.max(axis=1)
        # distance from a hit to the edge opposite vertex k = (barycentric weight k) x altitude k;
        # edges shared with a coplanar neighbour get an infinite altitude: picking the wrong one
        # of two coplanar faces changes nothing
        opp = np.stack([tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2], tri[:, 1] - tri[:, 0]], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            alt = area2[:, None] / np.linalg.norm(opp, axis=2)
        alt[~np.isfinite(alt)] = 0.0
        alt[self._coplanar_edges(np.asarray(mesh.faces, dtype=np.int64), n, np.einsum("ij,ij->i", n, v0))] = np.inf
        # per-face tables with a last row for a miss (face -1): plane (n, offset n . x), the three
        # altitudes, reflectance
        self._plane = np.zeros((F + 1, 4))
        self._plane[:F, :3] = n
        self._plane[:F, 3] = np.einsum("ij,ij->i", n, v0)
        self._alt = np.full((F + 1, 3), np.inf)
        self._alt[:F] = alt
        self._refl = np.append(np.asarray(scene.reflectance, dtype=np.float64), 0.0)
        # plane of each face as an id (coplanar faces share it; -1 = miss): neighbouring beams on
        # one plane see a continuous surface, not a depth edge
        key = np.round(self._plane[:F] * 1e8).astype(np.int64)
        _, pid = np.unique(key, axis=0, return_inverse=True)
        self._plane_id = np.append(pid.astype(np.int64).ravel(), -1)
        # barycentric below which a hit may lie within EDGE_TOL_M of a non-coplanar edge
        finite_alt = alt[np.isfinite(alt) & (alt > 0)]
        self._bary_prefilter = np.float32(min(1.0, self.EDGE_TOL_M / finite_alt.min()) if finite_alt.size else 0.0)
        self._grid = None
        self.n_faces = F

    @staticmethod
    def _coplanar_edges(faces: np.ndarray, n: np.ndarray, off: np.ndarray) -> np.ndarray:
        """(F, 3) bool: the edge opposite vertex k is shared with exactly one coplanar face."""
        F = len(faces)
        a = faces[:, [1, 2, 0]]
        b = faces[:, [2, 0, 1]]
        lo, hi = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
        key = lo * (int(faces.max()) + 1) + hi
        order = np.argsort(key, kind="stable")
        ks = key[order]
        same_next = ks[1:] == ks[:-1]
        # exactly two occurrences: equal to the next, and neither to the one before nor after that
        pair = same_next.copy()
        pair[1:] &= ~same_next[:-1]
        pair[:-1] &= ~same_next[1:]
        i0, i1 = order[:-1][pair], order[1:][pair]
        f0, f1 = i0 // 3, i1 // 3
        flat = (np.einsum("ij,ij->i", n[f0], n[f1]) > 1.0 - 1e-12) & (np.abs(off[f0] - off[f1]) < 1e-12)
        out = np.zeros(F * 3, bool)
        out[i0[flat]] = True
        out[i1[flat]] = True
        return out.reshape(F, 3)

    def _embree(self, o: np.ndarray, d: np.ndarray) -> dict:
        o32 = np.empty(o.shape, np.float32)
        np.subtract(o, self._shift, out=o32, casting="unsafe")
        d32 = np.empty(d.shape, np.float32)
        np.copyto(d32, d, casting="unsafe")
        return self._run(o32, d32, output=1)

    def _cast_rows(self, o: np.ndarray, d: np.ndarray, sl: slice) -> tuple[np.ndarray, np.ndarray, dict]:
        oc = np.ascontiguousarray(o[sl]).reshape(-1, 3)
        dc = np.ascontiguousarray(d[sl]).reshape(-1, 3)
        return oc, dc, self._embree(oc, dc)

    def cast_profiles(self, origins_m: np.ndarray, dirs: np.ndarray) -> list:
        """Embree's answers for whole profiles (N, B, 3) as :meth:`Lms141Model.measure` takes
        them (``hits``), chunk by chunk of :func:`profile_chunks`; embreex releases the GIL, so
        this can run in a thread while another chunk is modelled."""
        o = np.asarray(origins_m, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        if d.ndim != 3 or o.shape != d.shape:
            raise ScannerError(f"RayCaster.cast_profiles: origins {o.shape} and dirs {d.shape}, need two (N, B, 3)")
        return [self._cast_rows(o, d, sl) for sl in profile_chunks(d.shape[0], d.shape[1])]

    def cast_refined(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays with float64 ranges (the hot path of :meth:`Lms141Model.measure`).

        Parameters
        ----------
        o : (R, 3) float64 C-contiguous ray origins, world frame, metres.
        d : (R, 3) float64 C-contiguous unit directions, world frame.

        Returns
        -------
        range_m : (R,) float64 distance to the first hit, inf where nothing is hit.
        face : (R,) int64 index of the hit triangle, -1 where nothing is hit.
        cos_incidence : (R,) float64 |cos| of the angle between ray and face normal, 0 on a miss.
        reflectance : (R,) float64 of the hit face, 0 on a miss.
        """
        return self._refine(o, d, self._embree(o, d))

    def _refine(self, o: np.ndarray, d: np.ndarray, res: dict):
        """Float64 ranges from embree's float32 answer ``res`` (see :meth:`cast_refined`)."""
        face = res["primID"].astype(np.int64)  # -1 on a miss selects the tables' miss row
        P = np.take(self._plane, face, axis=0)  # np.take: several times faster than P[face]
        den = np.einsum("ij,ij->i", P[:, :3], d)
        t = np.einsum("ij,ij->i", P[:, :3], o)
        np.subtract(P[:, 3], t, out=t)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(t, den, out=t)  # distance to the plane of the hit face along the ray
        cos = np.abs(den, out=den)
        refl = np.take(self._refl, face)
        # rays near a triangle edge: embree's float32 test may have picked the neighbour face.
        # A cheap float32 prefilter on the barycentrics first, the exact distance on the few left.
        u, v = res["u"], res["v"]
        w = 1.0 - u - v
        m = np.minimum(np.minimum(u, v), w)
        cand = np.flatnonzero(m < self._bary_prefilter)
        if len(cand):
            A = np.take(self._alt, face[cand], axis=0)
            with np.errstate(invalid="ignore"):  # 0 x inf on misses
                ed = np.minimum(np.minimum(w[cand] * A[:, 0], u[cand] * A[:, 1]), v[cand] * A[:, 2])
            near = cand[ed < self.EDGE_TOL_M]
            if len(near):
                f_new, t_new = self._exact_first_hit(o[near], d[near], res["tfar"][near].astype(np.float64), face[near])
                face[near], t[near] = f_new, t_new
                cos[near] = np.abs(np.einsum("ij,ij->i", self._plane[f_new, :3], d[near]))
                refl[near] = self._refl[f_new]
        with np.errstate(invalid="ignore"):
            bad = np.flatnonzero(~(t > 0) | (cos < 1e-12))  # misses (nan), rays in their face's plane
        if len(bad):
            t[bad] = np.inf
            face[bad] = -1
            cos[bad] = 0.0
            refl[bad] = 0.0
        return t, face, cos, refl

    def _face_grid(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Uniform grid over the face boxes (built on first use): cell size, grid origin, dims,
        CSR row starts and face ids per cell."""
        if self._grid is None:
            lo_all, hi_all = self._lo.min(axis=0), self._hi.max(axis=0)
            ext = np.maximum(hi_all - lo_all, 1e-3)
            h = float(np.clip(0.5 * (np.prod(ext) / len(self._lo)) ** (1 / 3), 0.02, 2.0))
            h = max(h, float(np.prod(ext + h) / 4e6) ** (1 / 3))  # at most ~4 M cells
            g0 = lo_all - 2 * self.GRID_TOL_M
            dims = np.floor((ext + 4 * self.GRID_TOL_M) / h).astype(np.int64) + 1
            a = np.floor((self._lo - self.GRID_TOL_M - g0) / h).astype(np.int64)
            b = np.minimum(np.floor((self._hi + self.GRID_TOL_M - g0) / h).astype(np.int64), dims - 1)
            span = b - a + 1
            counts = span.prod(axis=1)
            starts = np.cumsum(counts) - counts
            fid = np.repeat(np.arange(len(counts)), counts)
            k = np.arange(counts.sum()) - np.repeat(starts, counts)
            sy, sz = span[fid, 1], span[fid, 2]
            cx = a[fid, 0] + k // (sy * sz)
            cy = a[fid, 1] + (k // sz) % sy
            cz = a[fid, 2] + k % sz
            cell = (cx * dims[1] + cy) * dims[2] + cz
            order = np.argsort(cell, kind="stable")
            row = np.zeros(int(dims.prod()) + 1, np.int64)
            np.cumsum(np.bincount(cell, minlength=int(dims.prod())), out=row[1:])
            self._grid = (h, g0, dims, row, fid[order])
        return self._grid

    def _exact_first_hit(self, o, d, t32, face32):
        """Float64 Moller-Trumbore against every face whose box holds the float32 hit point."""
        h, g0, dims, row, cell_faces = self._face_grid()
        X = o + t32[:, None] * d
        c = np.floor((X - g0) / h).astype(np.int64)
        inside = np.all((c >= 0) & (c < dims), axis=1)
        cell = np.where(inside, (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2], 0)
        n_c = np.where(inside, row[cell + 1] - row[cell], 0)
        ri = np.repeat(np.arange(len(o)), n_c)
        fj = cell_faces[np.repeat(row[cell], n_c) + np.arange(n_c.sum()) - np.repeat(np.cumsum(n_c) - n_c, n_c)]
        e1, e2 = self._e1[fj], self._e2[fj]
        dd = d[ri]
        pvec = np.cross(dd, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = o[ri] - self._v0[fj]
            uu = np.einsum("ij,ij->i", tvec, pvec) * inv
            qvec = np.cross(tvec, e1)
            vv = np.einsum("ij,ij->i", dd, qvec) * inv
            tt = np.einsum("ij,ij->i", e2, qvec) * inv
            eps = 1e-12
            ok = np.isfinite(tt) & (tt > 0) & (uu >= -eps) & (vv >= -eps) & (uu + vv <= 1 + eps)
        tt = np.where(ok, tt, np.inf)
        best_t = np.full(len(o), np.inf)
        np.minimum.at(best_t, ri, tt)
        best_f = face32.copy()
        win = ok & (tt == best_t[ri])
        best_f[ri[win]] = fj[win]
        # no exact hit (a ray grazing a shared vertex): keep embree's face on its plane
        none = ~np.isfinite(best_t)
        if none.any():
            P = self._plane[face32[none]]
            with np.errstate(divide="ignore", invalid="ignore"):
                best_t[none] = (P[:, 3] - np.einsum("ij,ij->i", P[:, :3], o[none])) / np.einsum(
                    "ij,ij->i", P[:, :3], d[none]
                )
        return best_f, best_t

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays.

        Parameters
        ----------
        origins : (R, 3) ray origins, world frame, metres.
        dirs : (R, 3) directions (normalised here), world frame.

        Returns
        -------
        range_m : (R,) float64 distance along the unit direction, inf where nothing is hit.
        face : (R,) int64 hit triangle, -1 where nothing is hit.
        """
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ScannerError(f"RayCaster.cast: origins {o.shape} and dirs {d.shape} differ")
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.ascontiguousarray(d / np.where(norm > 0, norm, 1.0))
        t = np.empty(len(o))
        f = np.empty(len(o), np.int64)
        for s in range(0, len(o), CHUNK_RAYS):
            sl = slice(s, s + CHUNK_RAYS)
            t[sl], f[sl], _, _ = self.cast_refined(o[sl], d[sl])
        return t, f


# --- measurement model ------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanBatch:
    """What the scanner delivers for N whole profiles of B beams.

    Attributes
    ----------
    ranges_m : (N, B) float32 measured ranges, metres, NaN where there is no valid return.
    intensities : (N, B) float32 remission values (0..~1000), 0 where there is no valid return.
    true_ranges_m : (N, B) float64 noise-free range of the central ray, NaN wherever ``ranges_m``
        is NaN (so that the truth points are exactly the valid beams).
    face : (N, B) int64 triangle hit by the central ray, -1 where nothing is hit (also for beams
        that were then dropped or gated).
    mixed : (N, B) bool, the range was changed by a mixed pixel (footprint on a neighbour's surface).
    dropped : (N, B) bool, the central ray hit something but the weak return was lost.
    """

    ranges_m: np.ndarray
    intensities: np.ndarray
    true_ranges_m: np.ndarray
    face: np.ndarray
    mixed: np.ndarray
    dropped: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(N, B) bool, beams with a valid return."""
        return np.isfinite(self.ranges_m)


def _checked_rays(origins_m: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origins and directions of :meth:`Lms141Model.measure` as float64 arrays of one (N, B, 3)
    shape (origins broadcast to the directions); raises on wrong shapes or non-unit directions."""
    o = np.asarray(origins_m, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if d.ndim != 3 or d.shape[2] != 3:
        raise ScannerError(f"Lms141Model.measure: dirs have shape {d.shape}, need (N, B, 3)")
    if o.shape != d.shape:
        try:
            o = np.broadcast_to(o, d.shape)
        except ValueError:
            raise ScannerError(f"Lms141Model.measure: origins {o.shape} do not match dirs {d.shape}") from None
    probe = d.reshape(-1, 3)[::97]
    if len(probe) and np.max(np.abs(np.einsum("ij,ij->i", probe, probe) - 1.0)) > 1e-6:
        raise ScannerError("Lms141Model.measure: beam directions must be unit vectors")
    return o, d


def _empty_batch(N: int, B: int) -> ScanBatch:
    """A :class:`ScanBatch` of N profiles of B beams to be filled (flags all False)."""
    return ScanBatch(
        np.empty((N, B), np.float32),
        np.empty((N, B), np.float32),
        np.empty((N, B), np.float64),
        np.empty((N, B), np.int64),
        np.zeros((N, B), bool),
        np.zeros((N, B), bool),
    )


def _cast_and_finish(chunks: list[slice], cast, finish, overlap: bool) -> None:
    """``finish(sl, *cast(sl))`` for every chunk in order; with ``overlap`` (and more than one
    chunk) chunk k+1 is cast in a worker thread while chunk k is finished here. The random
    streams are only used by ``finish``, in this thread and in chunk order: the same output."""
    if overlap and len(chunks) > 1:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="embree") as pool:
            nxt = pool.submit(cast, chunks[0])
            for k, sl in enumerate(chunks):
                cur = nxt.result()
                if k + 1 < len(chunks):
                    nxt = pool.submit(cast, chunks[k + 1])
                finish(sl, *cur)
    else:
        for sl in chunks:
            finish(sl, *cast(sl))


@dataclass(frozen=True)
class Lms141Model:
    """The LMS141 measurement model.

    Parameters
    ----------
    noise : NoiseConfig
    bias_m : float or None
        The systematic range bias of this dataset, metres. None: ``noise.bias_m`` if set, 0 when
        the bias is switched off, else unresolved: draw it once per dataset with
        ``model.with_bias(model.sample_bias_m(rng))`` or build with :meth:`from_rng`.
    """

    noise: NoiseConfig = field(default_factory=NoiseConfig)
    bias_m: float | None = None

    def __post_init__(self) -> None:
        b = self.bias_m
        if not self.noise.bias:
            b = 0.0
        elif b is None and self.noise.bias_m is not None:
            b = self.noise.bias_m
        object.__setattr__(self, "bias_m", None if b is None else float(b))

    @classmethod
    def from_rng(cls, noise: NoiseConfig, rng: np.random.Generator) -> Lms141Model:
        """A model whose dataset bias is drawn from ``rng`` (see :meth:`sample_bias_m`)."""
        m = cls(noise)
        return m if m.bias_m is not None else m.with_bias(m.sample_bias_m(rng))

    def sample_bias_m(self, rng: np.random.Generator) -> float:
        """One systematic range bias (m) for a dataset: uniform in +-``noise.bias_max_m``
        (``noise.bias_m`` if fixed, 0 if the bias is off). Draws one number from ``rng``."""
        if not self.noise.bias:
            return 0.0
        if self.noise.bias_m is not None:
            return float(self.noise.bias_m)
        return float(rng.uniform(-self.noise.bias_max_m, self.noise.bias_max_m))

    def with_bias(self, bias_m: float) -> Lms141Model:
        return Lms141Model(self.noise, float(bias_m))

    def measure(
        self,
        caster: RayCaster,
        origins_m: np.ndarray,
        dirs: np.ndarray,
        rng: np.random.Generator,
        hits: list | None = None,
    ) -> ScanBatch:
        """Measure N whole profiles.

        Parameters
        ----------
        caster : RayCaster of the scene.
        origins_m : (N, B, 3) float64 ray origin of every beam (the sensor position at the beam's
            own time), world frame, metres.
        dirs : (N, B, 3) float64 unit beam directions, world frame; beam b's neighbours are b-1 and
            b+1 of the same profile (used for mixed pixels).
        rng : numpy Generator; the same state gives the same output. Each noise part draws from its
            own child stream, so switching one part off leaves the others' draws unchanged.
        hits : embree's answers for these rays, ``caster.cast_profiles(origins_m, dirs)`` (cast
            beforehand, e.g. in another thread); None casts them here. The output is the same.

        Returns
        -------
        ScanBatch
        """
        if self.bias_m is None:
            raise ScannerError(
                "Lms141Model: the systematic bias is on but not drawn; use "
                "Lms141Model.from_rng(noise, rng) or model.with_bias(model.sample_bias_m(rng))"
            )
        o, d = _checked_rays(origins_m, dirs)
        N, B = d.shape[:2]
        seeds = rng.integers(0, 2**63 - 1, size=4)
        streams = tuple(np.random.default_rng(int(s)) for s in seeds)  # mix, drop, range, intensity
        out = _empty_batch(N, B)
        chunks = profile_chunks(N, B)
        if hits is not None and len(hits) != len(chunks):
            raise ScannerError(f"Lms141Model.measure: {len(hits)} cast chunks for {len(chunks)} profile chunks")

        def cast(sl: slice):
            return caster._cast_rows(o, d, sl)

        def finish(sl: slice, oc, dc, res) -> None:
            self._finish_chunk(caster, out, sl, streams, oc, dc, res)

        if hits is not None:
            for sl, h in zip(chunks, hits):
                finish(sl, *h)
        else:
            _cast_and_finish(chunks, cast, finish, overlap=caster.overlap)
        return out

    def _finish_chunk(self, caster: RayCaster, out: ScanBatch, sl: slice, streams: tuple, oc, dc, res) -> None:
        """Refine embree's hits of the profiles ``sl`` and write their measurements into ``out``
        (``streams``: the mixed-pixel, dropout, range and intensity generators, in that order)."""
        n = sl.stop - sl.start
        B = out.face.shape[1]
        g_mix, g_drop, g_range, g_int = streams
        t, face, cos, refl = caster._refine(oc, dc, res)
        out.face[sl] = face.reshape(n, B)
        self._profiles(
            caster,
            t.reshape(n, B),
            face.reshape(n, B),
            cos.reshape(n, B),
            refl.reshape(n, B),
            g_mix,
            g_drop,
            g_range,
            g_int,
            out.ranges_m[sl],
            out.intensities[sl],
            out.true_ranges_m[sl],
            out.mixed[sl],
            out.dropped[sl],
        )

    def _profiles(
        self, caster, t, face, cos, refl, g_mix, g_drop, g_range, g_int, ranges, intens, truth, mixed_out, drop_out
    ) -> None:
        """Noise model for (n, B) central-ray hits (t inf and face -1 on a miss); writes into
        the output slices. Written for few passes over the arrays: this is the hot path."""
        cfg = self.noise
        q = refl * cos  # remission x incidence, 0 on a miss
        S = t * t
        with np.errstate(divide="ignore"):
            np.divide(q, S, out=S)  # Lambertian return signal relative to white at 1 m; 0 on a miss
        r_rep = t
        if cfg.mixed_pixels and t.shape[1] > 1:
            r_rep = self._mix(t, S, q, face, caster._plane_id, g_mix, mixed_out)  # updates S and q of mixed beams
        r_meas = np.empty(t.shape)
        if cfg.range_noise:
            z = g_range.standard_normal(t.shape, dtype=np.float32)
            noise = z * np.float32(cfg.sigma_near_m)
            far = np.flatnonzero(r_rep > cfg.sigma_knee_m)
            if len(far):  # sigma grows beyond the knee (misses are inf: masked out later anyway)
                noise.flat[far] = z.flat[far] * cfg.sigma_m(np.minimum(r_rep.flat[far], 1e3))
            noise += np.float32(self.bias_m)
            np.add(r_rep, noise, out=r_meas)
        else:
            np.add(r_rep, self.bias_m, out=r_meas)
        if cfg.dropouts:
            # only beams whose loss probability exceeds 1e-6 draw a random number
            idx = np.flatnonzero(S < cfg.signal_min * 1e6 ** (1.0 / cfg.dropout_steepness))
            idx = idx[face.flat[idx] >= 0]
            p = 1.0 / (1.0 + (S.flat[idx] / cfg.signal_min) ** cfg.dropout_steepness)
            lost = idx[g_drop.random(len(idx)) < p]
            r_meas.flat[lost] = np.nan
            drop_out.flat[lost] = True
        with np.errstate(invalid="ignore"):
            bad = r_meas >= RANGE_MIN_M  # range gate; nan (dropped) and inf (miss) fail it
            bad &= r_meas <= RANGE_MAX_M
        np.logical_not(bad, out=bad)
        np.copyto(ranges, r_meas, casting="same_kind")
        np.copyto(ranges, np.nan, where=bad)
        np.copyto(truth, t)
        np.copyto(truth, np.nan, where=bad)
        # remission value from the measured range, in float32 (NaN where gated, zeroed below):
        # 1000 q / (1 + r / 20 m) = 20000 q / (20 m + r)
        den = ranges + np.float32(INTENSITY_RANGE_FALLOFF_M)
        I = np.empty(t.shape, np.float32)
        np.multiply(q, INTENSITY_SCALE * INTENSITY_RANGE_FALLOFF_M, out=I, casting="same_kind")
        I /= den
        if cfg.intensity_noise and cfg.intensity_noise_rel > 0:
            # triangular noise (difference of two uniforms, 6x cheaper than Gaussian draws) with
            # standard deviation intensity_noise_rel: sd(u1 - u2) = 1/sqrt(6)
            u = g_int.random((2,) + t.shape, dtype=np.float32)
            zi = u[0]
            zi -= u[1]
            amp = cfg.intensity_noise_rel * math.sqrt(6.0)
            zi *= np.float32(amp)
            zi += np.float32(1.0)
            I *= zi
            if amp > 1.0:  # only then can the factor turn negative
                np.maximum(I, np.float32(0.0), out=I)
        np.rint(I, out=intens)
        np.copyto(intens, np.float32(0.0), where=bad)

    def _mix(self, t, S, q, face, plane_id, g_mix, mixed_out) -> np.ndarray:
        """Mixed pixels from the neighbouring beams of the same profile.

        Returns the reported range (n, B) (``t`` itself when nothing mixes); updates the signal
        ``S`` and remission ``q`` of the mixed beams in place and marks changed ranges in
        ``mixed_out``.
        """
        cfg = self.noise
        n, B = t.shape
        with np.errstate(invalid="ignore"):
            dr = t[:, 1:] - t[:, :-1]  # nan where both miss, inf where one misses
            np.abs(dr, out=dr)
            fi = np.flatnonzero(dr > cfg.edge_threshold_m)
        key = fi + fi // (B - 1)  # flat index of the left beam of each edge, ascending
        ff = face.ravel()
        # two beams on one plane see a continuous (slanted) surface: the footprint's range spread
        # is symmetric about the centre there, not a mix of two surfaces
        key = key[np.take(plane_id, np.take(ff, key)) != np.take(plane_id, np.take(ff, key + 1))]
        if len(key) == 0:
            return t
        tf, Sf, qf = t.ravel(), S.ravel(), q.ravel()
        # the edge lies at a uniformly random angle between its two beams
        e = g_mix.random(len(key)) * ANGLE_INCREMENT_RAD
        # angular footprint diameter 15 mrad + 8 mm / range (top-hat profile); fR, fL: the part of
        # a beam's footprint on its right / left neighbour's surface
        fR = np.zeros(n * B)
        fL = np.zeros(n * B)
        fR[key] = np.clip(0.5 - e / (BEAM_DIVERGENCE_RAD + SPOT_AT_ZERO_M / np.take(tf, key)), 0.0, 0.5)
        fL[key + 1] = np.clip(
            0.5 - (ANGLE_INCREMENT_RAD - e) / (BEAM_DIVERGENCE_RAD + SPOT_AT_ZERO_M / np.take(tf, key + 1)), 0.0, 0.5
        )
        b = np.flatnonzero((fR > 0) | (fL > 0))
        b = b[np.take(ff, b) >= 0]  # a beam whose central ray misses reports nothing
        if len(b) == 0:
            return t
        fr, fl = np.take(fR, b), np.take(fL, b)
        bl, br = np.maximum(b - 1, 0), np.minimum(b + 1, n * B - 1)
        fs = 1.0 - fl - fr
        t0, tl, tr = np.take(tf, b), np.take(tf, bl), np.take(tf, br)
        ps, pl, pr = fs * np.take(Sf, b), fl * np.take(Sf, bl), fr * np.take(Sf, br)
        qs, ql, qr = fs * np.take(qf, b), fl * np.take(qf, bl), fr * np.take(qf, br)
        with np.errstate(invalid="ignore"):
            ml = (np.abs(tl - t0) <= cfg.echo_separation_m) & (fl > 0)
            mr = (np.abs(tr - t0) <= cfg.echo_separation_m) & (fr > 0)
        # merged echo: self plus the neighbours within the echo separation, power-weighted range
        pl_m, pr_m = np.where(ml, pl, 0.0), np.where(mr, pr, 0.0)
        P_m = ps + pl_m + pr_m
        q_m = qs + np.where(ml, ql, 0.0) + np.where(mr, qr, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            r_m = np.where(P_m > 0, (ps * t0 + pl_m * np.where(ml, tl, 0.0) + pr_m * np.where(mr, tr, 0.0)) / P_m, t0)
        # separate echoes (farther apart than the echo separation): the strongest one wins
        sl = np.where(~ml & np.isfinite(tl), pl, 0.0)
        sr = np.where(~mr & np.isfinite(tr), pr, 0.0)
        use_l = (sl > P_m) & (sl >= sr)
        use_r = (sr > P_m) & ~use_l
        r_new = np.where(use_l, tl, np.where(use_r, tr, r_m))
        r_rep = t.copy()
        r_rep.ravel()[b] = r_new
        Sf[b] = np.where(use_l, sl, np.where(use_r, sr, P_m))
        qf[b] = np.where(use_l, ql, np.where(use_r, qr, q_m))
        mixed_out.ravel()[b] = np.abs(r_new - t0) > 1e-6  # changed by more than a micrometre
        return r_rep
