"""``tfvs list``: the scenarios and studies that ship with the package."""

from __future__ import annotations

import typer

from tfvs_cli.cli.common import cli_errors
from tfvs_cli.config.shipped import KINDS, SHIPPED_CONFIGS, description, shipped


@cli_errors
def list_configs() -> None:
    """List the shipped scenarios and studies with their descriptions; use a name wherever a
    scenario or study YAML is expected (tfvs record NAME, tfvs evaluate NAME)."""
    typer.echo(f"shipped configs: {SHIPPED_CONFIGS}")
    for kind in KINDS:
        found = shipped(kind)
        typer.echo(f"\n{kind} ({len(found)}):")
        w = max((len(n) for n in found), default=0)
        for name, path in found.items():
            typer.echo(f"  {name:<{w}}  {description(path)}")
