"""The configuration of one benchmark run: one flat, sweepable model.

``ctbench run`` options, sweep cells and Table 1 rows are all :class:`RunSpec`. Each stage's part
of it resolves into that stage's own typed configuration; the stage is skipped when its output
folder already holds the same resolved configuration.
"""

from __future__ import annotations

import hashlib
import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer, model_validator

from slam.errors import InputError, validation_message

CALIB_KEYS = ("calib_dx_m", "calib_dy_m", "calib_dz_m", "calib_droll_deg", "calib_dpitch_deg", "calib_dyaw_deg")


DISTORTION_FORMS = "linear:AXIS:AMP, sine:AXIS:AMP:WAVENUMBER or random-walk:AXIS:AMP[:SEED]"


class RunSpec(BaseModel):
    """One run: simulate -> cloud -> distort -> correct -> evaluate.

    Units are in the names; angles in degrees and times in milliseconds because this is the
    user-facing edge (CLI, sweep files).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    program: Literal["circle", "multiline", "x"] = "multiline"
    params: dict[str, float] = Field(default_factory=dict, description="program parameter overrides")
    seed: int = Field(0, ge=0)
    time_scale: float = Field(1.0, gt=0)
    scene: str = "lab"
    robot: str = "kr16"
    noise: Literal["default", "none"] = "default"
    rsi_delay_ms: float = Field(0.0, ge=0, le=2000)
    laser_offset_ms: float = Field(0.0, ge=-2000, le=2000)
    calib_dx_m: float = 0.0
    calib_dy_m: float = 0.0
    calib_dz_m: float = 0.0
    calib_droll_deg: float = 0.0
    calib_dpitch_deg: float = 0.0
    calib_dyaw_deg: float = 0.0
    sync: Literal["standstill", "none", "truth"] = Field(
        "standstill",
        description="standstill: estimate the offset; none: stamps as recorded; truth: the injected offset",
    )
    per_beam_poses: bool = True
    calibrate: bool = Field(
        False,
        description="self-calibration (ctbench calibrate) after the cloud, the cloud "
        "built again with its result before distort / correct",
    )
    calibrate_estimate: str = Field("mount,time,range", description="what the calibration estimates (--estimate)")
    distortions: tuple[str, ...] = Field((), description="e.g. linear:x:1.0, sine:x:0.2:20, random-walk:yaw:2:1")
    preset: str | None = None
    slam: dict[str, float | int | bool] = Field(default_factory=dict, description="SLAM parameter overrides")
    correct: bool = True
    rrd: bool = True
    evaluation: Literal["full", "metrics"] = Field(
        "full", description="full: figures, map quality, every metric; metrics: numbers only (for sweep cells)"
    )

    @field_validator("calibrate_estimate")
    @classmethod
    def _estimate(cls, v):
        from slam.calibrate import parse_estimate

        parse_estimate(v)
        return v

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # a run without the calibration dumps (and hashes: stage markers, sweep cell folders) as it
        # did before the calibration keys existed, so that finished stages and cells stay valid
        d = handler(self)
        if not self.calibrate and self.calibrate_estimate == "mount,time,range":
            d.pop("calibrate", None)
            d.pop("calibrate_estimate", None)
        return d

    @field_validator("distortions", mode="before")
    @classmethod
    def _split(cls, v):
        if isinstance(v, str):
            return tuple(x for x in v.replace(";", ",").split(",") if x) if "," in v or ";" in v else (v,) if v else ()
        return tuple(v) if isinstance(v, (list, tuple)) else v  # anything else: pydantic's own type error

    @model_validator(mode="after")
    def _check(self):
        # the form only (kind and number of fields); the values are checked where the run parses them
        parts_of = {"linear": (3,), "sine": (4,), "random-walk": (3, 4)}
        for d in self.distortions:
            parts = d.split(":")
            if len(parts) not in parts_of.get(parts[0], ()):
                raise ValueError(f"distortion {d!r}: use {DISTORTION_FORMS}")
        return self

    @property
    def calib_error(self) -> tuple[float, float, float, float, float, float]:
        return tuple(float(getattr(self, k)) for k in CALIB_KEYS)  # type: ignore[return-value]

    def section(self, stage: str) -> dict:
        """The part of the spec a stage depends on (with everything upstream of it)."""
        sim_keys = [
            "program",
            "params",
            "seed",
            "time_scale",
            "scene",
            "robot",
            "noise",
            "rsi_delay_ms",
            "laser_offset_ms",
            *CALIB_KEYS,
        ]
        cal = ["calibrate", "calibrate_estimate"] if self.calibrate else []
        keys = {
            "dataset": sim_keys,
            "cloud": sim_keys + ["sync", "per_beam_poses"],
            "calibration": sim_keys + ["sync", "per_beam_poses"] + cal,
            "calibrated": sim_keys + ["sync", "per_beam_poses"] + cal,
            "distorted": sim_keys + ["sync", "per_beam_poses"] + cal + ["distortions"],
            "corrected": sim_keys + ["sync", "per_beam_poses"] + cal + ["distortions", "preset", "slam"],
        }[stage]
        d = self.model_dump(mode="json")
        return {k: d[k] for k in keys}


def spec_hash(section: dict) -> str:
    """A stable hash of a stage's configuration (sorted JSON)."""
    return hashlib.sha256(json.dumps(section, sort_keys=True).encode()).hexdigest()[:16]


def valid_keys() -> list[str]:
    return sorted(RunSpec.model_fields)


def parse_spec(data: dict, where: str) -> RunSpec:
    """Build a RunSpec from a dict; errors name ``where`` and list the valid keys for unknown ones."""
    unknown = sorted(set(data) - set(RunSpec.model_fields))
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(valid_keys())}")
    try:
        return RunSpec(**data)
    except ValidationError as e:
        raise InputError(f"{where}: {validation_message(e)}") from None
