"""Options of the self-calibration (one pydantic model; seconds, metres, degrees only where named)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

#: the eight components, in the order of the parameter vector: the mount error in the sensor frame
#: (as ``ctbench simulate --calib-error``: T_flange_sensor = T_initial @ make_T(Rx Ry Rz, (x, y, z))),
#: the time offset (arm stamp minus laser stamp) and the range offset (measured minus true range)
COMPONENTS = ("x", "y", "z", "roll", "pitch", "yaw", "time", "range")
#: which components each ``--estimate`` word switches on
GROUPS = {"mount": COMPONENTS[:6], "time": ("time",), "range": ("range",)}
#: units of the components as files and reports show them (inside: m, rad, s, m)
UNITS = {"x": "m", "y": "m", "z": "m", "roll": "deg", "pitch": "deg", "yaw": "deg", "time": "s", "range": "m"}


def parse_estimate(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``"mount,time,range"`` (any subset, in any order; single components such as ``yaw`` too)
    into the estimated components in :data:`COMPONENTS` order. Raises ValueError naming the word."""
    words = [w.strip().lower() for w in (text.split(",") if isinstance(text, str) else text)]
    words = [w for w in words if w]
    if not words:
        raise ValueError("estimate: name at least one of mount, time, range")
    chosen: set[str] = set()
    for w in words:
        if w in GROUPS:
            chosen.update(GROUPS[w])
        elif w in COMPONENTS:
            chosen.add(w)
        else:
            raise ValueError(
                f"estimate: unknown word {w!r}; use mount, time, range or a component ({', '.join(COMPONENTS)})"
            )
    return tuple(c for c in COMPONENTS if c in chosen)


class CalibrateOptions(BaseModel):
    """How the mount, the time offset and the range offset are estimated from a recording.

    The estimate minimises robust point-to-plane distances between the points of the recording
    measured at different times (see :mod:`slam.calibrate`). The defaults are the recommended
    configuration for any recording; the sample sizes bound the cost on a full program
    (benchmarks/bench_calibrate.py).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    estimate: tuple[str, ...] = Field(COMPONENTS, description="components to estimate (see parse_estimate)")
    # --- the prior: how far the initial guess may be off (1 sigma); it regularises the first
    # iterations and decides which components the motion determines, and is left out of the
    # final solve of the determined ones
    prior_translation_m: float = Field(0.05, gt=0, description="initial-guess uncertainty of x, y, z, m")
    prior_rotation_deg: float = Field(5.0, gt=0, description="initial-guess uncertainty of roll, pitch, yaw, deg")
    prior_time_s: float = Field(0.05, gt=0, description="initial-guess uncertainty of the time offset, s")
    prior_range_m: float = Field(0.03, gt=0, description="initial-guess uncertainty of the range offset, m")
    determined_ratio: float = Field(
        0.05,
        gt=0,
        lt=1,
        description="a component is determined when the data alone give it a standard deviation "
        "below this fraction of its prior one",
    )
    # --- the samples
    group_beams: int = Field(
        4,
        ge=1,
        le=16,
        description="consecutive beams averaged into one sample (their mean has half the range noise of one beam at 4)",
    )
    group_max_extent_m: float = Field(0.2, gt=0, description="a sample spans at most this much of its scan line, m")
    group_max_line_rms_m: float = Field(
        0.025, gt=0, description="a sample's beams lie on a line to this RMS, m (else it straddles a corner)"
    )
    edge_filter_m: float = Field(
        0.05,
        ge=0,
        description="leave out mixed pixels at depth edges (see slam.ctslam.pairs.depth_edges), m; 0 keeps every beam",
    )
    edge_guard: bool = Field(
        True,
        description="also drop a sample with a range step above edge_filter_m from the "
        "beam before it to the beam after it (mixed pixels that moved less "
        "than edge_filter_m)",
    )
    min_range_m: float = Field(0.3, ge=0, description="leave out ranges below this (the arm itself), m")
    max_samples: int = Field(600_000, ge=1000, description="samples of the fine stage (every n-th moving profile)")
    coarse_samples: int = Field(150_000, ge=1000, description="samples of the coarse stage")
    query_fraction: float = Field(0.5, gt=0, le=1, description="fraction of the samples used as queries")
    min_motion_deg_s: float = Field(
        0.5,
        gt=0,
        description="a profile counts as moving above this turn rate (or the equivalent translation at 2 m), deg/s",
    )
    min_moving_s: float = Field(3.0, gt=0, description="the recording must move at least this long, s")
    # --- the pairs
    n_blocks: int = Field(
        100,
        ge=8,
        description="time blocks of the motion (queries pair with blocks at least one block away; jackknife unit)",
    )
    min_block_s: float = Field(0.5, gt=0, description="shortest time block, s")
    max_block_s: float = Field(4.0, gt=0, description="longest time block, s")
    plane_neighbours: int = Field(
        40, ge=6, description="samples of a local plane (20 gave errors about 1.3 times larger on full programs)"
    )
    plane_radius_m: float = Field(0.12, gt=0, description="largest radius of a local plane (fine stage), m")
    coarse_radius_m: float = Field(
        0.3, gt=0, description="largest radius of a local plane and pair distance of the coarse stage, m"
    )
    plane_ratio: float = Field(
        0.1, gt=0, lt=1, description="a plane: smallest / middle eigenvalue of its neighbourhood below this"
    )
    normal_max_angle_deg: float = Field(
        30.0,
        gt=0,
        le=90,
        description="a query's own surface and its reference plane agree in orientation within this, deg",
    )
    cauchy_c: float = Field(3.0, gt=0, description="Cauchy weight scale in robust standard deviations")
    min_scale_m: float = Field(
        1e-5, gt=0, description="the robust scale is at least this, m (noise-free ranges have micrometre residuals)"
    )
    # --- the iterations
    coarse_iterations: int = Field(8, ge=0, description="most iterations of the coarse stage")
    max_iterations: int = Field(12, ge=1, description="most iterations of the fine stage")
    tol_translation_m: float = Field(2e-5, gt=0, description="converged: every step below these")
    tol_rotation_deg: float = Field(5e-4, gt=0)
    tol_time_s: float = Field(1e-5, gt=0)
    tol_range_m: float = Field(2e-5, gt=0)

    @field_validator("estimate", mode="before")
    @classmethod
    def _estimate(cls, v):
        return parse_estimate(v)

    def prior_sigmas(self) -> tuple[float, ...]:
        """(8,) prior standard deviations in internal units (m, rad, s, m)."""
        import math

        r = math.radians(self.prior_rotation_deg)
        t = self.prior_translation_m
        return (t, t, t, r, r, r, self.prior_time_s, self.prior_range_m)

    def tolerances(self) -> tuple[float, ...]:
        """(8,) convergence tolerances of the steps in internal units."""
        import math

        r = math.radians(self.tol_rotation_deg)
        t = self.tol_translation_m
        return (t, t, t, r, r, r, self.tol_time_s, self.tol_range_m)
