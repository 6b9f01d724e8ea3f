"""Parameters of the continuous-time SLAM and the presets of the paper's Table 1.

The names follow the paper (Koch et al. 2017, section 3): ``k`` (a metascan representative every
k profiles), ``l`` (each metascan fuses the l profiles around its representative), ``td_s`` (point
pairs only between points at least td seconds apart; paper: 4 s), ``d_max_m`` (largest point-pair
distance; paper: 25 cm) and ``iterations``. The remaining fields are the choices a reimplementation
must make and which the paper leaves open; each says what it means and in which unit.

Presets. :data:`PRESETS` holds one :class:`SlamPreset` per row group of Table 1 with the paper's
values (``paper``: its k, l and iteration count, everything else ours) and ours
(``recommended``). The paper ran 50-200 iterations for 1-35 hours; our iterations stop early on
the convergence thresholds, so the recommended iteration caps are lower. The ``*-sine`` presets
are ours for the sinusoidal rows (see ``_SINE``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam.errors import SlamError


class SlamParams(BaseModel):
    """Everything the correction needs besides the data. Lengths in metres, times in seconds,
    angles in radians."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- the paper's parameters ---------------------------------------------------------------
    k: int = Field(400, ge=1, description="a metascan representative every k profiles")
    l: int = Field(400, ge=1, description="profiles fused into each metascan (centred on its representative)")
    td_s: float = Field(4.0, gt=0, description="point pairs only between points at least td seconds apart")
    d_max_m: float = Field(0.25, gt=0, description="largest point-pair distance of the fine stages, m")
    iterations: int = Field(30, ge=0, description="outer (semi-rigid) iterations at most")
    metric: Literal["plane", "point"] = Field(
        "plane",
        description="pair residual: 'point' = point-to-point (the paper's Eq. 2, LUM as published), "
        "'plane' = point-to-plane along the target's normal (no sliding bias along surfaces)",
    )
    # --- metascan stage -----------------------------------------------------------------------
    metascan_iterations: int = Field(15, ge=0, description="LUM iterations at most per d_max stage")
    metascan_d_max_factors: tuple[float, ...] = Field(
        (2.0, 1.0),
        description="coarse-to-fine schedule of the metascan LUM: d_max_m times each factor in turn (the "
        "sequential pass before it absorbs large drifts at d_max)",
    )
    sequential: bool = Field(
        True,
        description="before LUM, register each metascan against the earlier ones in time order, "
        "carrying the correction forward (absorbs drifts far larger than d_max)",
    )
    sequential_window_s: float = Field(60.0, gt=0, description="earlier metascans used by the sequential pass, s")
    metascan_convergence_m: float = Field(
        1e-4, ge=0, description="stop a LUM stage when the mean metascan motion of an iteration is below this, m"
    )
    metascan_convergence_rad: float = Field(1e-5, ge=0, description="... and the mean rotation below this, rad")
    metascan_smooth_sigma_m: float | None = Field(
        None, gt=0,
        description="smoothness between consecutive metascans in LUM, m/sqrt(s) (None: smooth_sigma_m). Separate "
        "because the semi-rigid step may lean on the second-order term and keep its first-order term weak, "
        "while LUM has only this one to tie metascans with little overlap",
    )
    metascan_smooth_sigma_rad: float | None = Field(
        None, gt=0, description="... and of their rotation, rad/sqrt(s) (None: smooth_sigma_rad)"
    )
    metascan_every_iteration: bool = Field(
        False, description="re-run the metascan LUM (at d_max) before every semi-rigid iteration"
    )
    metascan_check: bool = Field(False, description="keep the metascan stage's correction only if it makes the "
                                 "surfaces agree better at the fine d_max (correct._consistency)")
    min_pairs: int = Field(30, ge=3, description="closest-point pairs an edge of the metascan graph needs")
    min_overlap: float = Field(
        0.3, ge=0, le=1,
        description="an edge of the metascan graph also needs this fraction of its query points to have a pair",
    )
    trim: float = Field(
        3.0, ge=0,
        description="drop point pairs farther apart than trim x the median pair distance (of the metascan edge, "
        "or of the semi-rigid iteration); 0 keeps all pairs within d_max",
    )
    metascan_queries: int = Field(
        1000, ge=10, description="query points per metascan and edge (subsample of the metascan)"
    )
    # --- point reduction and pairs ------------------------------------------------------------
    voxel_m: float = Field(0.05, gt=0, description="point reduction: one point per voxel per profile and per metascan, m")
    edge_filter_m: float = Field(
        0.05, ge=0,
        description="leave out beams that float between two surfaces at a depth edge of their profile (mixed "
        "pixels: farther than this from both neighbours, m; see pairs.depth_edges; 0: keep every beam)",
    )
    normal_radius_m: float = Field(0.2, gt=0, description="neighbourhood radius of the surface normals, m")
    normal_neighbours: int = Field(24, ge=5, description="neighbours (at most) of a surface normal")
    normal_max_angle_deg: float = Field(
        30.0, gt=0, le=90, description="point-to-plane pairs only where the two normals differ by less than this, deg"
    )
    normal_window_s: float = Field(1.0, gt=0, description="normals from points measured within about this time, s")
    target_voxel_m: float = Field(0.05, gt=0, description="pair targets: one point per voxel of this size ...")
    target_block_s: float = Field(0.2, gt=0, description="... per time block of this length, s")
    pair_by_orientation: bool = Field(
        False,
        description="semi-rigid pairs: search the nearest target among horizontal surfaces (normal within 45 deg "
        "of z) and among the others separately and keep the nearer one whose normal agrees (a floor point far "
        "off still finds the floor when a wall is nearer; point-to-plane metric only; preset multiline-sine40)",
    )
    tangent_max_angle_deg: float = Field(
        0.0, ge=0, le=90,
        description="with pair_by_orientation: also accept a pair whose normals disagree if the query's scan "
        "line lies within this angle of the target's plane (0: off; pairs.query_past_by_orientation), deg",
    )
    tangent_max_turn_deg_s: float = Field(
        0.0, ge=0,
        description="... and only where the input trajectory turns slower than this, deg/s (0: everywhere)",
    )
    tangent_all_targets: bool = Field(
        False, description="the scan-line test of pair_by_orientation for every target, not only horizontal "
        "ones (walls: a wave of rotation in the scan plane tilts their many-profile normals as a vertical "
        "wave tilts the floor's)"
    )
    target_min_turn_deg_s: float = Field(
        0.0, ge=0,
        description="semi-rigid pair targets only among the points of profiles where the input trajectory "
        "turns faster than this, deg/s (0: all profiles). Where the scanner hardly turns (Multiline's raises) "
        "a target's neighbourhood is spread by the trajectory's translation alone, so its normal carries the "
        "trajectory's errors; the points there still pair as queries",
    )
    renormal_iteration: int = Field(
        0, ge=0,
        description="re-estimate the normals (and neighbourhood means) from the corrected trajectory before this "
        "semi-rigid iteration (0: never): the first estimate comes from the input, whose errors tilt them",
    )
    renormal_every: int = Field(
        0, ge=0, description="... and again every this many iterations after that one (0: only once)"
    )
    queries_per_profile: int = Field(32, ge=1, description="semi-rigid query points per profile (evenly spread)")
    # --- semi-rigid stage ---------------------------------------------------------------------
    pair_sigma_m: float = Field(0.01, gt=0, description="standard deviation of a pair's residual, m (its weight)")
    pair_means: bool = Field(
        True,
        description="point-to-plane pairs measure between the means of the two points' neighbourhoods (from the normal "
        "estimation, fixed in each point's sensor frame) instead of between the two noisy points: the range noise "
        "of single points averaged out (point-to-plane metric only)",
    )
    smooth_sigma_m: float = Field(
        0.001, gt=0,
        description="smoothness: random-walk intensity of the correction's translation, m/sqrt(s) "
        "(the input's relative motion over dt is trusted to smooth_sigma_m * sqrt(dt))",
    )
    smooth_sigma_rad: float = Field(
        0.0001, gt=0, description="smoothness: random-walk intensity of the correction's rotation, rad/sqrt(s)"
    )
    accel_sigma_m: float = Field(
        0.0, ge=0,
        description="second-order smoothness: white-noise intensity of the correction's acceleration, m/s^1.5 (0: "
        "off). A constant drift then costs nothing, so where the data are weak (the first and last seconds) the "
        "correction continues the drift of its neighbours instead of stopping (semirigid.accel_terms)",
    )
    accel_sigma_rad: float = Field(0.0, ge=0, description="... of the correction's angular acceleration, rad/s^1.5")
    semi_rigid_d_max_factors: tuple[float, ...] = Field(
        (1.0,),
        description="coarse-to-fine d_max of the semi-rigid iterations: iteration i uses d_max_m times factor i "
        "(the last factor for all later iterations)",
    )
    damping_m: float = Field(
        0.05, ge=0,
        description="Levenberg-Marquardt damping of each semi-rigid step: a profile's displacement is damped as if "
        "it had a prior of this standard deviation, m (0: none; no effect on the converged solution)",
    )
    damping_rad: float = Field(0.01, gt=0, description="... and its rotation, rad")
    estimate_range_bias: bool = Field(
        True,
        description="estimate a constant offset of every measured range (the scanner's systematic error, e.g. "
        "the LMS141's up to +-30 mm) as one more unknown of the semi-rigid system; the corrected cloud has it removed",
    )
    range_bias_prior_m: float = Field(
        0.03, gt=0, description="standard deviation of the prior on the range offset (centred on 0), m"
    )
    anchor_s: float = Field(
        8.0, ge=0,
        description="queries of the first anchor_s seconds also pair with the future (from anchor_s + td on): they "
        "have no past, and without them the map is tied to the first profile, which fixes the frame, only weakly",
    )
    jump_m: float = Field(
        0.005, ge=0,
        description="a link between consecutive profiles whose input translation differs from its neighbours' by more "
        "than this (m) is a jump: the smoothness term does not hold it (0: never)",
    )
    jump_rad: float = Field(0.002, ge=0, description="... or whose rotation differs by more than this, rad")
    min_pairs_per_s: float = Field(
        20.0, ge=0,
        description="a stretch of trajectory with fewer point pairs per second (over td) is reported unconstrained",
    )
    vce: bool = Field(False, description="estimate the pair and prior variances from the solve (slam.ctslam.vce)")
    vce_probes: int = Field(4, ge=1, description="Hutchinson probes of the trace estimates")
    vce_groups: tuple[str, ...] = Field(("pair", "vel_m", "vel_rad", "acc_m", "acc_rad"),
                                        description="the variance groups VCE re-estimates")
    vce_lever_m: float = Field(0.0, ge=0, description="estimate translation and rotation of each prior order as "
                               "one group, sigma_rad = sigma_m / lever (0: apart)")
    vce_tol: float = Field(1e-6, gt=0, description="relative residual of the probe solves")
    vce_from: int = Field(0, ge=0, description="first semi-rigid iteration whose solve re-estimates the variances")
    vce_accel_min_m: float = Field(1e-6, gt=0, description="smallest second-order sigma VCE may choose, m/s^1.5")
    vce_accel_min_rad: float = Field(1e-6, gt=0, description="... rad/s^1.5")
    vce_vel_min_m: float = Field(1e-5, gt=0, description="smallest first-order sigma VCE may choose, m/sqrt(s)")
    vce_vel_min_rad: float = Field(1e-6, gt=0, description="... rad/sqrt(s)")
    knot_s: float = Field(0.0, ge=0, description="semi-rigid unknowns at knots this far apart, the profiles' steps "
                          "interpolated linearly between them (0: every profile), s")
    solver: Literal["cg", "splu"] = Field("cg", description="semi-rigid solver: preconditioned CG or sparse LU")
    cg_tol: float = Field(1e-6, gt=0, description="relative residual of the conjugate-gradient solve")
    cg_maxiter: int = Field(400, ge=1)
    coarse_profiles: int = Field(
        50, ge=0, description="CG preconditioner: a coarse knot every this many profiles (0: banded part only)"
    )
    # --- stopping, execution ------------------------------------------------------------------
    convergence_m: float = Field(1e-3, ge=0, description="stop when the mean position change of an iteration is below this, m")
    convergence_rad: float = Field(1e-4, ge=0, description="... and the mean rotation change below this, rad")
    workers: int = Field(-1, description="kd-tree query threads (-1: all cores)")
    seed: int = Field(0, description="seed of the query subsampling (runs are deterministic)")

    @model_validator(mode="after")
    def _check(self) -> "SlamParams":
        if self.l < self.k:
            raise ValueError(
                f"l={self.l} < k={self.k}: metascans of l profiles every k profiles leave gaps; use l >= k"
            )
        if (self.accel_sigma_m > 0) != (self.accel_sigma_rad > 0):
            raise ValueError("accel_sigma_m and accel_sigma_rad switch the second-order smoothness on together: "
                             "give both > 0 (or both 0: off)")
        for name in ("metascan_d_max_factors", "semi_rigid_d_max_factors"):
            f = getattr(self, name)
            if not f or any(x <= 0 for x in f):
                raise ValueError(f"{name} must be a non-empty list of positive factors")
        return self

    def check_against(self, n_profiles: int) -> None:
        """Raise :class:`SlamError` if the parameters make no sense for a trajectory of
        ``n_profiles`` profiles."""
        if n_profiles < 2:
            raise SlamError(f"the survey has {n_profiles} profile(s); ct-SLAM needs at least 2")
        if self.k > n_profiles:
            raise SlamError(f"k={self.k} is larger than the trajectory ({n_profiles} profiles)")
        if self.l > n_profiles:
            raise SlamError(f"l={self.l} is larger than the trajectory ({n_profiles} profiles)")


