"""``tfvs demo``: the Quick start's main job on the built-in default scenario."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tfvs_cli.cli.common import EXIT_FAILED, cli_errors, fail, interrupted
from tfvs_cli.cli.servo import format_summary
from tfvs_cli.config.scenario import load_config
from tfvs_cli.config.shipped import find_config
from tfvs_cli.control.registry import METHODS
from tfvs_cli.pipeline.outputs import check_output
from tfvs_cli.pipeline.record import load_dataset, record_dataset
from tfvs_cli.pipeline.reference import compute_reference, save_reference
from tfvs_cli.pipeline.servo import run_servo

#: The shipped scenario of the Quick start (package data: works from any directory).
DEFAULT_SCENARIO = "demo_general_motion_arm"


@cli_errors
def demo(
    config: Annotated[Path, typer.Option(
        help="Scenario YAML, or the name of a shipped scenario (tfvs list).")]
    = Path(DEFAULT_SCENARIO),
    method: Annotated[str, typer.Option(help="Controller.")] = "proposed",
) -> None:
    """Record, generate the reference and servo on the default scenario, then summarise.

    The demo overwrites its own three outputs: datasets/<name>.mcap, its reference YAML and
    runs/<name>.<method>.mcap.
    """
    if method not in METHODS:
        fail(f"--method: must be one of {', '.join(METHODS)}, got {method!r}")
    config = find_config(config, "scenarios")
    cfg = load_config(config)
    ds_path = Path("datasets") / f"{cfg.name}.mcap"
    ref_path = ds_path.with_name(ds_path.stem + ".reference.yaml")
    run_path = Path("runs") / f"{cfg.name}.{method}.mcap"
    for p in (ds_path, ref_path, run_path):
        check_output(p, inputs=[config], force=True)
    ds_path = record_dataset(cfg, ds_path, source=str(config))
    typer.echo(f"1/3 recorded {cfg.name} -> {ds_path}")
    ds = load_dataset(ds_path)
    ref = compute_reference(ds)
    ref_path = save_reference(ref, ref_path, dataset=str(ds_path), provenance=ds.provenance)
    typer.echo(f"2/3 reference view ({ref.pose.case}) -> {ref_path}")
    result = run_servo(ds, ref, method=method, out=run_path, progress=True)
    typer.echo("3/3 " + format_summary(result.summary))
    if result.summary["status"] == "interrupted":
        interrupted()
    if not result.converged:
        raise typer.Exit(EXIT_FAILED)
