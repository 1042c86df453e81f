"""Run a study: every closed loop once, in a process pool, serially or on Dask; resumable.

Each finished run is appended to the study folder's run store (:mod:`tfvs_cli.studies.store`)
keyed by its run id (:func:`tfvs_cli.studies.spec.run_id`). A restarted study skips the ids
it finds there, so an interrupted study resumes where it stopped. Runs are pure functions of
their specification (every random draw comes from the seed), so the executor does not change
a single number; only ``wall_s`` differs between runs of the same specification.

A run ends with a status: a closed loop's outcome (:mod:`tfvs_cli.errors`) is a result and
becomes a row. Anything else raised inside a run is a bug: the study stops with
:class:`StudyRunError`, and the run id and traceback are saved to
``<output>/errors/<run_id>.txt``.

Trajectories kept for figures (``figures.keep``) go to ``<output>/trajectories/<id>.npz``,
decimated to at most :data:`TRAJ_SAMPLES` frames and written by the parent process (Dask
workers may run on other machines). Metrics are computed from the full trajectory.
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tfvs_cli.config.perturbations import perturb_pose
from tfvs_cli.config.study import EXECUTORS, MAX_WORKERS, Study
from tfvs_cli.errors import ConfigError, Degenerate, FeatureLost, OutOfView, PlantLimit
from tfvs_cli.studies import executors
from tfvs_cli.studies.executors import StudyRunError
from tfvs_cli.studies.manifest import MANIFEST, Manifest
from tfvs_cli.studies.spec import RunSpec, expand_runs
from tfvs_cli.studies.store import RUNS_JSONL, TRAJ_DIR, UNFINISHED, RunStore, read_records

#: Largest number of frames of a kept trajectory (decimated beyond, for figures only).
TRAJ_SAMPLES = 600
#: Largest lockstep batch (runs of one method advanced together by one worker). Measured on
#: the noise study: per-loop time levels off beyond ~50 loops (see benchmarks/bench_study.py).
BATCH_MAX = 64
ERRORS_DIR = "errors"

__all__ = ["RUNS_JSONL", "StudyResult", "StudyRunError", "batches", "execute_batch",
           "execute_run", "perturb_pose", "read_records", "run_study"]


@dataclass
class StudyResult:
    """What :func:`run_study` did."""

    output: Path
    total: int
    skipped: int
    ran: int
    wall_s: float
    executor: str
    workers: int
    frames_run: int  # closed-loop frames of the runs done now
    busy_s: float  # sum of the per-run loop wall times of the runs done now
    files: list
    reused: int = 0  # seed-free runs copied from their first seed instead of run
    records: list = field(default_factory=list)  # every run's row, in the study's order


def _outcome_row(status: str, message: str, t0: float) -> dict:
    from tfvs_cli.config.columns import METRIC_COLUMNS

    row = {k: float("nan") for k in METRIC_COLUMNS}
    row.update(converged=False, status=status, message=message, iterations=0, time_s=0.0,
               unneeded_axes="", wall_s=time.perf_counter() - t0)
    return row


def execute_run(spec: RunSpec) -> dict:
    """One closed loop of a study: teach, Algorithm 1, servo, metrics.

    Returns
    -------
    dict
        ``record`` (the flat row: identification, ``config_hash`` and metrics) and
        ``trajectory`` (arrays for figures, or None).

    Raises
    ------
    StudyRunError
        On anything that is not a run outcome (a bug), with the run id and the traceback.
        Outcomes are results: ``out_of_view`` (the target is not in view at F_d or F_i:
        the start, not the method, fails), ``teach_failed`` (e.g. dots too close to tell
        apart), ``plant_limit``, ``reference_failed`` (Algorithm 1 on degenerate geometry),
        and the servo statuses of :func:`tfvs_cli.pipeline.servo.run_servo`.
    """
    from tfvs_cli.pipeline.servo import run_servo

    prep = _prepare(spec)
    if "record" in prep:
        return prep
    with _as_bug(spec):
        res = run_servo(prep["ds"], prep["ref"], method=spec.controller, keep_trajectory=True)
    return _finish(spec, prep, res)


def execute_batch(specs, lockstep: bool = True) -> list[dict]:
    """The runs of ``specs`` (a batch, e.g. of one method): those the lockstep engine covers
    (:func:`tfvs_cli.pipeline.lockstep.eligible`) advance together, the others one by one.

    Each result equals :func:`execute_run`'s for the same spec, bit for bit, except the
    ``wall_s`` of a lockstep run (its share of the batch's wall time).

    Parameters
    ----------
    specs : sequence of RunSpec
    lockstep : bool
        False runs every spec with :func:`execute_run` (the old path, for benchmarks).

    Returns
    -------
    list of dict
        In the order of ``specs``, as :func:`execute_run` returns them.
    """
    from tfvs_cli.pipeline.lockstep import eligible, run_lockstep

    specs = list(specs)
    if not lockstep:
        return [execute_run(s) for s in specs]
    results, groups = [None] * len(specs), {}
    for i, spec in enumerate(specs):
        prep = _prepare(spec)
        if "record" in prep:
            results[i] = prep
        elif eligible(prep["ds"]):
            groups.setdefault(len(prep["ds"].scenario.points_w), []).append((i, prep))
        else:
            with _as_bug(spec):
                from tfvs_cli.pipeline.servo import run_servo

                res = run_servo(prep["ds"], prep["ref"], method=spec.controller,
                                keep_trajectory=True)
            results[i] = _finish(spec, prep, res)
    for group in groups.values():
        try:
            out = run_lockstep([(p["ds"], p["ref"], specs[i].controller) for i, p in group])
        except Exception as exc:
            with _as_bug(specs[group[getattr(exc, "loop", 0)][0]]):
                raise
        for (i, prep), res in zip(group, out, strict=True):
            results[i] = _finish(specs[i], prep, res)
    return results


class _as_bug:
    """Turn anything raised that is not a run outcome into a :class:`StudyRunError` naming
    the run and keeping the traceback."""

    def __init__(self, spec: RunSpec):
        self.spec = spec

    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        if exc is None or isinstance(exc, StudyRunError) or not isinstance(exc, Exception):
            return False
        s = self.spec
        raise StudyRunError(f"run {s.run_id} ({s.scenario}, {s.method}, seed {s.seed}): "
                            f"{type(exc).__name__}: {exc}", s.run_id,
                            "".join(traceback.format_exception(exc))) from exc


def _prepare(spec: RunSpec) -> dict:
    """Teach and Algorithm 1 of a run: ``{"ds", "ref", "head", "t0"}``, or the finished
    result (``record``) of a run whose start failed."""
    from tfvs_cli.config.scenario import config_hash
    from tfvs_cli.pipeline.record import teach
    from tfvs_cli.pipeline.reference import compute_reference, normalized_views
    from tfvs_cli.tensor import relative_pose_from_views

    cfg = spec.cfg
    head = {**spec.head(), "config_hash": config_hash(cfg)}
    t0 = time.perf_counter()
    with _as_bug(spec):
        try:
            ds, _ = teach(cfg, source=f"study {spec.study}")
        except OutOfView as exc:
            return {"record": {**head, **_outcome_row(
                exc.status, f"teach: target out of view: {exc}", t0)}, "trajectory": None}
        except (FeatureLost, PlantLimit) as exc:
            status = "teach_failed" if isinstance(exc, FeatureLost) else exc.status
            return {"record": {**head, **_outcome_row(status, f"teach: {exc}", t0)},
                    "trajectory": None}
        try:
            pose = None
            if spec.pose_delta is not None:
                m_i, m_d = normalized_views(ds)
                pose = relative_pose_from_views(
                    m_i, m_d, pure_rotation_threshold=cfg.reference.pure_rotation_threshold_rad)
                pose = perturb_pose(pose, spec.pose_delta)
            ref = compute_reference(ds, pose=pose)
        except (Degenerate, np.linalg.LinAlgError) as exc:
            return {"record": {**head, **_outcome_row("reference_failed",
                                                      f"Algorithm 1: {exc}", t0)},
                    "trajectory": None}
    return {"ds": ds, "ref": ref, "head": head, "t0": t0}


def _finish(spec: RunSpec, prep: dict, res) -> dict:
    """The study row and kept trajectory of a servoed run."""
    from tfvs_cli.studies.metrics import run_metrics

    ds = prep["ds"]
    with _as_bug(spec):
        row = run_metrics(res.summary, res.trajectory, ds.scenario, ds.cfg.stop)
        traj = _kept_trajectory(res.trajectory, ds.scenario) if spec.keep_trajectory else None
    return {"record": {**prep["head"], **row}, "trajectory": traj}


def _kept_trajectory(tr: dict, scn) -> dict:
    """The trajectory decimated to about :data:`TRAJ_SAMPLES` frames, for figures."""
    from tfvs_cli.world.scenario import view_of

    n = len(scn.points_w)
    poses = np.concatenate([tr["w_T_c"].reshape(-1, 4, 4), tr["w_T_c_final"][None]])
    # Figures need no more than ~TRAJ_SAMPLES samples: keep every k-th frame and the last
    k = max(1, -(-len(poses) // TRAJ_SAMPLES))
    idx = np.unique(np.r_[np.arange(0, len(poses), k), len(poses) - 1])
    fidx = idx[idx < len(tr["twist"])]
    return {
        "w_T_c": poses[idx], "frame": idx,
        "twist": tr["twist"].reshape(-1, 6)[fidx].astype(np.float32),
        "uv": tr["uv"].reshape(-1, n, 2)[fidx].astype(np.float32),
        "error": tr["error"].reshape(-1)[fidx], "t": tr["t"].reshape(-1)[fidx],
        "uv_d": tr["uv_d"],
        "uv_i": view_of(scn, scn.w_T_i)[0], "w_T_d": scn.w_T_d, "w_T_i": scn.w_T_i,
        "points_w": scn.points_w,
        "dt": np.array(scn.dt), "image_size": np.array([scn.camera.width, scn.camera.height]),
    }


def batches(specs, workers: int = 1, max_size: int = BATCH_MAX) -> list[tuple]:
    """The runs grouped for :func:`execute_batch`: runs of the same method and scenario, in
    their order, cut into batches of at most ``max_size`` runs and small enough that every
    one of ``workers`` workers gets about two batches (load balance at the end)."""
    groups = {}
    for s in specs:
        groups.setdefault((s.method, s.scenario), []).append(s)
    size = max(1, min(max_size, -(-len(specs) // (2 * max(1, workers)))))
    out = []
    for group in groups.values():
        n = -(-len(group) // size)  # as many batches as needed, of even sizes
        cut = -(-len(group) // n)
        out += [tuple(group[i:i + cut]) for i in range(0, len(group), cut)]
    return out


def resolve_executor(study: Study, executor: str | None, workers: int | None,
                     scheduler: str | None) -> tuple[str, int]:
    """The executor and worker count of a run, checked (before anything is deleted).

    Raises
    ------
    ConfigError
        An unknown executor, a worker count out of bounds, or Dask without its extra.
    """
    executor = executor or ("dask" if scheduler else study.executor.type)
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor: must be one of {', '.join(EXECUTORS)}, got "
                          f"{executor!r}")
    workers = int(workers or study.executor.workers or os.cpu_count() or 1)
    if not 1 <= workers <= MAX_WORKERS:
        raise ConfigError(f"--workers: must be in [1, {MAX_WORKERS}], got {workers}")
    if executor == "dask":
        _require_dask()
    # no more processes than runs
    return executor, max(1, min(workers, study.n_runs))


def _require_dask() -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise ConfigError("--executor dask needs the optional extra: pip install "
                          "'tfvs[dask]'") from None


def _save_bug(out: Path, exc: StudyRunError) -> Path | None:
    """The traceback of a run that raised a bug, in ``<output>/errors/<run_id>.txt``."""
    if len(exc.args) < 3:
        return None
    folder = out / ERRORS_DIR
    folder.mkdir(exist_ok=True)
    path = folder / f"{exc.args[1]}.txt"
    path.write_text(f"{exc.args[0]}\n\n{exc.args[2]}")
    return path


def run_study(
    study: Study,
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    fresh: bool = False,
    force: bool = False,
    security=None,
    lockstep: bool = True,
) -> StudyResult:
    """Run every closed loop of a study that is not already in its ``runs.jsonl``.

    The tables and figures are written by :func:`tfvs_cli.reports.study.run_and_report`.

    Parameters
    ----------
    study : Study
        Validated (:func:`tfvs_cli.config.study.load_study`).
    executor : {"processes", "serial", "dask"}, optional
        Default: the study's ``executor.type`` (``dask`` when ``scheduler`` is given).
    workers : int, optional
        Worker processes (default: the study's ``executor.workers``, else the core count).
    scheduler : str, optional
        Dask scheduler address ``tcp://HOST:PORT``; default a local Dask cluster.
    progress : bool
        Show a tqdm progress bar on stderr.
    fresh : bool
        Forget finished runs (delete runs.jsonl and the kept trajectories, if tfvs wrote
        them: :mod:`tfvs_cli.studies.manifest`) first.
    force : bool
        Append to a ``runs.jsonl`` that tfvs did not record as its own.
    security : distributed.security.Security, optional
        TLS options of a ``tls://`` scheduler.
    lockstep : bool
        Run the runs in batches of one method (:func:`batches`), the eligible ones in
        lockstep (:func:`execute_batch`); False runs them one by one (the old path).

    Returns
    -------
    StudyResult

    Raises
    ------
    KeyboardInterrupt
        Interrupted; the finished runs are stored and a rerun resumes.
    StudyRunError
        A run raised a bug; its traceback is in ``<output>/errors/<run_id>.txt``.
    """
    specs = expand_runs(study)
    executor, workers = resolve_executor(study, executor, workers, scheduler)
    out = study.output
    manifest = Manifest(out)
    jsonl = out / RUNS_JSONL
    if jsonl.exists() and not manifest.may_write(jsonl, force):
        raise ConfigError(f"{jsonl}: not written by tfvs (no entry in {out / MANIFEST}); move "
                          "it away or use --force")
    if fresh:
        manifest.remove(jsonl)
        for f in sorted((out / TRAJ_DIR).glob("*.npz")) if (out / TRAJ_DIR).is_dir() else []:
            manifest.remove(f)
        if (out / TRAJ_DIR).is_dir() and not any((out / TRAJ_DIR).iterdir()):
            (out / TRAJ_DIR).rmdir()
    out.mkdir(parents=True, exist_ok=True)
    manifest.add(jsonl)
    manifest.save()
    done = read_records(out / RUNS_JSONL)
    wanted = {s.run_id for s in specs}
    # A kept trajectory that went missing means the run must be redone for its figures.
    for rid in list(done):
        tf = done[rid].get("trajectory_file")
        if rid in wanted and tf and not (out / tf).exists():
            del done[rid]
    todo = [s for s in specs if s.run_id not in done]
    skipped = len(specs) - len(todo)
    # Seed-free runs: run the first of each twin group only, copy it to the others.
    reuse = study.executor.reuse_seed_free
    sources = {r["twin_key"]: r for r in done.values()
               if reuse and r.get("twin_key") and not r.get("reused_from")}
    to_run, to_copy, queued = [], [], set()
    for s in todo:
        k = s.twin_key if reuse else None
        if k is not None and (k in sources or k in queued):
            to_copy.append(s)
        else:
            to_run.append(s)
            if k is not None:
                queued.add(k)
    store = RunStore(out)
    bar = None
    if progress:
        from tfvs_cli.pipeline.progress import progress_bar

        bar = progress_bar(len(specs), f"study {study.name}", "run", initial=skipped)
    stats = {"ran": 0, "frames": 0, "busy": 0.0, "failed": 0}

    def on_result(spec, res):
        rec = store.add(spec, res)
        if rec.get("trajectory_file"):
            manifest.add(out / rec["trajectory_file"])
            manifest.save()
        done[rec["run_id"]] = rec
        if rec["twin_key"]:
            sources[rec["twin_key"]] = rec
        stats["ran"] += 1
        stats["frames"] += int(rec.get("iterations") or 0)
        stats["busy"] += float(rec.get("wall_s") or 0.0)
        stats["failed"] += not rec["converged"]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=stats["failed"], refresh=False)

    def on_batch(group, results):
        unfinished = False
        for spec, res in zip(group, results, strict=True):
            if res["record"]["status"] in UNFINISHED:
                unfinished = True  # interrupted: not a result; a rerun redoes it
            else:
                on_result(spec, res)
        if unfinished:
            raise KeyboardInterrupt

    items, on_item, run_item = to_run, on_result, execute_run
    if lockstep:
        items, on_item, run_item = batches(to_run, workers), on_batch, execute_batch
    t0 = time.perf_counter()
    try:
        if to_run:
            if executor == "serial":
                executors.serial(items, on_item, run_item)
            elif executor == "processes":
                executors.processes(items, on_item, run_item, workers)
            elif executor == "dask":
                executors.dask(items, on_item, run_item, workers, scheduler,
                               security=security)
            else:
                raise ValueError(f"unknown executor {executor!r}")
        for s in to_copy:
            rec = store.add_copy(s, sources[s.twin_key])
            done[rec["run_id"]] = rec
            if bar is not None:
                bar.update(1)
    except StudyRunError as exc:
        path = _save_bug(out, exc)
        if path is not None:
            raise StudyRunError(f"{exc.args[0]} (traceback in {path})") from exc
        raise
    finally:
        store.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    return StudyResult(out, len(specs), skipped, stats["ran"], wall, executor,
                       1 if executor == "serial" else workers, stats["frames"], stats["busy"],
                       [], len(to_copy), [done[s.run_id] for s in specs])