@dataclass(frozen=True)
class SlamPreset:
    """A row group of the paper's Table 1: its own values and ours."""

    name: str
    description: str
    paper: SlamParams
    recommended: SlamParams


def _preset(name: str, description: str, paper_k: int, paper_l: int, paper_it: int, **ours) -> SlamPreset:
    paper = SlamParams(k=paper_k, l=paper_l, iterations=paper_it, convergence_m=0.0, convergence_rad=0.0)
    rec = SlamParams(**{"k": paper_k, "l": paper_l, **ours})
    return SlamPreset(name, description, paper, rec)


_SINE = dict(metascan_iterations=0, sequential=False, smooth_sigma_m=0.01, smooth_sigma_rad=0.001,
             semi_rigid_d_max_factors=(2.0, 2.0, 1.5, 1.5, 1.0), iterations=15, td_s=1.0)
"""Our values for sinusoidal distortions: no metascan stage (a metascan of several seconds is not
rigid under a wave of 6-12 s), a softer smoothness term (the wave's velocity of 0.1-0.2 m/s must be
allowed), a coarse-to-fine d_max in the semi-rigid step (the wave moves passes up to twice its
amplitude apart) and td = 1 s (pairs closer in the wave's phase; Multiline sine z wn 20, p95 to the
surface: td 4 s 0.0375 m, 2 s 0.0342, 1 s 0.0324, 0.5 s 0.0380). The LM damping stays: without it
the soft smoothness lets the whole map drift off profile 0. ``multiline-sine40`` (Table 1 "sine 2",
waves of 6 s) builds on them (:data:`_SINE40`)."""

