"""The configuration of a simulated recording from command-line style options (``ctbench simulate``)."""

from __future__ import annotations

from pydantic import ValidationError

from eval.stages.options import parse_floats, parse_key_values
from slam.errors import InputError, validation_message


def build_sim_config(
    program: str,
    seed: int = 0,
    time_scale: float = 1.0,
    scene: str = "lab",
    robot: str = "kr16",
    rsi_delay_ms: float = 0.0,
    laser_offset_ms: float = 0.0,
    rsi_jitter_ms: float = 0.0,
    rsi_quantum_deg: float = 0.0,
    calib_error: str | tuple = "0,0,0,0,0,0",
    noise: str = "default",
    params: list[str] | dict | None = None,
):
    """Resolve CLI-style options into a :class:`sim.simulate.SimConfig` (errors name the option)."""
    from sim import lms141
    from sim.clocks import ClockConfig
    from sim.programs import program_from_name
    from sim.simulate import SimConfig

    if noise not in ("default", "none"):
        raise InputError(f"--noise {noise!r}: choose 'default' or 'none'")
    if not time_scale > 0:
        raise InputError(f"--time-scale must be positive, got {time_scale}")
    overrides = params if isinstance(params, dict) else parse_key_values(params or [], "--param")
    ce = calib_error if isinstance(calib_error, tuple) else parse_floats(calib_error, 6, "--calib-error")
    try:
        prog = program_from_name(program, overrides)
        clocks = ClockConfig(
            rsi_delay_s=rsi_delay_ms / 1000.0,
            laser_clock_offset_s=laser_offset_ms / 1000.0,
            rsi_jitter_s=rsi_jitter_ms / 1000.0,
            rsi_quantum_deg=rsi_quantum_deg,
        )
        return SimConfig(
            program=prog,
            seed=seed,
            time_scale=time_scale,
            scene=scene,
            robot=robot,
            noise=lms141.NoiseConfig.none() if noise == "none" else lms141.NoiseConfig(),
            clocks=clocks,
            calib_error=ce,
        )
    except ValidationError as e:
        raise InputError(f"invalid simulation option {validation_message(e)}") from None
