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