_SINE_ACCEL = dict(_SINE, smooth_sigma_m=0.1, smooth_sigma_rad=0.01, accel_sigma_m=0.003, accel_sigma_rad=0.001)
"""Waves of 12 s and longer (Multiline wn 20: 12 s, Circle wn 12.5: 24 s, at 50 profiles/s): the
second-order smoothness (``accel_sigma_*``) with a weak first-order term. The first-order term holds the correction
constant where the data are weak, which left the map of Multiline sine z wn 20 10-20 mm off
profile 0 (the wave's slope at the start); the second-order one continues the wave's slope there
(surface p95 0.0324 -> 0.0271 m, max position error 0.104 -> 0.048 m). It is too stiff for the
6-s waves of wn 40 (sine x wn 40: p95 0.0273 -> 0.105 m at 0.003 m/s^1.5; z wn 40 0.0529 -> 0.0525 at
0.01), which therefore keep the first-order values of :data:`_SINE`."""

_SINE40 = dict(_SINE, pair_by_orientation=True, tangent_max_angle_deg=10.0, tangent_max_turn_deg_s=4.0,
               tangent_all_targets=True, renormal_iteration=4, renormal_every=4, target_min_turn_deg_s=4.0)
"""Waves of 6 s (Multiline wn 40): :data:`_SINE` with the semi-rigid pairs searched among
horizontal and other surfaces apart, and a pair accepted by the query's scan line (measured within
one profile) where the scanner turns slower than 4 deg/s. Multiline raises the scanner three times
for 4.6 s without roll; there the normals, from a second of profiles that the wave moves four
times faster than the raise, disagree, so the floor pairs were dropped and the raises stayed up to
0.27 m off. The threshold is 4 deg/s, not 2, because a yaw wave of 2 deg at wn 40 turns the input
itself by up to 2.04 deg/s (the lines roll at about 8 deg/s). The normals are estimated again from
the corrected trajectory before iterations 4, 8 and 12. Surface p95 of the bench
rows x / z / yaw, each step on top of the last: session 4 0.0273 / 0.0518 / 0.0347; orientation
search with the scan-line test on horizontal targets < 2 deg/s 0.0287 / 0.0397 / 0.0343; normals
again at 4 0.0272 / 0.0338 / 0.0364; and at 8, 12 0.0272 / 0.0299 / 0.0354; the scan-line test
for walls too, 4 deg/s, angular sigma 0.002 0.0285 / 0.0308 / 0.0281 (the rows then moved by 1-3 mm
with small changes: translation sigma 0.015: z 0.0295, yaw 0.0315). Last, the pair targets only
where the scanner turns faster than 4 deg/s: 0.0262 / 0.0278 / 0.0244, max position error 0.17 /
0.23 / 0.27 -> 0.14 / 0.049 / 0.035 m. In the raises the corrected scanner had been pushed up to
0.18 m sideways, along the scan plane's normal, although the wave (on z) moves it only up and down:
there each profile sees little that fixes it sideways, and the raise's own targets, whose normals
come from the wave-distorted neighbourhoods of the raise, were the ones that pushed. With that the
angular random walk went back to :data:`_SINE`'s 0.001 rad/sqrt(s) (session 6 had doubled it for
the yaw row's raises, which the raise targets had held; 0.0346 -> 0.0282 then): 0.0242 / 0.0256 /
0.0280, and on the datasets of simulation seeds 1 and 2 (``bench_ctslam.py --seed``), where 0.002
gave x 0.0313 and z 0.0334, every wn 40 row <= 0.0283 m (a yaw wave is then corrected less: max
orientation error 1.0 -> 1.5 deg on seed 0)."""

