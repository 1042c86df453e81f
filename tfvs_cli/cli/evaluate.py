"""``tfvs evaluate``: replay logs, run studies."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Annotated

import typer

from tfvs_cli.cli.common import EXIT_FAILED, cli_errors, echo_err, fail, interrupted


@cli_errors
def evaluate(
    study: Annotated[Path | None, typer.Argument(
        help="Study YAML, or the name of a shipped study (tfvs list).")] = None,
    replay: Annotated[Path | None, typer.Option(help="Replay a run log through its controller.")]
    = None,
    output: Annotated[Path | None, typer.Option(
        help="Study output folder (default: the study's, under reports/).")] = None,
    executor: Annotated[str | None, typer.Option(
        help="processes (default), serial or dask; overrides the study's executor.type.")]
    = None,
    workers: Annotated[int | None, typer.Option(
        min=1, max=64, help="Worker processes, 1-64 (default: the study's, else the core "
        "count).")] = None,
    scheduler: Annotated[str | None, typer.Option(
        envvar="TFVS_DASK_SCHEDULER",
        help="Dask scheduler tcp://HOST:PORT or tls://HOST:PORT (implies --executor dask); "
        "only from the command line or TFVS_DASK_SCHEDULER, never from a study file.")] = None,
    tls_ca_file: Annotated[Path | None, typer.Option(
        help="CA certificate that signed the scheduler's (tls:// only).")] = None,
    tls_cert: Annotated[Path | None, typer.Option(help="This client's certificate (tls://).")]
    = None,
    tls_key: Annotated[Path | None, typer.Option(help="This client's private key (tls://).")]
    = None,
    fresh: Annotated[bool, typer.Option(
        help="Forget finished runs (that tfvs wrote) instead of resuming.")] = False,
    force: Annotated[bool, typer.Option(
        help="Write into a study folder holding files tfvs did not write.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    json_out: Annotated[bool, typer.Option(
        "--json", help="Print the study summary as one JSON object on stdout (the human "
        "summary then goes to stderr).")] = False,
) -> None:
    """Replay a run log, or run a study into reports/<study>/ (resuming finished runs)."""
    say = echo_err if json_out else typer.echo
    if replay is None and study is None:
        fail("give a study YAML or --replay RUN.mcap")
    if replay is not None:
        from tfvs_cli.pipeline.replay import replay_run

        res = replay_run(replay)
        if json_out:
            typer.echo(json.dumps({"replay": str(replay), **res}))
        say(f"{replay}: replayed {res['frames']} frames through {res['method']}: largest "
            f"twist difference {res['max_abs_diff']:.3e}"
            + (" (log truncated)" if res["truncated"] else ""))
        if res["max_abs_diff"] > 1e-12:
            raise typer.Exit(EXIT_FAILED)
        return
    from tfvs_cli.config.io import read_yaml
    from tfvs_cli.config.replay_study import is_replay_study
    from tfvs_cli.config.shipped import find_config

    study = find_config(study, "studies")
    t0 = time.perf_counter()
    if is_replay_study(read_yaml(study, "study file")):
        _replay_study(study, output, force, progress, json_out, t0)
        return
    from tfvs_cli.config.study import EXECUTORS, load_study
    from tfvs_cli.reports.study import run_and_report
    from tfvs_cli.studies.runner import StudyRunError

    if executor is not None and executor not in EXECUTORS:
        fail(f"--executor: must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    st = load_study(study)  # every error here exits 2 before anything is written
    if output is not None:
        if str(output) == "" or "\x00" in str(output):
            fail("--output: an empty path or a path with NUL")
        st = dataclasses.replace(st, output=output)
    security = None
    if scheduler is not None:
        from tfvs_cli.studies.executors import check_scheduler, security_from

        security = security_from(tls_ca_file, tls_cert, tls_key)
        check_scheduler(scheduler, security=security)
    elif any(v is not None for v in (tls_ca_file, tls_cert, tls_key)):
        fail("--tls-ca-file/--tls-cert/--tls-key: only with --scheduler tls://HOST:PORT")
    try:
        res = run_and_report(st, executor=executor, workers=workers, scheduler=scheduler,
                             progress=progress, fresh=fresh, force=force, security=security)
    except KeyboardInterrupt:
        interrupted(f"finished runs are kept in {st.output}/runs.jsonl, rerun the same "
                    "command to resume")
    except StudyRunError as exc:
        fail(str(exc), EXIT_FAILED)
    total_s = time.perf_counter() - t0
    rate = ""
    if res.ran and res.wall_s > 0:
        rate = (f"; {res.ran / res.wall_s:.2f} runs/s, "
                f"{res.frames_run / res.wall_s / res.workers:.0f} frames/s per core")
    reused = f", {res.reused} copied from a seed-free twin" if res.reused else ""
    if json_out:
        typer.echo(json.dumps(_json_summary(st.name, res.output, res.files, total_s, {
            "kind": "closed_loop", "runs": res.total, "resumed": res.skipped, "ran": res.ran,
            "reused": res.reused, "executor": res.executor, "workers": res.workers,
            "runs_wall_s": res.wall_s, "frames_run": res.frames_run})))
    say(f"{st.name}: {res.total} runs ({res.skipped} already done, {res.ran} run now on "
        f"{res.executor} x{res.workers}{reused}) in {res.wall_s:.1f} s{rate}; with the "
        f"tables and figures {total_s:.1f} s in all")
    for f in res.files:
        if f.name in ("table.md", "runs.csv", "README.md"):
            say(f"  {f}")


def _json_summary(name: str, output: Path, files, total_s: float, counts: dict) -> dict:
    """The study summary of ``--json``: counts, times (s), files and the rows of table.csv
    (NaN as null, so that the output is strict JSON)."""
    import pandas as pd

    table = Path(output) / "table.csv"
    rows = pd.read_csv(table).to_dict(orient="records") if table.is_file() else []
    rows = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in r.items()} for r in rows]
    return {"study": name, "output": str(output), **counts, "total_wall_s": total_s,
            "files": [str(f) for f in files], "table": rows}


def _replay_study(path: Path, output: Path | None, force: bool, progress: bool,
                  json_out: bool, t0: float) -> None:
    """A replay study (``replay:`` instead of ``scenarios:``): recorded logs replayed open
    loop, serially; --executor, --workers, --scheduler and --fresh do not apply."""
    from tfvs_cli.config.replay_study import load_replay_study
    from tfvs_cli.reports.replay_study import run_replay_study

    st = load_replay_study(path)  # every error here exits 2 before anything is written
    if output is not None:
        st = dataclasses.replace(st, output=output)
    try:
        files = run_replay_study(st, progress=progress, force=force)
    except KeyboardInterrupt:
        interrupted(f"nothing was written to {st.output} (a replay study writes its reports "
                    "at the end): rerun the same command")
    total_s = time.perf_counter() - t0
    say = echo_err if json_out else typer.echo
    if json_out:
        typer.echo(json.dumps(_json_summary(st.name, st.output, files, total_s, {
            "kind": "replay", "cells": st.n_cells})))
    say(f"{st.name}: {st.n_cells} replay cells ({len(st.logs)} log(s) x {len(st.methods)} "
        f"method(s) x {len(st.levels)} level(s) x {len(st.seeds)} seed(s)), open loop, "
        f"in {total_s:.1f} s with the tables and figures")
    for f in files:
        if f.name in ("table.md", "runs.csv", "README.md"):
            say(f"  {f}")
