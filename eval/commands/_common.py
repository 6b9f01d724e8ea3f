"""Helpers shared by the subcommands: progress bars and output (presentation only)."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

import typer
from tqdm import tqdm


@contextlib.contextmanager
def stage_progress(enabled: bool = True) -> Iterator[Callable[[str, float], None]]:
    """A callback (stage, fraction) drawing one tqdm bar per stage on stderr."""
    bars: dict[str, tqdm] = {}
    show = enabled and sys.stderr.isatty()

    def cb(stage: str, frac: float) -> None:
        if not show:
            return
        bar = bars.get(stage)
        if bar is None:
            for b in bars.values():
                b.close()
            bar = bars[stage] = tqdm(
                total=100, desc=f"{stage:>9}", unit="%", leave=False, bar_format="{desc} {bar} {percentage:3.0f}%"
            )
        bar.n = int(round(100 * min(max(frac, 0.0), 1.0)))
        bar.refresh()

    try:
        yield cb
    finally:
        for b in bars.values():
            b.close()


def echo(msg: str) -> None:
    typer.echo(msg)


# ---- the options of the commands that read a recording (cloud, calibrate), declared once
# (typer copies a declaration before it fills it in)
RECORDING_IN = typer.Argument(..., metavar="IN", help="Dataset folder or bag (ROS1 .bag, ROS2 folder/.db3/.mcap).")
SCAN_TOPIC = typer.Option("/scan", "--scan-topic", help="sensor_msgs/LaserScan topic.")
JOINT_TOPIC = typer.Option(None, "--joint-topic", help="sensor_msgs/JointState topic [default: /rsi/joint_states].")
POSE_TOPIC = typer.Option(None, "--pose-topic", help="Flange pose topic (PoseStamped, TransformStamped or /tf).")
TF_FRAMES = typer.Option(None, "--tf-frames", help="PARENT:CHILD frames of a /tf pose stream.")
ROBOT = typer.Option(None, "--robot", help="Arm name (kr16, ur10, ...) [default: from the data].")
