"""``ctbench simulate``: one simulated recording of the paper's rig."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError

from eval.commands._common import echo, parse_floats, parse_key_values, stage_progress
from slam.errors import InputError


def build_sim_config(program: str, seed: int = 0, time_scale: float = 1.0, scene: str = "lab",
                     robot: str = "kr16", rsi_delay_ms: float = 0.0, laser_offset_ms: float = 0.0,
                     rsi_jitter_ms: float = 0.0, rsi_quantum_deg: float = 0.0,
                     calib_error: str | tuple = "0,0,0,0,0,0", noise: str = "default",
                     params: list[str] | dict | None = None):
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
        clocks = ClockConfig(rsi_delay_s=rsi_delay_ms / 1000.0, laser_clock_offset_s=laser_offset_ms / 1000.0,
                             rsi_jitter_s=rsi_jitter_ms / 1000.0, rsi_quantum_deg=rsi_quantum_deg)
        return SimConfig(program=prog, seed=seed, time_scale=time_scale, scene=scene, robot=robot,
                         noise=lms141.NoiseConfig.none() if noise == "none" else lms141.NoiseConfig(),
                         clocks=clocks, calib_error=ce)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise InputError(f"invalid simulation option {where}: {first['msg']}") from None


def register(app: typer.Typer) -> None:
    @app.command("simulate")
    def simulate_cmd(
        program: str = typer.Option(..., "--program", help="circle, multiline or x (the paper's programs)."),
        out: Path = typer.Option(..., "--out", help="Dataset folder to write."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of scene, clocks and noise."),
        time_scale: float = typer.Option(1.0, "--time-scale", help="Multiplies every duration (0.1: short test version)."),
        scene: str = typer.Option("lab", "--scene", help="'lab' or a mesh file (OBJ, PLY, STL, GLB)."),
        robot: str = typer.Option("kr16", "--robot", help="kr16 or an example-robot-data arm (e.g. ur10)."),
        rsi_delay_ms: float = typer.Option(0.0, "--rsi-delay-ms", min=0, help="Constant delay of the RSI stamps, ms."),
        laser_offset_ms: float = typer.Option(0.0, "--laser-offset-ms", help="Laser clock offset against true time, ms."),
        rsi_jitter_ms: float = typer.Option(0.0, "--rsi-jitter-ms", min=0, help="Std of RSI stamp jitter, ms."),
        rsi_quantum_deg: float = typer.Option(0.0, "--rsi-quantum-deg", min=0, help="Joint angle quantisation, deg."),
        calib_error: str = typer.Option("0,0,0,0,0,0", "--calib-error",
                                        help="Mount error 'dx,dy,dz,droll,dpitch,dyaw' (m, deg) in the sensor frame."),
        noise: str = typer.Option("default", "--noise", help="'default' (LMS141 model) or 'none' (perfect ranges)."),
        param: Optional[list[str]] = typer.Option(None, "--param", help="Program parameter KEY=VALUE (repeatable), e.g. radius_m=1.2."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        """Simulate the KR16 + LMS141 rig and write recording.bag, truth/ and dataset.json."""
        from sim.simulate import simulate

        cfg = build_sim_config(program, seed, time_scale, scene, robot, rsi_delay_ms, laser_offset_ms,
                               rsi_jitter_ms, rsi_quantum_deg, calib_error, noise, param)
        with stage_progress() as cb:
            res = simulate(cfg, out, force=force, progress=cb)
        wall = res.wall_s
        echo(f"simulated {cfg.program.name}: {res.n_profiles} profiles ({res.n_profiles_moving} moving), "
             f"{res.n_points} points, {res.n_joint_samples} RSI samples, {res.duration_s:.1f} s recorded "
             f"in {wall:.1f} s wall")
        echo(f"  {res.out_dir}/recording.bag, truth/trajectory.tum, truth/points.ply, dataset.json")
