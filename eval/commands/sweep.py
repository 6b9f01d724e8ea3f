"""``ctbench sweep``: ablations over any run configuration key, locally or on a Dask cluster."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from eval.commands._common import echo


def register(app: typer.Typer) -> None:
    @app.command("sweep")
    def sweep_cmd(
        file: str = typer.Argument(..., help="Sweep file (TOML) or a built-in name: sync, calibration."),
        out: Path = typer.Option(..., "--out", help="Sweep folder: cells/<id>/, results.csv, plots."),
        workers: int | None = typer.Option(None, "--workers", min=1, help="Local processes (default: all cores)."),
        dask: str | None = typer.Option(None, "--dask", help="Address of a Dask scheduler, e.g. tcp://host:8786."),
        quick: bool = typer.Option(False, "--quick", help="Use the -quick variant of the sweep."),
        plots: bool = typer.Option(True, "--plots/--no-plots"),
        max_attempts: int = typer.Option(
            3, "--max-attempts", min=1, help="Starts of a cell whose worker keeps dying before it is recorded failed."
        ),
    ) -> None:
        """Run every cell of a sweep (finished cells are skipped) and write results.csv and plots."""
        from tqdm import tqdm

        from eval.sweep import load_sweep, run_sweep

        sweep = load_sweep(file, quick=quick)
        bar = tqdm(
            total=len(sweep.cells), desc="cells", unit="cell", leave=False, disable=not sys.stderr.isatty()
        )  # no bar in logs: an error stays one line

        def cb(done: int, total: int) -> None:
            bar.n = done
            bar.refresh()

        try:
            cells = run_sweep(sweep, out, workers=workers, dask_address=dask, progress=cb, max_attempts=max_attempts)
        finally:
            bar.close()
        n_ok = sum(c.status == "ok" for c in cells)
        failed = [c for c in cells if c.status == "failed"]
        echo(f"sweep {sweep.name}: {n_ok}/{len(cells)} cells ok -> {out}/results.csv")
        for c in failed:
            echo(f"  failed {c.cell_id}: {c.error}")
        if plots:
            from eval.sweep_plots import plot_sweep

            for p in plot_sweep(out):
                echo(f"  plot: {p}")
        if failed:
            raise typer.Exit(1)