_LINEAR = dict(iterations=30, damping_m=0.0, smooth_sigma_m=0.01, smooth_sigma_rad=0.001,
               accel_sigma_m=2e-5, accel_sigma_rad=2e-5)
"""Our values for linear drifts (and no distortion): the second-order smoothness, stiff, and a weak
first-order term. A drift constant in time costs the second-order term nothing, so the drift of
the weakly observed first and last seconds is continued from their neighbours instead of being
left in (the first-order term alone, 1 mm/sqrt(s): Circle linear x 1 m max position error 16.6 mm,
the map 13 mm off profile 0 and the last 5% another 8 mm off; with it 0.9 mm). Stiff, it also keeps
the pairs' noise out of the trajectory (undistorted Circle 5.2 -> 0.9 mm). The rotation term is
10x softer than stiff (2e-5, not 2e-6 rad/s^1.5): a heading offset about the sensor's own axis
turns with the wrist roll in the world frame (Multiline linear yaw 5 deg: max orientation error
0.366 deg at 2e-6, 0.060 at 2e-5). No LM damping: it resists a motion of the whole map (every
profile pays for it), so a map that the metascan stage left a few mm off the first metascan was
pulled back only a little per iteration (undistorted Circle, first-order term alone: 10.4 -> 5.2 mm)."""

