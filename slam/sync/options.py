"""Options of the time synchronisation: one model per stage, nested in :class:`SyncOptions`.

Every field is used under its own name by the stage that reads it (seconds, metres, radians).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

_STRICT = ConfigDict(extra="forbid", frozen=True)


class StandstillOptions(BaseModel):
    """Stage 1: the start and end standstills of both streams and the coarse offset between them."""

    model_config = _STRICT

    min_standstill_s: float = Field(0.2, gt=0, description="shortest quiet run that counts as a standstill")
    noise_sigmas: float = Field(6.0, gt=0, description="motion threshold in multiples of the quiet RMS change")
    min_motion_s: float = Field(0.04, ge=0, description="motion shorter than this inside a standstill is a blip")
    max_drift_rad_s: float = Field(2e-3, gt=0, description="a standstill's joints may drift at most this fast")
    max_drift_m_s: float = Field(2e-3, gt=0, description="a standstill's pose may drift at most this fast")
    arm_floor: float = Field(1e-6, gt=0, description="smallest arm change per sample that is motion (rad or m)")
    arm_floor_rel: float = Field(1e-3, ge=0, description="... and as a fraction of the 99th percentile change")
    laser_cap_m: float = Field(0.05, gt=0, description="per-beam range change cap of the laser change signal")
    max_offset_s: float = Field(2.0, gt=0, description="largest |offset| between the streams' standstills")
    laser_lag_max: int = Field(25, ge=1, description="largest profile lag of the laser change signal")
    max_disagreement_s: float = Field(
        2.5, gt=0, description="largest start/end disagreement of the coarse offsets before giving up"
    )


class EndFitOptions(BaseModel):
    """Stage 2 (and the per-beam model of stage 3): the fit of the range changes to the motion."""

    model_config = _STRICT

    displacement_m: float | None = Field(
        None,
        gt=0,
        description="fit window: until the sensor moved this far (rotation times the median range); "
        "default: 3 cm for noise-free ranges, growing with the range noise to 10 cm",
    )
    degree: int | None = Field(
        None,
        ge=1,
        le=3,
        description="polynomial degree of a beam's response to the motion; default 1 with "
        "range noise, 2 for noise-free ranges when the window has enough motion",
    )
    degree2_profiles: int = Field(
        10, ge=3, description="noise-free: a second-order fit needs this many profiles of motion in the window"
    )
    pre_s: float = Field(0.3, gt=0, description="standstill time included before the motion in the fit")
    max_window_s: float = Field(2.0, gt=0, description="longest motion part used by the fit at each end")
    refine_s: float = Field(0.01, gt=0, description="offset bracket of the second, tight-window fit")
    rank_tol: float = Field(
        0.02, gt=0, lt=1, description="motion components below this fraction of the main one are left out of the fit"
    )
    min_profiles: int = Field(3, ge=1, description="the fit window covers at least this many profiles of motion")
    step_s: float = Field(0.002, gt=0, description="grid step of the offset search")


class EventOptions(BaseModel):
    """Stage 3: the fits at the instants inside the motion where the sensor (nearly) stops."""

    model_config = _STRICT

    enabled: bool | None = Field(
        None,
        description="fit at every stop inside the motion; default: with range noise (noise-free, the "
        "two ends alone are more accurate)",
    )
    speed_frac: float = Field(0.2, gt=0, lt=1, description="a stop: spot speed below this fraction of its median")
    lever_m: float = Field(2.0, gt=0, description="spot speed = translation speed + this times the angular speed")
    margin_s: float = Field(0.3, ge=0, description="no stop this close to the start or end of the motion")
    min_gap_s: float = Field(0.6, gt=0, description="stops at least this far apart")
    max_events: int = Field(12, ge=1, description="at most this many stops, evenly spread")


class WholeMotionOptions(BaseModel):
    """Stage 4: the refinement of the offset over the whole motion (point-to-plane consistency)."""

    model_config = _STRICT

    enabled: bool = Field(
        True,
        description="refine the offset over the whole motion: the consistency (point-to-plane) of the "
        "points measured at different times, built with the trial offset",
    )
    max_shift_s: float = Field(
        0.03,
        gt=0,
        description="the refinement may move the estimate this far; farther "
        "only if the point-to-plane scale fell by 10 % (else it is "
        "discarded)",
    )
    ref_profiles: int = Field(2500, ge=50, description="profiles in the reference clouds")
    query_profiles: int = Field(1500, ge=20, description="query profiles (chosen where the sensor moves fastest)")
    query_beam_stride: int = Field(4, ge=1, description="every n-th beam of a query profile")
    voxel_m: float = Field(0.02, gt=0, description="voxel of the reference clouds")
    radius_m: float = Field(0.06, gt=0, description="neighbourhood radius of the local planes")
    floor_s: float = Field(
        2e-4, ge=0, description="systematic floor added to the uncertainty with range noise (a tenth of it without)"
    )
    max_iterations: int = Field(8, ge=1, description="Gauss-Newton steps (each re-matches the points)")


class CombineOptions(BaseModel):
    """Combination of the end and stop estimates into one offset."""

    model_config = _STRICT

    outlier_mads: float = Field(
        4.0,
        gt=0,
        description="with three estimates or more, drop those farther from the median than this many robust sigmas ...",
    )
    outlier_sigmas: float = Field(3.0, gt=0, description="... and than this many of their own sigmas")


class SyncOptions(BaseModel):
    """Parameters of the time synchronisation, one sub-model per stage."""

    model_config = _STRICT

    method: Literal["fit", "onset"] = Field(
        "fit",
        description="'fit': align the laser range changes with the arm motion (sub-sample); "
        "'onset': interpolated motion start/end crossings only",
    )
    standstills: StandstillOptions = Field(default_factory=StandstillOptions)
    ends: EndFitOptions = Field(default_factory=EndFitOptions)
    events: EventOptions = Field(default_factory=EventOptions)
    whole: WholeMotionOptions = Field(default_factory=WholeMotionOptions)
    combine: CombineOptions = Field(default_factory=CombineOptions)
