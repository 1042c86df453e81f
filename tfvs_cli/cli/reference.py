"""``tfvs generate-reference DATASET``: Algorithm 1."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from tfvs_cli.cli.common import cli_errors, fail
from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import rotation_angle
from tfvs_cli.pipeline.outputs import check_output
from tfvs_cli.pipeline.record import load_dataset
from tfvs_cli.pipeline.reference import compute_reference, save_reference


def default_reference_path(dataset: Path) -> Path:
    return dataset.with_name(dataset.stem + ".reference.yaml")


@cli_errors
def generate_reference(
    dataset: Annotated[Path, typer.Argument(help="Dataset MCAP from `tfvs record`.")],
    out: Annotated[Path | None, typer.Option(
        help="Reference YAML to write (default: next to the dataset).")] = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing reference.")] = False,
) -> None:
    """Generate the virtual reference view F* (Algorithm 1) and write it as YAML."""
    out = check_output(out if out is not None else default_reference_path(dataset),
                       inputs=[dataset], force=force,
                       suffixes=(".yaml", ".yml"))
    ds = load_dataset(dataset)
    try:
        ref = compute_reference(ds)
    except Degenerate as exc:
        fail(f"{dataset}: Algorithm 1 failed: {exc}")
    save_reference(ref, out, dataset=str(dataset), provenance=ds.provenance)
    p, el = ref.pose, ref.elements
    typer.echo(
        f"{dataset}: case {p.case} (parallax {p.parallax:.4f} rad"
        + (f", cheirality {p.n_in_front} vs {p.n_in_front_runner_up}" if p.case == "general"
           else "") + ")\n"
        f"  ^dR_i: {np.rad2deg(rotation_angle(p.d_R_i)):.2f} deg   ^dt_i (unit): "
        f"{np.array2string(p.d_t_i, precision=4)}\n"
        f"  ^dR_*: {np.rad2deg(rotation_angle(ref.d_R_s)):.2f} deg   ^dt_*: "
        f"{np.array2string(ref.d_t_s, precision=4)}   points: "
        f"{'virtual (16)' if ref.virtual else 'real'}\n"
        f"  Algorithm 2: e_T <- T_bar_(1,{el.l + 1}), e_Q <- Q_bar_(1,{el.l1 + 1}), "
        f"Q_bar_(2,{el.l2 + 1}); ^dR_*({el.l + 1},1) = {el.r:.3f}, a1 = {el.a1:.3f}, "
        f"a2 = {el.a2:.3f}\n"
        f"-> {out}"
    )
