"""Run a replay study and write its reports: every (log x method x level x seed) cell replayed
open loop (:mod:`tfvs_cli.pipeline.replay_open_loop`), serially and deterministically, then
``runs.csv``, ``table.csv``, ``table.md``, the figures, ``study.json`` / ``study.yaml`` and
the reports index.

Everything is checked before anything is written: every log is read (a log without what a
perturbation or a method needs is refused with :class:`~tfvs_cli.errors.LogFormatError`
naming the file and the channel), every method's overrides are applied to each log's
configuration and its controller is built, and every file the study would write must be
absent or tfvs's own (:mod:`tfvs_cli.studies.manifest`).

The deviations of a cell are measured against the same method's replay of the same log with
no perturbation (its *baseline*): that isolates the perturbation's effect from the
difference between methods. For the logged method with the logged configuration, the
baseline is the logged twist itself, bit for bit (checked for every log and stated in the
Protocol). ``twist_vs_log_*`` and ``error_vs_log_rms`` compare with the logged twists and
errors directly.

No simulation runs: no plant, sensor or renderer is built; only the logs are read.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tfvs_cli import __version__
from tfvs_cli.config.perturbations import Draw, coarse_K
from tfvs_cli.config.replay_study import LOGGED, ReplayStudy
from tfvs_cli.errors import ConfigError
from tfvs_cli.pipeline.replay_open_loop import (
    OpenLoopPerturbation,
    RecordedRun,
    cell_config,
    check_replayable,
    deviation_metrics,
    load_recorded_run,
    replay_open_loop,
)
from tfvs_cli.reports.replay_report import make_figures, runs_frame, study_markdown, summary_table
from tfvs_cli.reports.study import check_outputs, owned_figures, record_outputs, update_index
from tfvs_cli.reports.tables import META_JSON, atomic_write, write_meta_files

#: The files a replay study writes at the top of its folder (figures are ``*.png``).
STUDY_FILES = (META_JSON, "study.yaml", "runs.csv", "table.csv", "table.md")
POSE_COLUMNS = ("drot_x_deg", "drot_y_deg", "drot_z_deg", "dt_x_frac", "dt_y_frac",
                "dt_z_frac")
K_COLUMNS = ("fx_used", "fy_used", "cx_used", "cy_used")


@dataclass(frozen=True, eq=False)
class ReplayCell:
    """One cell: a log, a method, a perturbation level resolved for a seed."""

    cell_id: str
    log: str
    method: str  # label
    controller: str
    seed: int
    columns: dict  # level columns, descriptive columns, the applied perturbation
    perturbation: OpenLoopPerturbation
    overrides: dict  # the method's controller.* / reference.* keys
    cfg: object  # ScenarioConfig of the cell (logged, with the method's overrides, K)
    base_key: tuple  # (log, method label): the baseline replay


def _cell_id(run: RecordedRun, controller: str, overrides: dict,
             pert: OpenLoopPerturbation, seed: int) -> str:
    blob = json.dumps({"log": run.config_hash, "frames": run.frames, "method": controller,
                       "overrides": overrides, "sigma_px": pert.sigma_px,
                       "pose_delta": pert.pose_delta, "K_used": pert.K_used, "seed": seed},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _perturbation(level, seed: int, cam: dict) -> tuple[OpenLoopPerturbation, dict]:
    """The perturbation of a level for one seed, and its descriptive columns."""
    cols = {**level.columns, **level.extra}
    noisy = "measurement.pixel_noise_std" in level.overrides  # a pixel_noise level
    sigma = float(level.overrides.get("measurement.pixel_noise_std", 0.0))
    pose = level.pose_delta
    if isinstance(pose, Draw):
        pose = pose.sample(seed)
    if pose is not None:
        pose = tuple(float(x) for x in pose)
        cols.update(zip(POSE_COLUMNS, pose, strict=True))
    K = None
    if level.K_draw is not None:
        K = tuple(float(x) for x in coarse_K(cam, level.K_draw, seed))
        cols.update(zip(K_COLUMNS, K, strict=True))
    return OpenLoopPerturbation(sigma, pose, K, from_pixels=noisy), cols


def expand_cells(study: ReplayStudy, runs: dict[str, RecordedRun]) -> list[ReplayCell]:
    """Every cell of a study in a fixed order (logs x methods x levels x seeds), each checked
    against its log: overrides valid on the logged configuration, the controller
    constructible, the log holding what the perturbation and the method need.

    Raises
    ------
    ConfigError, LogFormatError
    """
    from tfvs_cli.control.registry import make_controller
    from tfvs_cli.pipeline.servo import build_task, controller_params

    cells = []
    for lg in study.logs:
        run = runs[lg.label]
        cam = run.dataset.cfg.camera.dump()
        labels = []
        for j, m in enumerate(study.methods):
            controller = run.method if m.method == LOGGED else m.method
            label = m.label if m.label != LOGGED else run.method
            if label in labels:
                raise ConfigError(f"{study.source}: methods[{j}]: label {label!r} appears twice "
                                  f"for log {lg.path} (its logged method is {run.method})")
            labels.append(label)
            key = f"methods[{j}].overrides"
            base_cfg = cell_config(run, m.overrides, OpenLoopPerturbation(), study.source)
            try:
                make_controller(controller, build_task(run.dataset, run.reference),
                                controller_params(base_cfg, controller))
            except ValueError as exc:
                raise ConfigError(f"{study.source}: {key}: on {lg.path}: {exc}") from None
            for lv in study.levels:
                for seed in study.seeds:
                    pert, cols = _perturbation(lv, seed, cam)
                    cfg = cell_config(run, m.overrides, pert, study.source)
                    check_replayable(run, controller, cfg, pert)
                    cells.append(ReplayCell(
                        _cell_id(run, controller, m.overrides, pert, seed), lg.label, label,
                        controller, seed, cols, pert, m.overrides, cfg, (lg.label, label)))
    return cells


def _protocol(study: ReplayStudy, runs: dict[str, RecordedRun], checks: dict,
              n_frames: dict) -> list[str]:
    lines = ["## Protocol", ""]
    for lg in study.logs:
        r = runs[lg.label]
        c = r.dataset.cfg
        lines.append(
            f"- Replayed: `{lg.path}` (`config_hash` {r.config_hash}; recorded by "
            f"`{r.method}` on the {c.plant.type} plant, {c.camera.mode} camera "
            f"{c.camera.width}×{c.camera.height}; {r.frames} frames at "
            f"{c.camera.rate_hz:g} Hz = {r.frames * r.dt:g} s"
            + (", log truncated" if r.truncated else "") + "). Open loop: every frame's "
            "recorded measurements go through the controller; the camera path is the "
            "recorded one and the recomputed twist is not applied.")
        chk = checks[lg.label]
        lines.append(
            f"- Check: with no perturbation, `{r.method}` with the logged configuration "
            f"reproduces the logged twists of `{lg.label}`: largest |Δu| = {chk:.3g}"
            + (" (bit for bit)." if chk == 0 else " (NOT bit for bit: the log was written "
               "by another version, or its configuration does not reproduce it)."))
    words = {
        "none": "none (the recorded measurements as they are)",
        "pixel_noise": "`pixel_noise`: Gaussian noise of σ px added to the recorded pixels "
                       "of every frame (seeded stream 5, `replay`; the same standard normals "
                       "at every σ of a seed), normalised with the believed K; the taught "
                       "views and the reference are the recorded ones",
        "coarse_pose": "`coarse_pose`: the reference regenerated by Algorithm 1 from the "
                       "recorded teach views (metadata `views`) with ^dR_i, ^dt_i perturbed "
                       "(θu deg per axis, fractions of |^dt_i| per axis)",
        "coarse_K": "`coarse_K`: the recorded pixels of every frame and of the teach views "
                    "normalised with the wrong intrinsics, the reference regenerated from "
                    "the views so normalised",
    }
    for p in study.perturbations:
        params = ", ".join(f"{k}={v}" for k, v in p.model_dump().items()
                           if k != "type" and v is not None)
        lines.append(f"- Perturbation: {words[p.type]}" + (f" ({params})" if params else "")
                     + ".")
    lines.append(f"- Seeds: {', '.join(str(s) for s in study.seeds)}; frames per cell: "
                 + "; ".join(f"{n} ({lab})" for lab, n in n_frames.items()) + ".")
    meth = []
    for m in study.methods:
        s = f"`{m.label}`" + (f" = `{m.method}`" if m.method != m.label else "")
        if m.overrides:
            s += " with " + ", ".join(f"{k}: {v}" for k, v in m.overrides.items())
        if m.dropped:
            s += (" (preset keys " + ", ".join(m.dropped) + " left out: the teach views are "
                  "the recorded ones)")
        meth.append(s)
    lines.append("- Methods: " + "; ".join(meth) + ".")
    lines.append(
        "- Deviations: Δu_k = u_k - u_k^0, with u^0 the same method's replay of the same "
        "frames without perturbation (for the logged method: the logged twist); per axis, "
        "in norm, and the error norm's difference (`error_dev_rms`). `twist_vs_log_*` "
        "compare with the logged twist itself (for another method: mostly the difference "
        "between methods).")
    lines.append(
        "- Drift: the open-loop pose drift D = Π_k se3_exp(dt Δu_k), body frame, as the "
        "plant integrates twists: |t(D)| (m) and the angle of R(D) (rad) at the end and "
        "their maxima over the frames. It is what the perturbation alone would have added "
        "to the recorded path within the horizon, with no feedback correcting it.")
    lines.append("- A run outcome (e.g. `degenerate`, `reference_failed`) stops a cell at "
                 "that frame: its metrics cover the frames before it (`frames`).")
    return lines + [""]


def run_cells(study: ReplayStudy, runs: dict[str, RecordedRun], cells: list[ReplayCell], *,
              progress: bool = False) -> tuple[list[dict], dict, dict]:
    """Replay every cell (serially, in order); returns the rows, the per-frame series by
    cell id and the bit-exactness check of each log."""
    baselines: dict[tuple, object] = {}
    checks = {}
    for lg in study.logs:
        run = runs[lg.label]
        res = replay_open_loop(run)
        n = min(res.frames, run.frames)
        checks[lg.label] = (float(np.max(np.abs(res.twist[:n] - run.twist[:n])))
                            if res.status == "ok" and n == run.frames else float("inf"))
    bar = None
    if progress:
        from tfvs_cli.pipeline.progress import progress_bar

        bar = progress_bar(len(cells), f"replay {study.name}", "cell")
    rows, series = [], {}
    try:
        for c in cells:
            run = runs[c.log]
            t0 = time.perf_counter()
            if c.base_key not in baselines:
                base_cfg = cell_config(run, c.overrides, OpenLoopPerturbation(),
                                       study.source)
                baselines[c.base_key] = replay_open_loop(run, c.controller, cfg=base_cfg)
            base = baselines[c.base_key]
            res = (base if c.perturbation.is_none else
                   replay_open_loop(run, c.controller, cfg=c.cfg, perturbation=c.perturbation,
                                    seed=c.seed))
            metrics, s = deviation_metrics(res.twist, base.twist, run.dt, res.error,
                                           base.error)
            vs_log, _ = deviation_metrics(res.twist, run.twist, run.dt)
            err_log = float("nan")
            if c.controller == run.method and run.error is not None and res.frames:
                n = min(res.frames, run.frames)
                e = res.error[:n] - run.error[:n]
                err_log = float(np.sqrt(np.mean(e * e)))
            rows.append({
                "study": study.name, "log": c.log,
                "log_path": next(x.path for x in study.logs if x.label == c.log),
                "config_hash": run.config_hash, "logged_method": run.method,
                "method": c.method, "controller": c.controller, "seed": c.seed,
                **c.columns, "cell_id": c.cell_id, "frames": res.frames,
                "status": res.status, **metrics,
                "twist_vs_log_rms": vs_log["twist_dev_rms"],
                "twist_vs_log_max": vs_log["twist_dev_max"],
                "error_vs_log_rms": err_log,
                "reference_regenerated": bool(res.reference_regenerated),
                "message": res.message, "wall_s": time.perf_counter() - t0,
            })
            series[c.cell_id] = s
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return rows, series, checks


def write_meta(study: ReplayStudy, out: Path, n_cells: int) -> list[Path]:
    """``study.json`` (what the reports index reads) and ``study.yaml`` (the study as given)."""
    meta = {
        "name": study.name, "description": study.description, "source": study.source,
        "runs": n_cells, "kind": "replay",
        "perturbations": [p.model_dump() for p in study.perturbations],
        "methods": [m.label for m in study.methods],
        "logs": [{"label": x.label, "path": x.path} for x in study.logs],
        "seeds": list(study.seeds), "package": f"tfvs {__version__}",
    }
    return write_meta_files(out, meta, study.source, study.raw)


def _write_csv(df, path: Path) -> Path:
    tmp = path.with_name(path.name + ".part")
    df.to_csv(tmp, index=False)
    tmp.replace(path)
    return path


def run_replay_study(study: ReplayStudy, *, progress: bool = False,
                     force: bool = False) -> list[Path]:
    """Run every cell of a replay study and write its reports into ``study.output``.

    Parameters
    ----------
    study : ReplayStudy
        Validated (:func:`tfvs_cli.config.replay_study.load_replay_study`).
    progress : bool
        Show a tqdm progress bar on stderr.
    force : bool
        Overwrite files of the study folder that tfvs did not write.

    Returns
    -------
    list of Path
        The files written: ``study.json``, ``study.yaml``, ``runs.csv``, ``table.csv``,
        ``table.md`` and the figures (the reports index ``reports/README.md`` is updated
        too, where tfvs wrote it before or there is none).

    Raises
    ------
    ConfigError, LogFormatError
        Bad input, before anything is written; the message names the file and the key or
        channel.
    """
    runs = {lg.label: load_recorded_run(lg.path, **study.measurements) for lg in study.logs}
    cells = expand_cells(study, runs)
    check_outputs(study, force=force, files=STUDY_FILES)
    rows, series, checks = run_cells(study, runs, cells, progress=progress)

    out = study.output
    out.mkdir(parents=True, exist_ok=True)
    old_pngs = owned_figures(out)
    files = write_meta(study, out, len(cells))
    df = runs_frame(study, rows)
    files.append(_write_csv(df, out / "runs.csv"))
    table = summary_table(study, df)
    files.append(_write_csv(table, out / "table.csv"))
    n_frames = {lab: r.frames for lab, r in runs.items()}
    figs = []
    if study.figures.enabled:
        figs = make_figures(study, df, series, {lab: r.dt for lab, r in runs.items()}, out)
    protocol = _protocol(study, runs, checks, n_frames)
    atomic_write(out / "table.md", study_markdown(study, df, table, protocol, figs, out))
    files.append(out / "table.md")
    files += figs
    record_outputs(out, files, old_pngs)
    update_index(out.parent)
    return files


__all__ = ["ReplayCell", "expand_cells", "run_cells", "run_replay_study"]
