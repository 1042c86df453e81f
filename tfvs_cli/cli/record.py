"""``tfvs record CONFIG``: teach by showing."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tfvs_cli.cli.common import cli_errors, fail
from tfvs_cli.cli.live import Live, LiveAllowRemote, LiveHost, LivePort, LiveSpeed, live_server
from tfvs_cli.config.scenario import load_config
from tfvs_cli.config.shipped import find_config
from tfvs_cli.errors import FeatureLost, PlantLimit
from tfvs_cli.pipeline.outputs import check_output
from tfvs_cli.pipeline.record import record_dataset


@cli_errors
def record(
    config: Annotated[Path, typer.Argument(
        help="Scenario YAML, or the name of a shipped scenario (tfvs list).")],
    out: Annotated[Path | None, typer.Option(
        help="Dataset MCAP to write (default datasets/<name>.mcap).")] = None,
    force: Annotated[bool, typer.Option(
        help="Overwrite an existing dataset (its reference YAML is then stale).")] = False,
    live: Live = False,
    live_host: LiveHost = "127.0.0.1",
    live_port: LivePort = 8765,
    live_allow_remote: LiveAllowRemote = False,
    live_speed: LiveSpeed = 1.0,
) -> None:
    """Record the desired view, then the initial view, into a dataset MCAP."""
    config = find_config(config, "scenarios")
    cfg = load_config(config)
    out = check_output(out if out is not None else Path("datasets") / f"{cfg.name}.mcap",
                       inputs=[config], force=force, suffixes=(".mcap",))
    try:
        with live_server(live, live_host, live_port, live_allow_remote, live_speed) as server:
            path = record_dataset(cfg, out, source=str(config), live=server)
    except (FeatureLost, PlantLimit) as exc:
        fail(f"{config}: cannot record: {exc}")
    typer.echo(f"recorded {cfg.name} ({cfg.plant.type} plant, {cfg.camera.mode} "
               f"camera, seed {cfg.seed}) -> {path}")
