"""Configuration of the continuous-time SLAM: small nested models, one per concern.

The paper's parameters (Koch et al. 2017, section 3) keep their names inside their concern:
``metascans.k`` (a metascan representative every k profiles), ``metascans.l`` (each metascan
fuses the l profiles around its representative), ``pairs.td_s`` (point pairs only between points
at least td seconds apart; paper: 4 s), ``pairs.d_max_m`` (largest point-pair distance; paper:
25 cm) and ``solver.iterations``. The rest are the choices a reimplementation must make and the
paper leaves open; each field says what it does and in which unit. Lengths in metres, times in
seconds, angles in radians unless the name says degrees.

Presets are data files (``presets/*.toml``, :mod:`slam.ctslam.presets`), each a set of
overrides of these defaults; ``SlamParams()`` itself is the configuration for any survey.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam.errors import SlamError


class _Options(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MetascanOptions(_Options):
    """The metascan stage: rigid blocks of profiles registered with a sequential pass and LUM."""

    k: int = Field(400, ge=1, description="a metascan representative every k profiles")
    l: int = Field(400, ge=1, description="profiles fused into each metascan (centred on its representative)")
    iterations: int = Field(15, ge=0, description="LUM iterations at most per d_max stage (0: no metascan stage)")
    d_max_factors: tuple[float, ...] = Field(
        (2.0, 1.0),
        description="coarse-to-fine schedule of LUM: pairs.d_max_m times each factor in turn (the sequential "
        "pass before it absorbs large drifts at d_max)",
    )
    sequential: bool = Field(
        True,
        description="before LUM, register each metascan against the earlier ones in time order, carrying the "
        "correction forward (absorbs drifts far larger than d_max)",
    )
    sequential_window_s: float = Field(60.0, gt=0, description="earlier metascans used by the sequential pass, s")
    skip_share: float = Field(
        0.1,
        ge=0,
        description="after the sequential pass: if it registered most metascans and moved no point by this "
        "share of pairs.d_max_m, the trajectory is already well inside the semi-rigid stage's reach (moves of "
        "that size are the metascan registration's own noise, docs/ctslam-tuning.md); LUM and the check are "
        "skipped, the stage leaves the trajectory as it was, and the semi-rigid iterations start at the fine "
        "d_max (the last of pairs.d_max_factors: the coarse ones widen the reach for errors the metascans "
        "would have removed); 0: never skip",
    )
    convergence_m: float = Field(
        1e-4, ge=0, description="a LUM stage stops when the mean metascan motion is below this, m"
    )
    convergence_rad: float = Field(1e-5, ge=0, description="... and the mean rotation below this, rad")
    smooth_sigma_m: float | None = Field(
        0.001,
        gt=0,
        description="smoothness between consecutive metascans in LUM, m/sqrt(s) (None: prior.vel_sigma_m); LUM "
        "has only this term to tie metascans with little overlap, and no estimate of it: metascans that meet "
        "at a small overlap slide along the motion where it is looser (the undistorted X: 0.89 m at 0.01, "
        "74 mm at 0.001 m/sqrt(s) after the stage, docs/ctslam-tuning.md)",
    )
    smooth_sigma_rad: float | None = Field(1e-4, gt=0, description="... of their rotation, rad/sqrt(s)")
    check: bool = Field(
        True,
        description="keep the stage's correction only if the surfaces agree better after it at the fine d_max: "
        "a metascan of several seconds is rigid only if the trajectory error changes slowly over it",
    )
    min_pairs: int = Field(30, ge=3, description="closest-point pairs an edge of the metascan graph needs")
    min_overlap: float = Field(
        0.3, ge=0, le=1, description="an edge also needs this fraction of its query points to have a pair"
    )
    queries: int = Field(1000, ge=10, description="query points per metascan and edge (subsample of the metascan)")


class PointOptions(_Options):
    """Which points take part: reduction, pair targets, queries."""

    voxel_m: float = Field(0.05, gt=0, description="one point per voxel per profile and per metascan, m")
    edge_filter_m: float = Field(
        0.05,
        ge=0,
        description="leave out beams floating between two surfaces at a depth edge of their profile (mixed pixels: "
        "farther than this from both neighbours, m; pairs.depth_edges; 0: keep every beam)",
    )
    target_voxel_m: float = Field(0.05, gt=0, description="pair targets: one point per voxel of this size ...")
    target_block_s: float = Field(0.2, gt=0, description="... per time block of this length, s")
    queries_per_profile: int = Field(32, ge=1, description="semi-rigid query points per profile (evenly spread)")


class NormalOptions(_Options):
    """Surface normals of the point-to-plane metric."""

    radius_m: float = Field(0.2, gt=0, description="neighbourhood radius, m")
    neighbours: int = Field(24, ge=5, description="neighbours at most")
    max_angle_deg: float = Field(
        30.0, gt=0, le=90, description="point-to-plane pairs only where the two normals differ by less than this, deg"
    )
    window_s: float = Field(1.0, gt=0, description="neighbours only among points measured within about this time, s")
    renew_iteration: int = Field(
        4,
        ge=0,
        description="estimate the normals (and neighbourhood means) again from the corrected trajectory before this "
        "semi-rigid iteration (0: never): the first estimate comes from the input, whose errors tilt them",
    )
    renew_every: int = Field(4, ge=0, description="... and again every this many iterations after it (0: only once)")
    renew_residual_share: float = Field(
        0.1,
        ge=0,
        description="renew at those iterations only if the trajectory's change since the normals were estimated "
        "could tilt them enough to move a pair's point-to-plane residual at d_max by more than this share of the "
        "pair sigma (the tilt: 99th percentile over the profiles of the change of the relative motion within "
        "window_s, rotation plus translation over radius_m); 0: renew at every scheduled iteration",
    )


class PairOptions(_Options):
    """Point pairs of the semi-rigid step (``pairs.trim`` also trims the metascan edges)."""

    td_s: float = Field(1.0, gt=0, description="point pairs only between points at least td seconds apart")
    d_max_m: float = Field(0.25, gt=0, description="largest point-pair distance of the fine stages, m")
    d_max_factors: tuple[float, ...] = Field(
        (2.0, 2.0, 1.5, 1.5, 1.0),
        description="coarse-to-fine d_max of the semi-rigid iterations: iteration i uses d_max_m times factor i "
        "(the last factor for all later iterations)",
    )
    metric: Literal["plane", "point"] = Field(
        "plane",
        description="'point': point-to-point (the paper's Eq. 2, LUM as published); 'plane': point-to-plane along "
        "the target's normal (no sliding bias along surfaces)",
    )
    means: bool = Field(
        True,
        description="point-to-plane pairs between the means of the two points' neighbourhoods (fixed in each point's "
        "sensor frame) instead of the noisy points themselves",
    )
    sigma_m: float = Field(0.01, gt=0, description="standard deviation of a pair's residual, m (its weight)")
    trim: float = Field(
        3.0,
        ge=0,
        description="drop pairs farther apart than trim x the median pair distance (of the metascan edge, or of the "
        "semi-rigid iteration); 0 keeps all pairs within d_max",
    )
    anchor_s: float = Field(
        8.0,
        ge=0,
        description="queries of the first anchor_s seconds also pair with the future (from anchor_s + td on): they "
        "have no past, and without them the map is tied only weakly to the first profile, which fixes the frame",
    )
    anchor_end: bool = Field(
        True,
        description="... and queries of the last anchor_s seconds also pair with the past before them (from "
        "anchor_s + td back): no later queries take their points as targets, which leaves the last profiles "
        "held by half the pairs of the middle",
    )
    by_orientation: bool = Field(
        True,
        description="search the nearest target among horizontal surfaces (normal within 45 deg of z) and among the "
        "others apart and keep the nearer one whose normal agrees (point-to-plane only)",
    )
    tangent_max_angle_deg: float = Field(
        10.0,
        ge=0,
        le=90,
        description="with by_orientation: also accept a pair whose normals disagree if the query's scan line lies "
        "within this angle of the target's plane (0: off; pairs.query_past_by_orientation), deg",
    )
    tangent_max_turn_deg_s: float = Field(
        0.0, ge=0, description="... only where the input trajectory turns slower than this, deg/s (0: everywhere)"
    )
    tangent_max_turn_rel: float = Field(
        0.5,
        ge=0,
        description="... or slower than this fraction of the survey's median turn rate (0: off; off too if the "
        "survey hardly turns, correct.MIN_TURNING_DEG_S)",
    )
    tangent_all_targets: bool = Field(True, description="the scan-line test for every target, not only horizontal ones")
    target_min_turn_deg_s: float = Field(
        0.0,
        ge=0,
        description="pair targets only among the points of profiles where the input trajectory turns faster than "
        "this, deg/s (0: all): where the scanner hardly turns, a target's neighbourhood is spread by the "
        "translation alone and its normal carries the trajectory's errors; the points there still pair as queries",
    )
    target_min_turn_rel: float = Field(
        0.5,
        ge=0,
        description="... or faster than this fraction of the survey's median turn rate (0: off; off too if the "
        "survey hardly turns, correct.MIN_TURNING_DEG_S)",
    )


class PriorOptions(_Options):
    """The motion prior of the semi-rigid step: how the correction may change along the trajectory.

    First order: a random walk of the correction (white noise on its velocity), vel_sigma per
    sqrt(s). Second order: white noise on its acceleration, acc_sigma per s^1.5 (a constant drift
    costs it nothing). With ``estimate`` the sigmas (and the pairs' sigma) are variance components
    re-estimated from every solve (:mod:`slam.ctslam.vce`); the values here are the start.
    """

    vel_sigma_m: float = Field(0.01, gt=0, description="first order, translation, m/sqrt(s)")
    vel_sigma_rad: float = Field(0.001, gt=0, description="first order, rotation, rad/sqrt(s)")
    acc_sigma_m: float = Field(0.003, ge=0, description="second order, translation, m/s^1.5 (0: off)")
    acc_sigma_rad: float = Field(0.001, ge=0, description="second order, rotation, rad/s^1.5 (0: off)")
    jump_m: float = Field(
        0.005,
        ge=0,
        description="a link between consecutive profiles whose input translation differs from its neighbours' by "
        "more than this (m) is a jump: the prior does not hold it (0: never)",
    )
    jump_rad: float = Field(0.002, ge=0, description="... or whose rotation differs by more than this, rad")
    estimate: bool = Field(True, description="re-estimate the sigmas from every solve (variance components)")
    groups: tuple[Literal["pair", "vel_m", "vel_rad", "acc_m", "acc_rad"], ...] = Field(
        ("pair", "vel_m", "vel_rad", "acc_m", "acc_rad"), description="the sigmas the estimation may change"
    )
    estimate_from: int = Field(0, ge=0, description="first semi-rigid iteration whose solve re-estimates them")
    probes: int = Field(4, ge=1, description="random probe vectors of the trace estimates")
    probe_tol: float = Field(1e-6, gt=0, description="relative residual of the probes' solves")
    vel_min_m: float = Field(1e-4, gt=0, description="smallest first-order sigma the estimation may choose, m/sqrt(s)")
    vel_min_rad: float = Field(1e-5, gt=0, description="... rad/sqrt(s)")
    acc_min_m: float = Field(1e-5, gt=0, description="smallest second-order sigma, m/s^1.5")
    acc_min_rad: float = Field(1e-5, gt=0, description="... rad/s^1.5")

    @model_validator(mode="after")
    def _check(self) -> PriorOptions:
        if (self.acc_sigma_m > 0) != (self.acc_sigma_rad > 0):
            raise ValueError(
                "acc_sigma_m and acc_sigma_rad switch the second-order prior on together: give both > 0 "
                "(or both 0: off)"
            )
        return self


class SolverOptions(_Options):
    """The semi-rigid iterations and their linear solves."""

    iterations: int = Field(15, ge=0, description="semi-rigid iterations at most")
    convergence_m: float = Field(
        1e-3, ge=0, description="stop when the mean position change of an iteration is below this, m"
    )
    convergence_rad: float = Field(1e-4, ge=0, description="... and the mean rotation change below this, rad")
    damping_m: float = Field(
        0.0,
        ge=0,
        description="Levenberg-Marquardt damping: a profile's step is damped as if it had a prior of this standard "
        "deviation, m (0: none; no effect on the converged solution)",
    )
    damping_rad: float = Field(0.01, gt=0, description="... and its rotation, rad")
    method: Literal["cg", "splu"] = Field("cg", description="preconditioned conjugate gradients or sparse LU")
    cg_tol: float = Field(1e-6, gt=0, description="relative residual of the conjugate-gradient solve")
    cg_maxiter: int = Field(400, ge=1, description="conjugate-gradient iterations at most")
    coarse_profiles: int = Field(
        50, ge=0, description="CG preconditioner: a coarse knot every this many profiles (0: banded part only)"
    )
    knot_s: float = Field(
        0.1,
        ge=0,
        description="the unknowns are the steps of knots this far apart, every profile's step interpolated linearly "
        "in time between them (0: one unknown pose per profile), s",
    )


class RangeOffsetOptions(_Options):
    """A constant offset of every measured range (the scanner's systematic error) as one more unknown."""

    estimate: bool = Field(
        True,
        description="estimate it in the semi-rigid system (the LMS141's is up to +-30 mm); the corrected cloud has "
        "it removed",
    )
    prior_m: float = Field(0.03, gt=0, description="standard deviation of its prior (centred on 0), m")
    min_lever: float = Field(
        0.05,
        ge=0,
        description="estimate it only if the first semi-rigid iteration's pairs see it with at least this lever: the "
        "RMS over the pairs of how far one metre of offset moves a pair's residual (m/m; 0: always). A systematic "
        "residual of e moves the estimate by about e / lever; surveys that view each surface from nearly one "
        "direction (a scanner that does not roll) have a small lever (X 0.02-0.03, Multiline and Circle 0.08-0.09: "
        "docs/ctslam-tuning.md, the offset's lever)",
    )


class SlamParams(_Options):
    """Everything the correction needs besides the data."""

    metascans: MetascanOptions = Field(default_factory=MetascanOptions)
    points: PointOptions = Field(default_factory=PointOptions)
    normals: NormalOptions = Field(default_factory=NormalOptions)
    pairs: PairOptions = Field(default_factory=PairOptions)
    prior: PriorOptions = Field(default_factory=PriorOptions)
    solver: SolverOptions = Field(default_factory=SolverOptions)
    range_offset: RangeOffsetOptions = Field(default_factory=RangeOffsetOptions)
    min_pairs_per_s: float = Field(
        20.0, ge=0, description="a stretch with fewer point pairs per second (over td) is reported unconstrained"
    )
    workers: int = Field(-1, description="kd-tree query threads (-1: all cores)")
    seed: int = Field(0, description="seed of the random choices (trace probes); runs are deterministic")

    @model_validator(mode="after")
    def _check(self) -> SlamParams:
        m = self.metascans
        if m.l < m.k:
            raise ValueError(
                f"metascans.l={m.l} < metascans.k={m.k}: metascans of l profiles every k profiles leave "
                f"gaps; use l >= k"
            )
        for name, f in (
            ("metascans.d_max_factors", m.d_max_factors),
            ("pairs.d_max_factors", self.pairs.d_max_factors),
        ):
            if not f or any(x <= 0 for x in f):
                raise ValueError(f"{name} must be a non-empty list of positive factors")
        return self

    def check_against(self, n_profiles: int) -> None:
        """Raise :class:`SlamError` if the parameters make no sense for ``n_profiles`` profiles."""
        if n_profiles < 2:
            raise SlamError(f"the survey has {n_profiles} profile(s); ct-SLAM needs at least 2")
        if self.metascans.k > n_profiles:
            raise SlamError(f"metascans.k={self.metascans.k} is larger than the trajectory ({n_profiles} profiles)")
        if self.metascans.l > n_profiles:
            raise SlamError(f"metascans.l={self.metascans.l} is larger than the trajectory ({n_profiles} profiles)")

    def with_overrides(self, overrides: dict) -> SlamParams:
        """A copy with dotted-key overrides ``{"pairs.td_s": 1.0, "metascans.k": 100}`` (or nested
        dicts); raises ``pydantic.ValidationError`` naming the key."""
        data = self.model_dump()
        for key, value in _flatten(overrides).items():
            *path, leaf = key.split(".")
            node = data
            for p in path:
                if not isinstance(node.get(p), dict):
                    node[p] = {}  # not a section: validation names the key
                node = node[p]
            node[leaf] = value
        return SlamParams.model_validate(data)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, f"{key}."))
        else:
            out[key] = v
    return out
