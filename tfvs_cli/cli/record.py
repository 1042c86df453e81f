"""``tfvs record CONFIG``: teach by showing."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tfvs_cli.cli.common import cli_errors, fail
from tfvs_cli.config.scenario import load_config
from tfvs_cli.errors import FeatureLost, PlantLimit
from tfvs_cli.pipeline.record import record_dataset


@cli_errors
def record(
    config: Annotated[Path, typer.Argument(help="Scenario YAML (configs/scenarios/*.yaml).")],
    out: Annotated[Path | None, typer.Option(help="Dataset MCAP to write.")] = None,
) -> None:
    """Record the desired view, then the initial view, into a dataset MCAP."""
    cfg = load_config(config)
    out = out or Path("datasets") / f"{cfg.name}.mcap"
    try:
        path = record_dataset(cfg, out, source=str(config))
    except (FeatureLost, PlantLimit) as exc:
        fail(f"{config}: cannot record: {exc}")
    typer.echo(f"recorded {cfg.name} ({cfg.plant.type} plant, {cfg.camera.mode} "
               f"camera, seed {cfg.seed}) -> {path}")
