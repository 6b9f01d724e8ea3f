"""``ctbench table``: every row of the paper's Table 1, with the paper's figures beside ours."""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands._common import echo, stage_progress


def register(app: typer.Typer) -> None:
    @app.command("table")
    def table_cmd(
        out: Path = typer.Option(..., "--out", help="Folder for rows/<row>/ runs, table.md and table.csv."),
        quick: bool = typer.Option(False, "--quick", help="Short programs, 2 SLAM iterations (smoke test)."),
        rows: str | None = typer.Option(None, "--rows", help="Comma-separated row ids (default: all)."),
        seed: int = typer.Option(0, "--seed", min=0),
        force: bool = typer.Option(False, "--force", help="Replace row outputs of another configuration."),
        presets: bool = typer.Option(
            True, "--presets/--no-presets", help="Also correct every row with its tuned preset (on the same data)."
        ),
    ) -> None:
        """Run the paper's Table 1 (Circle, Multiline, X with their distortions) with the default configuration
        and each row's tuned preset, the paper's figures beside them."""
        from eval.table import run_table, select_rows

        with stage_progress() as cb:
            res = run_table(
                out, quick=quick, rows=select_rows(rows), seed=seed, force=force, progress=cb, presets=presets
            )
        echo(res.markdown.read_text())
        echo(f"table: {res.markdown} and {res.csv}")
