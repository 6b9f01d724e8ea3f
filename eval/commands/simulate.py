"""``ctbench simulate``: one simulated recording of the paper's rig."""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands._common import echo, stage_progress
from eval.stages.simulate import build_sim_config


def register(app: typer.Typer) -> None:
    @app.command("simulate")
    def simulate_cmd(
        program: str = typer.Option(..., "--program", help="circle, multiline or x (the paper's programs)."),
        out: Path = typer.Option(..., "--out", help="Dataset folder to write."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of scene, clocks and noise."),
        time_scale: float = typer.Option(
            1.0, "--time-scale", help="Multiplies every duration (0.1: short test version)."
        ),
        scene: str = typer.Option("lab", "--scene", help="'lab' or a mesh file (OBJ, PLY, STL, GLB)."),
        robot: str = typer.Option("kr16", "--robot", help="kr16 or an example-robot-data arm (e.g. ur10)."),
        rsi_delay_ms: float = typer.Option(0.0, "--rsi-delay-ms", min=0, help="Constant delay of the RSI stamps, ms."),
        laser_offset_ms: float = typer.Option(
            0.0, "--laser-offset-ms", help="Laser clock offset against true time, ms."
        ),
        rsi_jitter_ms: float = typer.Option(0.0, "--rsi-jitter-ms", min=0, help="Std of RSI stamp jitter, ms."),
        rsi_quantum_deg: float = typer.Option(0.0, "--rsi-quantum-deg", min=0, help="Joint angle quantisation, deg."),
        calib_error: str = typer.Option(
            "0,0,0,0,0,0",
            "--calib-error",
            help="Mount error 'dx,dy,dz,droll,dpitch,dyaw' (m, deg) in the sensor frame.",
        ),
        noise: str = typer.Option("default", "--noise", help="'default' (LMS141 model) or 'none' (perfect ranges)."),
        param: list[str] | None = typer.Option(
            None, "--param", help="Program parameter KEY=VALUE (repeatable), e.g. radius_m=1.2."
        ),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
    ) -> None:
        """Simulate the KR16 + LMS141 rig and write recording.bag, truth/ and dataset.json."""
        from sim.simulate import simulate

        cfg = build_sim_config(
            program,
            seed,
            time_scale,
            scene,
            robot,
            rsi_delay_ms,
            laser_offset_ms,
            rsi_jitter_ms,
            rsi_quantum_deg,
            calib_error,
            noise,
            param,
        )
        with stage_progress() as cb:
            res = simulate(cfg, out, force=force, progress=cb)
        wall = res.wall_s
        echo(
            f"simulated {cfg.program.name}: {res.n_profiles} profiles ({res.n_profiles_moving} moving), "
            f"{res.n_points} points, {res.n_joint_samples} RSI samples, {res.duration_s:.1f} s recorded "
            f"in {wall:.1f} s wall"
        )
        echo(f"  {res.out_dir}/recording.bag, truth/trajectory.tum, truth/points.ply, dataset.json")
