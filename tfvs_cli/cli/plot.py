"""``tfvs plot RUN.mcap``: the figures of one run, from its log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tfvs_cli.cli.common import cli_errors


@cli_errors
def plot(
    log: Annotated[Path, typer.Argument(help="Run log MCAP from `tfvs servo` or `tfvs demo`.")],
    out: Annotated[Path | None, typer.Option(
        help="Folder for the figures (default: RUN_plots/ next to the log).")] = None,
    force: Annotated[bool, typer.Option(
        help="Overwrite figures that tfvs drew there before.")] = False,
) -> None:
    """Draw the figures of one run: image trajectories, camera path in 3-D, twist, pose
    errors, e_T and e_Q, and d_star_hat and V (proposed method)."""
    from tfvs_cli.reports.figures.run import FIGURES, default_out_dir, plot_run

    folder = out if out is not None else default_out_dir(log)
    series, files = plot_run(log, folder, force=force)
    where = "" if out is not None else " (next to the log; choose with --out)"
    typer.echo(f"{log}: {series['method']}, {len(series['t'])} frames, {series['status']}"
               + (", log truncated" if series["truncated"] else "")
               + f" -> {folder}/{where}")
    for f in files:
        typer.echo(f"  {f.name}: {FIGURES[f.stem.rsplit('.', 1)[1]]}")