_CIRCLE = dict(_LINEAR, metascan_smooth_sigma_m=0.001, metascan_smooth_sigma_rad=0.0001)
"""Circle: :data:`_LINEAR`, with LUM's own (stiffer) smoothness between metascans: with the weak
first-order term of the semi-rigid step LUM took 84 s on Circle's 152 metascans, with 1 mm/sqrt(s)
47-53 s, the corrected rows the same to 0.1 mm. Not for Multiline (its 31 metascans take 6 s
either way): on the short Multiline with an RSI delay of 100 ms and no sync it made the map worse,
60.0 -> 65.4 mm (60.9 mm before ct-SLAM)."""

_X = dict(_LINEAR, estimate_range_bias=False)
"""X: the scanner does not roll, every surface is seen from nearly one direction, so the range
offset is barely observable and soaks up other errors instead (the X program at a fifth of its
duration, no time sync, RSI delay 24 / 100 ms: offset -56 / +41 mm, map error 12.8 -> 36.7 and
18.5 -> 41.9 mm, with the trajectory itself within 5 / 16 mm); it is not estimated.

``x-a`` (two metascans, the paper's failure) keeps the first-order term and the LM damping: with
the second-order term and no damping the 0.5 m drift came out worse than the input (max 0.52 m,
mean 0.38 m for the input's 0.25 m); with them 0.42 m, "almost no improvement" as in the paper."""

