"""``tfvs servo DATASET``: the closed loop."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from tfvs_cli.cli.common import EXIT_FAILED, cli_errors, echo_err, fail, interrupted
from tfvs_cli.cli.live import Live, LiveAllowRemote, LiveHost, LivePort, LiveSpeed, live_server
from tfvs_cli.cli.reference import default_reference_path
from tfvs_cli.control.registry import METHODS
from tfvs_cli.errors import Degenerate
from tfvs_cli.pipeline.outputs import check_output
from tfvs_cli.pipeline.record import load_dataset
from tfvs_cli.pipeline.reference import compute_reference, load_reference
from tfvs_cli.pipeline.servo import run_servo


def format_summary(s: dict) -> str:
    fe = s["final_feature_error"]
    head = "CONVERGED" if s["converged"] else f"FAILED ({s['status']})"
    return (
        f"{head}: {s['method']} on the {s['plant']} plant, {s['iterations']} frames "
        f"({s['time_s']:.1f} s simulated, {s['wall_s']:.1f} s wall) - {s['message']}\n"
        f"  final error: |t - t_d| = {s['final_translation_error_m']:.3e} m, "
        f"rotation = {np.rad2deg(s['final_rotation_error_rad']):.3e} deg, "
        f"err_I = {fe['err_I']:.3e}, {s['final_feature_error_px']:.3f} px\n"
        f"  path {s['path_length_m']:.3f} m, closest approach to the image border "
        f"{s['min_border_distance_px']:.1f} px"
        + (f"\n  log: {s['log_path']}" if s["log_path"] else "")
    )


@cli_errors
def servo(
    dataset: Annotated[Path, typer.Argument(help="Dataset MCAP from `tfvs record`.")],
    reference: Annotated[Path | None, typer.Option(
        help="Reference YAML (default: next to the dataset; computed if absent).")] = None,
    method: Annotated[str | None, typer.Option(
        help="Controller (default: the dataset's controller.method).")] = None,
    out: Annotated[Path | None, typer.Option(help="Run log MCAP to write.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON summary on stdout.")]
    = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    force: Annotated[bool, typer.Option(help="Overwrite an existing run log.")] = False,
    live: Live = False,
    live_host: LiveHost = "127.0.0.1",
    live_port: LivePort = 8765,
    live_allow_remote: LiveAllowRemote = False,
    live_speed: LiveSpeed = 1.0,
) -> None:
    """Servo from the initial to the desired view; exit 1 if the run fails."""
    ref_path = reference or default_reference_path(dataset)
    if method is not None and method not in METHODS:
        fail(f"--method: must be one of {', '.join(METHODS)}, got {method!r}")
    ds = load_dataset(dataset)
    method = method or ds.cfg.controller.method
    out = check_output(out if out is not None else Path("runs") / f"{dataset.stem}.{method}.mcap",
                       inputs=[dataset, ref_path, reference], force=force,
                       suffixes=(".mcap",))
    if reference is None and not ref_path.exists():
        try:
            ref = compute_reference(ds)
        except Degenerate as exc:
            fail(f"{dataset}: Algorithm 1 failed: {exc}")
    else:
        ref = load_reference(ref_path, config_hash=ds.provenance.get("config_hash"))
        if len(ref.m_s) != len(ds.desired.uv):
            fail(f"{ref_path}: m_s: {len(ref.m_s)} points for a dataset of "
                 f"{len(ds.desired.uv)}")
    with live_server(live, live_host, live_port, live_allow_remote, live_speed) as server:
        result = run_servo(ds, ref, method=method, out=out, progress=progress, live=server)
    if json_out:
        typer.echo(json.dumps(result.summary))
        echo_err(format_summary(result.summary))
    else:
        typer.echo(format_summary(result.summary))
    if result.summary["status"] == "interrupted":
        interrupted()
    if not result.converged:
        raise typer.Exit(EXIT_FAILED)