PRESETS: dict[str, SlamPreset] = {
    p.name: p
    for p in (
        _preset("circle", "Circle (15,194 profiles), Table 1: k=100, l=200, 200 iterations", 100, 200, 200,
                **_CIRCLE),
        _preset("circle-sine", "Circle with a sinusoid (Table 1: k=100, l=200, 200 iterations)", 100, 200, 200,
                **_SINE_ACCEL),
        _preset("multiline", "Multiline (12,321 profiles), Table 1: k=400, l=400, 200 iterations", 400, 400, 200,
                **_LINEAR),
        _preset("multiline-sine", "Multiline with a sinusoid of wavenumber about 20 (Table 1 sine 1: k=400, l=400, "
                "200 iterations)", 400, 400, 200, **_SINE_ACCEL),
        _preset("multiline-sine40", "Multiline with a sinusoid of wavenumber about 40 (Table 1 sine 2: k=400, l=400, "
                "200 iterations)", 400, 400, 200, **_SINE40),
        _preset("x-a", "X (8,400 profiles), Table 1 first row: k=4200, l=4200, 50 iterations", 4200, 4200, 50,
                iterations=20),
        _preset("x-b", "X (8,400 profiles), Table 1 second row: k=250, l=500, 100 iterations", 250, 500, 100,
                **_X),
    )
}


PRESET_ORDER = ("circle", "multiline", "multiline-sine", "multiline-sine40", "x-a", "x-b", "circle-sine")
"""The order presets are listed in messages (the Table 1 rows first)."""
assert set(PRESET_ORDER) == set(PRESETS)


def preset_params(name: str) -> SlamParams:
    """Parameters of a preset: ``NAME`` (our recommended values) or ``NAME:paper`` (Table 1)."""
    base, _, variant = name.partition(":")
    if base not in PRESETS:
        raise SlamError(f"unknown preset {name!r}; choose one of {', '.join(PRESET_ORDER)} (optionally NAME:paper)")
    if variant not in ("", "paper", "recommended"):
        raise SlamError(f"preset {name!r}: the variant after ':' must be 'paper' or 'recommended'")
    p = PRESETS[base]
    return p.paper if variant == "paper" else p.recommended
